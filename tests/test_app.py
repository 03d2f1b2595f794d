"""The dashboard against a real uvicorn on 127.0.0.1 (httpx, websockets): sessions,
PlanResult shapes in the state, takeover over the WebSocket, recordings, bad input,
access control, the scene's coordinate mapping, and `rip serve` as a process."""

from __future__ import annotations

import asyncio
import io
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")
websockets = pytest.importorskip("websockets")
uvicorn = pytest.importorskip("uvicorn")
pytest.importorskip("viser")

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def live(tmp_path_factory, start_server):
    with start_server(tmp_path_factory.mktemp("recordings")) as srv:
        yield srv


@pytest.fixture()
def client(live):
    with httpx.Client(base_url=live.url, timeout=60) as c:
        yield c


def create(client, **kw) -> dict:
    body = {"task": "Town-v0", "seed": 0, "query": "off", **kw}
    r = client.post("/api/sessions", json=body)
    assert r.status_code == 201, r.text
    return r.json()


# ----------------------------------------------------------------------------- life cycle


def test_session_life_cycle(client):
    st = create(client)
    sid = st["id"]
    assert st["mode"] == "paused" and st["step"] == 0 and st["driver"] == "rip"
    assert sid in [s["id"] for s in client.get("/api/sessions").json()]
    page = client.get("/")
    assert page.status_code == 200 and "viser" in page.text  # the operator page embeds the scene
    assert "<div id=\"root\">" in client.get("/viser/").text  # viser's client from our origin
    r = client.post(f"/api/sessions/{sid}/step", json={"n": 2})
    assert r.status_code == 200 and r.json()["step"] == 4  # 2 decisions x 2 control steps (5 Hz of 10 Hz)
    assert client.post(f"/api/sessions/{sid}/run", json={"rate_hz": 20}).json()["mode"] == "running"
    t0 = time.time()
    while client.get(f"/api/sessions/{sid}", params={"plan": False}).json()["step"] < 10 and time.time() - t0 < 20:
        time.sleep(0.05)
    paused = client.post(f"/api/sessions/{sid}/pause").json()
    assert paused["mode"] == "paused" and paused["step"] >= 10
    time.sleep(0.3)
    assert client.get(f"/api/sessions/{sid}").json()["step"] == client.get(f"/api/sessions/{sid}").json()["step"]
    reset = client.post(f"/api/sessions/{sid}/reset", json={"seed": 3}).json()
    assert reset["step"] == 0 and reset["seed"] == 3 and reset["episode_index"] == 1
    d = client.delete(f"/api/sessions/{sid}")
    assert d.status_code == 200
    assert client.get(f"/api/sessions/{sid}").status_code == 404


def test_state_has_plan_result_with_shapes(client):
    st = create(client, K=5, planner="sample")
    sid = st["id"]
    s = client.post(f"/api/sessions/{sid}/step").json()
    p = s["plan"]
    cand = np.array(p["candidates"])
    N, T, two = cand.shape
    ll = np.array(p["loglik"])
    assert two == 2 and T == 8 and N >= 64 and s["num_candidates"] == N
    assert ll.shape == (5, N) and s["num_members"] == 5
    assert np.array(p["score"]).shape == (N,)
    assert 0 <= p["chosen"] < N
    assert np.allclose(np.array(p["plan"]), cand[p["chosen"]])
    assert np.allclose(p["loglik_chosen"], ll[:, p["chosen"]])
    assert math.isclose(p["u"], float(np.var(ll[:, p["chosen"]])), rel_tol=1e-4, abs_tol=1e-6)  # Eq. (var)
    assert s["u"] == p["u"] and set(s["timings"]) == {"simulate_ms", "plan_ms", "draw_ms", "record_ms"}
    # a click near a candidate reports its per-member log-likelihoods, score and variance
    from rip_core.world.geometry import ego_to_world

    n = int(np.argmax(np.linalg.norm(cand[:, -1], axis=-1)))
    tip = ego_to_world(cand[n, -1], np.array(s["position"]), s["heading"])
    info = client.post(f"/api/sessions/{sid}/pick", json={"x": float(tip[0]), "y": float(tip[1])}).json()
    assert len(info["loglik"]) == 5 and math.isclose(info["variance"], float(np.var(info["loglik"])), rel_tol=1e-6)
    assert np.allclose(info["loglik"], ll[:, info["index"]], atol=1e-4)
    assert client.get(f"/api/sessions/{sid}").json()["picked"]["index"] == info["index"]
    client.delete(f"/api/sessions/{sid}")
    small = create(client, K=3)  # the first 3 members of the shipped ensemble
    p3 = client.post(f"/api/sessions/{small['id']}/step").json()["plan"]
    assert np.array(p3["loglik"]).shape[0] == 3
    client.delete(f"/api/sessions/{small['id']}")


