"""The dashboard as a hostile or careless client meets it, against a real
uvicorn on 127.0.0.1 with real HTTP and WebSocket clients: the token on every route,
socket and the 3D scene; foreign Origins; the operator lock on REST; the operator
WebSocket validating like REST; strict request types; body limits."""

from __future__ import annotations

import asyncio
import json
import socket
import time

import pytest

httpx = pytest.importorskip("httpx")
websockets = pytest.importorskip("websockets")
pytest.importorskip("uvicorn")
pytest.importorskip("viser")

from websockets.exceptions import ConnectionClosed, InvalidStatus  # noqa: E402

VISER_PROTO = "viser-v1.1.1"


def _create(c, **kw) -> dict:
    r = c.post("/api/sessions", json={"task": "Town-v0", "seed": 0, "query": "off", "record": False, **kw})
    assert r.status_code == 201, r.text
    return r.json()


async def _first_message(uri: str, timeout: float = 20, **kw):
    """The first message the server sends, or the close code if it closes first."""
    async with websockets.connect(uri, open_timeout=timeout, max_size=None, **kw) as ws:
        try:
            return await asyncio.wait_for(ws.recv(), timeout)
        except ConnectionClosed as e:
            return ("closed", e.rcvd.code if e.rcvd else None)


@pytest.fixture(scope="module")
def tok_srv(tmp_path_factory, start_server):
    with start_server(tmp_path_factory.mktemp("rec-token"), token="s3cret") as srv, httpx.Client(base_url=srv.url, timeout=60) as c:
        yield srv, c


@pytest.fixture(scope="module")
def plain_srv(tmp_path_factory, start_server):
    with start_server(tmp_path_factory.mktemp("rec-plain")) as srv, httpx.Client(base_url=srv.url, timeout=60) as c:
        yield srv, c


# ----------------------------------------------------------------------------- access


def test_token_needed_on_every_route_socket_and_the_scene(tok_srv):
    tok = "s3cret"
    auth = {"Authorization": f"Bearer {tok}"}
    srv, c = tok_srv
    if True:
        r = c.post("/api/sessions", json={"query": "off", "record": False, "agent": "autopilot"}, headers=auth)
        assert r.status_code == 201, r.text
        st = r.json()
        sid, vport = st["id"], st["viser_port"]
        # without the token: every route refuses, viewers and the scene's click included
        for method, path, body in (
            ("GET", "/api/info", None), ("GET", "/api/sessions", None),
            ("GET", f"/api/sessions/{sid}", None), ("GET", "/api/recordings", None), ("GET", "/openapi.json", None),
            ("POST", f"/api/sessions/{sid}/pick", {"x": 0.0, "y": 0.0}), ("POST", "/api/sessions/replay-x/seek", {"frame": 0}),
            ("POST", f"/api/sessions/{sid}/step", None), ("GET", "/static/app.js", None),
        ):
            r = c.request(method, path, json=body)
            assert r.status_code == 401 and "token" in r.json()["detail"], (path, r.status_code, r.text)
        # a person opening the page without ?token= gets a page saying so, not JSON
        r = c.get("/")
        assert r.status_code == 401 and r.headers["content-type"].startswith("text/html")
        assert "needs a token" in r.text and "?token=" in r.text
        # with it: through the header, ?token=, or the cookie that /?token= sets for the page's own loads
        assert c.get(f"/api/sessions/{sid}", headers=auth).status_code == 200
        assert c.post("/api/sessions/replay-x/seek", json={"frame": 0}, headers=auth).status_code == 404
        with httpx.Client(base_url=srv.url, timeout=60) as browser:
            assert browser.get("/", params={"token": tok}).status_code == 200
            assert browser.get("/static/app.js").status_code == 200 and browser.get(f"/api/sessions/{sid}").status_code == 200

        async def sockets():
            # the session socket, viewer role too: refused at the upgrade (HTTP 401), never opened
            for role in ("viewer", "operator"):
                with pytest.raises(InvalidStatus) as e:
                    await _first_message(f"{srv.ws_url}/ws/sessions/{sid}?role={role}")
                assert e.value.response.status_code == 401 and b"token" in e.value.response.body
            m = json.loads(await _first_message(f"{srv.ws_url}/ws/sessions/{sid}?role=viewer&token={tok}"))
            assert m["type"] == "hello"
            # the raw viser port: closed before it sends a byte of the scene
            got = await _first_message(f"ws://127.0.0.1:{vport}", subprotocols=[VISER_PROTO])
            assert got == ("closed", 4403), got
            # through our origin: no token -> refused; token -> the scene arrives
            with pytest.raises(InvalidStatus) as e:
                await _first_message(f"{srv.ws_url}/viser-ws/{vport}", subprotocols=[VISER_PROTO])
            assert e.value.response.status_code == 401
            got = await _first_message(f"{srv.ws_url}/viser-ws/{vport}?token={tok}", subprotocols=[VISER_PROTO])
            assert isinstance(got, bytes) and len(got) > 100, got
            # a port no session draws on is not proxied
            with pytest.raises(InvalidStatus) as e:
                await _first_message(f"{srv.ws_url}/viser-ws/1?token={tok}", subprotocols=[VISER_PROTO])
            assert e.value.response.status_code == 403

        asyncio.run(sockets())
        # the scene page rewrites a direct viser URL to the proxy before viser's script runs
        page = c.get("/viser/", headers=auth).text
        assert "/viser-ws/" in page and page.index("/viser-ws/") < page.index("<script data-p")
        # viser listens on loopback only: not on this host's other addresses
        try:
            ip = socket.gethostbyname(socket.gethostname())
        except OSError:
            ip = "127.0.0.1"
        if not ip.startswith("127."):
            with pytest.raises(OSError):
                socket.create_connection((ip, vport), timeout=2).close()


