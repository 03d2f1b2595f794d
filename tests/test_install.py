"""The installed package serves the page: build a wheel of this tree, install it (not
editable) into a fresh virtual environment, start `rip serve` from there and fetch the
page and its script over a real loopback HTTP request.

The fresh environment gets its dependencies (torch, highway-env, viser, ...) from the
test's own environment through a ``.pth`` path line, so nothing is downloaded; rip_core
and app come from the wheel alone (checked: their files lie in the fresh environment)."""

from __future__ import annotations

import signal
import site
import subprocess
import sys
import venv
from pathlib import Path

import pytest

httpx = pytest.importorskip("httpx")

ROOT = Path(__file__).resolve().parent.parent


def _run(cmd, **kw):
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, **kw)
    assert out.returncode == 0, f"{cmd[:3]} failed:\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}"
    return out


def test_wheel_install_serves_the_page(tmp_path, free_port, wait_up):
    # a wheel of the working tree (no build isolation: the setuptools here builds it)
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-cache-dir", "-q", "-w", str(wheels), str(ROOT)])
    (whl,) = wheels.glob("ripdash-*.whl")
    # a fresh environment, the wheel installed into it, the dependencies borrowed
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    fresh_site = Path(_run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    ours = [p for p in site.getsitepackages() if Path(p).is_dir()]
    (fresh_site / "_deps.pth").write_text("\n".join(ours) + "\n")  # plain paths: their .pth files (our editable finder) stay off
    _run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q", str(whl)])  # pip >= 22.3
    where = _run([str(py), "-c", "import rip_core, app, app.api; print(rip_core.__file__); print(app.api.STATIC)"], cwd=tmp_path).stdout.split()
    assert all(Path(w).resolve().is_relative_to(env_dir.resolve()) for w in where), where  # the wheel's copy, not this tree
    assert (Path(where[1]) / "index.html").is_file()
    rip = env_dir / "bin" / "rip"  # the wheel's console script
    assert rip.read_text().startswith(f"#!{py}")
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    proc = subprocess.Popen([str(rip), "serve", "--port", str(port), "--viser-port", str(free_port()), "--recordings", str(tmp_path / "rec")], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_up(url, proc)
        page = httpx.get(url, timeout=30)
        assert page.status_code == 200 and "<html" in page.text.lower() and "app.js" in page.text
        js = httpx.get(url + "static/app.js", timeout=30)
        assert js.status_code == 200 and "WebSocket" in js.text
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)
