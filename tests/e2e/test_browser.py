"""End to end in headless Debian Chromium (Playwright): a real server on 127.0.0.1, real
sessions, keys pressed inside the 3D view. One server and one browser for the module;
each test opens its own page and session.

- the takeover drive: keys reach the server at once and stay held however slow the page
  is, the recording says the same, the timeline, a late viewer, the help, the replay;
- keys never stick: a key held while RIP takes the wheel back, or while the episode ends,
  sends nothing afterwards, and counts again only when pressed again;
- a query answered with S keeps the wheel until Hand back;
- the speed cap, and Adapt now holding the session still while it runs;
- the banner names the autopilot when it answers a query.

A screenshot is saved to the test's tmp folder (with RIPDASH_SAVE_SCREENSHOT=1 also to
docs/screenshots/dashboard.png)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
if CHROMIUM is None:
    pytest.skip("Debian chromium not found (apt-get install -y chromium); the e2e tests need a real browser", allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api")
uvicorn = pytest.importorskip("uvicorn")

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEW = {"width": 1400, "height": 820}

# frames per second of the page over 3 s: requestAnimationFrame callbacks in viser's frame
# (the scene renders on demand, so this counts the frames the page manages, drawing included)
FPS_JS = "() => new Promise(res => { const w = document.getElementById('viser').contentWindow; let n = 0; const t0 = performance.now(); const f = () => { n++; if (performance.now() - t0 < 3000) w.requestAnimationFrame(f); else res(n * 1000 / (performance.now() - t0)); }; w.requestAnimationFrame(f); })"
# long tasks (> 50 ms) of the page's main thread, unix ms (the scene's frame shares it)
LONGTASKS_JS = "window.__long = []; try { new PerformanceObserver(l => { for (const e of l.getEntries()) window.__long.push([performance.timeOrigin + e.startTime, e.duration]); }).observe({ type: 'longtask', buffered: true }); } catch (e) {}"
BIG_CANVAS = "() => { const d = document.getElementById('viser').contentDocument; return !!d && [...d.querySelectorAll('canvas')].some(c => c.width > 300 && c.height > 200); }"
HIDE_NOTICE = "() => { const d = document.getElementById('viser').contentDocument; if (!d || !d.head) return; const st = d.createElement('style'); st.textContent = '.mantine-Notifications-root{display:none!important}'; d.head.appendChild(st); }"


@pytest.fixture(scope="module")
def server(tmp_path_factory, start_server):
    with start_server(tmp_path_factory.mktemp("recordings")) as srv:
        yield srv


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture()
def page(browser, server):
    """A fresh tab on the dashboard; page errors fail the test; the sessions it made are
    deleted after it."""
    pg = browser.new_page(viewport=VIEW)
    pg.add_init_script(LONGTASKS_JS)
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(server.url + "/")
    pg.wait_for_selector("#f-task option", state="attached")
    before = set(server.app.state.rip.sessions)
    yield pg
    pg.close()
    import httpx

    for sid in set(server.app.state.rip.sessions) - before:
        httpx.delete(f"{server.url}/api/sessions/{sid}", timeout=60)
    assert not errors, errors


def _wait(page, js: str, timeout_s: float = 120.0, what: str = "") -> None:
    """Wait (generously: the machine is shared) until ``js`` holds on the page; on a
    timeout say what the page showed."""
    try:
        page.wait_for_function(js, timeout=timeout_s * 1000, polling=100)
    except Exception:
        shown = page.evaluate("() => [document.querySelector('#state')?.innerText, document.querySelector('#prompt')?.innerText, document.querySelector('#log')?.innerText].join(' | ')")
        raise AssertionError(f"timed out waiting for {what or js}: the page shows {shown!r}") from None


def _until(cond, timeout_s: float = 120.0, what: str = "") -> None:
    t0 = time.time()
    while not cond():
        assert time.time() - t0 < timeout_s, f"timed out waiting for {what}"
        time.sleep(0.02)


def _num(text: str) -> float:
    return float(text.split()[0])


def _new_session(page, server, **form):
    """A session made with the page's own form (``task``, ``query``, ``seed``, ``tau``);
    returns the server's session object once the page shows it and its scene."""
    page.click("#new-form summary")
    for key in ("task", "query"):
        if key in form:
            page.select_option(f"#f-{key}", form[key])
    for key in ("seed", "tau"):
        if key in form:
            page.fill(f"#f-{key}", str(form[key]))
    page.dispatch_event("#btn-new", "click")
    page.click("#new-form summary")  # fold the settings away again
    # Step and Take over on: the page holds the session's controls (a click on a button still
    # off, on a loaded machine, would be lost)
    _wait(page, "document.querySelector('#s-step').textContent.startsWith('0') && !document.querySelector('#btn-step').disabled && !document.querySelector('#btn-takeover').disabled", 180, "the new session")
    _wait(page, BIG_CANVAS, 180, "the 3D view")
    sid = page.eval_on_selector("#session-select", "e => e.value")
    return server.app.state.rip.sessions[sid]


