"""A person's demonstrations count, end to end: the dashboard under a real uvicorn on
127.0.0.1, driven only through its REST API and session WebSocket.

1. RIP drives the scene (task, seed) alone: the u of its decisions, its success.
2. The same scene again: a scripted person takes over at the first decision and drives it
   to its end over the WebSocket (keys as the page sends them, with its heartbeat). The
   person decides like the autopilot: a twin of the scene (the same task and seed, the
   same commands) runs in the test, the autopilot picks each decision's command there,
   and the person sends the keys that produce it (``PersonConfig``'s mapping, inverted).
   The twin checks itself against the server's position after every decision.
3. "Adapt now" (``POST .../adapt``), then the same scene again, RIP alone: the median u
   of that episode falls well below the first one's and it succeeds if the first did;
   the state's ``adaptation`` says the same.

The scene was measured (benchmarks/adaptation/README.md, "The person's scene"); the
assertion compares medians over whole episodes with a wide margin.
"""

from __future__ import annotations

import asyncio
import json
import math
import time

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
websockets = pytest.importorskip("websockets")
pytest.importorskip("uvicorn")
pytest.importorskip("viser")

#: the scene: an even-indexed task (tau's calibration tasks, not a reported curve task),
#: short (the autopilot arrives in about 20 s), where the shipped ensemble is unsure
TASK, SEED = "AbnormalTurns4-v0", 0
#: the adapted episode's median u is at most this share of the unadapted one's (measured
#: with the shipped ensemble: 2.82 -> 1.77, 0.63; both episodes arrive)
U_RATIO = 0.8


def decisions_until_done(client, sid: str, chunk: int = 20) -> dict:
    """Step RIP (query off: it drives alone) to the episode's end -> the last state."""
    while True:
        st = client.get(f"/api/sessions/{sid}", params={"plan": False}).json()
        if st["done"]:
            return st
        r = client.post(f"/api/sessions/{sid}/step", json={"n": chunk})
        assert r.status_code in (200, 409), r.text  # 409: the episode ended inside the chunk


class ScriptedPerson:
    """Keys that drive like the autopilot, chosen on a twin of the server's scene."""

    def __init__(self, task: str, seed: int) -> None:
        from rip_core.adarip import PersonConfig, PersonExpert
        from rip_core.world.env import World
        from rip_core.world.expert import Autopilot

        self.world = World(task)
        self.world.reset(seed)
        self.autopilot = Autopilot()
        self.autopilot.reset(self.world)
        self.cfg = PersonConfig(release_s=None)
        self.hands = PersonExpert(self.cfg)  # the server's mapping from keys to the car, on the twin

    def keys(self) -> tuple[float, float]:
        """(throttle, steer) in [-1, 1] whose command is nearest the autopilot's now."""
        acc, steer = self.autopilot.control(self.world)
        c, v = self.cfg, float(self.world.ego.speed)
        if acc >= 0:
            throttle = acc / c.acc_max
        else:  # braking: the mapping adds the coast-down drag; gentler than coasting -> coast
            throttle = min(0.0, (acc + (c.rolling_acc + c.drag_per_m * v * v if v > 0.05 else 0.0)) / c.brake_max)
        return float(np.clip(throttle, -1, 1)), float(np.clip(steer / c.steer_max, -1, 1))

    def drive_twin(self, keys: tuple[float, float], steps: int) -> None:
        self.hands.set_input(*keys)
        for _ in range(steps):
            acc, steer = self.hands.control(self.world)
            self.world.step(acc, steer)


