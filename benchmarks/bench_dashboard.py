"""Server-side time per dashboard step, split into simulate / plan / draw / record, and
the bytes viser sends per frame.

A dashboard step is one decision: RIP plans (K members x N candidates), the world
advances to the next decision (2 control steps at 10 Hz), the scene is redrawn
(one line-segments node for all candidates, one batched mesh for all cars) and
every control step is appended to the recording. The same ``app.session.LiveSession``
the server runs, with a real ``viser.ViserServer`` and one real websocket client
connected to it (so the bytes are what a browser receives), no browser rendering.

    .venv/bin/python benchmarks/bench_dashboard.py --decisions 150

Target: >= 10 steps per second with K = 5 and >= 64 candidates (the default:
planner "sample", 16 samples per member = 80 candidates).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ByteCounter:
    """A raw websocket client on the session's viser server, counting received bytes."""

    def __init__(self, port: int) -> None:
        import viser
        from websockets.sync.client import connect

        self.ws = connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.bytes = 0
        self.messages = 0
        self._stop = False
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                m = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:
                return
            self.bytes += len(m)
            self.messages += 1

    def settle(self, quiet_s: float = 0.3) -> None:
        last, t0 = -1, time.time()
        while self.bytes != last and time.time() - t0 < 10:
            last = self.bytes
            time.sleep(quiet_s)

    def close(self) -> None:
        self._stop = True
        self.ws.close()


def run(planner: str, decisions: int, task: str, seed: int, samples: int) -> dict:
    import viser

    from app.session import LiveSession, ModelCache, SessionConfig

    srv = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    rec = Path(tempfile.mkdtemp(prefix="bench_dash_"))
    s = LiveSession(SessionConfig(task=task, seed=seed, planner=planner, query="off", samples_per_member=samples), MODELS, rec, viser_server=srv)
    bc = ByteCounter(srv.get_port())
    time.sleep(0.5)
    for _ in range(5):  # warm-up (torch, first draw)
        s.step_decision()
    bc.settle()
    b0 = bc.bytes
    rows, walls, state_bytes, ncand, K = [], [], [], 0, 0
    done_resets = 0
    for i in range(decisions):
        if s.episode.done:
            s.reset(seed=seed + 1000 + done_resets)
            done_resets += 1
        t0 = time.perf_counter()
        tm = s.step_decision()
        walls.append((time.perf_counter() - t0) * 1000)
        rows.append(tm)
        st = s.state()
        state_bytes.append(len(json.dumps(st)))
        if s.last_plan is not None:
            ncand, K = s.last_plan.num_candidates, s.last_plan.num_members
    bc.settle()
    total_bytes = bc.bytes - b0
    s.close()
    bc.close()
    srv.stop()
    keys = ("simulate_ms", "plan_ms", "draw_ms", "record_ms")
    a = {k: np.array([r[k] for r in rows]) for k in keys}
    w = np.array(walls)
    return {
        "planner": planner,
        "N": ncand,
        "K": K,
        **{k: float(np.mean(v)) for k, v in a.items()},
        "total_ms": float(np.mean(w)),
        "p90_ms": float(np.percentile(w, 90)),
        "steps_per_s": 1000.0 / float(np.mean(w)),
        "bytes_per_frame": total_bytes / decisions,  # includes the new maps of episodes reset on the way
        "resets": done_resets,
        "state_bytes": float(np.mean(state_bytes)),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--decisions", type=int, default=150)
    p.add_argument("--task", default="Town-v0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--planners", default="sample,hybrid,gradient")
    p.add_argument("--samples-per-member", type=int, default=16)
    p.add_argument("--threads", type=int, default=1, help="torch threads (the server uses 1)")
    args = p.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    global MODELS
    from app.session import ModelCache

    MODELS = ModelCache()
    print(f"task {args.task}, {args.decisions} decisions per planner, torch threads {args.threads}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores\n")
    print("| planner | N | K | simulate ms | plan ms | draw ms | record ms | total ms (mean) | p90 ms | steps/s | viser bytes/frame | state JSON bytes |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    base = None
    for planner in args.planners.split(","):
        r = run(planner.strip(), args.decisions, args.task, args.seed, args.samples_per_member)
        base = base or r
        print(f"| {r['planner']} | {r['N']} | {r['K']} | {r['simulate_ms']:.1f} | {r['plan_ms']:.1f} | {r['draw_ms']:.1f} | {r['record_ms']:.1f} | {r['total_ms']:.1f} | {r['p90_ms']:.1f} | {r['steps_per_s']:.1f} | {r['bytes_per_frame'] / 1024:.1f} KiB | {r['state_bytes'] / 1024:.1f} KiB |", flush=True)
    print("\n(episodes that ended were reset on the way; their new map's bytes are included in bytes/frame)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