def _focus_scene(page) -> None:
    """Keyboard focus INSIDE the 3D view: the page's capture-phase listener on the
    iframe's window must still get the keys (and keep them from viser's camera)."""
    box = page.locator("#viser").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.6)
    assert page.evaluate("document.activeElement.id") == "viser"


def _control(page) -> str:
    return page.evaluate("window.ripdashInput.control()")


def _last_change(page, control: str) -> float:
    """Unix s of the worker's last change to ``control``."""
    changes = page.evaluate("window.ripdashInput.changes")
    return next(c[0] for c in reversed(changes) if c[1] == control) / 1000


def _sent_since(page, t: float) -> list[tuple[float, float]]:
    """(throttle, steer) of every control message the worker sent after unix time ``t``."""
    return [(th, st) for at, th, st in page.evaluate("window.ripdashInput.workerSends()") if at / 1000 >= t]


def _arrived_since(sess, t: float) -> list[tuple[float, float]]:
    """(throttle, steer) of every input the server took after unix time ``t``."""
    return [(th, st) for at, th, st in list(sess.person.history) if at >= t]


def test_page_takeover_with_keys(page, browser, server):
    """Take over, hold W inside the 3D view: the driver switches, the speed rises, the
    keyup slows the car at once; the timeline, a late viewer, the help and the replay."""
    sess = _new_session(page, server, query="off", seed=4)
    webgl = page.evaluate("document.documentElement.dataset.webgl")
    assert page.evaluate("document.getElementById('viser').contentWindow.location.origin") == page.evaluate("location.origin")
    page.dispatch_event("#btn-step", "click")  # RIP drives a decision, then the person takes the wheel
    _wait(page, "parseInt(document.querySelector('#s-step').textContent) >= 2", 180)
    page.dispatch_event("#btn-takeover", "click")
    _wait(page, "!document.querySelector('#btn-handback').disabled && window.ripdashInput.control() === 'on'", 180, "the takeover")
    assert "You have the wheel" in page.inner_text("#prompt")
    speed0 = _num(page.inner_text("#s-speed"))
    _focus_scene(page)
    page.keyboard.down("w")
    page.dispatch_event("#btn-run", "click")  # (a dispatched click leaves the focus in the scene)
    _wait(page, "document.querySelector('#s-driver').textContent === 'person'", 180)
    # W held for 10 control steps (1 simulated s), counted on the server (the page's
    # display lags on a busy machine), however slow the machine: the input worker's
    # heartbeat keeps it held while the page is busy drawing
    with sess.lock:
        step0 = sess.episode.step_index
    _until(lambda: sess.episode.step_index >= step0 + 10 or sess.episode.done, 180, "10 steps with W")
    with sess.lock:
        speed1 = float(sess.episode.world.ego.speed)
        assert not sess.episode.done, "the episode ended while W was held"
    hist = list(sess.person.history)
    first_w = next(i for i, h in enumerate(hist) if h[1] == 1.0)
    released = sum(1 for h in hist[first_w:] if h[1] == 0.0)
    # the keyup goes out at once: time from keyup to the server holding throttle 0
    t_up = time.time()
    page.keyboard.up("w")
    zero = None
    while zero is None and time.time() - t_up < 30:
        zero = next((h[0] for h in list(sess.person.history) if h[0] >= t_up and h[1] == 0.0), None)
        time.sleep(0.005)
    assert zero is not None, "the server never saw the throttle released"
    with sess.lock:
        step_zero = sess.episode.step_index
        held = [r for r in sess.episode.records[step0:step_zero] if r.driver == "person"]
    keyup_ms = (zero - t_up) * 1000
    print(f"\n[e2e] keyup -> server sees throttle 0: {keyup_ms:.0f} ms (WebGL: {webgl})")
    # where it went: the browser creating the event, this page's thread handling it, the
    # input worker sending it, the server receiving it
    log = page.evaluate("window.ripdashInput")
    up = next((k for k in reversed(log["keys"]) if k["type"] == "keyup" and k["code"] == "KeyW"), None)
    assert up is not None, "the page never saw the keyup"
    sent = next((x for x in log["sent"] if x["throttle"] == 0 and x["at"] >= up["handled"] - 1), None)
    longs = page.evaluate(f"window.__long.filter(e => e[0] + e[1] > {t_up * 1000 - 2000})")
    parts = f"created +{up['created'] - t_up * 1000:.0f} ms, handled +{up['handled'] - t_up * 1000:.0f} ms" + (f", sent by the worker +{sent['at'] - t_up * 1000:.0f} ms" if sent else "")
    gaps = np.diff([h[0] for h in hist[first_w:]] + [zero]) * 1000
    wsent = np.array([s[0] for s in page.evaluate("window.ripdashInput.workerSends()")]) / 1000
    wgaps = np.diff(wsent[(wsent >= hist[first_w][0] - 0.5) & (wsent <= t_up)]) * 1000
    wgaps = wgaps if len(wgaps) else np.zeros(1)
    pushing = sum(1 for r in held if r.acceleration > 0)
    print(f"[e2e]   W held: {pushing} of {len(held)} steps accelerating (full throttle, then the speed cap's approach); the worker sent it every {np.median(wgaps):.0f} ms (median; longest gap {wgaps.max():.0f} ms), the server received it every {np.median(gaps):.0f} ms (longest gap {gaps.max():.0f} ms)")
    print(f"[e2e]   keyup {parts}, server +{keyup_ms:.0f} ms; main-thread long tasks around it: {len(longs)}, longest {max([e[1] for e in longs] or [0]):.0f} ms")
    # the release applies from the next decision on: from the first coasting step, 15 more
    # steps slow the car. Meanwhile the page's frame rate while the scene moves
    coast = []
    _until(lambda: coast.append(next((r for r in sess.episode.records[step_zero:] if r.driver == "person" and r.acceleration < 0), None)) or coast[-1] is not None, 120, "coasting after the keyup")
    step1, v1 = coast[-1].step, float(coast[-1].speed)
    fps = page.evaluate(FPS_JS)
    print(f"[e2e] page frames per second while running (WebGL: {webgl}, {VIEW['width']}x{VIEW['height']}): {fps:.1f}")
    _wait(page, f"parseInt(document.querySelector('#s-step').textContent) >= {step1 + 15} || document.querySelector('#s-mode').textContent.startsWith('done')", 180, "15 steps of coasting")
    if not page.inner_text("#s-mode").startswith("done"):
        page.dispatch_event("#btn-pause", "click")
        _wait(page, "/^(paused|done)/.test(document.querySelector('#s-mode').textContent)", 60, "the pause")
    speed2 = _num(page.inner_text("#s-speed"))
    assert page.inner_text("#s-driver") == "person"
    assert released == 0, "a throttle 0 reached the server while W was held"
    assert speed1 > speed0 + 1.5 and speed2 < v1, (speed0, speed1, v1, speed2)
    recorded = sess.recording_dir
    # the timeline is the episode's history: a point per decision, the takeover marked
    n_dec = len(sess.timeline.data["t"])
    _wait(page, f"Number(document.querySelector('#timeline').dataset.points) === {n_dec}", 180)
    assert n_dec >= 5 and any(m["kind"] == "takeover" for m in sess.timeline.data["marks"])
    # a late viewer (a second tab) gets all of it, names itself, and has a help for every field
    late = browser.new_page(viewport=VIEW)
    late.goto(server.url + "/")
    _wait(late, f"Number(document.querySelector('#timeline').dataset.points) === {n_dec} && Number(document.querySelector('#timeline').dataset.marks) >= 1", 180)
    assert late.title().startswith("ripdash · tab-") and late.title() != page.title()
    assert "controls: tab-" in late.inner_text("#lock") and "person" in late.inner_text("#lock")
    late.keyboard.press("?")
    helped = late.inner_text("#help")
    for said in ("Space", "the chosen plan", "fallback", "0.032", "other scores", "u max", "step ms", "sim", "query modes", "autopilot", "Adapt now", "hand-back", "speed cap", "magenta line", "last episode end", "model version"):
        assert said in helped, said
    late.close()
    # live: a click on the timeline pauses and shows that decision
    tl = page.locator("#timeline").bounding_box()
    page.mouse.click(tl["x"] + tl["width"] * 0.3, tl["y"] + tl["height"] * 0.3)
    _wait(page, "document.querySelector('#s-mode').textContent.includes('showing the decision')", 180)
    assert sess.inspecting is not None and sess.inspecting < sess.episode.step_index
    assert page.inner_text("#s-step").startswith(f"{sess.inspecting} · "), page.inner_text("#s-step")  # the shown decision's step, not the present's
    page.evaluate(HIDE_NOTICE)  # viser's "software WebGL" notice would cover the view in the picture
    page.wait_for_timeout(800)
    shot = server.recordings.parent / "dashboard.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20000
    if os.environ.get("RIPDASH_SAVE_SCREENSHOT"):  # refresh the committed picture on request only
        out = ROOT / "docs" / "screenshots" / "dashboard.png"
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(shot, out)
    # replay of this recording: its timeline is filled, a click seeks, the slider moves the cursor
    name = recorded.name
    page.evaluate(f"async () => {{ const s = await api('POST', '/api/recordings/{name}/replay'); await refreshSessions(s.id); }}")
    _wait(page, "!document.querySelector('#replay').classList.contains('hidden') && Number(document.querySelector('#timeline').dataset.points) > 0", 120, "the replay's timeline")
    assert int(page.eval_on_selector("#timeline", "e => e.dataset.points")) == n_dec
    f0 = page.eval_on_selector("#scrub", "e => e.value")
    tl = page.locator("#timeline").bounding_box()
    page.mouse.click(tl["x"] + tl["width"] * 0.7, tl["y"] + tl["height"] * 0.3)
    _wait(page, f"document.querySelector('#scrub').value !== '{f0}'", 60, "the replay to seek where the timeline was clicked")
    c0 = float(page.eval_on_selector("#timeline", "e => e.dataset.cursor"))
    sc = page.locator("#scrub").bounding_box()
    page.mouse.click(sc["x"] + 4, sc["y"] + sc["height"] / 2)  # the slider's start
    _wait(page, f"Number(document.querySelector('#timeline').dataset.cursor) < {c0} - 1", 60, "the timeline's cursor to follow the slider")
    # the recording's 3D link: one per episode, named, opening viser's player behind the ego
    # at the start (the episode's scene is written when it ends: the session is closed here)
    import httpx

    assert httpx.delete(f"{server.url}/api/sessions/{sess.id}", timeout=60).status_code == 200
    page.dispatch_event("#btn-refresh-rec", "click")
    _wait(page, f"[...document.querySelectorAll('a.scene-link')].some(a => a.closest('li').textContent.includes('{name}'))", 60, "the recording's 3D link")
    link = page.eval_on_selector(f"xpath=//li[contains(., '{name}')]//a[contains(@class, 'scene-link')]", "a => [a.textContent, a.href]")
    from rip_core.recording import recording_info, read_recording

    pose = recording_info(recorded)["episodes"][0]["start_pose"]
    assert link[0] == "ep 0" and "initialCameraLookAt" in link[1] and f"{pose[0] + 8 * np.cos(pose[2]):.2f}" in link[1]
    # the recording says the same: RIP drove, then the person, faster
    df = read_recording(recorded)
    df = df[df.episode_index == 0]
    assert (df.driver == "rip").any() and (df.driver == "person").any()
    first = int(np.argmax((df.driver == "person").to_numpy()))
    assert (df.driver.iloc[:first] != "person").all() and bool(df.intervention_start.iloc[first])
    person = df[df.driver == "person"]
    assert person.ego_speed.max() > df.ego_speed.iloc[first] + 1.5
    assert np.isclose(person.acceleration.to_numpy(), 3.0).sum() >= 5  # W = full throttle (PersonConfig.acc_max)
    # after the keyup the car coasts down: negative acceleration, falling speed
    tail = person.iloc[-8:]
    assert (tail.acceleration < 0).all() and tail.ego_speed.iloc[-1] < tail.ego_speed.iloc[0]
    # the HIL columns: a person's steps are interventions, and RIP proposed something else
    assert person.intervention.all() and (person.action_source == "person").all()