def test_foreign_origin_refused_with_or_without_token(plain_srv, tok_srv):
    evil = {"Origin": "http://evil.example"}
    srv, c = plain_srv
    if True:
        n0 = len(c.get("/api/sessions").json())
        r = c.post("/api/demo", json={"run": False}, headers=evil)
        assert r.status_code == 403 and "Origin" in r.json()["detail"]
        assert len(c.get("/api/sessions").json()) == n0  # nothing started
        assert c.get("/api/info", headers={"Origin": "http://127.0.0.1:1"}).status_code == 403  # another port is another origin
        assert c.get("/api/info", headers={"Origin": srv.url}).status_code == 200  # our own page
        sid = _create(c, agent="autopilot")["id"]

        async def ws_origin():
            with pytest.raises(InvalidStatus) as e:
                await _first_message(f"{srv.ws_url}/ws/sessions/{sid}?role=operator", origin="http://evil.example")
            assert e.value.response.status_code == 403 and b"Origin" in e.value.response.body
            m = json.loads(await _first_message(f"{srv.ws_url}/ws/sessions/{sid}?role=operator", origin=srv.url))
            assert m["type"] == "hello" and m["role"] == "operator"

        asyncio.run(ws_origin())
    srv, c = tok_srv
    r = c.get("/api/info", headers={**evil, "Authorization": "Bearer s3cret"})
    assert r.status_code == 403  # a token does not make a foreign page welcome


def test_rest_control_refused_while_an_operator_holds_the_lock(plain_srv):
    srv, c = plain_srv
    if True:
        sid = _create(c, agent="autopilot")["id"]

        async def scenario():
            async with websockets.connect(f"{srv.ws_url}/ws/sessions/{sid}?role=operator&name=op") as op:
                hello = json.loads(await op.recv())
                assert hello["role"] == "operator"
                me = hello["you"]["id"]
                for path, body in (("step", None), ("run", {"rate_hz": 5}), ("reset", {"seed": 1}), ("control", {"throttle": 0.5, "steer": 0.0}), ("pause", None)):
                    r = await asyncio.to_thread(c.post, f"/api/sessions/{sid}/{path}", json=body)
                    assert r.status_code == 409 and "operated by" in r.json()["detail"], (path, r.text)
                assert c.get(f"/api/sessions/{sid}").json()["step"] == 0  # nobody else drove
                r = await asyncio.to_thread(c.post, f"/api/sessions/{sid}/step", headers={"X-Operator": me})
                assert r.status_code == 200 and r.json()["step"] > 0  # the holder may use REST too
                async with websockets.connect(f"{srv.ws_url}/ws/sessions/{sid}?role=viewer") as viewer:
                    assert json.loads(await viewer.recv())["type"] == "hello"
                    await viewer.send(json.dumps({"type": "cmd", "action": "step"}))
                    while (m := json.loads(await viewer.recv()))["type"] != "error":
                        pass
                    assert m["code"] == 409
            # the lock is released with the connection: REST drives again
            t0 = time.time()
            while c.get(f"/api/sessions/{sid}").json()["operator"] is not None and time.time() - t0 < 10:
                await asyncio.sleep(0.05)
            assert c.post(f"/api/sessions/{sid}/step").status_code == 200

        asyncio.run(scenario())


# ----------------------------------------------------------------------------- bad input