# ----------------------------------------------------------------------------- takeover


def documented(message: dict) -> dict:
    """A session WebSocket message fits its documented model (app.schemas.messages), and
    carries no key the model leaves out."""
    from app.schemas import WsAck, WsError, WsHello, WsLiveState, WsReplayState

    model = {"hello": WsHello, "ack": WsAck, "error": WsError}.get(message["type"]) or (WsReplayState if message.get("kind") == "replay" else WsLiveState)
    model.model_validate(message)
    assert set(message) <= set(model.model_fields), (message["type"], set(message) - set(model.model_fields))
    return message


async def _ws_takeover(live, sid: str) -> dict:
    uri = f"{live.ws_url}/ws/sessions/{sid}?role=operator&name=tester"
    async with websockets.connect(uri) as ws:
        hello = documented(json.loads(await ws.recv()))
        assert hello["type"] == "hello" and hello["role"] == "operator"

        async def until(pred, timeout=30.0):
            t0 = time.time()
            while time.time() - t0 < timeout:
                m = documented(json.loads(await asyncio.wait_for(ws.recv(), timeout)))
                if pred(m):
                    return m
            raise AssertionError("no such message")

        # a second operator is refused the lock and sees who holds it
        async with websockets.connect(f"{live.ws_url}/ws/sessions/{sid}?role=operator&name=other") as ws2:
            h2 = documented(json.loads(await ws2.recv()))
            assert h2["role"] == "viewer" and h2["locked"] and h2["operator"]["name"] == "tester"
        await ws.send(json.dumps({"type": "cmd", "action": "takeover"}))
        await until(lambda m: m.get("type") == "ack" and m["action"] == "takeover")
        speeds = []
        for i in range(40):  # full throttle for 8 decisions, then coast: 8 s of person driving
            await ws.send(json.dumps({"type": "control", "throttle": 1.0 if i < 8 else 0.0, "steer": 0.0}))
            await ws.send(json.dumps({"type": "cmd", "action": "step"}))
            await until(lambda m: m.get("type") == "ack" and m["action"] == "step")
        await ws.send(json.dumps({"type": "control", "throttle": float("nan"), "steer": 0.0}))
        err = await until(lambda m: m.get("type") == "error")
        assert "finite" in err["message"]
        st = await until(lambda m: m.get("type") == "state" and m["step"] >= 82)
        return st


def first_person_step(state: dict) -> int:
    return next(m["step"] for m in state["timeline"]["marks"] if m["driver"] == "person")