def test_keys_never_stick_across_changes_of_control(page, server):
    """W held while RIP takes the wheel back, and while the episode ends: from the change
    on, nothing but one zero is sent; at the next takeover the key, still down (and
    auto-repeating), counts only once pressed again."""
    sess = _new_session(page, server, query="off", seed=6)  # straight on at full throttle, off the road in about 4 s
    page.dispatch_event("#btn-takeover", "click")
    _wait(page, "window.ripdashInput.control() === 'on'", 120, "the takeover")
    _focus_scene(page)
    page.keyboard.down("w")
    page.dispatch_event("#btn-run", "click")
    _until(lambda: any(r.driver == "person" and r.acceleration > 0 for r in sess.episode.records), 180, "the person's W")
    # RIP takes the wheel back (the server's decision, not this page's)
    sess.hand_back()
    _wait(page, "window.ripdashInput.control() === 'off'", 120, "the page to let go")
    t_off = _last_change(page, "off")
    page.keyboard.down("w")  # the key is still down: an auto-repeat
    time.sleep(1.0)
    assert _sent_since(page, t_off) == [(0, 0)] or _sent_since(page, t_off) == [], _sent_since(page, t_off)
    assert all(th == 0 for th, _ in _arrived_since(sess, t_off + 0.5)), "a throttle reached the server after RIP took the wheel"
    _until(lambda: sess.ada.driver == "rip", 60, "RIP driving")
    # take over again with W still down: nothing drives until W is pressed again
    page.dispatch_event("#btn-takeover", "click")
    _wait(page, "window.ripdashInput.control() === 'on'", 120, "the second takeover")
    t_on = _last_change(page, "on")
    page.keyboard.down("w")  # auto-repeat
    _until(lambda: sess.ada.driver == "fallback" or sess.mode == "waiting", 60, "the car to wait for a key")
    time.sleep(1.0)
    assert all(th == 0 for th, _ in _sent_since(page, t_on)), "a key held across the change counted"
    assert sess.ada.waiting and "press a drive key" in page.inner_text("#s-mode")
    page.keyboard.up("w")
    page.keyboard.down("w")  # pressed again: it counts
    _until(lambda: any(th == 1.0 for th, _ in _arrived_since(sess, t_on)), 60, "W to reach the server")
    # held into the episode's end (off the road)
    _until(lambda: sess.episode.done, 180, "the episode to end")
    _wait(page, "window.ripdashInput.control() === 'off' && document.querySelector('#s-mode').textContent.startsWith('done')", 120, "the page to see the end")
    t_end = _last_change(page, "off")
    assert sess.last_end["why"] in ("offroad", "collision") and sess.last_end["driver"] == "person"
    assert page.is_disabled("#btn-takeover") and page.inner_text("#prompt") == ""
    page.keyboard.down("w")
    time.sleep(1.0)
    assert all(th == 0 for th, _ in _sent_since(page, t_end)) and len(_sent_since(page, t_end)) <= 1
    # a reset, a takeover: the W held through all of it still drives nothing
    page.dispatch_event("#btn-reset", "click")
    _wait(page, "document.querySelector('#s-step').textContent.startsWith('0') && !document.querySelector('#btn-takeover').disabled", 120, "the reset")
    page.dispatch_event("#btn-takeover", "click")
    _wait(page, "window.ripdashInput.control() === 'on'", 120, "the takeover after the reset")
    t_on = _last_change(page, "on")
    page.dispatch_event("#btn-run", "click")
    page.keyboard.down("w")
    _until(lambda: sess.mode == "waiting", 60, "the session to wait for a key")
    time.sleep(1.0)
    assert sess.ada.waiting and sess.episode.step_index == 0
    assert all(th == 0 for th, _ in _sent_since(page, t_on)) and not any(th for th, _ in _arrived_since(sess, t_on))
    page.keyboard.up("w")


