"""A person's dashboard drive becomes training data: a scripted takeover through the real
API (uvicorn on 127.0.0.1), the recording listed with its task, agent and episodes,
exported as a LeRobot dataset (the dashboard's download and `rip export` alike), and
`rip adapt --from-recordings` fine-tunes the shipped ensemble on the export offline: its
NLL on those demonstrations falls."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

httpx = pytest.importorskip("httpx")


def _drive(client, name: str) -> str:
    """RIP drives, a person takes over and drives (throttle and a little steering), hands
    back; a second episode starts; the session ends. -> the recording's name."""
    r = client.post("/api/sessions", json={"task": "Town-v0", "seed": 4, "query": "off", "name": name, "samples_per_member": 4})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert client.post(f"/api/sessions/{sid}/step", json={"n": 3}).status_code == 200
    assert client.post(f"/api/sessions/{sid}/takeover").status_code == 200
    for i in range(30):  # 6 s of a person's driving on a straight road: throttle, then easing off
        assert client.post(f"/api/sessions/{sid}/control", json={"throttle": 0.6 if i < 12 else 0.1, "steer": 0.0}).status_code == 200
        assert client.post(f"/api/sessions/{sid}/step").status_code == 200
    assert client.post(f"/api/sessions/{sid}/handback").status_code == 200
    r = client.post(f"/api/sessions/{sid}/step", json={"n": 3})
    assert r.status_code == 200, r.text
    assert client.post(f"/api/sessions/{sid}/reset", json={"seed": 5}).status_code == 200  # a second episode
    assert client.post(f"/api/sessions/{sid}/step", json={"n": 2}).status_code == 200
    rec = client.delete(f"/api/sessions/{sid}").json()["recording"]
    assert rec == name
    return rec


def test_a_takeover_fine_tunes_the_model_offline_from_its_export(tmp_path, start_server, one_thread, capsys):
    from rip_core.cli import main
    from rip_core.learn.checkpoint import default_checkpoint, load_model
    from rip_core.learn.train import evaluate, to_tensors
    from rip_core.recording import read_recording, recorded_demonstrations

    with start_server(tmp_path / "recordings") as srv, httpx.Client(base_url=srv.url, timeout=120) as client:
        rec = _drive(client, "takeover-demo")
        listed = {r["name"]: r for r in client.get("/api/recordings").json()}[rec]
        assert listed["damaged"] is None and listed["tasks"] == ["Town-v0"] and listed["agent"] == "adarip-rip-wcm"  # AdaRIP around the RIP agent (takeover)
        assert listed["episodes"] == 2 and listed["observations"] and listed["format"] == "ripdash-recording-v2"
        z = client.get(f"/api/recordings/{rec}/download", params={"format": "lerobot"})
        assert z.status_code == 200 and z.headers["content-type"] == "application/zip"
        zf = zipfile.ZipFile(io.BytesIO(z.content))
        names = zf.namelist()
        assert {f"{rec}-lerobot/meta/info.json", f"{rec}-lerobot/meta/tasks.parquet", f"{rec}-lerobot/meta/stats.json",
                f"{rec}-lerobot/meta/episodes/chunk-000/file-000.parquet", f"{rec}-lerobot/data/chunk-000/file-000.parquet"} <= set(names)
        zf.extractall(tmp_path / "download")
    df = read_recording(tmp_path / "recordings" / rec)
    assert (df.driver == "person").sum() >= 50 and df.episode_index.nunique() == 2
    # the same export from the command line
    export = tmp_path / "export"
    assert main(["export", rec, "--recordings", str(tmp_path / "recordings"), "--format", "lerobot", "--out", str(export)]) == 0
    info = json.loads((export / "meta" / "info.json").read_text())
    assert info == json.loads((tmp_path / "download" / f"{rec}-lerobot" / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2 and info["total_frames"] == len(df)
    demos = recorded_demonstrations(export)
    assert len(demos) >= 10 and set(demos.task) == {"Town-v0"}
    # the export's demonstrations are the recording's, bit for bit
    same = recorded_demonstrations(tmp_path / "recordings" / rec)
    np.testing.assert_array_equal(demos.raster, same.raster)
    np.testing.assert_array_equal(demos.y, same.y)
    # fine-tune offline on the export, then compare the NLL of those demonstrations
    out = tmp_path / "adapted.pt"
    assert main(["adapt", "--from-recordings", str(export), "--out", str(out), "--replay", "none", "--ft-steps", "30", "--threads", "1", "--json"]) == 0
    base, adapted = load_model(default_checkpoint("ensemble")), load_model(out)
    before = np.mean(evaluate("ensemble", base.model, to_tensors(demos, base.normaliser, None)))
    after = np.mean(evaluate("ensemble", adapted.model, to_tensors(demos, adapted.normaliser, None)))
    assert after < before - 1.0, (before, after)  # nats per demonstration, mean over the members
    # `rip train --data` takes the export (and the recording) as its demonstrations: a small
    # ensemble trained from scratch on what the person drove
    tiny = {"hidden": 16, "feat": 16, "conv_channels": [4, 8], "conv_kernels": [3, 3], "conv_strides": [2, 2], "ego_hidden": 8, "cil_hidden": 16}
    model_args = [a for k, v in tiny.items() for a in ("--model", f"{k}={json.dumps(v)}")]
    for i, data in enumerate((export, tmp_path / "recordings" / rec)):
        ck = tmp_path / f"from-drives-{i}.pt"
        capsys.readouterr()
        with pytest.warns(UserWarning, match="no validation samples"):  # the person drove in one episode: nothing to hold out
            assert main(["train", "--data", str(data), "--out", str(ck), "--members", "2", "--epochs", "1", "--seed", "0", "--threads", "1", "--quiet", "--json", *model_args]) == 0
        summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert summary["n_train"] == len(demos) and summary["n_val"] == 0  # every demonstration the person gave, and only those
        assert load_model(ck).num_members == 2
    # a recording with nothing to learn from says so (exit 2, one line)
    assert main(["adapt", "--from-recordings", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.pt"), "--replay", "none"]) == 2