def test_takeover_over_websocket_drives_and_labels(live, client, unlocked):
    sid = create(client, seed=4, query="off")["id"]  # seed 4: a straight enough road ahead for 8 s without steering
    before = client.post(f"/api/sessions/{sid}/step", json={"n": 1}).json()
    assert before["driver"] == "rip" and before["buffer_size"] == 0
    st = asyncio.run(_ws_takeover(live, sid))
    assert st["driver"] == "person" and st["intervening"]
    assert st["speed"] > before["speed"]  # full throttle (3 m/s2) for 1.6 s, then 6.4 s of coasting down
    assert st["buffer_size"] >= 15  # every decision with a driven 4 s future became (x, y)
    assert st["counters"]["takeovers"] == 1
    # the WebSocket closed during the takeover: the session paused safely
    after = unlocked(client, sid, 5)
    assert after["mode"] == "paused" and "lost" in after["reason"] and after["operator"] is None
    assert client.post(f"/api/sessions/{sid}/step").status_code == 409  # no stale input drives on
    # "Adapt now": the update runs on the buffer and the model version increments
    v = client.post(f"/api/sessions/{sid}/adapt", params={"wait": True}).json()
    assert v["model_version"] == 1 and v["counters"]["updates"] == 1
    hb = client.post(f"/api/sessions/{sid}/handback").json()
    assert hb["takeover_allowed"]
    rec = client.delete(f"/api/sessions/{sid}").json()["recording"]
    # the replay names every event as live did (the takeover included): both read the record's
    rp = client.post(f"/api/recordings/{rec}/replay").json()
    end = client.post(f"/api/sessions/{rp['id']}/seek", json={"frame": rp["frames"] - 1}).json()
    client.delete(f"/api/sessions/{rp['id']}")
    marks = lambda st: [(m["kind"], m["step"], m["driver"]) for m in st["timeline"]["marks"]]
    assert marks(end) == marks(hb) and ("takeover", first_person_step(hb), "person") in marks(hb)
    assert [e for e in end["events"] if e["kind"] != "episode_end"][-5:] == hb["events"][-5:]
    # the recording says who drove, with the person's labels
    from rip_core.recording import read_recording

    df = read_recording(live.recordings / rec)
    assert (df.driver == "person").sum() >= 70 and (df.driver == "rip").sum() >= 2
    assert df.intervention_start.sum() == 1
    first = int(df.index[df.intervention_start][0])
    assert df.driver[first] == "person" and df.driver[first - 1] == "rip"
    person_acc = df.acceleration[(df.driver == "person")].to_numpy()
    assert np.isclose(person_acc[:10], 3.0).all()  # throttle 1 -> PersonConfig.acc_max
    v = df.ego_speed[df.driver == "person"].to_numpy()
    assert v.max() > before["speed"] + 3.0 and v[-1] < v.max() - 1.0  # throttle, then released: it slows
    labelled = df[df.label_plan.notna()]
    assert len(labelled) >= 15 and (labelled.driver == "person").all()
    assert np.array(list(labelled.label_plan.iloc[0])).shape == (8, 2)


def test_human_query_pauses_until_a_person_answers(client):
    sid = create(client, query="human", tau=0.0, seed=4)["id"]  # tau 0: RIP asks at the first decision
    client.post(f"/api/sessions/{sid}/run", json={"rate_hz": 20})
    t0 = time.time()
    while (st := client.get(f"/api/sessions/{sid}", params={"plan": False}).json())["mode"] != "waiting" and time.time() - t0 < 10:
        time.sleep(0.05)
    assert st["mode"] == "waiting" and st["reason"].startswith("AdaRIP asks") and st["counters"]["queries"] == 1
    time.sleep(0.4)
    held = client.get(f"/api/sessions/{sid}", params={"plan": False}).json()
    assert held["step"] == st["step"] and held["mode"] == "waiting"  # nobody answered: nothing moves
    assert client.post(f"/api/sessions/{sid}/step").status_code == 409
    assert client.post(f"/api/sessions/{sid}/control", json={"throttle": 0.5, "steer": 0.0}).status_code == 200
    t0 = time.time()
    while (st := client.get(f"/api/sessions/{sid}", params={"plan": False}).json())["step"] < held["step"] + 6 and time.time() - t0 < 10:
        time.sleep(0.05)
    assert st["driver"] == "person" and st["mode"] == "running"
    client.delete(f"/api/sessions/{sid}")


# ----------------------------------------------------------------------------- recordings


