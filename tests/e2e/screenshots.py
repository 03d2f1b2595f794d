"""One picture per dashboard state, for docs/screenshots/: empty, the Demo (running, the
autopilot answering a query, its result), a query to a person, the person driving, Adapt
now running and done, a replay, the help. Real server (127.0.0.1, a free port), real
headless Debian Chromium (software WebGL), real sessions; nothing is staged in the page.

    .venv/bin/python tests/e2e/screenshots.py [OUT_DIR]      (default docs/screenshots)

Chromium flags: --headless --no-sandbox --disable-gpu --disable-quic --no-first-run
--disable-background-networking --disable-component-update --disable-sync; 1400x820.
It takes minutes: the whole Demo runs in real time, and every wait is on the page's state."""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))

from conftest import LiveServer  # noqa: E402

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"]
HIDE_NOTICE = "() => { const d = document.getElementById('viser').contentDocument; if (!d || !d.head) return; const st = d.createElement('style'); st.textContent = '.mantine-Notifications-root{display:none!important}'; d.head.appendChild(st); }"
BIG_CANVAS = "() => { const d = document.getElementById('viser').contentDocument; return !!d && [...d.querySelectorAll('canvas')].some(c => c.width > 300 && c.height > 200); }"


def wait(page, js: str, timeout_s: float = 300.0) -> None:
    page.wait_for_function(js, timeout=timeout_s * 1000, polling=200)


def shot(page, out: Path, name: str, what: str, settle_ms: int = 1500) -> None:
    page.evaluate(HIDE_NOTICE)  # viser's "software WebGL" notice would cover the scene
    page.wait_for_timeout(settle_ms)  # a frame or two of the scene at a few frames a second
    p = out / f"{name}.png"
    page.screenshot(path=str(p))
    print(f"{p.relative_to(ROOT) if p.is_relative_to(ROOT) else p}: {what}", flush=True)


def focus_scene(page) -> None:
    box = page.locator("#viser").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.6)


def close_session(page) -> None:
    sid = page.eval_on_selector("#session-select", "e => e.value")
    page.evaluate(f"async () => {{ closeSession(); sid = null; await api('DELETE', '/api/sessions/{sid}'); }}")