def test_a_query_answered_with_s_keeps_the_wheel_until_hand_back(page, server):
    """RIP asks (u > tau), the person answers by holding S: the wheel stays theirs while u
    stays below tau_exit for longer than the query's hand-back time, and after S is
    released, until Hand back; then the mode text no longer asks."""
    sess = _new_session(page, server, query="human", seed=0, tau=15)
    page.dispatch_event("#btn-run", "click")
    _wait(page, "window.ripdashInput.control() === 'query' && document.querySelector('#prompt').textContent.startsWith('RIP is unsure')", 180, "the query")
    assert sess.mode == "waiting" and "press a drive key" in page.inner_text("#s-mode")
    _focus_scene(page)
    page.keyboard.down("s")
    _until(lambda: sess.ada.driver == "person", 60, "the person's answer")
    _wait(page, "document.querySelector('#prompt').textContent.startsWith('You are driving')", 60, "the page to say so")
    start = sess.episode.step_index
    # 10 s: the shipped ensemble's u at a standstill jumps between about 1 and 12, so a
    # stretch below tau_exit (7.5) as long as the hand-back time takes a few seconds to come
    _until(lambda: sess.episode.step_index >= start + 100 or sess.episode.done, 300, "10 s of the person braking")
    page.keyboard.up("s")
    with sess.lock:
        recs = sess.episode.records[start:]
        decisions = [r for r in recs if r.decision]
    assert all(r.driver == "person" for r in recs)
    below = longest = 0
    for r in decisions:  # the query's hysteresis would have handed back after min_handback_s below tau_exit
        below = below + 1 if r.u < sess.ada.cfg.tau_exit else 0
        longest = max(longest, below)
    assert longest * 0.2 > sess.ada.cfg.min_handback_s, "u never stayed below tau_exit: nothing was shown"
    time.sleep(1.0)
    assert sess.ada.driver == "person" and _control(page) == "on"
    page.dispatch_event("#btn-handback", "click")
    _until(lambda: sess.ada.driver == "rip", 60, "RIP driving again")
    # the page shows RIP, or (u still above tau) RIP already asking again: never the person
    _wait(page, "['rip', 'fallback'].includes(document.querySelector('#s-driver').textContent) && window.ripdashInput.control() !== 'on'", 60, "the page to show RIP")
    for _ in range(20):  # the mode text follows: running is never captioned with the old question
        shown = page.inner_text("#s-mode")
        assert not (shown.startswith("running") and "asks" in shown), shown
        time.sleep(0.1)
    page.dispatch_event("#btn-pause", "click")