def test_recording_read_back_with_pandas(live, client):
    import pandas as pd

    from rip_core.recording import COLUMNS

    st = create(client, seed=1, name="readback-test")
    sid = st["id"]
    client.post(f"/api/sessions/{sid}/step", json={"n": 5})
    listing = {r["name"]: r for r in client.get("/api/recordings").json()}
    assert "readback-test" in listing
    client.delete(f"/api/sessions/{sid}")  # ends the episode: parquet + .viser written
    d = live.recordings / "readback-test"
    pq = d / "data" / "chunk-000" / "episode_000000.parquet"
    df = pd.read_parquet(pq)
    assert list(df.columns) == list(COLUMNS)
    assert len(df) == 10 and list(df.frame_index) == list(range(10))  # one row per control step
    dec = df[df.decision]
    assert len(dec) == 5 and (dec.chosen >= 0).all()
    assert np.array([list(x) for x in dec.loglik.iloc[0]]).shape[0] == 5
    assert (df.task == "Town-v0").all() and (df.seed == 1).all() and (df.model_version == 0).all()
    info = json.loads((d / "meta" / "info.json").read_text())
    assert info["total_frames"] == 10 and info["session"]["seed"] == 1
    assert (d / "scene" / "episode_000000.viser").stat().st_size > 1000
    assert len((d / "meta" / "episodes.jsonl").read_text().splitlines()) == 1
    z = client.get("/api/recordings/readback-test/download")
    assert z.status_code == 200
    names = zipfile.ZipFile(io.BytesIO(z.content)).namelist()
    assert "readback-test/data/chunk-000/episode_000000.parquet" in names and "readback-test/meta/info.json" in names
    f = client.get("/api/recordings/readback-test/files/scene/episode_000000.viser")
    assert f.status_code == 200 and len(f.content) > 1000
    assert client.get("/api/recordings/readback-test/files/../../x").status_code == 404
    # open it in the dashboard: a replay session with a timeline to scrub
    rp = client.post("/api/recordings/readback-test/replay")
    assert rp.status_code == 201 and rp.json()["kind"] == "replay" and rp.json()["frames"] == 10
    rid = rp.json()["id"]
    sk = client.post(f"/api/sessions/{rid}/seek", json={"frame": 7}).json()
    assert sk["frame"] == 7 and sk["t"] == pytest.approx(float(df.timestamp[7])) and sk["speed"] == pytest.approx(float(df.ego_speed[7]))
    assert client.post(f"/api/sessions/{rid}/seek", json={"frame": 10}).status_code == 422
    assert client.post(f"/api/sessions/{rid}/takeover").status_code == 409
    client.delete(f"/api/sessions/{rid}")


