"""``create_app()``: the FastAPI app; its lifespan starts and stops the viser servers.

One process: uvicorn serves the REST API, the operator WebSocket and the page;
each session draws into its own ``viser.ViserServer`` (viser's own thread), on
``viser_port`` or the next free port. The page embeds viser's client from OUR
origin (``/viser/``, the client's single ``index.html`` served by FastAPI) and
points it at the session's viser websocket (``?websocket=ws://host:port``), so
the iframe is same-origin and the page can capture the driving keys inside it
with capture-phase listeners before viser's own camera hotkeys see them.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
import os
import secrets
import threading
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fastapi import FastAPI

log = logging.getLogger("ripdash.app")

# Arrow's default pool (mimalloc) keeps what the first parquet write of an episode's end
# took, ~45 MiB for the life of the process; the system allocator gives it back (with
# app.limits.trim_heap). Read when pyarrow first loads: `rip serve` loads it after this.
os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")

# glibc: large blocks freed in any thread go back to the OS (app.limits.fix_mmap_threshold)
from .limits import fix_mmap_threshold  # noqa: E402

fix_mmap_threshold()

ROOT = Path(__file__).resolve().parent.parent
RECORDINGS = ROOT / "recordings"


@dataclass
class Settings:
    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = 8080
    token: str | None = None
    recordings: Path = RECORDINGS
    model: str | None = None  # ensemble checkpoint (default: the shipped one)
    replay: Path | None = None  # `rip replay DIR`: open this recording at start
    demo_at_start: bool = False
    max_sessions: int = 16  # live + replay sessions at once; past it a create gets 429
    idle_timeout: float = 1800.0  # s without a client or a request naming it: the session closes (0: never)
    recordings_quota: int = 2 * 1024**3  # bytes in recordings/; oldest finished ones rotated out (0: no quota)
    record_candidates: int | None = None  # candidates stored per recorded step (None: all, 80 by default)
    adarip_buffer: int | None = None  # AdaRIP buffer cap per session (None: rip_core.adarip.DEFAULT_BUFFER_CAP)
    adarip_buffer_policy: str = "oldest"  # past the cap: oldest | reservoir


class ViserHub:
    """Starts one ViserServer per session (port = viser_port or the next free one);
    one is started ahead at app start-up so the first session opens at once."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._spare = None
        self._servers: list[Any] = []
        self._lock = threading.Lock()
        #: the header our /viser-ws proxy sends upstream; viser drops any other connection
        self.secret = secrets.token_urlsafe(24)

    def _new(self):
        import viser

        with self._lock:
            used = {s.get_port() for s in self._servers}
            port = self.port
            while port in used:
                port += 1
            with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own URL box: `rip serve` prints ONE URL
                srv = viser.ViserServer(host=self.host, port=port, verbose=False)
            gate_viser(srv, self.secret)
            self._servers.append(srv)
            return srv

    def start(self) -> None:
        self._spare = self._new()

    def acquire(self):
        with self._lock:
            srv, self._spare = self._spare, None
        if srv is None:
            srv = self._new()
        return srv

    def release(self, srv) -> None:
        with self._lock:
            if srv in self._servers:
                self._servers.remove(srv)
        try:
            srv.stop()
        except Exception:
            pass

    def stop(self) -> None:
        for srv in list(self._servers):
            self.release(srv)
        self._spare = None


def gate_viser(srv, secret: str) -> None:
    """Only our token- and Origin-checked proxy (``/viser-ws/PORT``) may open the scene:
    viser 1.1.1 has no auth hook, but it awaits its connect callbacks before it sends a
    client anything, so the first callback closes a connection without the proxy's
    secret header (viser's private ``_websock_server``; viser is pinned at 1.1.1)."""
    from .api import PROXY_HEADER

    ws_srv = srv._websock_server

    async def gate(client) -> None:
        conn = ws_srv._live_connections.get(client.client_id)
        if conn is None:
            return
        got = conn.request.headers.get(PROXY_HEADER, "") if conn.request is not None else ""
        if not secrets.compare_digest(got.encode(), secret.encode()):
            await conn.close(4403, "open the scene through the dashboard (/viser-ws/PORT)")

    ws_srv._client_connect_cb.insert(0, gate)


@dataclass
class AppState:
    settings: Settings
    sessions: dict[str, Any] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    hub: ViserHub | None = None
    models: Any = None
    seen: dict[str, float] = field(default_factory=dict)  # session id -> last request or client (app.limits)


def create_app(settings: Settings | None = None) -> FastAPI:
    from .api import install_routes
    from .session import ModelCache
    from .ws import install_ws

    settings = settings or Settings()
    settings.recordings = Path(settings.recordings)
    settings.recordings.mkdir(parents=True, exist_ok=True)
    state = AppState(settings=settings, models=ModelCache(settings.model))

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        import torch

        torch.set_num_threads(1)  # sessions plan at K x N = 5 x 80: one thread is fastest on a shared CPU
        from rip_core.recording import recover_partials

        for name, n in recover_partials(settings.recordings):  # what a crash left: normal recordings again
            log.warning("recording %s: consolidated a partial episode of %d steps left by a crash", name, n)
        # what the first episode end (parquet) and the first replay (pandas) import: here, once,
        # not on a session's thread under its lock (a ~1 s stall, +67 MiB mid-run)
        await asyncio.to_thread(_warm_imports)
        # viser listens on loopback only: browsers reach the scene through /viser-ws/PORT (token-checked)
        state.hub = ViserHub("127.0.0.1", settings.viser_port)
        state.hub.start()
        if settings.replay is not None:
            from .session import ReplaySession

            rs = ReplaySession(settings.replay, state.hub.acquire())
            state.sessions[rs.id] = rs
        from .limits import reaper

        reaping = asyncio.create_task(reaper(state))  # idle sessions, the recordings quota
        try:
            yield
        finally:
            reaping.cancel()
            with contextlib.suppress(BaseException):
                await reaping
            with state.lock:
                sessions = list(state.sessions.values())
                state.sessions.clear()
            for s in sessions:
                try:
                    s.close()
                except Exception:
                    log.exception("closing session %s", getattr(s, "id", "?"))
            state.hub.stop()

    app = FastAPI(
        title="ripdash",
        version="0.1.0",
        description=(
            "Robust Imitative Planning dashboard: sessions (one episode each), the state stream, "
            "takeover and labelled recordings. Writes need `Authorization: Bearer TOKEN` when the "
            "server was started with --token."
        ),
        lifespan=lifespan,
    )
    app.state.rip = state
    from .api import Guard

    app.add_middleware(Guard, state=state)
    install_routes(app, state)
    install_ws(app, state)
    from .api import document_errors, state_limits_in_openapi

    document_errors(app)
    state_limits_in_openapi(app, state)
    return app


def _warm_imports() -> None:
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401


def make_token() -> str:
    return secrets.token_urlsafe(16)
