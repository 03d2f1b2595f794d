"""A recording opened in the dashboard: the same scene and state as the live session
drew, read from the recorded rows, with a timeline to scrub (``seek``) or play (``run``).
It cannot be driven: the driving calls are refused with a ``SessionError``."""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from .rows import Timeline, infraction_counts, label_world, row_events, shown
from .protocol import Listeners, Mode, Presence, ScenePicks, SessionError, SessionKind

DRIVE_REFUSED = "a replay cannot be driven; start a live session"


class ReplaySession(Listeners, ScenePicks):
    """One recording directory, one row shown at a time (``DashboardSession``)."""

    kind: SessionKind = "replay"

    def __init__(self, recording_dir, viser_server) -> None:
        from rip_core.recording import read_recording, recording_info

        from ..scene import SessionScene

        super().__init__()
        self.dir = Path(recording_dir)
        self.info = recording_info(self.dir)
        self.df = read_recording(self.dir)
        if not len(self.df):
            raise SessionError(f"{self.dir}: the recording has no steps")
        self.id = "replay-" + uuid.uuid4().hex[:6]
        self.lock = threading.RLock()
        self.presence = Presence()
        self.server = viser_server
        self.recording_dir: Path | None = self.dir
        self.frame_i = 0
        self.mode: Mode = "paused"
        self.rate_hz = 10.0
        self.picked: dict | None = None
        self._closed = False
        self._task = None
        self._decision = None
        self._episodes: dict[int, dict[str, Any]] = {}  # episode -> its rows' timeline, events, meta
        self._worlds: dict[str, Any] = {}
        self.scene = SessionScene(viser_server, title=f"replay · {self.dir.name}", on_pick=self._on_pick)
        self.seek(0)
        self._thread = threading.Thread(target=self._loop, name=f"replay-{self.id}", daemon=True)
        self._thread.start()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- the recording ------------------------------------------------------------------
    def _map_for(self, task: str) -> None:
        from rip_core.world.env import World

        if task != self._task:
            w = self._worlds.get(task) or World(task)
            self._worlds[task] = w
            row = self.df[self.df.task == task]
            K = len(next((l for l in row.loglik if l is not None), [[0]]))
            self.scene.set_map(w.road_map, max(K, 1))
            self._task = task

    def _meta(self, episode_index: int) -> dict:
        return next((e for e in self.info.get("episodes", []) if e.get("episode_index") == episode_index), {})

    def _episode(self, episode_index: int) -> dict[str, Any]:
        """An episode's positions in the table, its whole timeline (as the live page built
        it), every row's event-log entries and its end, computed once."""
        if episode_index in self._episodes:
            return self._episodes[episode_index]
        df = self.df
        pos = np.flatnonzero((df.episode_index == episode_index).to_numpy())
        recs = df.iloc[pos].to_dict("records")
        meta = self._meta(episode_index)
        tl = Timeline(episode_index, frames=True)
        events = []
        for i, r in zip(pos, recs):
            tl.add(r, frame=int(i))
            events.append(row_events(r))
        end = None
        last = recs[-1]
        if meta.get("end_reason"):
            end = {"why": str(meta["end_reason"]), "driver": str(meta.get("end_driver", "")), "episode_index": int(episode_index), "t": round(float(last["timestamp"]), 2), "task": str(last["task"])}
            if not meta.get("aborted"):  # it ended by itself, as the live timeline marks it
                tl.end(last, end["why"], frame=int(pos[-1]))
        out = {"pos": pos, "rows": recs, "timeline": tl.data, "events": events, "end": end, "meta": meta}
        self._episodes[episode_index] = out
        return out

    def _episode_starts(self) -> dict[str, int]:
        ei = self.df.episode_index.to_numpy()
        return {str(int(e)): int(np.flatnonzero(ei == e)[0]) for e in np.unique(ei)}

    # -- showing a row ------------------------------------------------------------------
    def seek(self, frame: int) -> None:
        """Draw recorded row ``frame`` as the live session drew it (``frame_from_row``):
        the last decision's plans, the latest label known by then (``label_frame``)."""
        from ..scene import frame_from_row

        with self.lock:
            n = len(self.df)
            if not 0 <= frame < n:
                raise ValueError(f"frame must be in 0..{n - 1}, got {frame}")
            self.frame_i = int(frame)
            r = self.df.iloc[self.frame_i]
            self._map_for(r.task)
            e = self._episode(int(r.episode_index))
            k = int(np.searchsorted(e["pos"], self.frame_i))  # r's place in its episode
            ep = e["rows"][: k + 1]
            d = next((x for x in reversed(ep) if bool(x["decision"])), None)
            # the latest label known by this row (the live scene drew the last one completed)
            known = [x for x in e["rows"] if 0 <= int(x["label_frame"]) <= int(r.frame_index)]
            latest = max(known, key=lambda x: (int(x["label_frame"]), int(x["frame_index"])), default=None)
            expert = None if latest is None else label_world(latest)
            self.scene.draw(frame_from_row(r, d, expert_plan=expert, destination=e["meta"].get("destination")))
            self._decision = d
            self.notify()

    def inspect(self, step: int) -> None:
        """A click on the timeline: seek to control step ``step`` of the episode shown."""
        r = self.df.iloc[self.frame_i]
        pos = np.flatnonzero(((self.df.episode_index == r.episode_index) & (self.df.frame_index == step)).to_numpy())
        if not len(pos):
            raise ValueError(f"step {step!r} is not in episode {int(r.episode_index)} of this recording")
        self.mode = "paused"
        self.seek(int(pos[0]))

    def step_decision(self) -> dict[str, float]:
        if self.frame_i + 1 >= len(self.df):
            raise SessionError("end of the recording")
        self.seek(self.frame_i + 1)
        return {}

    def run(self, rate_hz: float | None = None) -> None:
        if rate_hz:
            self.rate_hz = float(rate_hz)
        self.mode = "running"
        self.notify()

    def pause(self, reason: str = "") -> None:
        self.mode = "paused"
        self.notify()

    def _loop(self) -> None:
        while not self._closed:
            if self.mode == "running":
                try:
                    self.step_decision()
                except SessionError:
                    self.mode = "paused"
                    self.notify()
                time.sleep(1.0 / self.rate_hz)
            else:
                time.sleep(0.1)

    # -- refused ------------------------------------------------------------------------
    def take_over(self) -> None:
        raise SessionError(DRIVE_REFUSED)

    def hand_back(self) -> None:
        raise SessionError(DRIVE_REFUSED)

    def set_input(self, throttle: float, steer: float) -> None:
        raise SessionError(DRIVE_REFUSED)

    def adapt(self, background: bool = True) -> None:
        raise SessionError(DRIVE_REFUSED)

    def reset(self, seed: int | None = None, task: str | None = None) -> None:
        raise SessionError(DRIVE_REFUSED)

    def pilot_left(self) -> None:
        self.notify()

    # -- state --------------------------------------------------------------------------
    def state(self, full: bool = False) -> dict[str, Any]:
        """What the page and the API show (``app.schemas.ReplayState``), read from the
        recorded rows as the live session reads its own."""
        with self.lock:
            if self._closed:
                raise SessionError("session is closed")
            r = self.df.iloc[self.frame_i]
            ep_i = int(r.episode_index)
            e = self._episode(ep_i)
            k = int(np.searchsorted(e["pos"], self.frame_i))
            d = self._decision
            events = [x for evs in e["events"][: k + 1] for x in evs]
            end = e["end"]
            if end is not None and k == len(e["pos"]) - 1:  # the episode's end, once the replay gets there
                events.append({"kind": "episode_end", "step": int(r.frame_index), "t": end["t"], "driver": end["driver"], "what": end["why"]})
            infr = infraction_counts(e["rows"][: k + 1])
            return {
                "id": self.id,
                "kind": self.kind,
                "recording": self.dir.name,
                "mode": self.mode,
                "reason": "",
                "frame": self.frame_i,
                "frames": len(self.df),
                "step": int(r.frame_index),
                "episode_index": ep_i,
                "task": str(r.task),
                "seed": int(r.seed),
                **shown(r, d, 0),
                "model_version": int(r.model_version),
                "infractions": int(sum(infr.values())),
                "infractions_by_kind": infr,
                "events": events[-20:],
                "takeover_allowed": False,
                "operator": self.presence.public(),
                "viewers": self.presence.viewers,
                "picked": self.picked,
                "scenes": self.info.get("scenes", []),
                "viser_port": self.server.get_port(),
                "timeline": e["timeline"],
                "episode_frames": len(e["pos"]),  # the slider counts this episode's steps
                "episode_first_frame": int(e["pos"][0]),
                "episode_starts": self._episode_starts(),  # episode -> its first frame (the episode picker)
                "last_end": end,
                "buffer_size": None,
                "adapting": False,
            }

    def close(self) -> None:
        self._closed = True
        self.clear_listeners()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2)  # the player stops within 0.1 s (or one frame at its rate)

    def release(self) -> None:
        for name in ("scene", "df", "_worlds", "_episodes", "_decision"):
            setattr(self, name, None)
        self.clear_listeners()
