"""`rip serve`, `rip export`, `rip replay` (a plug-in of rip_core.cli: ``register(sub)``).

Top level imports only light modules; FastAPI, viser and torch load inside the commands.
"""

from __future__ import annotations

import argparse
import ipaddress
import socket
import sys
from pathlib import Path


def _cli_error(msg: str):
    from rip_core.errors import CLIError

    return CLIError(msg)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
            return True
        except OSError:
            return False


def free_port(host: str, start: int, avoid: set[int] = frozenset(), tries: int = 200) -> int:
    """``start`` if it can be bound on ``host``, else the next free port above it."""
    for p in range(start, start + tries):
        if p not in avoid and p < 65536 and _port_free(host, p):
            return p
    raise _cli_error(f"no free port in {start}..{start + tries - 1} on {host}; pass --port")


def _serve(args, replay: Path | None = None) -> int:
    import uvicorn

    from .main import Settings, create_app

    host = args.host
    if not _is_loopback(host) and not args.token:
        raise _cli_error(f"--host {host} is not a loopback address: pass --token TOKEN so that only you can control sessions")
    if args.model and not Path(args.model).is_file():
        raise _cli_error(f"--model {args.model}: no such file")
    if not 0 < args.port < 65536 or not 0 < args.viser_port < 65536:
        raise _cli_error("--port and --viser-port must be in 1..65535")
    port = free_port(host, args.port)
    vport = free_port(host, args.viser_port, avoid={port})
    rec = Path(args.recordings)
    try:
        rec.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _cli_error(f"--recordings {rec}: {e.strerror}") from None
    if args.model:
        from rip_core.learn.checkpoint import load_model

        try:
            loaded = load_model(args.model)  # fail here, in one line, not on the first session
        except Exception as e:
            raise _cli_error(f"--model {args.model}: {e}") from None
        if loaded.kind not in ("ensemble", "dropout"):
            raise _cli_error(f"--model {args.model}: a {loaded.kind!r} model; the dashboard plans with a density model (kind 'ensemble' or 'dropout', e.g. rip_core/assets/ensemble.pt)")
    if args.max_sessions < 1:
        raise _cli_error(f"--max-sessions must be >= 1, got {args.max_sessions}")
    limits = _limits(args)
    settings = Settings(host=host, port=port, viser_port=vport, token=args.token, recordings=rec, model=args.model, replay=replay, max_sessions=args.max_sessions, **limits)
    app = create_app(settings)
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    url = f"http://{shown}:{port}/" + (f"?token={args.token}" if args.token else "")
    config = uvicorn.Config(app, host=host, port=port, log_level="warning", lifespan="on")
    server = uvicorn.Server(config)
    import signal
    import threading
    import time

    def announce() -> None:  # the URL once the API answers: uvicorn has run the lifespan and bound the port
        while not server.started and not server.should_exit:
            time.sleep(0.02)
        if server.started:
            print(url, flush=True)

    threading.Thread(target=announce, name="announce-url", daemon=True).start()

    # uvicorn shuts down cleanly on SIGTERM, then re-raises it: a no-op handler here makes
    # that re-raise harmless, so SIGTERM ends like Ctrl-C (exit 0, the line below)
    signal.signal(signal.SIGTERM, lambda *_: None)
    try:
        server.run()  # Ctrl-C: uvicorn stops, the lifespan closes sessions (recordings consolidated) and viser
    except KeyboardInterrupt:  # uvicorn re-raises the captured SIGINT after its clean shutdown
        pass
    print(f"rip {args.command}: stopped; recordings are in {rec}", file=sys.stderr)
    return 0


def _limits(args) -> dict:
    """The long-use flags, checked (one line and exit 2 for a bad one)."""
    import math

    from rip_core.adarip import BUFFER_POLICIES

    from .limits import parse_size

    if not (math.isfinite(args.idle_timeout) and args.idle_timeout >= 0):
        raise _cli_error(f"--idle-timeout must be seconds >= 0 (0: never expire), got {args.idle_timeout}")
    try:
        quota = parse_size(args.recordings_quota)
    except ValueError as e:
        raise _cli_error(f"--recordings-quota: {e}") from None
    if args.record_candidates is not None and args.record_candidates < 1:
        raise _cli_error(f"--record-candidates must be >= 1 (the chosen plan is always stored), got {args.record_candidates}")
    if args.adarip_buffer < 0:
        raise _cli_error(f"--adarip-buffer must be >= 1, or 0 for no cap; got {args.adarip_buffer}")
    if args.adarip_buffer_policy not in BUFFER_POLICIES:
        raise _cli_error(f"--adarip-buffer-policy must be one of {', '.join(BUFFER_POLICIES)}; got {args.adarip_buffer_policy!r}")
    return {"idle_timeout": float(args.idle_timeout), "recordings_quota": quota, "record_candidates": args.record_candidates,
            "adarip_buffer": args.adarip_buffer or None, "adarip_buffer_policy": args.adarip_buffer_policy}


def cmd_serve(args) -> int:
    return _serve(args)


