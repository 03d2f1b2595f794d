"""The session WebSocket: ``/ws/sessions/{sid}?role=operator|viewer&name=&token=``.

Out (server -> page): ``{"type": "state", ...}`` on every change (at most ~25 per
second) and at least twice a second; ``{"type": "error", "message"}``;
``{"type": "hello", "role", "operator"}`` once.

In (operator only): ``{"type": "control", "throttle", "steer"}`` (20 Hz or more while
driving; [-1, 1], NaN/out of range -> an error message, input ignored) and
``{"type": "cmd", "action": takeover|handback|step|run|pause|reset|adapt|inspect|seek, ...}``
(``inspect``: ``step``, a live decision to show; ``seek``: ``frame``, a replay's row).

One operator at a time: the first operator connection holds the session's lock
(shown to everybody in ``state.operator``); a second operator is told
``locked`` and served as a viewer. If the operator's connection drops during a
takeover the session pauses (``Session.operator_lost``).
"""

from __future__ import annotations

import asyncio
import json
import math
import time
import uuid

from fastapi import FastAPI, WebSocket, WebSocketDisconnect


def install_ws(app: FastAPI, state) -> None:
    from .session import SessionError

    @app.websocket("/ws/sessions/{sid}")
    async def session_ws(ws: WebSocket, sid: str, role: str = "viewer", name: str = "operator", token: str | None = None):
        await ws.accept()
        s = state.sessions.get(sid)
        if s is None:
            await ws.send_json({"type": "error", "message": f"no session {sid!r}"})
            await ws.close(code=4404)
            return
        if role not in ("operator", "viewer"):
            await ws.send_json({"type": "error", "message": f"role must be operator or viewer, got {role!r}"})
            await ws.close(code=4422)
            return
        if role == "operator" and state.settings.token and token != state.settings.token:
            await ws.send_json({"type": "error", "message": "operator connections need ?token= (the server was started with --token)"})
            await ws.close(code=4401)
            return
        me = {"id": uuid.uuid4().hex[:8], "name": (name or "operator")[:40], "since": time.time()}
        is_op = False
        with s.lock:
            if role == "operator":
                if s.operator is None:
                    s.operator = me
                    is_op = True
            s.viewers += 0 if is_op else 1
        loop = asyncio.get_running_loop()
        changed = asyncio.Event()

        def on_change() -> None:
            loop.call_soon_threadsafe(changed.set)

        s.subscribe(on_change)
        await ws.send_json({"type": "hello", "role": "operator" if is_op else "viewer", "you": me, "operator": s.operator, **({"locked": True} if role == "operator" and not is_op else {})})
        s._notify()

        async def sender() -> None:
            last = 0.0
            while True:
                try:
                    await asyncio.wait_for(changed.wait(), timeout=0.5)
                except asyncio.TimeoutError:
                    pass
                changed.clear()
                wait = 0.04 - (time.perf_counter() - last)
                if wait > 0:
                    await asyncio.sleep(wait)
                last = time.perf_counter()
                if getattr(s, "_closed", False):  # deleted or expired: say so, let go of it
                    await ws.close(code=4410, reason="the session was closed")
                    return
                st = await asyncio.to_thread(s.state)
                st["type"] = "state"
                st["you_operate"] = is_op
                await ws.send_text(json.dumps(st))

        send_task = asyncio.create_task(sender())
        try:
            while True:
                raw = await ws.receive()
                if raw["type"] == "websocket.disconnect":
                    break
                text = raw.get("text")
                if text is None:
                    await ws.send_json({"type": "error", "code": 400, "message": "messages are JSON text, not binary"})
                    continue
                if len(text) > MAX_MESSAGE:
                    await ws.send_json({"type": "error", "code": 413, "message": f"message too large ({len(text)} characters; at most {MAX_MESSAGE})"})
                    continue
                try:
                    msg = json.loads(text)
                except (ValueError, RecursionError) as e:
                    await ws.send_json({"type": "error", "code": 400, "message": f"messages are JSON objects; this one does not parse ({str(e)[:80]})"})
                    continue
                if not isinstance(msg, dict):
                    await ws.send_json({"type": "error", "code": 400, "message": "messages are JSON objects"})
                    continue
                if not is_op:
                    await ws.send_json({"type": "error", "code": 409, "message": "viewers cannot control: the session is operated by " + str((s.operator or {}).get("name", "nobody") if s.operator else "nobody (reconnect with role=operator)")})
                    continue
                kind = msg.get("type")
                try:
                    if kind == "control":
                        th, st_ = msg.get("throttle"), msg.get("steer")
                        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and -1 <= v <= 1 for v in (th, st_)):
                            raise ValueError(f"throttle and steer must be finite numbers in [-1, 1], got {th!r}, {st_!r}")
                        s.set_input(th, st_)
                    elif kind == "cmd":
                        _check_command(msg)
                        await asyncio.to_thread(_command, s, msg)
                        await ws.send_json({"type": "ack", "action": msg.get("action")})
                    else:
                        raise ValueError(f"unknown message type {kind!r} (control, cmd)")
                except (SessionError, ValueError) as e:
                    await ws.send_json({"type": "error", "code": 409 if isinstance(e, SessionError) else 422, "message": str(e)[:500]})
        except WebSocketDisconnect:
            pass
        except Exception:
            pass
        finally:
            send_task.cancel()
            try:
                await send_task  # retrieve its exception (a disconnect mid-send): no "never retrieved" noise
            except BaseException:
                pass
            s.unsubscribe(on_change)
            if is_op:
                s.operator_lost()
            else:
                with s.lock:
                    s.viewers = max(0, s.viewers - 1)


#: the longest message text accepted (characters): a control message is ~60
MAX_MESSAGE = 16 * 1024


def _check_command(msg: dict) -> None:
    """The same rules as REST (app.schemas): a bad seed or rate is refused with a message
    and changes nothing."""
    from pydantic import ValidationError

    from .schemas import ResetRequest, RunRequest

    a = msg.get("action")
    try:
        if a == "reset":
            ResetRequest.model_validate({k: msg[k] for k in ("seed",) if k in msg})
        elif a == "run":
            RunRequest.model_validate({k: msg[k] for k in ("rate_hz",) if k in msg})
        elif a in ("seek", "inspect"):
            key = "frame" if a == "seek" else "step"
            v = msg.get(key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{a}: {key} must be a non-negative integer, got {v!r}")
    except ValidationError as e:
        err = e.errors()[0]
        raise ValueError(f"{a}: {'.'.join(map(str, err['loc']))}: {err['msg']}") from None


def _command(s, msg: dict) -> None:
    a = msg.get("action")
    if a == "takeover":
        s.take_over()
    elif a == "handback":
        s.hand_back()
    elif a == "step":
        s.step_decision()
    elif a == "run":
        rate = msg.get("rate_hz")
        if rate is not None and not (isinstance(rate, (int, float)) and 0 < rate <= 60):
            raise ValueError("rate_hz must be in (0, 60]")
        s.run(rate)
    elif a == "pause":
        s.pause()
    elif a == "reset":
        s.reset(seed=msg.get("seed"))
    elif a == "adapt":
        s.adapt()
    elif a == "inspect":  # issue 15: a click on the timeline pauses and shows that decision
        s.inspect(msg.get("step"))
    elif a == "seek":  # a replay's slider, timeline click or episode picker
        if not hasattr(s, "seek"):
            raise ValueError("seek is for replays; a live session shows a past decision with inspect")
        s.seek(msg["frame"])
    else:
        raise ValueError(f"unknown action {a!r}: takeover, handback, step, run, pause, reset, adapt, inspect, seek")