def test_the_speed_cap_and_adapt_now_holding_the_session(page, server):
    """W held: the car reaches the lane's limit + 10 % and stays there (the page shows the
    cap). Adapt now while the person drives: the session holds still (no step) with a
    progress line, and goes on, with model v1, when it is done."""
    sess = _new_session(page, server, query="off", seed=4)
    page.dispatch_event("#btn-takeover", "click")
    _wait(page, "window.ripdashInput.control() === 'on'", 120, "the takeover")
    _focus_scene(page)
    page.keyboard.down("w")
    page.dispatch_event("#btn-run", "click")
    cap = sess.state()["speed_cap"]
    assert cap == pytest.approx(9.9)
    _until(lambda: sum(r.driver == "person" for r in sess.episode.records) >= 60 or sess.episode.done, 240, "6 s of W")
    with sess.lock:
        speeds = np.array([r.speed for r in sess.episode.records if r.driver == "person"])
    assert speeds.max() <= cap + 1e-6 and np.all(np.abs(speeds[-15:] - cap) < 0.1), speeds
    assert "cap 9.9" in page.inner_text("#s-speed") and "9.9 m/s" in page.inner_text("#prompt")
    _until(lambda: len(sess.ada.buffer) > 0, 120, "demonstrations")
    page.dispatch_event("#btn-adapt", "click")
    _until(lambda: sess.adapting or sess.ada.model_version == 1, 60, "the update")
    _wait(page, "!document.querySelector('#adapt-line').classList.contains('hidden') && document.querySelector('#adapt-line').textContent.includes('fine-tuning')", 60, "the progress line")
    held = sess.episode.step_index
    assert sess.mode == "paused" and "goes on (running)" in page.inner_text("#adapt-line")
    while sess.adapting:
        assert sess.episode.step_index == held, "the session moved during the update"
        time.sleep(0.05)
    assert sess.ada.model_version == 1
    _until(lambda: sess.episode.step_index > held or sess.episode.done, 60, "the session to go on")
    _wait(page, "document.querySelector('#adapt-line').classList.contains('hidden') && document.querySelector('#s-version').textContent.startsWith('1')", 60, "the page to show v1")
    page.keyboard.up("w")
    page.dispatch_event("#btn-pause", "click")