def cmd_replay(args) -> int:
    d = Path(args.dir)
    if not _is_recording(d):
        raise _cli_error(f"{str(d)[:100]}: not a recording (no meta/info.json); `rip export` or the dashboard's recordings list name them")
    from rip_core.recording import RecordingError, read_recording, recording_info

    try:  # refuse a damaged recording here, in one line, before the server starts
        recording_info(d)
        read_recording(d)
    except RecordingError as e:
        raise _cli_error(str(e)) from None
    except Exception as e:
        raise _cli_error(f"{d}: unreadable recording ({type(e).__name__}: {str(e)[:120]})") from None
    args.recordings = str(d.resolve().parent)
    return _serve(args, replay=d.resolve())


def cmd_export(args) -> int:
    """A session's recording (its name under --recordings, or a path) -> one zip file."""
    from .api.routes.recordings import zip_dir

    from rip_core.recording import RecordingError, read_recording

    src = _find_recording(args.source, Path(args.recordings))
    out = Path(args.out)
    if out.suffix.lower() != ".zip":
        raise _cli_error(f"--out must end in .zip, got {out}")
    if out.exists() and not args.force:
        raise _cli_error(f"{out} exists; pass --force to overwrite")
    try:
        n = len(read_recording(src))  # readable, partial episodes included
    except RecordingError as e:
        raise _cli_error(f"{src}: {e}") from None
    except Exception as e:  # a damaged file the reader did not foresee: still one line
        raise _cli_error(f"{src}: unreadable recording ({type(e).__name__}: {str(e)[:120]})") from None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(zip_dir(src))
    except OSError as e:
        raise _cli_error(f"--out {out}: cannot write ({e.strerror or e})") from None
    print(f"wrote {out} ({n} steps from {src})")
    return 0


def _is_recording(d: Path) -> bool:
    try:
        return (d / "meta" / "info.json").is_file()
    except OSError:  # a name too long for the file system
        return False


def _find_recording(source: str, recordings: Path) -> Path:
    """A recording directory, a recording name under ``recordings``, or a session id
    (the ``session`` its meta/info.json names)."""
    import json

    for cand in (Path(source), recordings / source):
        if _is_recording(cand):
            return cand
    if recordings.is_dir():
        for d in sorted(recordings.iterdir()):
            if not _is_recording(d):
                continue
            try:
                info = json.loads((d / "meta" / "info.json").read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            sess = info.get("session") if isinstance(info, dict) else None
            if isinstance(sess, dict) and sess.get("id") == source:
                return d
    raise _cli_error(f"{source[:100]}: not a recording directory, nor a recording name or session id under {recordings}")


def _server_args(p) -> None:
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1; any other needs --token)")
    p.add_argument("--port", type=int, default=8000, help="HTTP port for the page and the API (next free one if busy; default 8000)")
    p.add_argument("--viser-port", type=int, default=8080, help="first port for the sessions' viser servers (default 8080)")
    p.add_argument("--token", default=None, help="require this token for everything (the page, REST, the session WebSocket, the 3D scene)")
    p.add_argument("--recordings", default="recordings", help="folder for session recordings (default ./recordings)")
    p.add_argument("--max-sessions", type=int, default=16, help="sessions open at once; past it a create gets 429 (default 16)")
    p.add_argument("--idle-timeout", type=float, default=1800.0, metavar="SECONDS", help="close a session with no client and no request for this long (default 1800; 0: never)")
    p.add_argument("--recordings-quota", default="2GB", metavar="SIZE", help="most bytes kept in --recordings: past it the oldest finished recordings are DELETED, and a new recorded session is refused (507) if only live ones are left (default 2GB; 0: no quota)")
    p.add_argument("--record-candidates", type=int, default=None, metavar="N", help="candidates stored per recorded decision: the chosen one and the best-scored others (default: all, 80 at the default planner; ~8.5 kB per step)")
    p.add_argument("--adarip-buffer", type=int, default=500, metavar="N", help="AdaRIP demonstrations kept per session, ~82 KB of raster each (default 500; 0: no cap)")
    p.add_argument("--adarip-buffer-policy", default="oldest", metavar="oldest|reservoir", help="past the cap: the oldest goes out, or a seeded uniform sample of all seen is kept (default oldest)")


def register(sub) -> None:
    p = sub.add_parser("serve", help="the dashboard: prints one URL to open", description="Start the dashboard (FastAPI + viser). Open the printed URL; OpenAPI docs at /docs.")
    _server_args(p)
    p.add_argument("--model", default=None, help="ensemble checkpoint (default: the shipped rip_core/assets/ensemble.pt)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("replay", help="open a recording in the dashboard", description="Serve the dashboard with a recording DIR opened for replay (scrub its timeline).")
    p.add_argument("dir", help="a recording directory (has meta/info.json)")
    _server_args(p)
    p.set_defaults(func=cmd_replay, model=None)

    p = sub.add_parser("export", help="zip a recording", description="Write a session's recording (directory, or its name under --recordings) to a zip file.")
    p.add_argument("source", metavar="SESSION_OR_DIR")
    p.add_argument("--out", required=True, help="output .zip file")
    p.add_argument("--recordings", default="recordings", help="where recording names are looked up (default ./recordings)")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    p.set_defaults(func=cmd_export)
