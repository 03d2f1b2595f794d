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


# ----------------------------------------------------------------------------- locks that hold

AUTH = {"Authorization": "Bearer s3cret"}


async def _until(ws, pred, timeout: float = 30.0) -> dict:
    """The next message ``pred`` accepts (those before it are read and dropped)."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        m = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        if pred(m):
            return m
    raise AssertionError("no such message")


def test_the_lock_key_is_told_to_its_holder_alone_and_every_write_asks_for_it(tok_srv):
    """The attack: a second client with the token reads the holder's id from the session's
    state (REST, a viewer's hello and state messages) and sends it back as X-Operator to
    hand back, step, pause or DELETE. The key is in no state nor any other connection's
    hello, and every write, DELETE included, refuses a request without it (409)."""
    srv, c = tok_srv
    sid = c.post("/api/sessions", json={"query": "off", "record": False}, headers=AUTH).json()["id"]

    async def scenario():
        async with websockets.connect(f"{srv.ws_url}/ws/sessions/{sid}?role=operator&name=holder&token=s3cret") as op:
            hello = json.loads(await op.recv())
            assert hello["role"] == "operator"
            key = hello["you"]["id"]
            seen: list[str] = []
            # everything anybody else is told: REST's states, a viewer's and a refused operator's hello and states
            for path in (f"/api/sessions/{sid}", "/api/sessions"):
                r = await asyncio.to_thread(c.get, path, headers=AUTH)
                seen.append(r.text)
                assert r.status_code == 200
            st = json.loads(seen[0])
            assert st["operator"]["name"] == "holder" and "id" not in st["operator"]  # someone holds it: who, not the key
            for role in ("viewer", "operator"):
                async with websockets.connect(f"{srv.ws_url}/ws/sessions/{sid}?role={role}&name=intruder&token=s3cret") as other:
                    h = await other.recv()
                    seen.append(h)
                    assert json.loads(h)["role"] == "viewer" and "id" not in json.loads(h)["you"]
                    for _ in range(3):
                        seen.append(json.dumps(await _until(other, lambda m: m["type"] == "state")))
            assert not [t for t in seen if key in t]
            leaked = [v for v in (st["operator"].get("id"), json.loads(seen[2])["operator"].get("id")) if v]
            # each write, with what an intruder can know (nothing, a leaked id, a guess), is refused
            for hdr in ({}, *({"X-Operator": v} for v in leaked), {"X-Operator": "0" * len(key)}, {"X-Operator": ""}):
                for method, path, body in (("POST", "handback", None), ("POST", "step", None), ("POST", "pause", None), ("POST", "takeover", None),
                                           ("POST", "control", {"throttle": 1.0, "steer": 0.0}), ("POST", "reset", {"seed": 3}), ("DELETE", "", None)):
                    url = f"/api/sessions/{sid}/{path}".rstrip("/")
                    r = await asyncio.to_thread(c.request, method, url, json=body, headers={**AUTH, **hdr})
                    assert r.status_code == 409 and "operated by 'holder'" in r.json()["detail"], (method, path, hdr, r.status_code, r.text)
            after = (await asyncio.to_thread(c.get, f"/api/sessions/{sid}", headers=AUTH)).json()
            assert after["step"] == 0 and after["seed"] == 0 and after["operator"]["name"] == "holder"
            assert len(key) >= 20  # a secret (24 url-safe characters), not a short id to guess
            # the holder still holds it, and its key lets REST write, DELETE included
            await op.send(json.dumps({"type": "cmd", "action": "step"}))
            await _until(op, lambda m: m["type"] == "ack")
            r = await asyncio.to_thread(c.post, f"/api/sessions/{sid}/step", headers={**AUTH, "X-Operator": key})
            assert r.status_code == 200 and r.json()["step"] > 0
            r = await asyncio.to_thread(c.delete, f"/api/sessions/{sid}", headers={**AUTH, "X-Operator": key})
            assert r.status_code == 200 and r.json()["deleted"] == sid

    asyncio.run(scenario())


def test_the_session_cap_holds_against_concurrent_creates(tmp_path, start_server):
    """The attack: 11 concurrent creates under --max-sessions 6 all got 201 (the count and
    the insert were apart). The slot is taken before a session is built: 6 get 201, 5 get
    429, and 6 sessions are open."""
    from concurrent.futures import ThreadPoolExecutor

    with start_server(tmp_path / "rec", max_sessions=6) as srv, httpx.Client(base_url=srv.url, timeout=300) as c:
        barrier = __import__("threading").Barrier(11)

        def create(_):
            with httpx.Client(base_url=srv.url, timeout=300) as own:
                barrier.wait()
                return own.post("/api/sessions", json={"record": False, "agent": "autopilot"})

        with ThreadPoolExecutor(11) as pool:
            answers = list(pool.map(create, range(11)))
        codes = sorted(r.status_code for r in answers)
        assert codes == [201] * 6 + [429] * 5, codes
        assert all("cap is 6" in r.json()["detail"] for r in answers if r.status_code == 429)
        assert len(c.get("/api/sessions").json()) == 6
        # a failed create gives its slot back: a bad task is 404, and a slot is still free after a delete
        c.delete(f"/api/sessions/{answers[[r.status_code for r in answers].index(201)].json()['id']}")
        assert c.post("/api/sessions", json={"record": False, "agent": "autopilot", "task": "Nope"}).status_code == 404
        assert c.post("/api/sessions", json={"record": False, "agent": "autopilot"}).status_code == 201
        assert c.post("/api/sessions", json={"record": False, "agent": "autopilot"}).status_code == 429


def test_a_host_off_the_allow_list_is_refused_token_or_not(plain_srv):
    """DNS rebinding: a page on attacker.example (resolving to 127.0.0.1) sends its own
    Host and a matching Origin. Refused (403) on every request and WebSocket upgrade, with
    or without a token; loopback names and --allowed-host names pass."""
    srv, c = plain_srv
    port = srv.port
    forged = {"Host": f"attacker.example:{port}", "Origin": f"http://attacker.example:{port}"}
    n0 = len(c.get("/api/sessions").json())
    r = c.post("/api/sessions", json={"record": False, "agent": "autopilot"}, headers=forged)
    assert r.status_code == 403 and "attacker.example" in r.json()["detail"] and "--allowed-host" in r.json()["detail"], r.text
    assert len(c.get("/api/sessions").json()) == n0
    for path in ("/api/recordings", "/api/info", "/", "/openapi.json"):
        assert c.get(path, headers=forged).status_code == 403, path
        assert c.get(path, headers={"Host": f"attacker.example:{port}"}).status_code == 403, path  # no Origin: the same
    for ok in (f"localhost:{port}", f"127.0.0.1:{port}", f"LOCALHOST:{port}", f"[::1]:{port}"):
        assert c.get("/api/info", headers={"Host": ok}).status_code == 200, ok
    for bad in ("", f"127.0.0.1.attacker.example:{port}", f"user@127.0.0.1:{port}", "127.0.0.1:nope"):
        assert c.get("/api/info", headers={"Host": bad}).status_code == 403, bad
    sid = _create(c, agent="autopilot")["id"]

    async def upgrades():
        with pytest.raises(InvalidStatus) as e:
            await _first_message(f"ws://attacker.example:{port}/ws/sessions/{sid}?role=operator", host="127.0.0.1", port=port, origin=f"http://attacker.example:{port}")
        assert e.value.response.status_code == 403 and b"attacker.example" in e.value.response.body
        m = json.loads(await _first_message(f"ws://localhost:{port}/ws/sessions/{sid}?role=viewer", host="127.0.0.1", port=port))
        assert m["type"] == "hello"

    asyncio.run(upgrades())
    settings = srv.app.state.rip.settings  # rip serve --allowed-host dash.example
    settings.allowed_hosts = ("dash.example",)
    try:
        assert c.get("/api/info", headers={"Host": f"dash.example:{port}", "Origin": f"http://dash.example:{port}"}).status_code == 200
        assert c.get("/api/info", headers=forged).status_code == 403
    finally:
        settings.allowed_hosts = ()


def test_the_allow_list_of_a_wildcard_bind_names_this_machine_not_the_wildcard():
    import socket as so

    from app.security import allowed_hosts, host_name
    from app.state import Settings

    names = allowed_hosts(Settings(host="0.0.0.0", allowed_hosts=("Dash.Example",)))
    assert {"127.0.0.1", "localhost", "::1", "dash.example", so.gethostname().lower()} <= names and "0.0.0.0" not in names
    assert allowed_hosts(Settings(host="192.0.2.7")) == {"127.0.0.1", "localhost", "::1", "192.0.2.7"}
    assert [host_name(h) for h in ("LocalHost:80", "[::1]:8000", "127.0.0.1", "a b", "x:99999999", "u@h:1", "")] == ["localhost", "::1", "127.0.0.1", None, None, None, None]


def test_a_forged_host_is_refused_with_the_token_too(tok_srv):
    srv, c = tok_srv
    r = c.get("/api/sessions", headers={**AUTH, "Host": f"attacker.example:{srv.port}", "Origin": f"http://attacker.example:{srv.port}"})
    assert r.status_code == 403


def test_the_token_has_one_rule_for_its_three_forms(tok_srv):
    """The header, ?token= and the page's cookie are equivalent everywhere, the operator
    WebSocket included (it refused a header or cookie with 4401); X-Token is not a form."""
    srv, c = tok_srv
    sid = c.post("/api/sessions", json={"query": "off", "record": False, "agent": "autopilot"}, headers=AUTH).json()["id"]

    async def forms():
        base = f"{srv.ws_url}/ws/sessions/{sid}?role=operator"
        for url, kw in ((base + "&token=s3cret", {}), (base, {"additional_headers": AUTH}), (base, {"additional_headers": {"Cookie": "ripdash_token=s3cret"}})):
            async with websockets.connect(url, **kw) as ws:
                h = json.loads(await ws.recv())
                assert h["type"] == "hello" and h["role"] == "operator" and h["you"]["id"], (kw, h)
                await ws.send(json.dumps({"type": "cmd", "action": "pause"}))
                assert (await _until(ws, lambda m: m["type"] in ("ack", "error")))["type"] == "ack"
            t0 = time.time()  # the lock is let go with the connection
            while (await asyncio.to_thread(c.get, f"/api/sessions/{sid}", headers=AUTH)).json()["operator"] is not None:
                assert time.time() - t0 < 10
                await asyncio.sleep(0.05)
        for kw in ({"additional_headers": {"X-Token": "s3cret"}}, {"additional_headers": {"Cookie": "ripdash_token=nope"}}):
            with pytest.raises(InvalidStatus) as e:
                await _first_message(base, **kw)
            assert e.value.response.status_code == 401

    asyncio.run(forms())
    assert c.get("/api/info", headers={"X-Token": "s3cret"}).status_code == 401
    assert c.get("/api/info", params={"token": "s3cret"}).status_code == 200
    assert c.get("/api/info", headers={"Cookie": "ripdash_token=s3cret"}).status_code == 200
    assert c.get("/api/info", headers={"Cookie": "ripdash_token=wrong"}).status_code == 401


def test_the_help_and_the_openapi_say_what_the_token_guards(tok_srv):
    import subprocess
    import sys

    srv, c = tok_srv
    desc = " ".join(c.get("/openapi.json", headers=AUTH).json()["info"]["description"].split())
    assert "Writes need" not in desc  # it said so: reads need it too
    assert "every request and WebSocket upgrade, reads included" in desc and "Authorization: Bearer TOKEN" in desc and "?token=TOKEN" in desc and "cookie" in desc
    out = subprocess.run([sys.executable, "-m", "rip_core.cli", "serve", "--help"], capture_output=True, text=True, timeout=120).stdout
    flat = " ".join(out.split())
    opts = flat[flat.index("options:"):]
    token_help = opts[opts.index("--token TOKEN"):opts.index("--recordings RECORDINGS")]
    assert "every request" in token_help and "reads included" in token_help and "Bearer" in token_help and "?token=" in token_help and "cookie" in token_help
    assert "--allowed-host NAME" in flat and "DNS rebinding" in flat


def test_head_of_the_page_is_answered(plain_srv):
    srv, c = plain_srv
    r = c.head("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html") and r.content == b""


def test_a_websocket_reset_to_an_unknown_task_is_refused_as_rest_refuses_it(plain_srv):
    srv, c = plain_srv
    sid = _create(c, agent="autopilot")["id"]
    assert c.post(f"/api/sessions/{sid}/reset", json={"task": "Nope"}).status_code == 404

    async def scenario():
        async with websockets.connect(f"{srv.ws_url}/ws/sessions/{sid}?role=operator") as ws:
            assert json.loads(await ws.recv())["role"] == "operator"
            await ws.send(json.dumps({"type": "cmd", "action": "reset", "task": "Nope", "seed": 5}))
            m = await _until(ws, lambda m: m["type"] in ("ack", "error"))
            assert m["type"] == "error" and m["code"] == 404 and "Nope" in m["message"], m
            st = await asyncio.to_thread(c.get, f"/api/sessions/{sid}")
            assert st.json()["task"] == "Town-v0" and st.json()["seed"] == 0  # nothing changed
            await ws.send(json.dumps({"type": "cmd", "action": "reset", "task": "Roundabouts1-v0", "seed": 5}))
            assert (await _until(ws, lambda m: m["type"] in ("ack", "error")))["type"] == "ack"
        st = c.get(f"/api/sessions/{sid}").json()
        assert st["task"] == "Roundabouts1-v0" and st["seed"] == 5

    asyncio.run(scenario())
    c.delete(f"/api/sessions/{sid}")


def test_step_n_that_advanced_answers_200(plain_srv):
    """``step {"n": 2}`` where AdaRIP asks a person at the first decision (tau 0: every u is
    above it): the first decision advanced the episode, so the answer is 200 with the
    state saying it waits, not a 409 that reads as "nothing happened"; a step then is 409."""
    srv, c = plain_srv
    sid = _create(c, agent="rip-wcm", query="human", tau=0.0)["id"]
    r = c.post(f"/api/sessions/{sid}/step", json={"n": 2})
    assert r.status_code == 200, r.text
    st = r.json()
    assert st["step"] > 0 and st["mode"] == "waiting" and st["waiting"] and "AdaRIP asks" in st["reason"], st
    r = c.post(f"/api/sessions/{sid}/step", json={"n": 2})
    assert r.status_code == 409 and c.get(f"/api/sessions/{sid}").json()["step"] == st["step"]
    c.delete(f"/api/sessions/{sid}")
