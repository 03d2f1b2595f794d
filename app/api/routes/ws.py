"""The session WebSocket: ``/ws/sessions/{sid}?role=operator|viewer&name=&token=``.

Its messages are ``app.schemas.messages`` (in the OpenAPI document's components):
server -> page ``WsHello`` once, then ``WsLiveState`` / ``WsReplayState`` on every change
(at most ~25 a second) and at least twice a second, ``WsAck`` after each command,
``WsError`` for a refused message; page -> server (the pilot only) ``WsControl`` and
``WsCommand``.

One pilot at a time: the first ``role=operator`` connection holds the session's control
lock (shown to everybody in the state's ``operator``); a second one is told ``locked``
and served as a viewer. If the pilot's connection drops during a takeover the session
pauses (``DashboardSession.pilot_left``).
"""

from __future__ import annotations

import asyncio
import json
import time

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from ...schemas import WsCommand, WsControl
from ...schemas.messages import ACTIONS
from ...session import DashboardSession, SessionError
from ..deps import StateDep

router = APIRouter()

#: the longest message text accepted (characters): a control message is ~60
MAX_MESSAGE = 16 * 1024
#: the state stream: at most one state per this many seconds, at least one per HEARTBEAT_S
MIN_INTERVAL_S = 0.04
HEARTBEAT_S = 0.5


@router.websocket("/ws/sessions/{sid}")
async def session_ws(ws: WebSocket, sid: str, state: StateDep, role: str = "viewer", name: str = "operator", token: str | None = None) -> None:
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
    me, piloting = s.presence.join(name, wants_to_pilot=role == "operator")
    loop = asyncio.get_running_loop()
    changed = asyncio.Event()

    def on_change() -> None:
        loop.call_soon_threadsafe(changed.set)

    s.subscribe(on_change)
    hello = {"type": "hello", "role": "operator" if piloting else "viewer", "you": me.public(), "operator": s.presence.public()}
    await ws.send_json({**hello, **({"locked": True} if role == "operator" and not piloting else {})})
    s.notify()

    async def sender() -> None:
        last = 0.0
        while True:
            try:
                await asyncio.wait_for(changed.wait(), timeout=HEARTBEAT_S)
            except asyncio.TimeoutError:
                pass
            changed.clear()
            wait = MIN_INTERVAL_S - (time.perf_counter() - last)
            if wait > 0:
                await asyncio.sleep(wait)
            last = time.perf_counter()
            try:
                if s.closed:
                    raise SessionError("closed")
                st = await asyncio.to_thread(s.state)
            except SessionError:  # deleted or expired: say so, let go of it
                await ws.close(code=4410, reason="the session was closed")
                return
            st["type"] = "state"
            st["you_operate"] = piloting
            await ws.send_text(json.dumps(st))

    send_task = asyncio.create_task(sender())
    try:
        while True:
            raw = await ws.receive()
            if raw["type"] == "websocket.disconnect":
                break
            reply = await _handle(s, raw.get("text"), piloting)
            if reply is not None:
                await ws.send_json(reply)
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
        s.presence.leave(me, piloting)
        if piloting:
            s.pilot_left()


def _error(code: int, message: str) -> dict:
    return {"type": "error", "code": code, "message": message}


async def _handle(s: DashboardSession, text: str | None, piloting: bool) -> dict | None:
    """One message from the page -> the reply (None: a control message, taken silently)."""
    if text is None:
        return _error(400, "messages are JSON text, not binary")
    if len(text) > MAX_MESSAGE:
        return _error(413, f"message too large ({len(text)} characters; at most {MAX_MESSAGE})")
    try:
        msg = json.loads(text)
    except (ValueError, RecursionError) as e:
        return _error(400, f"messages are JSON objects; this one does not parse ({str(e)[:80]})")
    if not isinstance(msg, dict):
        return _error(400, "messages are JSON objects")
    if not piloting:
        holder = s.presence.pilot
        return _error(409, "viewers cannot control: the session is operated by " + (holder.name if holder else "nobody (reconnect with role=operator)"))
    kind = msg.get("type")
    try:
        if kind == "control":
            try:
                c = WsControl.model_validate(msg, strict=True)
            except ValidationError:
                raise ValueError(f"throttle and steer must be finite numbers in [-1, 1], got {msg.get('throttle')!r}, {msg.get('steer')!r}") from None
            s.set_input(c.throttle, c.steer)
            return None
        if kind == "cmd":
            cmd = _command(msg)
            await asyncio.to_thread(_carry_out, s, cmd)
            return {"type": "ack", "action": cmd.action}
        raise ValueError(f"unknown message type {kind!r} (control, cmd)")
    except (SessionError, ValueError) as e:
        return _error(409 if isinstance(e, SessionError) else 422, str(e)[:500])


def _command(msg: dict) -> WsCommand:
    """A ``cmd`` message checked as REST checks its bodies (``WsCommand``): a bad seed or
    rate is refused with a message and changes nothing."""
    a = msg.get("action")
    if a not in ACTIONS:
        raise ValueError(f"unknown action {a!r}: {', '.join(ACTIONS)}")
    try:
        cmd = WsCommand.model_validate(msg)
    except ValidationError as e:
        err = e.errors()[0]
        raise ValueError(f"{a}: {'.'.join(map(str, err['loc']))}: {err['msg']}") from None
    for action, key, value in (("inspect", "step", cmd.step), ("seek", "frame", cmd.frame)):
        if a == action and value is None:
            raise ValueError(f"{a}: {key} must be a non-negative integer, got {msg.get(key)!r}")
    return cmd


def _carry_out(s: DashboardSession, cmd: WsCommand) -> None:
    a = cmd.action
    if a == "takeover":
        s.take_over()
    elif a == "handback":
        s.hand_back()
    elif a == "step":
        s.step_decision()
    elif a == "run":
        s.run(cmd.rate_hz)
    elif a == "pause":
        s.pause()
    elif a == "reset":
        s.reset(seed=cmd.seed)
    elif a == "adapt":
        s.adapt()
    elif a == "inspect":  # a click on the timeline pauses and shows that decision
        s.inspect(cmd.step)
    elif a == "seek":  # a replay's slider, timeline click or episode picker
        s.seek(cmd.frame)
