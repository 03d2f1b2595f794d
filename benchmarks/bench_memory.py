"""Resident memory of ``rip serve`` under a steady load, over minutes (the aim: no more
than 10 % growth after the first minute, the AdaRIP buffer counted apart).

A real ``rip serve`` process on 127.0.0.1 (its own recordings folder in a temporary
directory); one live session (RIP-WCM, the autopilot answering AdaRIP's queries,
recording on) running at 5 decisions per second; an operator WebSocket sending control
messages at ``--control-hz`` and taking the wheel for 8 s every 30 s (so the AdaRIP
buffer and the labels grow as in real use), resetting when an episode ends; ``--viewers``
session WebSockets reading every state message; ``--scene-clients`` 3D clients on the
token-checked viser proxy (``/viser-ws/PORT``, viser's subprotocol) reading every frame.
Every ``--sample-s`` seconds it prints the server's RSS (``/proc/PID/status``), its
thread count, the session's step, the AdaRIP buffer (demonstrations and the bytes the
session's state reports, ``buffer_bytes``) and the machine's load; at the end: RSS at
1 minute, at the end, the peak, the growth after the first minute, and that growth with
the buffer counted apart (what the buffer added is a bounded, capped use:
``--adarip-buffer`` demonstrations at most; the rest is what the aim is about).

    .venv/bin/python benchmarks/bench_memory.py                       # the 15-minute soak
    .venv/bin/python benchmarks/bench_memory.py --minutes 3           # a shorter one
    .venv/bin/python benchmarks/bench_memory.py --seconds 8 --sample-s 2 --viewers 1 --scene-clients 1   # a smoke run (no figure)
    .venv/bin/python benchmarks/bench_memory.py --episode-ends 12     # what each episode's end keeps

Seeded (session seed 0); the numbers depend on the machine's load (the client runs in
this process, beside the server).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_status(pid: int) -> tuple[float, int]:
    rss, threads = 0.0, 0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024
            elif line.startswith("Threads:"):
                threads = int(line.split()[1])
    return rss, threads


async def viewer(url: str, stop: asyncio.Event, counts: dict) -> None:
    import websockets

    async with websockets.connect(url, max_size=None, open_timeout=120, ping_interval=None) as ws:
        while not stop.is_set():
            try:
                await asyncio.wait_for(ws.recv(), 2)
                counts["viewer_msgs"] += 1
            except asyncio.TimeoutError:
                continue


async def scene_client(url: str, stop: asyncio.Event, counts: dict) -> None:
    import websockets

    async with websockets.connect(url, subprotocols=["viser-v1.1.1"], max_size=None, open_timeout=120, ping_interval=None) as ws:
        while not stop.is_set():
            try:
                m = await asyncio.wait_for(ws.recv(), 2)
                counts["scene_bytes"] += len(m)
            except asyncio.TimeoutError:
                continue


async def operator(url: str, stop: asyncio.Event, hz: float, counts: dict) -> None:
    import websockets

    async with websockets.connect(url, max_size=None, open_timeout=120, ping_interval=None) as ws:
        hello = json.loads(await ws.recv())
        assert hello.get("role") == "operator", hello
        await ws.send(json.dumps({"type": "cmd", "action": "run"}))
        t0 = time.time()
        driving = False
        last_state: dict = {}

        async def reader():
            while not stop.is_set():
                try:
                    m = json.loads(await asyncio.wait_for(ws.recv(), 2))
                except asyncio.TimeoutError:
                    continue
                if m.get("type") == "state":
                    last_state.update(m)

        rt = asyncio.create_task(reader())
        try:
            while not stop.is_set():
                phase = (time.time() - t0) % 30.0
                want = 10.0 <= phase < 18.0  # 8 s of takeover every 30 s
                if want != driving:
                    await ws.send(json.dumps({"type": "cmd", "action": "takeover" if want else "handback"}))
                    driving = want
                if last_state.get("mode") == "done":
                    await ws.send(json.dumps({"type": "cmd", "action": "reset", "seed": int(last_state.get("seed", 0)) + 1}))
                    await ws.send(json.dumps({"type": "cmd", "action": "run"}))
                    counts["episodes"] += 1
                    last_state["mode"] = "resetting"
                elif last_state.get("mode") == "paused":
                    await ws.send(json.dumps({"type": "cmd", "action": "run"}))
                    last_state["mode"] = "resuming"
                await ws.send(json.dumps({"type": "control", "throttle": 0.3, "steer": 0.0}))
                counts["controls"] += 1
                await asyncio.sleep(1.0 / hz)
        finally:
            rt.cancel()


async def main_async(args) -> int:
    import httpx

    tmp = Path(tempfile.mkdtemp(prefix="ripdash-bench-mem-"))
    port, vport = free_port(), free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "rip_core.cli", "serve", "--port", str(port), "--viser-port", str(vport), "--recordings", str(tmp / "recordings"), *args.serve_args.split()],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    try:
        async with httpx.AsyncClient(base_url=base, timeout=120) as c:
            t0 = time.time()
            while True:
                try:
                    if (await c.get("/api/info")).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if proc.poll() is not None or time.time() - t0 > 300:
                    print("the server did not start:", proc.stderr.read()[-2000:] if proc.stderr else "", file=sys.stderr)
                    return 1
                await asyncio.sleep(0.3)
            st = (await c.post("/api/sessions", json={"task": "Town-v0", "seed": 0, "agent": "rip-wcm", "query": "autopilot"})).json()
            sid, sport = st["id"], st["viser_port"]
            if args.episode_ends:
                return await episode_ends(c, proc.pid, sid, args)
            ws = f"ws://127.0.0.1:{port}"
            stop = asyncio.Event()
            counts = {"viewer_msgs": 0, "scene_bytes": 0, "controls": 0, "episodes": 0}
            tasks = [asyncio.create_task(operator(f"{ws}/ws/sessions/{sid}?role=operator&name=bench", stop, args.control_hz, counts))]
            tasks += [asyncio.create_task(viewer(f"{ws}/ws/sessions/{sid}?role=viewer", stop, counts)) for _ in range(args.viewers)]
            tasks += [asyncio.create_task(scene_client(f"{ws}/viser-ws/{sport}", stop, counts)) for _ in range(args.scene_clients)]
            samples: list[tuple[float, float, int]] = []
            buf_at: list[tuple[float, int, float]] = []  # t, demonstrations, MiB
            loads: list[float] = []
            cap = st.get("buffer_cap")
            print(f"rip serve pid {proc.pid}; session {sid}; {args.viewers} viewers, {args.scene_clients} 3D clients, operator at {args.control_hz:g} Hz, {args.seconds:g} s; load average at the start {os.getloadavg()[0]:.1f} ({os.cpu_count()} cores)")
            print(f"{'t s':>6} {'RSS MiB':>8} {'threads':>7} {'step':>6} {'episode':>7} {'buffer':>6} {'buf MiB':>7} {'viewer msgs':>11} {'scene MB':>8} {'load':>5}")
            t_start = time.time()
            while time.time() - t_start < args.seconds:
                await asyncio.sleep(args.sample_s)
                bad = [t for t in tasks if t.done()]
                if bad:
                    exc = bad[0].exception()
                    print(f"a client stopped: {exc!r}", file=sys.stderr)
                    return 1
                rss, th = proc_status(proc.pid)
                s = (await c.get(f"/api/sessions/{sid}", params={"plan": False})).json()
                t = time.time() - t_start
                samples.append((t, rss, th))
                buf_at.append((t, int(s["buffer_size"]), int(s["buffer_bytes"]) / 1024**2))
                loads.append(os.getloadavg()[0])
                print(f"{t:6.0f} {rss:8.1f} {th:7d} {s['step']:6d} {s['episode_index']:7d} {s['buffer_size']:6d} {buf_at[-1][2]:7.1f} {counts['viewer_msgs']:11d} {counts['scene_bytes'] / 1e6:8.1f} {loads[-1]:5.1f}", flush=True)
            stop.set()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
    print(growth_report(samples, buf_at, cap))
    print(f"threads {samples[0][2]} -> {samples[-1][2]}; {counts['episodes']} episode resets, {counts['controls']} control messages, {counts['viewer_msgs']} state messages to viewers, {counts['scene_bytes'] / 1e6:.1f} MB of scene")
    print(f"machine load average over the run: median {sorted(loads)[len(loads) // 2]:.1f}, max {max(loads):.1f} ({os.cpu_count()} cores)")
    return 0


def growth_report(samples: list[tuple[float, float, int]], buf_at: list[tuple[float, int, float]], cap: int | None) -> str:
    """The growth after the first minute, raw and with the AdaRIP buffer counted apart:
    ``samples`` (t s, RSS MiB, threads), ``buf_at`` (t s, demonstrations, MiB) at the same
    times. The buffer grows to its cap by design (each demonstration one raster, ~80 KiB);
    what RSS grew beyond it is what the 10 % aim is about."""
    i1 = next((i for i, (t, _, _) in enumerate(samples) if t >= 60), 0)
    at_1, end, peak = samples[i1][1], samples[-1][1], max(r for _, r, _ in samples)
    smoke = samples[i1][0] < 60  # no sample after the first minute
    (_, n1, m1), (_, n2, m2) = buf_at[i1], buf_at[-1]
    per = m2 / n2 if n2 else (m1 / n1 if n1 else 0.0)
    bound = "" if cap is None or not per else f"; at most {cap * per:.1f} MiB at its cap of {cap} (--adarip-buffer)"
    rest = end - at_1 - (m2 - m1)
    at, after = ("1 min", "the first minute") if not smoke else (f"{samples[i1][0]:.0f} s", f"the first sample (a smoke run of {samples[-1][0]:.0f} s: no figure for the aim)")
    return "\n".join((
        f"RSS at {at} {at_1:.1f} MiB, at the end {end:.1f} MiB, peak {peak:.1f} MiB: growth after {after} {end - at_1:+.1f} MiB ({100.0 * (end - at_1) / at_1:+.1f} %)",
        f"AdaRIP buffer {n1} -> {n2} demonstrations, {m1:.1f} -> {m2:.1f} MiB ({m2 - m1:+.1f} MiB{bound})",
        f"growth after {after} with the buffer counted apart: {rest:+.1f} MiB ({100.0 * rest / at_1:+.1f} %; aim <= 10 %)",
    ))


async def episode_ends(c, pid: int, sid: str, args) -> int:
    """``--episode-ends N``: no clients; N recorded episodes of ``--episode-steps`` decisions,
    each ended by a reset (its parquet written, its 3D scene serialised), RSS after each."""
    rss = []
    for e in range(args.episode_ends):
        for path, body in ((f"/api/sessions/{sid}/step", {"n": args.episode_steps}), (f"/api/sessions/{sid}/reset", {"seed": e + 1})):
            r = await c.post(path, json=body)
            if r.status_code != 200:
                print(f"{path}: {r.status_code} {r.text[:200]}", file=sys.stderr)
                return 1
        rss.append(proc_status(pid)[0])
        print(f"episode {e + 1:3d} ended: RSS {rss[-1]:7.1f} MiB", flush=True)
    print(f"RSS after episode 1 {rss[0]:.1f} MiB, after episode {len(rss)} {rss[-1]:.1f} MiB: {rss[-1] - rss[0]:+.1f} MiB ({100.0 * (rss[-1] - rss[0]) / rss[0]:+.1f} %)")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=15.0, help="load duration (default 15)")
    ap.add_argument("--seconds", type=float, default=None, help="load duration in seconds instead of --minutes; a run of a minute or less is a smoke run (it checks the load runs, its growth is no figure for the aim)")
    ap.add_argument("--viewers", type=int, default=10, help="session WebSocket viewers (default 10)")
    ap.add_argument("--scene-clients", type=int, default=5, help="3D clients on the viser proxy (default 5)")
    ap.add_argument("--control-hz", type=float, default=10.0, help="operator control messages per second (default 10)")
    ap.add_argument("--sample-s", type=float, default=10.0, help="seconds between RSS samples (default 10)")
    ap.add_argument("--episode-ends", type=int, default=0, help="instead of the load: N recorded episodes ended by a reset, RSS after each (default 0: the load)")
    ap.add_argument("--episode-steps", type=int, default=15, help="decisions per episode with --episode-ends (default 15)")
    ap.add_argument("--serve-args", default="", help="more `rip serve` flags, e.g. '--adarip-buffer 50' (default none)")
    args = ap.parse_args()
    if args.episode_ends < 0 or args.episode_steps < 1:
        print("--episode-ends must be >= 0 and --episode-steps >= 1", file=sys.stderr)
        return 2
    if args.seconds is None:
        if args.minutes <= 1:
            print("--minutes must be > 1 (growth is measured after the first minute; --seconds S for a smoke run)", file=sys.stderr)
            return 2
        args.seconds = args.minutes * 60
    if args.seconds <= 0 or args.viewers < 0 or args.scene_clients < 0 or args.control_hz <= 0 or args.sample_s <= 0:
        print("--seconds must be > 0; counts >= 0; rates > 0", file=sys.stderr)
        return 2
    if args.sample_s > args.seconds:
        print(f"--sample-s {args.sample_s:g} is longer than the run ({args.seconds:g} s): no sample would be taken", file=sys.stderr)
        return 2
    return asyncio.run(main_async(args))


if __name__ == "__main__":
    sys.exit(main())