async def person_drives(live, client, sid: str, person: ScriptedPerson, every: int) -> dict:
    """Take over at the first decision and drive the episode to its end over the WebSocket."""
    uri = f"{live.ws_url}/ws/sessions/{sid}?role=operator&name=person"
    async with websockets.connect(uri) as ws:
        assert json.loads(await ws.recv())["role"] == "operator"
        keys = [0.0, 0.0]

        async def until_ack(action: str, timeout: float = 60.0) -> dict:
            while True:
                m = json.loads(await asyncio.wait_for(ws.recv(), timeout))
                if m.get("type") == "error":
                    raise AssertionError(m)
                if m.get("type") == "ack" and m["action"] == action:
                    return m

        async def heartbeat() -> None:  # the page's input worker resends the held keys every 100 ms
            while True:
                await ws.send(json.dumps({"type": "control", "throttle": keys[0], "steer": keys[1]}))
                await asyncio.sleep(0.1)

        await ws.send(json.dumps({"type": "cmd", "action": "takeover"}))
        await until_ack("takeover")
        beat = asyncio.create_task(heartbeat())
        try:
            while True:
                keys[:] = person.keys()
                await ws.send(json.dumps({"type": "control", "throttle": keys[0], "steer": keys[1]}))
                await ws.send(json.dumps({"type": "cmd", "action": "step"}))
                await until_ack("step")
                person.drive_twin(tuple(keys), every)
                st = await asyncio.to_thread(lambda: client.get(f"/api/sessions/{sid}", params={"plan": False}).json())
                twin = person.world.ego.position
                assert math.dist(st["position"], (float(twin[0]), float(twin[1]))) < 1e-3, f"the twin lost the server's car at step {st['step']}"
                if st["done"]:
                    return st
        finally:
            beat.cancel()


def test_a_persons_takeover_then_adapt_now_lowers_u_on_that_scene(tmp_path, start_server, one_thread, unlocked):
    t0 = time.time()
    with start_server(tmp_path / "recordings") as live, httpx.Client(base_url=live.url, timeout=120) as client:
        r = client.post("/api/sessions", json={"task": TASK, "seed": SEED, "query": "off", "record": False})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        # 1. RIP alone, before any update
        first = decisions_until_done(client, sid)
        u0, end0 = np.median(first["timeline"]["u"]), first["last_end"]
        assert first["model_version"] == 0 and first["adaptation"] is None
        # 2. the person drives the same scene
        client.post(f"/api/sessions/{sid}/reset", json={"seed": SEED}).raise_for_status()
        person = ScriptedPerson(TASK, SEED)
        every = int(round(person.world.config.sim_hz / 5))  # control steps per decision (5 Hz decisions)
        drove = asyncio.run(person_drives(live, client, sid, person, every))
        assert drove["last_end"]["why"] == "success", drove["last_end"]
        assert drove["buffer_size"] >= 50 and drove["counters"]["takeovers"] == 1  # every decision with 4 s of the person's driving after it
        marks = {m["driver"] for m in drove["timeline"]["marks"]}
        assert "person" in marks
        # 3. Adapt now, then the same scene again, once the control lock has left with the WebSocket
        assert unlocked(client, sid, 30, {"plan": False})["operator"] is None, "the control lock outlived its WebSocket by 30 s"
        r = client.post(f"/api/sessions/{sid}/adapt", params={"wait": True})
        assert r.status_code == 200, r.text
        v = r.json()
        assert v["model_version"] == 1 and v["adapt_error"] is None, v
        client.post(f"/api/sessions/{sid}/reset", json={"seed": SEED}).raise_for_status()
        after = decisions_until_done(client, sid)
        u1, end1 = np.median(after["timeline"]["u"]), after["last_end"]
        client.delete(f"/api/sessions/{sid}")
    print(f"\nu median {u0:.3g} -> {u1:.3g}; ends {end0['why']} -> {end1['why']}; {len(first['timeline']['u'])} and {len(after['timeline']['u'])} decisions; {drove['buffer_size']} demonstrations; {after['adaptation']['line']}; {time.time() - t0:.0f} s")
    assert u1 <= U_RATIO * u0, f"median u on the scene {u0:.3g} before the update, {u1:.3g} after"
    if end0["why"] == "success":
        assert end1["why"] == "success", (end0, end1)
    # the page's figures: RIP's drive of this scene after the update against its drive before
    eff = after["adaptation"]
    assert eff["model_version"] == 1 and eff["after"]["model_version"] == 1 and eff["before"]["model_version"] == 0
    assert eff["after"]["u_median"] == pytest.approx(u1, rel=1e-3) and eff["before"]["u_median"] == pytest.approx(u0, rel=1e-3)
    assert eff["after"]["rip_steps"] == eff["after"]["steps"]  # RIP drove all of it (no queries)
    assert eff["line"].startswith("adaptation lowered u on this scene")