def test_replay_draws_the_live_frame_from_the_same_rows(live, client):
    """Live and replay build the frame from the same step-table rows: the last live frame
    and the replay of that row match, and the replay's timeline and sidebar are filled."""
    st = create(client, seed=2, name="same-frame")
    sid = st["id"]
    client.post(f"/api/sessions/{sid}/step", json={"n": 4})
    sess = live.app.state.rip.sessions[sid]
    lf = sess.scene.last
    live_state = client.get(f"/api/sessions/{sid}", params={"plan": False}).json()
    client.delete(f"/api/sessions/{sid}")
    rp = client.post("/api/recordings/same-frame/replay").json()
    rid = rp["id"]
    seek = client.post(f"/api/sessions/{rid}/seek", json={"frame": rp["frames"] - 1}).json()
    rf = live.app.state.rip.sessions[rid].scene.last
    assert rf.t == lf.t and rf.driver == lf.driver and rf.chosen == lf.chosen >= 0
    np.testing.assert_array_equal(rf.ego, lf.ego)
    np.testing.assert_array_equal(rf.decision_pose, lf.decision_pose)  # the pose before the decision
    for name in ("traffic", "candidates", "loglik", "score", "goals"):  # float32 columns: equal up to their storage
        np.testing.assert_allclose(getattr(rf, name), getattr(lf, name), rtol=1e-6, atol=1e-5, err_msg=name)
    assert rf.u == pytest.approx(lf.u) and rf.tau == pytest.approx(lf.tau)
    # the timeline: one point per decision with u, tau and the markers, as live showed it
    rep_tl, live_tl = seek["timeline"], live_state["timeline"]
    assert len(rep_tl["t"]) == len(live_tl["t"]) == 4
    for k in ("t", "u", "tau", "step"):
        np.testing.assert_allclose(np.asarray(rep_tl[k], dtype=float), np.asarray(live_tl[k], dtype=float), err_msg=k)
    assert [(m["kind"], m["step"]) for m in rep_tl["marks"]] == [(m["kind"], m["step"]) for m in live_tl["marks"]]
    # one state: the sidebar shows the frame the scene drew (same t, driver, u)
    assert live_state["t"] == pytest.approx(lf.t) and live_state["driver"] == lf.driver and live_state["u"] == pytest.approx(lf.u)
    # the sidebar: candidates and members of the shown decision, the events so far
    assert seek["num_candidates"] == live_state["num_candidates"] == len(lf.candidates) > 0
    assert seek["num_members"] == live_state["num_members"] == 5
    # the episode's end, explained: the session was deleted mid-episode, with RIP driving
    assert seek["events"] == [{"kind": "episode_end", "step": 7, "t": pytest.approx(0.8), "driver": "rip", "what": "closed"}]
    assert seek["last_end"]["why"] == "closed" and seek["last_end"]["driver"] == "rip"

    async def streamed() -> dict:  # a replay's WebSocket stream fits its documented messages too
        async with websockets.connect(f"{live.ws_url}/ws/sessions/{rid}?role=viewer") as ws:
            assert documented(json.loads(await ws.recv()))["role"] == "viewer"
            while (m := documented(json.loads(await asyncio.wait_for(ws.recv(), 30))))["type"] != "state":
                pass
            return m

    st = asyncio.run(streamed())
    assert st["kind"] == "replay" and st["frame"] == seek["frame"] and st["timeline"] == seek["timeline"]
    client.delete(f"/api/sessions/{rid}")


def test_demo_tour_goes_town_ood_adapted_and_ends_with_a_summary(client):
    """The Demo's tour through the API: Town, the OOD scene, the same scene again, then a
    summary; it ends (no loop), and further steps are refused with a message."""
    from app.session import DEMO_TOUR

    st = client.post("/api/demo", json={"seconds": 1.0, "run": False})
    assert st.status_code == 201
    st = st.json()
    sid = st["id"]
    assert st["demo"] and st["task"] == "Town-v0" and st["query_mode"] == "autopilot"
    assert [x["stage"] for x in st["demo_tour"]["stages"]] == ["town", "ood", "adapted"]
    seen = [st["task"]]
    for _ in range(20):
        r = client.post(f"/api/sessions/{sid}/step", json={"n": 1})
        if r.status_code == 409:
            break
        seen.append(r.json()["task"])
    st = client.get(f"/api/sessions/{sid}", params={"plan": False}).json()
    assert "demo is over" in r.json()["detail"]
    assert list(dict.fromkeys(seen)) == list(dict.fromkeys(x["task"] for x in DEMO_TOUR))
    tour = st["demo_tour"]
    assert [e["stage"] for e in tour["log"]] == ["town", "ood", "adapted"] and tour["summary"]
    assert all(e["u_median"] is not None and e["decisions"] >= 2 for e in tour["log"])
    assert st["mode"] == "done" and st["reason"].startswith("the Demo is over") and "median u" in tour["summary"]
    assert st["episode_index"] == 2  # three episodes, the last one stays on screen
    client.delete(f"/api/sessions/{sid}")


def test_demo_scenes_are_sound_for_the_autopilot(one_thread):
    """The tour's scenes are ones the autopilot drives for the demo's time
    without a collision or leaving the road (the whole tour, RIP asking and the autopilot
    answering, is the slow test below)."""
    from app.session import DEMO_SECONDS, DEMO_TOUR
    from rip_core.agents import AgentSpec, build_agent
    from rip_core.loop.episode import Episode, EpisodeConfig

    for task, seed in dict.fromkeys((x["task"], int(x["seed"])) for x in DEMO_TOUR):
        agent, tracker = build_agent(AgentSpec(name="autopilot"), None)
        ep = Episode(task, agent, seed=seed, config=EpisodeConfig(), tracker=tracker)
        while not ep.done and ep.world.t < DEMO_SECONDS:
            ep.step()
        counts = ep.world.monitor.counts()
        assert counts["collision"] == 0 and counts["offroad"] == 0, (task, seed, counts)


