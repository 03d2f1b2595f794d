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


def _num(text: str) -> float:
    return float(text.split()[0])


def test_page_takeover_with_keys(server, tmp_path):
    url, rec, app = server
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 820})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url + "/?viser=fixedDpr%3D0.75")  # software WebGL: fewer pixels per frame
            page.wait_for_selector("#f-task option", state="attached")
            page.click("#new-form summary")  # the settings panel
            page.select_option("#f-query", "off")
            page.fill("#f-seed", "4")
            page.dispatch_event("#btn-new", "click")
            page.wait_for_function("document.querySelector('#s-step').textContent.startsWith('0')", timeout=30000, polling=100)
            # viser's client, same origin, draws into a canvas
            big_canvas = "() => { const d = document.getElementById('viser').contentDocument; return !!d && [...d.querySelectorAll('canvas')].some(c => c.width > 300 && c.height > 200); }"
            page.wait_for_function(big_canvas, timeout=60000, polling=100)
            assert page.evaluate("document.getElementById('viser').contentWindow.location.origin") == page.evaluate("location.origin")
            for n in (2,):  # RIP drives a decision (Step), then the person takes the wheel
                page.dispatch_event("#btn-step", "click")
                page.wait_for_function(f"parseInt(document.querySelector('#s-step').textContent) >= {n}", timeout=30000, polling=100)
            page.dispatch_event("#btn-takeover", "click")
            try:
                page.wait_for_function("!document.querySelector('#btn-handback').disabled", timeout=60000, polling=100)
            except Exception:
                raise AssertionError("takeover not shown: " + page.inner_text("#log") + " | " + page.inner_text("#state") + f" | page errors {errors}")
            speed0 = _num(page.inner_text("#s-speed"))
            # focus INSIDE the 3D view: the parent's capture-phase listener on the iframe's
            # window must still get the key (and keep it from viser's camera)
            box = page.locator("#viser").bounding_box()
            page.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.6)
            assert page.evaluate("document.activeElement.id") == "viser"  # keyboard focus is in the scene
            page.keyboard.down("w")
            page.dispatch_event("#btn-run", "click")  # (a dispatched click leaves the focus in the scene)
            page.wait_for_function("document.querySelector('#s-driver').textContent === 'person'", timeout=60000, polling=100)
            time.sleep(1.6)
            speed1 = _num(page.inner_text("#s-speed"))
            sid = page.eval_on_selector("#session-select", "e => e.value")
            sess = app.state.rip.sessions[sid]
            # the keyup goes out at once: time from keyup to the server holding throttle 0
            t_up = time.time()
            page.keyboard.up("w")
            zero = None
            while zero is None and time.time() - t_up < 30:
                zero = next((h[0] for h in list(sess.person.history) if h[0] >= t_up and h[1] == 0.0), None)
                time.sleep(0.005)
            assert zero is not None, "the server never saw the throttle released"
            keyup_ms = (zero - t_up) * 1000
            print(f"\n[e2e] keyup -> server sees throttle 0: {keyup_ms:.0f} ms")
            time.sleep(1.5)  # coasting: the released throttle slows the car
            page.dispatch_event("#btn-pause", "click")
            assert page.inner_text("#s-driver") == "person"
            assert speed1 > speed0 + 2.0, (speed0, speed1)
            recorded = sess.recording_dir
            # the page's frame rate under software WebGL (viser's canvas, requestAnimationFrame)
            fps = page.evaluate("() => new Promise(res => { const w = document.getElementById('viser').contentWindow; let n = 0; const t0 = performance.now(); const f = () => { n++; if (performance.now() - t0 < 3000) w.requestAnimationFrame(f); else res(n * 1000 / (performance.now() - t0)); }; w.requestAnimationFrame(f); })")
            print(f"[e2e] page frames per second (software WebGL, 1400x820, fixedDpr 0.75): {fps:.1f}")
            # the timeline is the episode's history: a point per decision, the takeover marked
            n_dec = len(sess.timeline["t"])
            page.wait_for_function(f"Number(document.querySelector('#timeline').dataset.points) === {n_dec}", timeout=30000, polling=200)
            assert n_dec >= 5 and any(m["kind"] == "takeover" for m in sess.timeline["marks"])
            # a late viewer (a second tab) gets all of it, names itself, and has a key help
            late = browser.new_page(viewport={"width": 1400, "height": 820})
            late.on("pageerror", lambda e: errors.append(str(e)))
            late.goto(url + "/?viser=fixedDpr%3D0.5")
            late.wait_for_function(f"Number(document.querySelector('#timeline').dataset.points) === {n_dec} && Number(document.querySelector('#timeline').dataset.marks) >= 1", timeout=60000, polling=200)
            assert late.title().startswith("ripdash · tab-") and late.title() != page.title()
            assert late.inner_text("#lock").startswith("operated by tab-")
            late.keyboard.press("?")
            assert late.is_visible("#help") and "Space" in late.inner_text("#help") and "the chosen plan" in late.inner_text("#help")
            late.close()
            # live: a click on the timeline pauses and shows that decision
            tl = page.locator("#timeline").bounding_box()
            page.mouse.click(tl["x"] + tl["width"] * 0.3, tl["y"] + tl["height"] * 0.3)
            page.wait_for_function("document.querySelector('#s-mode').textContent.includes('showing the decision')", timeout=30000, polling=200)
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
            page.wait_for_function("!document.querySelector('#replay').classList.contains('hidden') && Number(document.querySelector('#timeline').dataset.points) > 0", timeout=60000, polling=200)
            assert int(page.eval_on_selector("#timeline", "e => e.dataset.points")) == n_dec
            f0 = page.eval_on_selector("#scrub", "e => e.value")
            tl = page.locator("#timeline").bounding_box()
            page.mouse.click(tl["x"] + tl["width"] * 0.7, tl["y"] + tl["height"] * 0.3)
            page.wait_for_function(f"document.querySelector('#scrub').value !== '{f0}'", timeout=30000, polling=200)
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
    assert person.ego_speed.max() > df.ego_speed.iloc[first] + 2.0
    assert np.isclose(person.acceleration.to_numpy(), 3.0).sum() >= 5  # W = full throttle (PersonConfig.acc_max)
    # after the keyup the car coasts down: negative acceleration, falling speed
    tail = person.iloc[-8:]
    assert (tail.acceleration < 0).all() and tail.ego_speed.iloc[-1] < tail.ego_speed.iloc[0]
    # the HIL columns: a person's steps are interventions, and RIP proposed something else
    assert person.intervention.all() and (person.action_source == "person").all()