def test_the_banner_names_the_autopilot_when_it_answers(page, server):
    """With the autopilot as AdaRIP's expert (as in the Demo), an answered query is the
    autopilot's: the banner and the header say so, never "you"; a takeover is yours."""
    sess = _new_session(page, server, query="autopilot", seed=0, tau=0.5)
    page.dispatch_event("#btn-run", "click")
    _until(lambda: sess.ada.driver == "autopilot", 120, "the autopilot answering")
    _wait(page, "document.querySelector('#s-driver').textContent === 'autopilot'", 120, "the page to show the autopilot")
    prompt, pill = page.inner_text("#prompt"), page.inner_text("#lock")
    assert prompt.startswith("The autopilot is driving") and "Take over" in prompt and "You" not in prompt, prompt
    assert pill.startswith("the autopilot drives") and "you" not in pill.split("·")[0], pill
    assert _control(page) == "off"
    page.dispatch_event("#btn-takeover", "click")
    _wait(page, "document.querySelector('#prompt').textContent.startsWith('You have the wheel')", 120, "the takeover")
    _focus_scene(page)
    page.keyboard.down("d")
    _wait(page, "document.querySelector('#lock').textContent.startsWith('you drive')", 120, "the person driving")
    page.keyboard.up("d")
    page.dispatch_event("#btn-handback", "click")
    page.dispatch_event("#btn-pause", "click")