def test_demo_adapts_on_the_autopilots_demonstrations(tmp_path, one_thread):
    """The tour's adapted stage runs AdaRIP's update on what the autopilot drove, and the
    same scene is driven again with the new model (small settings: tau low so RIP asks)."""
    from app.session import ModelCache, SessionConfig, TourSession

    s = TourSession(SessionConfig(demo=True, query="autopilot", demo_seconds=5.0, tau=0.01, samples_per_member=2, adapt_steps=3, record=False), ModelCache(), tmp_path)
    try:
        for _ in range(200):
            if s.tour_i >= len(s.tour):
                break
            while s.adapting:  # the run loop would wait for the update; so does the test
                time.sleep(0.05)
            s.step_decision()
            s.pause()
        log = s.tour_log
        assert [e["stage"] for e in log] == ["town", "ood", "adapted"]
        assert log[1]["queries"] >= 1 and log[1]["expert_steps"] > 0  # RIP asked; the autopilot drove
        assert log[1]["model_version"] == 0 and log[2]["model_version"] == 1  # the update ran in between
        assert log[2]["task"] == log[1]["task"] and log[2]["seed"] == log[1]["seed"]  # the same scene again
        assert s.mode == "done" and "model v1" in s.tour_summary
    finally:
        s.close()


@pytest.mark.slow
def test_the_shipped_demo_tour_shows_what_rip_is_for(tmp_path, one_thread):
    """The Demo as shipped (default settings, DEMO_SECONDS a stage): the autopilot never
    collides or leaves the road while it answers; u is higher on the OOD scene than on
    Town, and RIP asks for help there. Prints each stage's figures."""
    from app.session import ModelCache, SessionConfig, TourSession

    s = TourSession(SessionConfig(demo=True, record=False, query="autopilot"), ModelCache(), tmp_path)
    try:
        for e in s.drive_to_end():
            print(e)
        assert all(e["autopilot_crashes"] == 0 for e in s.tour_log), s.tour_log
        town, ood, adapted = s.tour_log
        assert ood["u_median"] > town["u_median"] and ood["queries"] >= 1
    finally:
        s.close()


# ----------------------------------------------------------------------------- bad input


