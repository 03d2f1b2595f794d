"""Long use of the dashboard: counters that count each
episode once, the AdaRIP buffer cap, the recordings quota and the candidates kept per
step, partial recordings consolidated on the next start, idle sessions expired and
memory given back on delete. Real sessions (simulator, shipped model, viser) and a real
uvicorn on 127.0.0.1 where a server is named."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _session(tmp_path, **kw):
    from app.session import LiveSession, ModelCache, SessionConfig

    cfg = SessionConfig(**{"task": "Town-v0", "seed": 0, "query": "off", **kw})
    return LiveSession(cfg, ModelCache(), tmp_path / "rec", viser_server=None)


def _short_episodes(s, seconds: float = 0.4) -> None:
    """Episodes of ``seconds`` simulated seconds (the world's own time limit): the next
    reset starts one; a test of many episodes then takes a second, not minutes."""
    s.episode.world.config.time_limit = seconds


# ------------------------------------------------------------------ episode counter


def test_ten_episodes_count_ten(tmp_path, one_thread):
    """After 10 episodes that ended (done, then reset), the counters read 10, and the
    recording has 10 episode lines, not 20."""
    s = _session(tmp_path)
    try:
        _short_episodes(s)
        s.reset()  # the first episode was started before the time limit: start a short one
        ended0 = s.ada.counters["episodes"]
        lines0 = len((s.recording_dir / "meta" / "episodes.jsonl").read_text().splitlines())
        for i in range(10):
            while s.mode != "done":
                s.step_decision()
            assert s.episode.done
            s.reset(seed=i + 1)
        assert s.ada.counters["episodes"] - ended0 == 10
        assert s.state()["counters"]["episodes"] - ended0 == 10
        lines = (s.recording_dir / "meta" / "episodes.jsonl").read_text().splitlines()
        assert len(lines) - lines0 == 10
        assert all(not json.loads(l)["aborted"] for l in lines[lines0:])
    finally:
        s.close()
    # closing after "done" does not end the last episode twice either
    assert s.ada.counters["episodes"] - ended0 == 10


# ------------------------------------------------------------------ partial recordings

_KILLED_WRITER = r"""
import os, signal, sys
from rip_core.loop.episode import Episode
from rip_core.loop.schema import step_row
from rip_core.recording import RecordingWriter
from rip_core.world.expert import Autopilot
w = RecordingWriter(sys.argv[1], info={"session": {"id": "killed"}})
ep = Episode("Town-v0", Autopilot(), seed=3)
w.begin_episode(task="Town-v0", seed=3)
for _ in range(int(sys.argv[2])):
    rec = ep.step()
    w.append(step_row(rec, task="Town-v0", seed=3))
    for frame, y in rec.labels:
        w.label(frame, y)
os.kill(os.getpid(), signal.SIGKILL)  # a crash mid-episode: no end_episode, no clean-up
"""


def test_partial_left_by_a_killed_writer_is_consolidated_on_start(tmp_path, start_server):
    httpx = pytest.importorskip("httpx")
    from rip_core.recording import RecordingWriter, read_recording, recover_partials

    rec = tmp_path / "recordings"
    r = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(rec / "crashed"), "30"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    chunk = rec / "crashed" / "data" / "chunk-000"
    assert [p.name for p in chunk.iterdir()] == ["episode_000000.partial.jsonl"]
    # a live writer's stream (this process holds it) is left alone
    live = RecordingWriter(rec / "live")
    live.begin_episode(task="Town-v0", seed=0)
    live.append({"task": "Town-v0", "seed": 0})
    with start_server(rec) as srv, httpx.Client(base_url=srv.url, timeout=60) as c:
        # consolidated at start-up, before anyone asks for the list
        assert sorted(p.name for p in chunk.iterdir()) == ["episode_000000.parquet"]
        by = {x["name"]: x for x in c.get("/api/recordings").json()}
        assert by["crashed"]["frames"] == 30 and by["crashed"]["episodes"] == 1, by["crashed"]
        assert by["live"]["frames"] == 1  # the episode being recorded counts its rows so far
        info = c.get("/api/recordings/crashed").json()
        ep = info["episodes"][0]
        assert ep["finished"] and ep["length"] == 30 and ep["aborted"] and "crash" in ep["recovered"]
        assert info["total_frames"] == 30 and info["total_episodes"] == 1
    assert sorted(p.name for p in chunk.iterdir()) == ["episode_000000.parquet"]
    df = read_recording(rec / "crashed")
    assert len(df) == 30 and list(df.frame_index) == list(range(30)) and set(df.seed) == {3}
    assert (rec / "live" / "data" / "chunk-000" / "episode_000000.partial.jsonl").exists()  # still live
    assert recover_partials(rec) == []  # nothing left to do; the live stream is still held
    live.end_episode()


def test_the_list_leaves_partials_alone_while_a_session_writes(tmp_path, start_server):
    """The recordings list (the page asks every 5 s) consolidates what a crash left only
    while no session of the server writes: a session ending episodes meanwhile turns its
    own stream into parquet, and the two never work on one stream at once."""
    import threading

    httpx = pytest.importorskip("httpx")
    from rip_core.recording import RecordingWriter

    rec = tmp_path / "recordings"
    with start_server(rec) as srv, httpx.Client(base_url=srv.url, timeout=60) as c:
        sid = c.post("/api/sessions", json={"query": "off", "samples_per_member": 1, "name": "busy"}).json()["id"]
        crashed = RecordingWriter(rec / "crashed")  # a writer of another process that died mid-episode
        crashed.begin_episode(task="Town-v0", seed=0)
        crashed.append({"task": "Town-v0", "seed": 0})
        crashed.current.fh.close()  # its lock is gone, as a dead process's is
        stop, listed = threading.Event(), []

        def poll() -> None:
            with httpx.Client(base_url=srv.url, timeout=60) as p:
                while not stop.is_set():
                    listed.append(p.get("/api/recordings").status_code)

        t = threading.Thread(target=poll)
        t.start()
        try:
            for _ in range(12):  # episodes end (a reset) while the list is asked for
                assert c.post(f"/api/sessions/{sid}/step").status_code == 200
                assert c.post(f"/api/sessions/{sid}/reset").status_code == 200
        finally:
            stop.set()
            t.join()
        assert listed and set(listed) == {200}
        assert (rec / "crashed" / "data" / "chunk-000" / "episode_000000.partial.jsonl").exists()  # left for later
        c.delete(f"/api/sessions/{sid}")
        by = {x["name"]: x for x in c.get("/api/recordings").json()}  # nobody writes now: recovered
        assert by["crashed"]["episodes"] == 1 and by["crashed"]["frames"] == 1
    metas = [json.loads(line) for line in (rec / "busy" / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert [m["episode_index"] for m in metas] == list(range(13)) and not any("recovered" in m for m in metas)


# ------------------------------------------------------------------ AdaRIP buffer cap


def test_adarip_buffer_is_capped_oldest_out_and_said_in_the_state(tmp_path, one_thread):
    """A person drives a long takeover: every driven decision becomes a demonstration,
    but the buffer holds at most the cap, the newest ones (oldest out); the session's
    state says the cap and the policy (the page shows them next to the buffer size)."""
    from app.session import SessionConfig  # noqa: F401

    s = _session(tmp_path, query="human", buffer_cap=6, record=False)
    try:
        st = s.state()
        assert st["buffer_cap"] == 6 and st["buffer_policy"] == "oldest"
        s.take_over()
        for i in range(60):  # 12 simulated seconds at 5 decisions per second
            s.set_input(0.3, 0.0)
            s.step_decision()
            if s.mode == "done":
                break
        st = s.state()
        seen = st["counters"]["labels"]
        assert seen > 6, st["counters"]
        assert st["buffer_size"] == 6 and st["counters"]["buffer_dropped"] == seen - 6
    finally:
        s.close()
    # the page says it: app.js renders the cap and the policy beside the buffer size
    js = (ROOT / "app" / "static" / "app.js").read_text()
    assert "buffer_cap" in js and "oldest out" in js


def test_adarip_buffer_reservoir_keeps_a_seeded_uniform_sample(one_thread):
    import numpy as np

    from rip_core.adarip import AdaRIPAgent, AdaRIPConfig, AdaRIPError
    from rip_core.agents import AgentSpec, build_agent
    from rip_core.learn.checkpoint import default_checkpoint, load_model
    from rip_core.world.env import World

    with pytest.raises(AdaRIPError, match="buffer_policy"):
        AdaRIPConfig(buffer_policy="newest")
    with pytest.raises(AdaRIPError, match="buffer_cap"):
        AdaRIPConfig(buffer_cap=0)
    model = load_model(default_checkpoint("ensemble"))
    obs = World("Town-v0").reset(0)

    def fill(policy: str, seed: int) -> list[int]:
        agent, _ = build_agent(AgentSpec("rip-wcm", planner="sample", seed=0, adarip=AdaRIPConfig(query="off", update="manual", buffer_cap=10, buffer_policy=policy, seed=seed)), model)
        assert isinstance(agent, AdaRIPAgent)
        T = model.model.config.horizon
        for i in range(200):
            agent.add_demonstration(obs, np.full((T, 2), float(i), np.float32))
        assert len(agent.buffer) == 10 and agent.counters["labels"] == 200 and agent.counters["buffer_dropped"] == 190
        return [int(y[0, 0]) for _, y in agent.buffer]

    assert fill("oldest", 0) == list(range(190, 200))
    a, b, c = fill("reservoir", 0), fill("reservoir", 0), fill("reservoir", 1)
    assert a == b and a != c  # seeded: same seed, same sample
    assert min(a) < 100 and len(set(a)) == 10  # not only the newest: early ones stay with p = cap / seen


# ------------------------------------------------------------------ recordings: candidates and quota


def test_candidates_stored_per_step_is_a_setting(tmp_path, one_thread):
    """With record_candidates = 5 a recorded decision keeps 5 of its 80 candidates: the
    chosen one (still ``candidates[chosen] == plan``) and the best-scored others, with
    their scores and log-likelihoods; the rows are several times smaller."""
    import numpy as np

    from rip_core.recording import read_recording

    sizes = {}
    for n in (None, 5):
        s = _session(tmp_path / str(n), record_candidates=n, agent="rip-wcm")
        try:
            for _ in range(6):
                s.step_decision()
            full = s.last_plan
        finally:
            s.close()
        df = read_recording(s.recording_dir)
        dec = df[df.decision]
        sizes[n] = sum(p.stat().st_size for p in (s.recording_dir / "data").rglob("*.parquet")) / len(df)
        for r in dec.itertuples():
            k = len(r.candidates)
            assert k == (full.num_candidates if n is None else 5)
            assert len(r.score) == k and all(len(l) == k for l in r.loglik) and len(r.loglik) == 5
            assert 0 <= r.chosen < k
            assert np.allclose(np.stack(r.candidates[r.chosen]), np.stack(r.plan), atol=1e-5)
            if n is not None:  # the kept ones are the best-scored
                assert r.score[r.chosen] == max(r.score) or s.cfg.agent != "rip-wcm"
    info = json.loads((s.recording_dir / "meta" / "info.json").read_text())
    assert info["max_candidates"] == 5
    assert sizes[5] < sizes[None] / 2, sizes  # the decisions' observations (~0.5 kB each on Town) are stored either way


def _fake_recording(root: Path, name: str, nbytes: int, age_s: float) -> Path:
    """A finished recording of about ``nbytes`` (its scene file), ``age_s`` old."""
    d = root / name
    (d / "meta").mkdir(parents=True)
    (d / "data" / "chunk-000").mkdir(parents=True)
    (d / "scene").mkdir()
    (d / "scene" / "episode_000000.viser").write_bytes(os.urandom(nbytes))
    (d / "meta" / "info.json").write_text(json.dumps({"format": "ripdash-recording-v1", "fps": 10}))
    t = time.time() - age_s
    os.utime(d / "meta" / "info.json", (t, t))
    return d


def test_recordings_quota_rotates_the_oldest_then_refuses(tmp_path, start_server):
    httpx = pytest.importorskip("httpx")
    rec = tmp_path / "recordings"
    _fake_recording(rec, "old", 100_000, age_s=3000)
    _fake_recording(rec, "mid", 100_000, age_s=2000)
    _fake_recording(rec, "new", 100_000, age_s=1000)
    (tmp_path / "mine.bin").write_bytes(os.urandom(400_000))
    (rec / "link").symlink_to(tmp_path / "mine.bin")  # a link is never followed or removed
    with start_server(rec, recordings_quota=250_000) as srv, httpx.Client(base_url=srv.url, timeout=60) as c:
        r = c.post("/api/sessions", json={"query": "off", "agent": "autopilot"})
        assert r.status_code == 201, r.text
        live = r.json()["recording"]
        names = {p.name for p in rec.iterdir()}
        assert "old" not in names and {"mid", "new", "link", live} <= names  # the oldest finished one went
        assert (tmp_path / "mine.bin").stat().st_size == 400_000
        # a quota only live recordings exceed: a new recorded session is refused, saying why
        srv.app.state.rip.settings.recordings_quota = 1000
        r = c.post("/api/sessions", json={"query": "off", "agent": "autopilot"})
        assert r.status_code == 507 and "quota" in r.json()["detail"] and "record=false" in r.json()["detail"], r.text
        assert {p.name for p in rec.iterdir()} == {"link", live}  # every finished one rotated out first
        assert c.post("/api/sessions", json={"query": "off", "agent": "autopilot", "record": False}).status_code == 201


def test_quota_and_limit_flags_are_checked(tmp_path):
    from app.limits import parse_size

    assert parse_size("2GB") == 2 * 1024**3 and parse_size("500 MB") == 500 * 1024**2 and parse_size("0") == 0
    for bad in ("lots", "-1GB", "2XB"):
        with pytest.raises(ValueError):
            parse_size(bad)
    for args, what in ((["--recordings-quota", "lots"], "--recordings-quota"), (["--idle-timeout", "-5"], "--idle-timeout"),
                       (["--record-candidates", "0"], "--record-candidates"), (["--adarip-buffer-policy", "newest"], "--adarip-buffer-policy"),
                       (["--allowed-host", "http://dash.example:80"], "--allowed-host")):
        r = subprocess.run([sys.executable, "-m", "rip_core.cli", "serve", "--recordings", str(tmp_path / "r"), *args], capture_output=True, text=True, timeout=120, cwd=ROOT)
        err = r.stderr.strip()
        assert r.returncode == 2 and len(err.splitlines()) == 1 and what in err, (args, r.returncode, r.stderr[-800:])


# ------------------------------------------------------------------ idle sessions, memory on delete


def test_idle_sessions_expire_watched_ones_stay(tmp_path, start_server):
    """With --idle-timeout 2 s: a session nobody watches or asks about is closed (its
    recording finished); one with a viewer stays, and goes once the viewer leaves."""
    import asyncio

    httpx = pytest.importorskip("httpx")
    websockets = pytest.importorskip("websockets")
    with start_server(tmp_path / "rec", idle_timeout=2.0) as srv, httpx.Client(base_url=srv.url, timeout=60) as c:
        b = c.post("/api/sessions", json={"query": "off", "agent": "autopilot", "record": False}).json()

        def ids() -> set:
            return {s["id"] for s in c.get("/api/sessions").json()}  # the list names no session: not a touch

        async def watch_b():
            async with websockets.connect(f"{srv.ws_url}/ws/sessions/{b['id']}?role=viewer") as ws:
                a = (await asyncio.to_thread(c.post, "/api/sessions", json={"query": "off", "agent": "autopilot"})).json()
                t0 = time.time()
                while a["id"] in await asyncio.to_thread(ids):
                    assert time.time() - t0 < 30, "the unwatched session did not expire"
                    await asyncio.wait_for(ws.recv(), 5)  # keep reading the watched one's states
                assert time.time() - t0 >= 2.0  # not before its time
                await asyncio.sleep(2.5)  # past the timeout again: the watched one stays
                assert b["id"] in await asyncio.to_thread(ids)
                return a

        a = asyncio.run(watch_b())
        lines = (srv.recordings / a["recording"] / "meta" / "episodes.jsonl").read_text().splitlines()
        assert len(lines) == 1 and json.loads(lines[0])["aborted"]  # closed as DELETE closes it
        t0 = time.time()
        while b["id"] in ids():
            assert time.time() - t0 < 30, "the session its viewer left did not expire"
            time.sleep(0.25)


def _rss_mib() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def _replay_collected() -> None:
    """Wait for the server's Town replay (collected once, in the background, when the first
    session starts: memory the model cache keeps) so that it is in the base, not the growth."""
    import threading

    for t in threading.enumerate():
        if t.name == "town-replay":
            t.join(600)


def _churn(c, n: int, record: bool):
    made = [c.post("/api/sessions", json={"query": "off", "seed": i, "record": record}).json() for i in range(n)]
    for m in made:
        assert c.post(f"/api/sessions/{m['id']}/step", json={"n": 5}).status_code == 200
    peak = _rss_mib()
    for m in made:
        assert c.delete(f"/api/sessions/{m['id']}").status_code == 200
    return made, peak


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads RSS from /proc")
def test_memory_threads_and_ports_given_back_on_delete(tmp_path, start_server):
    """Create 8 sessions, step them, delete them, twice: no session object survives, the
    threads and viser ports go, and the resident memory falls back near where it was
    (without the trim it stayed at its peak and crept up, 451 -> 472 MiB over 3 rounds)."""
    import gc
    import socket
    import threading

    from app.session import LiveSession

    httpx = pytest.importorskip("httpx")
    with start_server(tmp_path / "rec") as srv, httpx.Client(base_url=srv.url, timeout=120) as c:
        _churn(c, 1, record=False)
        _replay_collected()
        base, threads0 = _rss_mib(), {t.name for t in threading.enumerate()}
        for _ in range(2):
            made, peak = _churn(c, 8, record=False)
            after = _rss_mib()
            assert after - base <= max(0.5 * (peak - base), 4.0), (base, peak, after)
        gc.collect()
        assert not [o for o in gc.get_objects() if issubclass(type(o), LiveSession)]  # type(): a dead weakref proxy in the heap raises on isinstance
        assert not [t.name for t in threading.enumerate() if t.name.startswith("session-")]
        assert len(threading.enumerate()) <= len(threads0) + 2
        for m in made:  # the viser servers are stopped: nothing listens on their ports
            with pytest.raises(OSError):
                socket.create_connection(("127.0.0.1", m["viser_port"]), timeout=1).close()


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads RSS from /proc")
def test_memory_given_back_when_recorded_sessions_are_deleted(tmp_path, start_server):
    """Recorded sessions give their memory back too: each episode's end writes a parquet and
    serialises the 3D scene (multi-MB buffers, freed in short-lived threads' malloc arenas).
    With glibc's sliding mmap threshold those arenas kept ~14 MiB each (8 sessions, 3
    rounds: 418 -> 496 -> 528 -> 538 MiB); app.limits.fix_mmap_threshold holds it, and RSS
    came back to 423 MiB after every round. Two checks: each round falls back near the
    base (as the unrecorded test), and the second round leaves no more than the first."""
    httpx = pytest.importorskip("httpx")
    with start_server(tmp_path / "rec") as srv, httpx.Client(base_url=srv.url, timeout=120) as c:
        _churn(c, 1, record=True)
        _replay_collected()
        base = _rss_mib()
        after = []
        for _ in range(2):
            _, peak = _churn(c, 8, record=True)
            after.append(_rss_mib())
            assert after[-1] - base <= max(0.5 * (peak - base), 4.0), (base, peak, after)
        assert after[1] - after[0] <= 8.0, (base, after)  # the leak added 32 MiB a round
        assert list((tmp_path / "rec").glob("*/scene/*.viser")), "the sessions recorded their scenes"


def test_a_deleted_sessions_sockets_are_told_and_let_go(tmp_path, start_server):
    """A viewer of a session that is deleted gets a close (4410, "closed") instead of a
    stale state forever (its socket held the whole session in memory)."""
    import asyncio

    httpx = pytest.importorskip("httpx")
    websockets = pytest.importorskip("websockets")
    from websockets.exceptions import ConnectionClosed

    with start_server(tmp_path / "rec") as srv, httpx.Client(base_url=srv.url, timeout=60) as c:
        sid = c.post("/api/sessions", json={"query": "off", "agent": "autopilot", "record": False}).json()["id"]

        async def watch():
            async with websockets.connect(f"{srv.ws_url}/ws/sessions/{sid}?role=viewer") as ws:
                assert json.loads(await ws.recv())["type"] == "hello"
                await asyncio.to_thread(c.delete, f"/api/sessions/{sid}")
                with pytest.raises(ConnectionClosed) as e:
                    while True:
                        await asyncio.wait_for(ws.recv(), 10)
                assert e.value.rcvd.code == 4410 and "closed" in e.value.rcvd.reason

        asyncio.run(watch())
