"""The one interface of a dashboard session, whatever drives it: a live episode
(``LiveSession``), the Demo's tour (``TourSession``, a live session that walks
``DEMO_TOUR``) or a recording opened for replay (``ReplaySession``).

The API, the WebSocket and ``app.limits`` hold sessions as ``DashboardSession`` and use
nothing else: a request a session cannot honour (driving a replay, seeking a live
episode) is a ``SessionError`` (HTTP 409) raised by the session itself, never a probe of
what it happens to have.

Words: the *driver* is whoever drives the car (``rip``, ``person``, ``autopilot``,
``fallback``: the step table's ``driver``); the *pilot* is the one WebSocket connection
allowed to control a session (step, run, take over). On the wire the pilot keeps its
public name: ``role=operator``, the ``X-Operator`` header, the state's ``operator``.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Literal, Protocol, runtime_checkable

from rip_core.errors import RipError

if TYPE_CHECKING:
    from ..scene import SessionScene

log = logging.getLogger("ripdash.session")

SessionKind = Literal["live", "replay"]
#: ``paused`` | ``running`` | ``waiting`` (AdaRIP asked a person, or a takeover started, and
#: no input came yet: the loop holds) | ``done`` (episode or tour over; reset starts again)
Mode = Literal["paused", "running", "waiting", "done"]


class SessionError(RipError):
    """A request the session cannot honour now (HTTP 409)."""


@dataclass(frozen=True)
class Pilot:
    """The connection holding a session's control lock (``operator`` on the wire)."""

    id: str
    name: str
    since: float

    def public(self) -> dict[str, Any]:
        return {"id": self.id, "name": self.name, "since": self.since}


class Presence:
    """Who is connected to a session's WebSocket: at most one pilot, any number of viewers.
    The first connection asking to pilot gets the lock; a later one is served as a viewer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.pilot: Pilot | None = None
        self.viewers = 0

    def join(self, name: str, wants_to_pilot: bool) -> tuple[Pilot, bool]:
        """A new connection: returns (its identity, whether it holds the lock)."""
        import uuid

        me = Pilot(id=uuid.uuid4().hex[:8], name=(name or "operator")[:40], since=time.time())
        with self._lock:
            if wants_to_pilot and self.pilot is None:
                self.pilot = me
                return me, True
            self.viewers += 1
            return me, False

    def leave(self, me: Pilot, piloted: bool) -> None:
        with self._lock:
            if piloted:
                if self.pilot is not None and self.pilot.id == me.id:
                    self.pilot = None
            else:
                self.viewers = max(0, self.viewers - 1)

    def may_control(self, pilot_id: str | None) -> bool:
        """A REST control call: allowed while nobody holds the lock, or naming its holder."""
        p = self.pilot
        return p is None or pilot_id == p.id

    @property
    def watched(self) -> bool:
        return self.pilot is not None or self.viewers > 0

    def public(self) -> dict[str, Any] | None:
        p = self.pilot
        return None if p is None else p.public()


class Listeners:
    """The state stream's subscribers: callbacks run after every change (a failing one
    never stops the session)."""

    def __init__(self) -> None:
        self._listeners: list[Callable[[], None]] = []

    def subscribe(self, cb: Callable[[], None]) -> None:
        self._listeners.append(cb)

    def unsubscribe(self, cb: Callable[[], None]) -> None:
        if cb in self._listeners:
            self._listeners.remove(cb)

    def notify(self) -> None:
        for cb in list(self._listeners):
            try:
                cb()
            except Exception:
                log.debug("state listener failed", exc_info=True)

    def clear_listeners(self) -> None:
        self._listeners = []


class ScenePicks:
    """The candidate clicked in the scene or asked for by ``pick`` (the state's ``picked``)."""

    scene: "SessionScene | None"
    lock: threading.RLock
    picked: dict[str, Any] | None

    def pick(self, x: float, y: float) -> dict[str, Any] | None:
        if self.scene is None:
            raise SessionError("this session has no scene")
        with self.lock:
            info = self.scene.pick_point((x, y))
        if info is not None:
            self.picked = info
        return info

    def _on_pick(self, info: dict[str, Any]) -> None:  # a click in the scene (with Listeners)
        self.picked = info
        self.notify()


@runtime_checkable
class DashboardSession(Protocol):
    """What the API, the WebSocket and ``app.limits`` may use of a session."""

    id: str
    kind: SessionKind
    #: held while the session advances or changes; readers of several fields take it too
    lock: threading.RLock
    #: the session's own ``viser.ViserServer`` (None: drawn nowhere, e.g. in a test)
    server: Any
    scene: "SessionScene | None"
    #: the recording this session writes (live) or reads (replay); None: not recorded
    recording_dir: Path | None
    presence: Presence

    @property
    def closed(self) -> bool: ...

    def state(self, full: bool = False) -> dict[str, Any]:
        """What the page and the API show (``app.schemas.SessionState``); ``full`` adds the
        shown decision's plan arrays. Raises SessionError once the session is closed."""
        ...

    def subscribe(self, cb: Callable[[], None]) -> None: ...

    def unsubscribe(self, cb: Callable[[], None]) -> None: ...

    def notify(self) -> None: ...

    def step_decision(self) -> dict[str, float]:
        """One dashboard step (live: to the next decision; replay: the next row)."""
        ...

    def run(self, rate_hz: float | None = None) -> None: ...

    def pause(self, reason: str = "") -> None: ...

    def reset(self, seed: int | None = None, task: str | None = None) -> None: ...

    def take_over(self) -> None: ...

    def hand_back(self) -> None: ...

    def set_input(self, throttle: float, steer: float) -> None: ...

    def adapt(self, background: bool = True) -> None: ...

    def inspect(self, step: int) -> None:
        """Show the episode's decision at control step ``step`` (a click on the timeline)."""
        ...

    def seek(self, frame: int) -> None:
        """Show recorded row ``frame`` (a replay's slider)."""
        ...

    def pick(self, x: float, y: float) -> dict[str, Any] | None:
        """The shown candidate nearest the world point (x, y), or None within none's reach."""
        ...

    def pilot_left(self) -> None:
        """The pilot's connection dropped (the lock is already released)."""
        ...

    def close(self) -> None:
        """Stop: the episode ended and recorded, the session's thread joined."""
        ...

    def release(self) -> None:
        """After ``close``: drop what the session held (episode, agent, scene, tables) at once."""
        ...