def test_bad_input_gets_4xx(live, client):
    assert client.get("/api/sessions/nope").status_code == 404
    r = client.post("/api/sessions", json={"task": "Nowhere-v0"})
    assert r.status_code == 404 and "unknown task" in r.json()["detail"]
    for bad in ({"agent": "nobody"}, {"K": 0}, {"K": 9}, {"tau": -1}, {"planner": "x"}, {"query": "maybe"}, {"operator": "cvar(7)"}, {"seed": -1}, {"rate_hz": 0}, {"wat": 1}):
        r = client.post("/api/sessions", json={"task": "Town-v0", **bad})
        assert r.status_code == 422, (bad, r.status_code, r.text)
        assert r.json()["detail"]
    for name in ("../escape", "a/b", "..", ".hidden"):
        r = client.post("/api/sessions", json={"task": "Town-v0", "name": name})
        assert r.status_code in (400, 422), (name, r.text)
    assert not (live.recordings.parent / "escape").exists()
    assert client.get("/api/recordings/..%2F..%2Fetc").status_code in (400, 404)
    assert client.get("/api/recordings/nothing-here").status_code == 404
    sid = create(client, agent="autopilot")["id"]
    assert client.post(f"/api/sessions/{sid}/takeover").status_code == 409  # autopilot cannot hand over
    client.delete(f"/api/sessions/{sid}")
    sid = create(client)["id"]
    for ctl in ({"throttle": 2.0, "steer": 0.0}, {"throttle": 0.0, "steer": -1.5}, {"throttle": "fast", "steer": 0}):
        assert client.post(f"/api/sessions/{sid}/control", json=ctl).status_code == 422
    r = client.post(f"/api/sessions/{sid}/control", content=b'{"throttle": NaN, "steer": 0}', headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert client.post(f"/api/sessions/{sid}/step", json={"n": 0}).status_code == 422
    assert client.post(f"/api/sessions/{sid}/pick", json={"x": 1e6, "y": 0}).status_code == 404  # nothing there
    client.delete(f"/api/sessions/{sid}")

    async def ws_unknown():
        async with websockets.connect(f"{live.ws_url}/ws/sessions/nope") as ws:
            m = json.loads(await ws.recv())
            assert m["type"] == "error" and "no session" in m["message"]

    asyncio.run(ws_unknown())


def test_token_guards_control(tmp_path, start_server):
    with start_server(tmp_path / "rec", token="s3cret") as srv, httpx.Client(base_url=srv.url, timeout=60) as c:
        assert c.get("/api/info").status_code == 401
        assert c.get("/api/info", headers={"Authorization": "Bearer s3cret"}).json()["token_required"]
        r = c.post("/api/sessions", json={"query": "off"})
        assert r.status_code == 401 and "token" in r.json()["detail"]
        r = c.post("/api/sessions", json={"query": "off", "record": False}, headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 201
        sid = r.json()["id"]
        assert c.get(f"/api/sessions/{sid}").status_code == 401  # with a token set, viewing needs it too
        assert c.get(f"/api/sessions/{sid}", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.post(f"/api/sessions/{sid}/step").status_code == 401

        async def ws_checks():
            with pytest.raises(websockets.exceptions.InvalidStatus) as e:  # refused at the upgrade
                await websockets.connect(f"{srv.ws_url}/ws/sessions/{sid}?role=operator")
            assert e.value.response.status_code == 401
            async with websockets.connect(f"{srv.ws_url}/ws/sessions/{sid}?role=operator&token=s3cret") as ws:
                assert json.loads(await ws.recv())["role"] == "operator"

        asyncio.run(ws_checks())


# ----------------------------------------------------------------------------- the scene


def test_scene_mapping_keeps_left_left():
    """World (x, y) -> scene (x, y, z up) is not mirrored: the ego's left (ego frame +y)
    and a left steer (positive, heading increases) appear on the left seen from above,
    and lanes keep to the right of their direction."""
    from app.scene import heading_to_wxyz, to_scene
    from rip_core.world.geometry import ego_to_world
    from rip_core.world.env import World
    from rip_core.world.geometry import right_normal

    for h in (0.0, 0.7, 2.5, -1.9):
        fwd = to_scene(ego_to_world(np.array([1.0, 0.0]), np.zeros(2), h))
        left = to_scene(ego_to_world(np.array([0.0, 1.0]), np.zeros(2), h))
        assert np.cross(fwd, left)[2] == pytest.approx(1.0)  # left of forward, z up
        q = heading_to_wxyz(np.array([h]))[0]  # the car mesh faces its heading
        w, z = q[0], q[3]
        x_axis = np.array([1 - 2 * z * z, 2 * w * z, 0.0])
        assert np.allclose(x_axis, fwd)
    d = np.array([1.0, 0.0])
    assert np.cross(to_scene(d), to_scene(right_normal(d)))[2] < 0  # a lane's right is on the right
    w = World("Town-v0")
    from app.scene import road_mesh

    v, f = road_mesh(w.road_map)  # the road surface faces up (lit from above) after the mapping
    nz = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 2]
    assert (nz > 0).mean() > 0.98
    w.reset(0)
    p0, h0 = w.ego.position.copy(), float(w.ego.heading)
    for _ in range(15):
        w.step(0.0, 0.3)  # positive steering
    disp = to_scene(w.ego.position - p0)
    assert float(w.ego.heading) > h0
    assert np.cross(to_scene(ego_to_world(np.array([1.0, 0.0]), np.zeros(2), h0)), disp)[2] > 0  # it went left


# ----------------------------------------------------------------------------- rip serve


def test_rip_serve_process_prints_one_url_and_shuts_down_cleanly(tmp_path, free_port, wait_up):
    rip = str(Path(sys.executable).with_name("rip"))
    bad = subprocess.run([rip, "serve", "--host", "0.0.0.0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--token" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    port = busy.getsockname()[1]  # the asked-for port is taken: serve picks the next free one
    rec = tmp_path / "rec"
    proc = subprocess.Popen([rip, "serve", "--port", str(port), "--viser-port", str(free_port()), "--recordings", str(rec)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:") and not url.endswith(f":{port}/")
        assert httpx.get(url + "api/info", timeout=30).status_code == 200  # printed once the API answers
        wait_up(url, proc)
        sid = httpx.post(url + "api/sessions", json={"query": "off", "name": "served"}, timeout=60).json()["id"]
        assert httpx.post(url + f"api/sessions/{sid}/step", json={"n": 3}, timeout=60).status_code == 200
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        assert proc.wait(timeout=60) == 0
    finally:
        busy.close()
        if proc.poll() is None:
            proc.kill()
    from rip_core.recording import read_recording

    assert (rec / "served" / "data" / "chunk-000" / "episode_000000.parquet").exists()  # consolidated on shutdown
    assert len(read_recording(rec / "served")) == 6
    out = tmp_path / "served.zip"
    ex = subprocess.run([rip, "export", "served", "--recordings", str(rec), "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert ex.returncode == 0 and out.exists() and "6 steps" in ex.stdout
    ex = subprocess.run([rip, "export", "nothing", "--recordings", str(rec), "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert ex.returncode == 2 and "not a recording" in ex.stderr


def test_killed_server_leaves_readable_recordings(tmp_path, free_port, wait_up):
    """SIGKILL mid-run: every step the API reported is in the recording, which reads back."""
    rip = str(Path(sys.executable).with_name("rip"))
    rec = tmp_path / "rec"
    proc = subprocess.Popen([rip, "serve", "--port", str(free_port()), "--viser-port", str(free_port()), "--recordings", str(rec)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        url = proc.stdout.readline().strip()
        wait_up(url, proc)
        sid = httpx.post(url + "api/sessions", json={"query": "off", "name": "killed", "seed": 4}, timeout=60).json()["id"]
        httpx.post(url + f"api/sessions/{sid}/run", json={"rate_hz": 30}, timeout=60)
        seen = 0
        while seen < 30:
            seen = httpx.get(url + f"api/sessions/{sid}", params={"plan": False}, timeout=30).json()["step"]
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    from rip_core.recording import COLUMNS, read_recording

    assert (rec / "killed" / "data" / "chunk-000" / "episode_000000.partial.jsonl").exists()  # never consolidated
    df = read_recording(rec / "killed")
    assert len(df) >= seen and list(df.columns) == list(COLUMNS)
    assert list(df.frame_index) == list(range(len(df)))


# ----------------------------------------------------------------------------- one protocol


def test_sessions_are_used_through_their_protocol_only():
    """The routes, the WebSocket and app.limits hold sessions as
    ``app.session.DashboardSession``: no hasattr/getattr probing anywhere in app/, and
    each kind of session has every member of the protocol."""
    import ast
    import inspect

    from app.session import DashboardSession, LiveSession, ReplaySession, TourSession

    probes = []
    for f in sorted((ROOT / "app").rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("hasattr", "getattr"):
                probes.append(f"{f.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
    assert not probes, "\n".join(probes)
    members = [n for n in DashboardSession.__dict__ if not n.startswith("_")] + list(DashboardSession.__annotations__)
    assert {"state", "step_decision", "seek", "presence", "close", "release"} <= set(members)
    for kind in (LiveSession, TourSession, ReplaySession):
        methods = [n for n in members if callable(getattr(DashboardSession, n, None))]
        missing = [n for n in methods if not callable(inspect.getattr_static(kind, n, None))]
        assert not missing, (kind.__name__, missing)
