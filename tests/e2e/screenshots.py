"""One picture per dashboard state, for docs/screenshots/: empty, demo, query,
takeover, adapt, replay. Real server (127.0.0.1, a free port), real headless Debian
Chromium (software WebGL), real sessions; nothing is staged in the page.

    .venv/bin/python tests/e2e/screenshots.py [OUT_DIR]      (default docs/screenshots)

Chromium flags: --headless --no-sandbox --disable-gpu --disable-quic --no-first-run
--disable-background-networking --disable-component-update --disable-sync; 1400x820.
Takes a few minutes on a loaded 2-core machine (every wait is on the page's state)."""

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


def shot(page, out: Path, name: str, what: str) -> None:
    page.evaluate(HIDE_NOTICE)  # viser's "software WebGL" notice would cover the scene
    page.wait_for_timeout(1500)  # a frame or two of the scene at 2-5 fps
    p = out / f"{name}.png"
    page.screenshot(path=str(p))
    print(f"{p.relative_to(ROOT) if p.is_relative_to(ROOT) else p}: {what}", flush=True)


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
        shot(page, out, "empty", "no session yet: the page says to press Demo or New session")

        # demo: the tour's first stage (Town), running, with its stage list
        page.dispatch_event("#btn-demo", "click")
        wait(page, "!document.querySelector('#demo').classList.contains('hidden') && parseInt(document.querySelector('#s-step').textContent) >= 30")
        wait(page, BIG_CANVAS)
        shot(page, out, "demo", "the Demo on Town: candidates coloured by the ensemble's disagreement, the chosen plan white, the tour's stages in the sidebar")
        demo_id = page.eval_on_selector("#session-select", "e => e.value")
        page.evaluate(f"async () => {{ closeSession(); sid = null; await api('DELETE', '/api/sessions/{demo_id}'); }}")

        # query: a human-query session with a low tau, so RIP asks at once and waits
        page.click("#new-form summary")
        page.select_option("#f-task", "AbnormalTurns0-v0")
        page.select_option("#f-query", "human")
        page.fill("#f-seed", "0")
        page.fill("#f-tau", "0.5")
        page.dispatch_event("#btn-new", "click")
        page.click("#new-form summary")  # fold the settings away again
        wait(page, "document.querySelector('#s-step').textContent.startsWith('0')")
        wait(page, BIG_CANVAS)
        page.dispatch_event("#btn-run", "click")
        wait(page, "document.querySelector('#s-mode').textContent.startsWith('waiting') && !document.querySelector('#prompt').classList.contains('hidden')")
        shot(page, out, "query", "RIP is unsure (u > tau): the session waits and the prompt asks a person to take the wheel")

        # takeover: answer the query by driving (W held in the scene)
        box = page.locator("#viser").bounding_box()
        page.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.6)
        page.keyboard.down("w")
        wait(page, "document.querySelector('#s-driver').textContent === 'person'")
        step = int(page.inner_text("#s-step").split()[0])
        wait(page, f"parseInt(document.querySelector('#s-step').textContent) >= {step + 8}")
        page.keyboard.up("w")  # W for about a second, then coast
        wait(page, f"parseInt(document.querySelector('#s-step').textContent) >= {step + 14}")
        shot(page, out, "takeover", "a person drives (answering the query with W): driver 'person', the prompt says so, the timeline marks the query")
        page.dispatch_event("#btn-handback", "click")
        # RIP drives on; the person's decisions become demonstrations once their 4 s horizon is driven
        wait(page, "!document.querySelector('#s-buffer').textContent.startsWith('0') || document.querySelector('#s-mode').textContent.startsWith('done')")
        page.dispatch_event("#btn-pause", "click")
        wait(page, "/^(paused|done)/.test(document.querySelector('#s-mode').textContent) && !document.querySelector('#btn-adapt').disabled")

        # adapt: AdaRIP's update on the demonstrations just driven
        page.dispatch_event("#btn-adapt", "click")
        wait(page, "document.querySelector('#s-version').textContent.startsWith('1')", 600)
        shot(page, out, "adapt", "after Adapt now: the model version is 1 (fine-tuned on the person's demonstrations)")
        rec = page.inner_text("#s-rec").strip()
        sid = page.eval_on_selector("#session-select", "e => e.value")
        page.evaluate(f"async () => {{ closeSession(); sid = null; await api('DELETE', '/api/sessions/{sid}'); }}")

        # replay: the recording just made, half way through its first episode
        page.evaluate(f"async () => {{ const s = await api('POST', '/api/recordings/{rec}/replay'); await refreshSessions(s.id); }}")
        wait(page, "!document.querySelector('#replay').classList.contains('hidden') && Number(document.querySelector('#timeline').dataset.points) > 0")
        n = int(page.eval_on_selector("#scrub", "e => e.max"))
        page.evaluate(f"cmd('seek', {{ frame: {n // 2} }})")
        wait(page, f"Number(document.querySelector('#scrub').value) === {n // 2}")
        wait(page, BIG_CANVAS)
        shot(page, out, "replay", "a replay: the recorded episode's timeline, its per-episode step counter, live-only controls hidden")
        browser.close()


if __name__ == "__main__":
    t0 = time.time()
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs" / "screenshots")
    print(f"screenshots: done in {time.time() - t0:.0f} s")