def test_operator_socket_validates_like_rest(plain_srv):
    srv, c = plain_srv
    if True:
        sid = _create(c, agent="autopilot")["id"]

        async def next_reply(ws):
            while True:
                m = json.loads(await asyncio.wait_for(ws.recv(), 30))
                if m["type"] in ("error", "ack"):
                    return m

        async def scenario():
            async with websockets.connect(f"{srv.ws_url}/ws/sessions/{sid}?role=operator", max_size=None) as ws:
                assert json.loads(await ws.recv())["role"] == "operator"
                bad = [
                    {"type": "cmd", "action": "reset", "seed": "abc"},
                    {"type": "cmd", "action": "reset", "seed": -1},
                    {"type": "cmd", "action": "reset", "seed": 2**70},
                    {"type": "cmd", "action": "reset", "seed": False},
                    {"type": "cmd", "action": "run", "rate_hz": 1e-300},
                    {"type": "cmd", "action": "run", "rate_hz": True},
                ]
                for msg in bad:
                    await ws.send(json.dumps(msg))
                    m = await next_reply(ws)
                    assert m["type"] == "error" and m["code"] == 422, (msg, m)
                for text in ("not json", "[" * 1000 + "]" * 1000, "{" * 5):
                    await ws.send(text)
                    m = await next_reply(ws)
                    assert m["type"] == "error" and m["code"] == 400, (text[:20], m)
                await ws.send("x" * 100_000)
                assert (await next_reply(ws))["code"] == 413
                # still connected and the session still works
                await ws.send(json.dumps({"type": "cmd", "action": "reset", "seed": 4}))
                assert (await next_reply(ws))["type"] == "ack"
                await ws.send(json.dumps({"type": "cmd", "action": "step"}))
                assert (await next_reply(ws))["type"] == "ack"
            st = c.get(f"/api/sessions/{sid}").json()
            assert st["seed"] == 4 and st["step"] > 0

        asyncio.run(scenario())


def test_strict_types_and_body_limits(plain_srv):
    srv, c = plain_srv
    for bad in ({"record": 0}, {"seed": False}, {"seed": "3"}, {"K": 5.0}, {"rate_hz": 1e-300}):
        r = c.post("/api/sessions", json={"task": "Town-v0", "query": "off", **bad})
        assert r.status_code == 422 and isinstance(r.json()["detail"], list), (bad, r.text)
    sid = _create(c, agent="autopilot")["id"]
    assert c.post(f"/api/sessions/{sid}/control", json={"throttle": 0.0, "steer": False}).status_code == 422
    assert c.post(f"/api/demo", json={"run": 1}).status_code == 422
    # a 50 MB body is refused at once, without being read or echoed
    big = b'{"task":"Town-v0","junk":[' + b"1," * (25 * 1024 * 1024) + b"1]}"
    t0 = time.time()
    r = c.post("/api/sessions", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and len(r.content) < 1000, (r.status_code, len(r.content))
    print(f"50 MB body refused in {time.time() - t0:.2f} s")

    def chunks():
        for _ in range(200):
            yield b"1," * 5000

    r = c.post("/api/sessions", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413  # chunked, no Content-Length: stopped at the limit
    # a validation error does not echo a large input back
    r = c.post("/api/sessions", json={"task": "Town-v0", "name": "n" * 20000, "seed": "x" * 20000})
    assert r.status_code == 422 and len(r.content) < 4000, len(r.content)


def test_openapi_documents_what_the_server_answers(plain_srv):
    srv, c = plain_srv
    o = c.get("/openapi.json").json()
    step = o["paths"]["/api/sessions/{sid}/step"]["post"]["responses"]
    assert {"401", "403", "404", "409", "413", "422"} <= set(step)
    assert "application/zip" in o["paths"]["/api/recordings/{name}/download"]["get"]["responses"]["200"]["content"]
    assert {"400", "404"} <= set(o["paths"]["/api/recordings/{name}"]["get"]["responses"])
    # the server's own 422s (raised after validation) have the documented list shape too
    r = c.post("/api/sessions", json={"task": "Town-v0", "query": "off", "K": 9})
    assert r.status_code == 422 and isinstance(r.json()["detail"], list) and r.json()["detail"][0]["msg"]


def test_session_cap_gives_429(plain_srv):
    srv, c = plain_srv
    settings = srv.app.state.rip.settings  # the live server's own setting (rip serve --max-sessions)
    keep = settings.max_sessions
    settings.max_sessions = len(c.get("/api/sessions").json()) + 1
    try:
        sid = _create(c, agent="autopilot")["id"]
        r = c.post("/api/sessions", json={"query": "off", "record": False, "agent": "autopilot"})
        assert r.status_code == 429 and "cap" in r.json()["detail"]
        assert c.post("/api/demo", json={"run": False}).status_code == 429
        assert c.delete(f"/api/sessions/{sid}").status_code == 200
        sid = _create(c, agent="autopilot")["id"]  # room again
        c.delete(f"/api/sessions/{sid}")
    finally:
        settings.max_sessions = keep
