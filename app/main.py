"""``create_app()``: the FastAPI app; its lifespan starts and stops the viser servers.

One process: uvicorn serves the REST API, the session WebSocket and the page; each
session draws into its own ``viser.ViserServer`` (viser's own thread), on ``viser_port``
or the next free port. The page embeds viser's client from OUR origin (``/viser/``, the
client's single ``index.html`` served by FastAPI) and points it at the session's viser
websocket (``?websocket=ws://host:port``, rewritten to the token-checked proxy
``/viser-ws/PORT``), so the iframe is same-origin and the page can capture the driving
keys inside it with capture-phase listeners before viser's own camera hotkeys see them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI

log = logging.getLogger("ripdash.app")

# Arrow's default pool (mimalloc) keeps what the first parquet write of an episode's end
# took for the life of the process; the system allocator gives it back (with
# app.limits.trim_heap). Read when pyarrow first loads: `rip serve` loads it after this.
os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")

# glibc: large blocks freed in any thread go back to the OS (app.limits.fix_mmap_threshold)
from .limits import fix_mmap_threshold  # noqa: E402
from .state import AppState, Settings, ViserHub  # noqa: E402

fix_mmap_threshold()

__all__ = ["Settings", "create_app"]

DESCRIPTION = (
    "Robust Imitative Planning dashboard: sessions (one episode each), the state stream, "
    "takeover and labelled recordings.\n\n"
    "**Access.** A server started with `--token TOKEN` needs it on every request and "
    "WebSocket upgrade, reads included (the page, this document, the API, the session "
    "WebSocket in either role, the 3D scene), in any of three equivalent forms: the header "
    "`Authorization: Bearer TOKEN`, the query `?token=TOKEN`, or the `ripdash_token` cookie "
    "that opening `/?token=TOKEN` sets for the page. Without it: 401. Token or not, a "
    "request must name the server by an allowed host (127.0.0.1, localhost, `--host`, "
    "each `--allowed-host`) and a page of another origin is refused: 403."
)


def create_app(settings: Settings | None = None) -> FastAPI:
    from .api import install
    from .security import Guard
    from .session import ModelCache

    settings = settings or Settings()
    settings.recordings = Path(settings.recordings)
    settings.recordings.mkdir(parents=True, exist_ok=True)
    state = AppState(settings=settings, models=ModelCache(settings.model, settings.replay_episodes))

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        import torch

        torch.set_num_threads(1)  # sessions plan at K x N = 5 x 80: one thread is fastest on a shared CPU
        from rip_core.recording import recover_partials

        for name, n in recover_partials(settings.recordings):  # what a crash left: normal recordings again
            log.warning("recording %s: consolidated a partial episode of %d steps left by a crash", name, n)
        # what the first episode end (parquet) and the first replay (pandas) import: here, once,
        # not on a session's thread under its lock (a stall mid-run)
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
                    log.exception("closing session %s", s.id)
            state.hub.stop()

    app = FastAPI(title="ripdash", version="0.1.0", description=DESCRIPTION, lifespan=lifespan)
    app.state.rip = state
    app.add_middleware(Guard, state=state)
    install(app, state)
    return app


def _warm_imports() -> None:
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401
