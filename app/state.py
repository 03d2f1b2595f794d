"""The server's settings (``Settings``, one per ``rip serve``), the state its routes share
(``AppState``) and the viser servers the sessions draw into (``ViserHub``)."""

from __future__ import annotations

import contextlib
import io
import secrets
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .session import DashboardSession, ModelCache

#: the header the /viser-ws proxy sends upstream (``ViserHub.secret``); ``gate_viser`` drops
#: viser connections without it
PROXY_HEADER = "X-Ripdash-Proxy"

ROOT = Path(__file__).resolve().parent.parent
RECORDINGS = ROOT / "recordings"


@dataclass
class Settings:
    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = 8080
    token: str | None = None  # with it, every request and upgrade needs it (app.security)
    allowed_hosts: tuple[str, ...] = ()  # more Host names than loopback and `host` (`rip serve --allowed-host`)
    recordings: Path = RECORDINGS
    model: str | None = None  # ensemble checkpoint (default: the shipped one)
    replay: Path | None = None  # `rip replay DIR`: open this recording at start
    max_sessions: int = 16  # live + replay sessions at once; past it a create gets 429
    idle_timeout: float = 1800.0  # s without a client or a request naming it: the session closes (0: never)
    recordings_quota: int = 2 * 1024**3  # bytes in recordings/; oldest finished ones rotated out (0: no quota)
    record_candidates: int | None = None  # candidates stored per recorded step (None: all, 80 by default)
    adarip_buffer: int | None = None  # AdaRIP buffer cap per session (None: rip_core.adarip.DEFAULT_BUFFER_CAP)
    adarip_buffer_policy: str = "oldest"  # past the cap: oldest | reservoir
    replay_episodes: int | None = None  # Town autopilot episodes AdaRIP's updates replay (None: app.session.config.REPLAY_EPISODES; 0: none)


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
    """What the routes share (``app.state.rip``; ``app.api.deps.StateDep`` hands it to a route)."""

    settings: Settings
    models: ModelCache
    sessions: dict[str, DashboardSession] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    hub: ViserHub | None = None
    seen: dict[str, float] = field(default_factory=dict)  # session id -> last request or client (app.limits)
    reserved: int = 0  # sessions being built: their slots under the cap are taken (``reserve_slot``)

    @contextlib.contextmanager
    def reserve_slot(self):
        """A slot under ``settings.max_sessions`` for a session about to be built, taken
        under the lock before it is built (concurrent creates cannot pass the cap between
        a count and an insert), given back when the block ends: by then ``add`` has put the
        session in, or it failed. Raises ``SessionCapError`` when there is no room."""
        cap = self.settings.max_sessions
        with self.lock:
            n = len(self.sessions) + self.reserved
            if n >= cap:
                raise SessionCapError(f"{n} sessions are open or opening, the cap is {cap} (rip serve --max-sessions): delete one first")
            self.reserved += 1
        try:
            yield
        finally:
            with self.lock:
                self.reserved -= 1

    def add(self, s: "DashboardSession") -> None:
        """A built session joins the open ones (inside ``reserve_slot``: its slot was taken)."""
        import time

        with self.lock:
            self.sessions[s.id] = s
            self.seen[s.id] = time.time()


class SessionCapError(Exception):
    """``--max-sessions`` are open (HTTP 429)."""
