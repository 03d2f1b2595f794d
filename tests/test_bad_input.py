"""Bad input never gives a 5xx or a traceback: damaged recordings on the
live server, a wrong or corrupt model at `rip serve`, corrupt checkpoints, a garbled
JSONL line, and the CLI slips (a real uvicorn / real subprocesses, no mocks)."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from rip_core.loop.episode import Episode
from rip_core.loop.schema import step_row
from rip_core.recording import RecordingWriter, read_recording
from rip_core.world.expert import Autopilot

ROOT = Path(__file__).resolve().parent.parent


def rip(*args: str, timeout: float = 180, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rip_core.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=cwd)


def one_line_exit_2(r: subprocess.CompletedProcess) -> str:
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (r.returncode, r.stderr[-2000:])
    return err


def _record(root: Path, name: str, n: int, finish: bool = True, sid: str = "s1") -> Path:
    w = RecordingWriter(root / name, info={"session": {"id": sid, "agent": "autopilot"}})
    ep = Episode("Town-v0", Autopilot(), seed=0)
    w.begin_episode(task="Town-v0", seed=0)
    for _ in range(n):
        rec = ep.step()
        w.append(step_row(rec, task="Town-v0", seed=0))
        for frame, y in rec.labels:
            w.label(frame, y)
    if finish:
        w.end_episode(ep.summary())
    return root / name  # unfinished: the partial stream, flushed per step


@pytest.fixture(scope="module")
def recs(tmp_path_factory):
    """A recordings folder holding one good recording and the damaged kinds."""
    root = tmp_path_factory.mktemp("recordings")
    _record(root, "good", 12)
    (root / "badinfo" / "meta").mkdir(parents=True)
    (root / "badinfo" / "meta" / "info.json").write_text("[1]")
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "foreign" / "meta").mkdir(parents=True)
    (root / "foreign" / "meta" / "info.json").write_text("{}")
    (root / "foreign" / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table({"a": [1, 2], "b": ["x", "y"]}), root / "foreign" / "data" / "chunk-000" / "episode_000000.parquet")
    secret = root.parent / "secret.txt"
    secret.write_text("not yours")
    (root / "good" / "link.txt").symlink_to(secret)
    return root


@pytest.fixture(scope="module")
def srv(recs, start_server):
    httpx = pytest.importorskip("httpx")
    with start_server(recs) as s, httpx.Client(base_url=s.url, timeout=60) as c:
        yield s, c


def test_damaged_recordings_are_4xx_never_5xx(srv):
    s, c = srv
    r = c.get("/api/recordings")
    assert r.status_code == 200
    by = {x["name"]: x for x in r.json()}
    assert by["good"]["frames"] == 12 and "damaged" not in by["good"]
    assert "info.json" in by["badinfo"]["damaged"]  # listed as damaged, the list still works for everyone
    assert c.get("/api/recordings/badinfo").status_code == 400
    r = c.post("/api/recordings/foreign/replay")
    assert r.status_code == 400 and "missing columns" in r.json()["detail"], r.text
    for path in ("a" * 256, "a" * 256 + "/b", "x/" + "b" * 300, "%00"):
        r = c.get(f"/api/recordings/good/files/{path}")
        assert r.status_code == 404, (path[:10], r.status_code)
    # the zip packs the recording's own files, not what a link inside points at
    r = c.get("/api/recordings/good/download")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    names = zipfile.ZipFile(io.BytesIO(r.content)).namelist()
    assert any(n.endswith(".parquet") for n in names) and not any("link.txt" in n for n in names)
    assert c.get("/api/recordings/good/files/link.txt").status_code == 404


def test_one_garbled_jsonl_line_loses_only_that_line(tmp_path):
    d = _record(tmp_path, "rec", 100, finish=False)
    part = next((d / "data" / "chunk-000").glob("*.partial.jsonl"))
    lines = part.read_text().splitlines(keepends=True)
    rows = [i for i, l in enumerate(lines) if '"_label"' not in l]
    assert len(rows) == 100
    lines[rows[30]] = '{"frame_index": 30, "garb\n'
    part.write_text("".join(lines))
    with pytest.warns(RuntimeWarning, match="skipped 1 unreadable line"):
        df = read_recording(d)
    assert len(df) == 99 and 30 not in set(df.frame_index) and df.frame_index.max() == 99


def test_checkpoint_with_16_bytes_overwritten_is_refused(tmp_path):
    from rip_core.learn.checkpoint import CheckpointError, load_model

    bad = tmp_path / "bad.pt"
    shutil.copy(ROOT / "rip_core" / "assets" / "ensemble.pt", bad)
    data = bytearray(bad.read_bytes())
    with zipfile.ZipFile(bad) as z:  # overwrite 16 bytes inside the largest tensor's data
        info = max(z.infolist(), key=lambda i: i.file_size)
    at = info.header_offset + 30 + len(info.filename) + len(info.extra) + info.file_size // 2
    data[at:at + 16] = b"\xff" * 16
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupt checkpoint") as e:
        load_model(bad)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)
    load_model(ROOT / "rip_core" / "assets" / "ensemble.pt")  # the good one still loads
    err = one_line_exit_2(rip("serve", "--model", str(bad)))
    assert str(bad) in err and "corrupt" in err


def test_serve_refuses_the_wrong_kind_of_model():
    err = one_line_exit_2(rip("serve", "--model", "rip_core/assets/cil.pt", cwd=ROOT))
    assert "'cil'" in err and "ensemble" in err


def test_cli_slips(tmp_path):
    err = one_line_exit_2(rip("tasks", "Nope"))
    assert "Nope" in err
    r = rip("drive", "--agent", "nobody", "--task", "Town-v0")
    err = one_line_exit_2(r)
    assert err.count("autopilot") == 1, err
    recs = tmp_path / "recordings"
    _record(recs, "20260101-000000-abc123", 8, sid="abc123")
    out = tmp_path / "o.zip"
    r = rip("export", "abc123", "--recordings", str(recs), "--out", str(out))  # a session id
    assert r.returncode == 0 and out.is_file(), r.stderr
    # bad recordings: one line, exit 2, for export and replay alike
    trunc = _record(recs, "trunc", 8)
    pq = next((trunc / "data" / "chunk-000").glob("*.parquet"))
    pq.write_bytes(pq.read_bytes()[:200])
    assert "damaged" in one_line_exit_2(rip("export", "trunc", "--recordings", str(recs), "--out", str(tmp_path / "t.zip")))
    assert one_line_exit_2(rip("replay", str(trunc)))
    one_line_exit_2(rip("export", "x" * 300, "--recordings", str(recs), "--out", str(tmp_path / "l.zip")))
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert "cannot write" in one_line_exit_2(rip("export", "abc123", "--recordings", str(recs), "--out", str(blocker / "o.zip")))
    foreign = tmp_path / "foreign"
    (foreign / "meta").mkdir(parents=True)
    (foreign / "meta" / "info.json").write_text("[1]")
    assert "info.json" in one_line_exit_2(rip("replay", str(foreign)))


def test_sigterm_stops_serve_cleanly(tmp_path, free_port, wait_up):
    import signal

    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "rip_core.cli", "serve", "--port", str(port), "--viser-port", str(free_port()), "--recordings", str(tmp_path / "rec")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_up(f"http://127.0.0.1:{port}/", proc, timeout_s=240)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, (proc.returncode, err[-1500:])
    assert "stopped; recordings are in" in err and "Traceback" not in err


def test_schema_and_server_agree_on_K_and_names(srv):
    """The OpenAPI states what the server accepts: K up to the loaded ensemble's size (a
    larger K the schema already refuses), and a recording name by the server's own rule
    (a pattern), so a unicode name is refused by the schema and the server alike."""
    import re

    s, c = srv
    spec = c.get("/openapi.json").json()
    props = spec["components"]["schemas"]["SessionCreate"]["properties"]
    k_max = next(a["maximum"] for a in props["K"].get("anyOf", [props["K"]]) if a.get("type") == "integer")
    members = s.app.state.rip.models.get("ensemble").num_members
    assert k_max == members == 5
    base = {"query": "off", "record": False, "agent": "autopilot"}
    ok = c.post("/api/sessions", json={**base, "agent": "rip-wcm", "K": k_max})
    assert ok.status_code == 201, ok.text
    c.delete(f"/api/sessions/{ok.json()['id']}")
    r = c.post("/api/sessions", json={**base, "agent": "rip-wcm", "K": k_max + 1})
    assert r.status_code == 422 and isinstance(r.json()["detail"], list) and "K" in r.json()["detail"][0]["msg"], r.text
    name = next(a for a in props["name"].get("anyOf", [props["name"]]) if a.get("type") == "string")
    pat = re.compile(name["pattern"])
    for bad in ("caf\u00e9", "\u0661\u0662", "a..b", ".hidden", "a/b", "-x", "x" * 129):
        assert not (pat.search(bad) and len(bad) <= name["maxLength"]), bad
        r = c.post("/api/sessions", json={**base, "name": bad})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][-1] == "name", (bad, r.status_code, r.text)
    for good in ("run-1", "a.b_c", "x.", "A9" + "z" * 126):
        assert pat.search(good) and len(good) <= name["maxLength"], good
        r = c.post("/api/sessions", json={**base, "name": good})
        assert r.status_code == 201, (good, r.text)
        c.delete(f"/api/sessions/{r.json()['id']}")


def test_name_pattern_is_the_recordings_rule():
    """The schema's name pattern and ``rip_core.recording.safe_child`` accept the same
    strings (a property test over ASCII and unicode text)."""
    import re

    from hypothesis import given, settings, strategies as st

    from app.schemas import NAME_PATTERN
    from rip_core.recording import RecordingError, safe_child

    pat = re.compile(NAME_PATTERN)
    alphabet = st.sampled_from(list("aZ09._-/\\ \u00e9\u0661\n"))

    @settings(max_examples=400, deadline=None, derandomize=True)
    @given(st.one_of(st.text(alphabet, max_size=12), st.text(max_size=8)))
    def agree(name):
        try:
            safe_child("/tmp/ripdash-names", name)
            server = True
        except RecordingError:
            server = False
        assert bool(pat.fullmatch(name)) == server, name

    agree()
