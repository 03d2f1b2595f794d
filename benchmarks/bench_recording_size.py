"""Bytes per step of a recording, with and without the decisions' observations, and of its
LeRobot v3.0 export.

One RIP-WCM agent (the dashboard's default planner: sample, 16 samples per member, so 80
candidates a decision) drives ``--steps`` control steps of each task (episodes of seeds 0, 1, ... until then); every step's row goes
to four writers at once, so the rows are the same and only what is stored differs:
observations on or off, every candidate or ``--record-candidates`` of them. Each episode
is consolidated (parquet + sha256) and its file measured; the partial stream's bytes are
measured before consolidation; the recording with observations is then exported with
``export_lerobot`` and the export measured. A flat map (Town) and a hilly one (Hills1: its
elevation channel is not zero, so it is stored) are both run.

    .venv/bin/python benchmarks/bench_recording_size.py --steps 200

Seeded (episode seed 0); the bytes depend only on the rows (and pyarrow's encoder).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def run(task: str, steps: int, seed: int, keep: int) -> dict:
    from rip_core.agents import AgentSpec, build_agent
    from rip_core.learn.checkpoint import default_checkpoint, load_model
    from rip_core.loop.episode import Episode
    from rip_core.loop.schema import step_row
    from rip_core.recording import RecordingWriter, export_lerobot

    spec = AgentSpec("rip-wcm", planner="sample", planner_kwargs={"samples_per_member": 16}, seed=seed)
    agent, tracker = build_agent(spec, load_model(default_checkpoint("ensemble")))
    ep = Episode(task, agent, seed=seed, tracker=tracker)
    with tempfile.TemporaryDirectory() as tmp:
        kinds = {
            ("all", "with"): RecordingWriter(Path(tmp) / "all-with"),
            ("all", "without"): RecordingWriter(Path(tmp) / "all-without", observations=False),
            (f"{keep}", "with"): RecordingWriter(Path(tmp) / "keep-with", max_candidates=keep),
            (f"{keep}", "without"): RecordingWriter(Path(tmp) / "keep-without", max_candidates=keep, observations=False),
        }
        size = {key: {"parquet": 0, "stream": 0} for key in kinds}

        def end() -> None:
            for key, w in kinds.items():
                size[key]["stream"] += w.current.path.stat().st_size
                size[key]["parquet"] += w.end_episode().stat().st_size

        for w in kinds.values():
            w.begin_episode(task=task, seed=seed)
        n, decisions, episodes = 0, 0, 1
        while n < steps:
            if ep.done:  # the next episode (seed + 1, ...) until --steps steps are recorded
                end()
                ep.reset(seed + episodes)
                for w in kinds.values():
                    w.begin_episode(task=task, seed=seed + episodes)
                episodes += 1
            rec = ep.step()
            row = step_row(rec, task=task, seed=int(ep.seed), wall_time=0.0)
            for w in kinds.values():
                w.append(row, ep.observation if rec.decision else None)
                for f, y in rec.labels:
                    w.label(f, y)
            n += 1
            decisions += rec.decision
        end()
        out = {"task": task, "steps": n, "decisions": decisions, "episodes": episodes}
        for key in kinds:
            out[key] = {k: v / n for k, v in size[key].items()}
        lr = export_lerobot(Path(tmp) / "all-with", Path(tmp) / "lerobot")
        out["lerobot"] = lr["bytes"] / lr["frames"]
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=200, help="control steps per task (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--record-candidates", type=int, default=8, metavar="N", help="the trimmed writers' candidates per decision (default %(default)s)")
    ap.add_argument("--tasks", default="Town-v0,ripdash/Hills1-v0")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    keep = str(args.record_candidates)
    print(f"bytes per control step (10 Hz; decisions at 5 Hz), {args.steps} steps, seed {args.seed}")
    print(f"{'task':<20} {'candidates':>10} {'obs':>8} {'parquet B/step':>15} {'stream B/step':>14} {'obs cost B/step':>16}")
    for task in args.tasks.split(","):
        r = run(task, args.steps, args.seed, args.record_candidates)
        for cand in ("all", keep):
            w, wo = r[(cand, "with")], r[(cand, "without")]
            for obs, v in (("with", w), ("without", wo)):
                cost = f"{w['parquet'] - wo['parquet']:16.0f}" if obs == "with" else " " * 16
                print(f"{r['task']:<20} {cand:>10} {obs:>8} {v['parquet']:15.0f} {v['stream']:14.0f} {cost}")
        print(f"{r['task']:<20} {'LeRobot export (top 8 candidates, the raster on every frame)':>52}: {r['lerobot']:.0f} B/frame   ({r['steps']} steps in {r['episodes']} episodes, {r['decisions']} decisions)")


if __name__ == "__main__":
    main()