def main(out: Path) -> None:
    from playwright.sync_api import sync_playwright

    out.mkdir(parents=True, exist_ok=True)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("screenshots: Debian chromium not found (apt-get install -y chromium)")
    with LiveServer(Path(tempfile.mkdtemp(prefix="ripdash-shots-"))) as srv, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 820})
        page.goto(srv.url + "/")
        wait(page, "document.querySelector('#f-task option') !== null")
        shot(page, out, "empty", "no session yet: the page says to press Demo or New session; the session buttons are off")

        # the Demo: its first stage (Town), running, with its stage list
        page.dispatch_event("#btn-demo", "click")
        wait(page, "!document.querySelector('#demo').classList.contains('hidden') && parseInt(document.querySelector('#s-step').textContent) >= 30")
        wait(page, BIG_CANVAS)
        shot(page, out, "demo", "the Demo on Town: candidates coloured by the ensemble's disagreement, the chosen plan white, the tour's stages in the sidebar")
        # RIP asks, the autopilot answers: the banner and the header name it (Pause, pressed as
        # the banner shows, holds the moment for the picture; Run goes on)
        wait(page, "(() => { if (!document.querySelector('#prompt').textContent.startsWith('The autopilot is driving')) return false; cmd('pause'); return true; })()", 600)
        wait(page, "document.querySelector('#s-mode').textContent.startsWith('paused')")
        shot(page, out, "autopilot", "the Demo's autopilot answering RIP's query (paused for the picture): the banner and the header say the autopilot drives")
        page.dispatch_event("#btn-run", "click")
        # the tour's end: the result in a panel of its own
        wait(page, "!document.querySelector('#demo-end').classList.contains('hidden')", 900)
        shot(page, out, "demo-end", "the Demo's result in its own panel: a row per stage (model version, median and p90 u, queries, the autopilot's time at the wheel, how it ended) and Repeat the demo")
        close_session(page)

        # a query to a person: a human-query session with a low tau, so RIP asks at once and waits
        page.click("#new-form summary")
        page.select_option("#f-task", "Town-v0")
        page.select_option("#f-query", "human")
        page.fill("#f-seed", "4")  # a straight road ahead: the person's W does not crash
        page.fill("#f-tau", "0.5")
        page.dispatch_event("#btn-new", "click")
        page.click("#new-form summary")  # fold the settings away again
        wait(page, "document.querySelector('#s-step').textContent.startsWith('0') && !document.querySelector('#btn-run').disabled")
        wait(page, BIG_CANVAS)
        page.dispatch_event("#btn-run", "click")
        wait(page, "window.ripdashInput.control() === 'query' && document.querySelector('#prompt').textContent.startsWith('RIP is unsure')")
        shot(page, out, "query", "RIP is unsure (u > tau): the session waits and the prompt asks the person to press a drive key")

        # the person answers by holding W in the scene: the wheel is theirs until Hand back
        focus_scene(page)
        page.keyboard.down("w")
        wait(page, "document.querySelector('#s-driver').textContent === 'person' && document.querySelector('#prompt').textContent.startsWith('You are driving')")
        step = int(page.inner_text("#s-step").split()[0])
        wait(page, f"(() => {{ if (parseInt(document.querySelector('#s-step').textContent) < {step + 30}) return false; cmd('pause'); return true; }})()")
        wait(page, "document.querySelector('#s-mode').textContent.startsWith('paused')")
        shot(page, out, "takeover", "the query answered with W (paused for the picture, W still held): the person drives at the speed cap the prompt and the speed row give; the timeline marks the query")
        page.keyboard.up("w")
        page.dispatch_event("#btn-handback", "click")  # RIP drives on from the next decision (and with tau 0.5 soon asks again)
        page.dispatch_event("#btn-run", "click")
        # the person's decisions become demonstrations once their 4 s horizon is driven
        wait(page, "!document.querySelector('#s-buffer').textContent.startsWith('0 ') || document.querySelector('#s-mode').textContent.startsWith('done')")

        # Adapt now: the session holds still while AdaRIP fine-tunes, then goes on
        wait(page, "!document.querySelector('#btn-adapt').disabled")
        page.dispatch_event("#btn-adapt", "click")
        wait(page, "!document.querySelector('#adapt-line').classList.contains('hidden')", 120)
        shot(page, out, "adapt", "Adapt now running: the session holds still, the progress line says what is fine-tuned and that it goes on when done", settle_ms=300)
        wait(page, "document.querySelector('#s-version').textContent.startsWith('1') && document.querySelector('#adapt-line').classList.contains('hidden')", 600)
        if not page.inner_text("#s-mode").startswith("done"):
            page.dispatch_event("#btn-pause", "click")
            wait(page, "/^(paused|done)/.test(document.querySelector('#s-mode').textContent)")
        shot(page, out, "adapted", "after Adapt now: model version 1, the session paused")
        rec = page.inner_text("#s-rec").strip()
        close_session(page)

        # replay: the recording just made, half way through its first episode
        page.evaluate(f"async () => {{ const s = await api('POST', '/api/recordings/{rec}/replay'); await refreshSessions(s.id); }}")
        wait(page, "!document.querySelector('#replay').classList.contains('hidden') && Number(document.querySelector('#timeline').dataset.points) > 0")
        n = int(page.eval_on_selector("#scrub", "e => e.max"))
        page.evaluate(f"cmd('seek', {{ frame: {n // 2} }})")
        wait(page, f"Number(document.querySelector('#scrub').value) === {n // 2}")
        wait(page, BIG_CANVAS)
        page.dispatch_event("#btn-refresh-rec", "click")
        wait(page, "document.querySelectorAll('a.scene-link').length > 0")
        page.evaluate("document.querySelector('#recordings').scrollIntoView()")
        shot(page, out, "replay", "a replay: the recorded episode's timeline with the cursor at the shown step, the per-episode step counter, the recordings with a named 3D link per episode")
        # the first episode's 3D link, as a person opens it: viser's own player, behind the car at the start
        href = page.eval_on_selector("a.scene-link[data-episode='0']", "a => a.href")
        player = browser.new_page(viewport={"width": 1400, "height": 820})
        player.goto(href)
        wait(player, "[...document.querySelectorAll('canvas')].some(c => c.width > 300 && c.height > 200)")
        player.add_style_tag(content=".mantine-Notifications-root{display:none!important}")
        player.wait_for_timeout(3000)  # the recording's download and its first frames
        player.mouse.click(22, 800)  # the player's pause button (bottom left)
        player.wait_for_timeout(500)
        player.mouse.click(97, 800)  # its slider's start: the episode's first frame (a slow first pass can show a later one at 0.0)
        player.wait_for_timeout(3000)
        p = out / "player.png"
        player.screenshot(path=str(p), timeout=180000)  # software WebGL at a few frames a second
        print(f"{p.relative_to(ROOT) if p.is_relative_to(ROOT) else p}: the 'ep 0' link: viser's player from behind the ego at the episode's start", flush=True)
        player.close()
        page.evaluate("document.querySelector('aside').scrollTop = 0")
        page.keyboard.press("?")
        shot(page, out, "help", "? : the keys, taking the wheel, the query modes, the speed cap, Adapt now, the scene's symbols and colour scale, every sidebar field", settle_ms=300)
        browser.close()


if __name__ == "__main__":
    t0 = time.time()
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs" / "screenshots")
    print(f"screenshots: done in {time.time() - t0:.0f} s")
