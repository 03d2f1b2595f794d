"""Fixtures shared by the test modules: one torch thread, free loopback ports, and the
dashboard under a real uvicorn on 127.0.0.1 (started and stopped here)."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def one_thread():
    """One torch intra-op thread while the test runs: seeded runs then fix the reduction
    order too, and tiny tensors skip barrier waits (badly slow on a busy machine)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def free_port():
    """``free_port()`` -> a TCP port free on 127.0.0.1 now."""
    return _free_port


class LiveServer:
    """``app.main.create_app()`` under a real ``uvicorn.Server`` in a thread; a context
    manager (``url``, ``ws_url``, ``app``, ``recordings``)."""

    def __init__(self, recordings: Path, token: str | None = None, **settings) -> None:
        import uvicorn

        from app.main import Settings, create_app

        self.port = _free_port()
        self.app = create_app(Settings(port=self.port, viser_port=_free_port(), recordings=recordings, token=token, **settings))
        self.server = uvicorn.Server(uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.url = f"http://127.0.0.1:{self.port}"
        self.ws_url = f"ws://127.0.0.1:{self.port}"
        self.recordings = recordings

    def start(self, timeout_s: float = 300.0) -> "LiveServer":
        """Start serving and wait until uvicorn is up (start-up took 40 s at load 13 on
        2 cores, hence the generous wait); also usable without ``with``."""
        self.thread.start()
        t0 = time.time()
        while not self.server.started:
            if time.time() - t0 > timeout_s or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __enter__(self) -> "LiveServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


@pytest.fixture(scope="session")
def start_server():
    """``start_server(recordings, token=None, **Settings)`` -> a ``LiveServer`` to use in a ``with``."""
    pytest.importorskip("uvicorn")
    pytest.importorskip("viser")
    return LiveServer


@pytest.fixture
def running_server(tmp_path, start_server):
    """A dashboard serving on 127.0.0.1 for one test, recording into ``tmp_path/recordings``."""
    with start_server(tmp_path / "recordings") as srv:
        yield srv


def wait_until_up(url: str, proc, timeout_s: float = 60.0) -> None:
    """Poll ``url + 'api/info'`` until the served API answers; ``proc`` (the server's
    process) must stay alive meanwhile."""
    import httpx

    t0 = time.time()
    while True:
        try:
            if httpx.get(url + "api/info", timeout=5).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        assert time.time() - t0 < timeout_s and proc.poll() is None, "the server did not come up"
        time.sleep(0.2)


@pytest.fixture(scope="session")
def wait_up():
    """``wait_up(url, proc)``: block until a ``rip serve`` process answers on ``url``."""
    return wait_until_up


def state_when_unlocked(client, sid: str, timeout_s: float, params: dict | None = None) -> dict:
    """Poll a session's state until no WebSocket holds its control lock, or ``timeout_s``
    passes; -> the last state (its ``operator`` is None unless it timed out). The server
    frees the lock when it has seen the socket close, which may come after the client
    has left: until then an HTTP write is the holder's alone (409)."""
    t0 = time.time()
    while (st := client.get(f"/api/sessions/{sid}", params=params).json())["operator"] is not None and time.time() - t0 < timeout_s:
        time.sleep(0.05)
    return st


@pytest.fixture(scope="session")
def unlocked():
    """``unlocked(client, sid, timeout_s)``: the session's state once its control lock is free."""
    return state_when_unlocked
