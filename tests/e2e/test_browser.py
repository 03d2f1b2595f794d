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
                raise AssertionError("takeover not shown: " + page.inner_text("#log") + " | " + page.inner_text("#state"))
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
            page.keyboard.up("w")
            page.dispatch_event("#btn-pause", "click")
            assert page.inner_text("#s-driver") == "person"
            assert speed1 > speed0 + 2.0, (speed0, speed1)
            sid = page.eval_on_selector("#session-select", "e => e.value")
            recorded = app.state.rip.sessions[sid].recording_dir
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
