"""End to end in headless Debian Chromium (Playwright): load the page, see viser's
canvas, start a session, take over, hold W inside the 3D view, and see the driver
switch and the speed rise, on the page and in the recording. Saves a screenshot
(to the test's tmp folder; with RIPDASH_SAVE_SCREENSHOT=1 also to docs/screenshots/)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
if CHROMIUM is None:
    pytest.skip("Debian chromium not found (apt-get install -y chromium); the e2e test needs a real browser", allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api")
uvicorn = pytest.importorskip("uvicorn")

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture()
def server(running_server):
    yield running_server.url, running_server.recordings, running_server.app


# frames per second of the page over 3 s: requestAnimationFrame callbacks in viser's frame
# (the scene renders on demand, so this counts the frames the page manages, drawing included)
FPS_JS = "() => new Promise(res => { const w = document.getElementById('viser').contentWindow; let n = 0; const t0 = performance.now(); const f = () => { n++; if (performance.now() - t0 < 3000) w.requestAnimationFrame(f); else res(n * 1000 / (performance.now() - t0)); }; w.requestAnimationFrame(f); })"


# long tasks (> 50 ms) of the page's main thread, unix ms (the scene's frame shares it)
LONGTASKS_JS = "window.__long = []; try { new PerformanceObserver(l => { for (const e of l.getEntries()) window.__long.push([performance.timeOrigin + e.startTime, e.duration]); }).observe({ type: 'longtask', buffered: true }); } catch (e) {}"


def _wait(page, js: str, timeout_s: float = 120.0, what: str = "") -> None:
    """Wait (generously: the machine is shared) until ``js`` holds on the page; on a
    timeout say what the page showed."""
    try:
        page.wait_for_function(js, timeout=timeout_s * 1000, polling=100)
    except Exception:
        shown = page.evaluate("() => [document.querySelector('#state')?.innerText, document.querySelector('#log')?.innerText].join(' | ')")
        raise AssertionError(f"timed out waiting for {what or js}: the page shows {shown!r}") from None


def _num(text: str) -> float:
    return float(text.split()[0])


def test_page_takeover_with_keys(server, tmp_path):
    url, rec, app = server
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 820})
            page.add_init_script(LONGTASKS_JS)
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url + "/")  # the page detects software WebGL and draws the scene at half resolution
            page.wait_for_selector("#f-task option", state="attached")
            webgl = page.evaluate("document.documentElement.dataset.webgl")
            page.click("#new-form summary")  # the settings panel
            page.select_option("#f-query", "off")
            page.fill("#f-seed", "4")
            page.dispatch_event("#btn-new", "click")
            _wait(page, "document.querySelector('#s-step').textContent.startsWith('0')", 180)
            # viser's client, same origin, draws into a canvas
            big_canvas = "() => { const d = document.getElementById('viser').contentDocument; return !!d && [...d.querySelectorAll('canvas')].some(c => c.width > 300 && c.height > 200); }"
            _wait(page, big_canvas, 180)
            assert page.evaluate("document.getElementById('viser').contentWindow.location.origin") == page.evaluate("location.origin")
            for n in (2,):  # RIP drives a decision (Step), then the person takes the wheel
                page.dispatch_event("#btn-step", "click")
                _wait(page, f"parseInt(document.querySelector('#s-step').textContent) >= {n}", 180)
            page.dispatch_event("#btn-takeover", "click")
            try:
                _wait(page, "!document.querySelector('#btn-handback').disabled", 180)
            except Exception:
                raise AssertionError("takeover not shown: " + page.inner_text("#log") + " | " + page.inner_text("#state") + f" | page errors {errors}")
            speed0 = _num(page.inner_text("#s-speed"))
            # focus INSIDE the 3D view: the parent's capture-phase listener on the iframe's
            # window must still get the key (and keep it from viser's camera)
            box = page.locator("#viser").bounding_box()
            page.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.6)
            assert page.evaluate("document.activeElement.id") == "viser"  # keyboard focus is in the scene
            sid = page.eval_on_selector("#session-select", "e => e.value")
            sess = app.state.rip.sessions[sid]
            page.keyboard.down("w")
            page.dispatch_event("#btn-run", "click")  # (a dispatched click leaves the focus in the scene)
            _wait(page, "document.querySelector('#s-driver').textContent === 'person'", 180)
            # W held for 10 control steps (1 simulated s), counted on the server (the page's
            # display lags on a busy machine), however slow the machine: the input worker's
            # heartbeat keeps it held while the page is busy drawing
            with sess.lock:
                step0 = sess.episode.step_index
            t_w = time.time()
            while sess.episode.step_index < step0 + 10 and not sess.episode.done and time.time() - t_w < 180:
                time.sleep(0.01)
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
            # where it went: the browser creating the event, this page's thread handling it,
            # the input worker sending it, the server receiving it
            log = page.evaluate("window.ripdashInput")
            up = next((k for k in reversed(log["keys"]) if k["type"] == "keyup" and k["code"] == "KeyW"), None)
            assert up is not None, "the page never saw the keyup"
            sent = next((x for x in log["sent"] if x["throttle"] == 0 and x["at"] >= up["handled"] - 1), None)
            longs = page.evaluate(f"window.__long.filter(e => e[0] + e[1] > {t_up * 1000 - 2000})")
            parts = f"created +{up['created'] - t_up * 1000:.0f} ms, handled +{up['handled'] - t_up * 1000:.0f} ms" + (f", sent by the worker +{sent['at'] - t_up * 1000:.0f} ms" if sent else "")
            gaps = np.diff([h[0] for h in hist[first_w:]] + [zero]) * 1000
            wsent = np.array(page.evaluate("window.ripdashInput.workerSends()")) / 1000
            wgaps = np.diff(wsent[(wsent >= hist[first_w][0] - 0.5) & (wsent <= t_up)]) * 1000
            wgaps = wgaps if len(wgaps) else np.zeros(1)
            full = sum(1 for r in held if np.isclose(r.acceleration, 3.0))
            print(f"[e2e]   W held: {full} of {len(held)} steps at full throttle; the worker sent it every {np.median(wgaps):.0f} ms (median; longest gap {wgaps.max():.0f} ms), the server received it every {np.median(gaps):.0f} ms (longest gap {gaps.max():.0f} ms)")
            print(f"[e2e]   keyup {parts}, server +{keyup_ms:.0f} ms; main-thread long tasks around it: {len(longs)}, longest {max([e[1] for e in longs] or [0]):.0f} ms")
            # the release applies from the next decision on: from the first coasting step, 15
            # more steps slow the car. Meanwhile the page's frame rate while the scene moves
            t_c = time.time()
            coast = None
            while coast is None and time.time() - t_c < 120:
                with sess.lock:
                    coast = next((r for r in sess.episode.records[step_zero:] if r.driver == "person" and r.acceleration < 0), None)
                time.sleep(0.05)
            assert coast is not None, "the car never coasted after the keyup"
            step1, v1 = coast.step, float(coast.speed)
            t_fps = time.time()
            fps = page.evaluate(FPS_JS)
            print(f"[e2e] page frames per second while running (WebGL: {webgl}, 1400x820): {fps:.1f}")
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
            # a late viewer (a second tab) gets all of it, names itself, and has a key help
            late = browser.new_page(viewport={"width": 1400, "height": 820})
            late.on("pageerror", lambda e: errors.append(str(e)))
            late.goto(url + "/")
            _wait(late, f"Number(document.querySelector('#timeline').dataset.points) === {n_dec} && Number(document.querySelector('#timeline').dataset.marks) >= 1", 180)
            assert late.title().startswith("ripdash · tab-") and late.title() != page.title()
            assert late.inner_text("#lock").startswith("operated by tab-")
            late.keyboard.press("?")
            assert late.is_visible("#help") and "Space" in late.inner_text("#help") and "the chosen plan" in late.inner_text("#help")
            late.close()
            # live: a click on the timeline pauses and shows that decision
            tl = page.locator("#timeline").bounding_box()
            page.mouse.click(tl["x"] + tl["width"] * 0.3, tl["y"] + tl["height"] * 0.3)
            _wait(page, "document.querySelector('#s-mode').textContent.includes('showing the decision')", 180)
            assert sess.inspecting is not None and sess.inspecting < sess.episode.step_index
            # viser's "software WebGL" notice (headless Chromium) would cover the view in the picture
            page.evaluate("() => { const d = document.getElementById('viser').contentDocument; const st = d.createElement('style'); st.textContent = '.mantine-Notifications-root{display:none!important}'; d.head.appendChild(st); }")
            page.wait_for_timeout(800)
            shot = tmp_path / "dashboard.png"
            page.screenshot(path=str(shot))
            assert shot.stat().st_size > 20000
            if os.environ.get("RIPDASH_SAVE_SCREENSHOT"):  # refresh the committed picture on request only
                out = ROOT / "docs" / "screenshots" / "dashboard.png"
                out.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(shot, out)
            # replay of this recording: its timeline is filled, and a click seeks
            name = recorded.name
            page.evaluate(f"async () => {{ const s = await api('POST', '/api/recordings/{name}/replay'); await refreshSessions(s.id); }}")
            _wait(page, "!document.querySelector('#replay').classList.contains('hidden') && Number(document.querySelector('#timeline').dataset.points) > 0", 120, "the replay's timeline")
            assert int(page.eval_on_selector("#timeline", "e => e.dataset.points")) == n_dec
            f0 = page.eval_on_selector("#scrub", "e => e.value")
            tl = page.locator("#timeline").bounding_box()
            page.mouse.click(tl["x"] + tl["width"] * 0.7, tl["y"] + tl["height"] * 0.3)
            _wait(page, f"document.querySelector('#scrub').value !== '{f0}'", 60, "the replay to seek where the timeline was clicked")
            assert not errors, errors
        finally:
            browser.close()
    # the recording says the same: RIP drove, then the person, faster
    from rip_core.recording import read_recording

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
