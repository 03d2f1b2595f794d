"""The `rip` command line, one package: tasks, render, drive, collect, train
(``cli/train.py``), eval-offline here; bench and report (``cli/bench.py``);
calibrate and adapt (``cli/adarip.py``); the dashboard's serve, export and replay
come from ``app.cli`` through the "ripdash.commands" entry point.

Every sub-command has ``--help``. Bad input exits with code 2 and one line
saying what to fix (``rip_core.errors.CLIError``, a ``RipError``).

The top floor of the library: it may import every room of ``rip_core``, never
``app`` (whose commands it finds through the entry point only).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os

import numpy as np
import sys
from pathlib import Path

# OpenMP threads that spin-wait are ruinous when processes outnumber cores (a training
# epoch many times slower on a loaded machine); must precede torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from ..agents import AgentSpec
from ..errors import CLIError, RipError
from ..names import AGENT_NAMES, DEFAULT_GOAL, GOAL_LIKELIHOODS, PLANNER_NAMES
from ..plan.aggregate import DEFAULT_REACH
from .flags import Flag, add_config_flags, config_values


def _agent(spec):
    """``rip_core.agents.build_agent(spec)`` -> (agent, tracker); bad input -> ``CLIError``."""
    from ..agents import build_agent

    if spec.checkpoint and not Path(spec.checkpoint).exists():
        raise CLIError(f"--model {spec.checkpoint}: no such file")
    try:
        return build_agent(spec)
    except ValueError as e:
        raise CLIError(str(e)) from None


def cmd_tasks(args) -> int:
    from ..world.tasks import TASKS, task_ids

    try:
        ids = task_ids(args.select)
    except KeyError as e:
        raise CLIError(str(e).strip("'\"")) from None
    for tid in ids:
        t = TASKS[tid]
        line = f"{t.short_id} {t.family}"
        if args.describe:
            line += f"  # {t.description}"
        print(line)
    return 0


def cmd_render(args) -> int:
    from ..world.render import render_world

    w = _world(args.task)
    w.reset(args.seed)
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise CLIError(f"--out must be a .png file, got {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    render_world(w, out=str(out))
    print(f"wrote {out}")
    return 0


def _world(task: str):
    from ..world.env import World

    try:
        return World(task)
    except KeyError as e:
        raise CLIError(str(e).strip("'\"")) from None


def cmd_drive(args) -> int:
    from ..loop.episode import Episode
    from ..world.tasks import get_task

    try:
        get_task(args.task)
    except KeyError as e:
        raise CLIError(str(e).strip("'\"")) from None
    if not args.epsilon > 0:
        raise CLIError(f"--epsilon must be > 0, got {args.epsilon}")
    spec = AgentSpec(args.agent, **config_values(args, DRIVE_FLAGS), planner_kwargs={"goal": args.goal, "reach": args.reach})
    agent, tracker = _agent(spec)
    ep = Episode(args.task, agent, seed=args.seed, tracker=tracker)
    summary = ep.run()
    summary["events"] = ep.events()
    us = [r.u for r in ep.records if r.u is not None]
    if us:
        summary["u_mean"] = round(float(np.mean(us)), 4)
        summary["u_max"] = round(float(np.max(us)), 4)
        summary["planner"] = args.planner
    if args.plot:
        from ..world.render import render_world

        colour = None
        if us:  # colour the driven path by the u of the decision that drove each step
            u_step, last = [], us[0]
            it = iter(us)
            for r in ep.records:
                if r.decision:
                    last = next(it)
                u_step.append(last)
            colour = np.log10(np.maximum(np.array(u_step), 1e-6))
        render_world(ep.world, out=args.plot, path_xy=ep.trajectory(), path_color=colour, title=f"{ep.world.task.short_id} seed {args.seed}: {args.agent} (success={summary['success']})")
        summary["plot"] = args.plot
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"task {summary['task']}  seed {summary['seed']}  agent {summary['agent']}")
        print(f"  success      {summary['success']}" + ("  (timeout)" if summary["timeout"] else ""))
        kinds = ", ".join(f"{k} {v}" for k, v in summary["infractions_by_kind"].items() if v) or "none"
        print(f"  infractions  {summary['infractions']} ({kinds}); {summary['infractions_per_km']:.2f} per km")
        print(f"  distance     {summary['distance_m']:.1f} m of a {summary['route_m']:.1f} m route in {summary['duration_s']:.1f} s")
        ev = ", ".join(f"{e['kind']} at {e['t']:.1f} s" for e in summary["events"] if e["kind"] != "infraction") or "none"
        print(f"  events       {ev}")
        if us:
            print(f"  uncertainty  u(y*) mean {summary['u_mean']:.4f}, max {summary['u_max']:.4f} (Var_k log q_k of the chosen plan)")
        if args.plot:
            print(f"  plot         {args.plot}")
    return 0


def _betas(text: str) -> list[float]:
    try:
        betas = [float(b) for b in text.split(",") if b.strip()]
    except ValueError:
        raise CLIError(f"--beta takes probabilities separated by commas (one per iteration), got {text!r}") from None
    if not betas or not all(0.0 <= b <= 1.0 for b in betas):
        raise CLIError(f"--beta values must be probabilities in [0, 1], got {text!r}")
    return betas


def cmd_collect(args) -> int:
    from ..agents import learner_agent
    from ..learn.dagger import dagger
    from ..learn.data import DataError, LearnerConfig, aggregate, collect
    from ..world.tasks import task_ids

    if args.workers < 1:
        raise CLIError("--workers must be at least 1")
    if args.iterations is not None and not args.learner:
        raise CLIError("--iterations runs DAgger: it needs --learner FILE")
    if args.aggregate and not args.learner and args.episodes is not None:
        raise CLIError("--aggregate alone joins existing collections: drop --episodes (or add --learner and --iterations for DAgger)")
    if args.aggregate and args.learner and args.iterations is None:
        raise CLIError("--learner with --aggregate runs DAgger: give --iterations N")
    try:
        if args.aggregate and not args.learner:
            meta = aggregate(args.out, args.aggregate)
            print(f"wrote {args.out}: " + ", ".join(f"{k} {v}" for k, v in meta["counts"].items()) + f"; dataset hash {meta['dataset_hash'][:12]}")
            return 0
        if args.episodes is None or args.episodes < 1:
            raise CLIError("--episodes must be given, at least 1")
        try:
            tasks = task_ids(args.tasks)
        except KeyError as e:
            raise CLIError(str(e).strip("'\"")) from None
        from ..world.expert import AutopilotConfig

        if args.perturb < 0:
            raise CLIError("--perturb must be >= 0")
        if args.perturb_accel < 0:
            raise CLIError("--perturb-accel must be >= 0")
        if args.episode_offset < 0:
            raise CLIError("--episode-offset must be >= 0")
        learner = None
        if args.learner:
            if not Path(args.learner).is_file():
                raise CLIError(f"--learner {args.learner}: no such file")
            if args.perturb or args.perturb_accel:
                raise CLIError("--learner collections are labelled by the clean autopilot: drop --perturb/--perturb-accel")
            if args.label_every < 1:
                raise CLIError("--label-every must be at least 1")
            betas = _betas(args.beta)
            if args.focus < 0:
                raise CLIError("--focus must be >= 0")
            learner = LearnerConfig(args.learner, agent=args.learner_agent, beta=betas[0], label_every=args.label_every, focus_m=args.focus)
        if args.iterations is not None:
            if args.iterations < 1:
                raise CLIError("--iterations must be at least 1")
            if not args.aggregate or len(args.aggregate) != 1:
                raise CLIError("DAgger (--iterations) needs the base data: --aggregate BASE_DIR (one folder)")
            rounds = dagger(args.out, args.aggregate[0], learner, args.iterations, args.episodes, betas, seed=args.seed, workers=args.workers, tasks=tuple(tasks), progress=not args.quiet, make_learner=learner_agent)
            for r in rounds:
                print(f"iteration {r['iteration']} (beta {r['beta']}): +{r['new_samples']} samples -> {r['data']} ({r['samples']['train']['samples']} train), hash {r['dataset_hash'][:12]}; {r['model']} best val {r['best_val']:.4f}")
            return 0
        meta = collect(args.out, args.episodes, workers=args.workers, seed=args.seed, tasks=tuple(tasks), val_fraction=args.val_fraction, progress=not args.quiet, autopilot=AutopilotConfig(perturb_rate=args.perturb, perturb_accel_rate=args.perturb_accel), learner=learner, make_learner=learner_agent, episode_offset=args.episode_offset)
    except (DataError, ValueError) as e:
        raise CLIError(str(e).splitlines()[0]) from None
    counts = meta.get("counts", {})
    print(f"wrote {args.out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0


def cmd_train(args) -> int:
    from .train import run_from_args

    return run_from_args(args)


def cmd_eval_offline(args) -> int:
    from ..bench.offline import OfflineConfig, eval_offline, format_tables
    from ..bench.runner import checkpoint_list
    from ..learn.checkpoint import CheckpointError, default_checkpoint, load_checkpoint

    if not Path(args.model).exists():
        raise CLIError(f"--model {args.model}: no such file")
    paths = checkpoint_list(args.dim_model)
    if "member0" in paths and len(paths) > 1:
        raise CLIError("--dim-model member0 (DIM = the ensemble's member 0) goes alone, not with checkpoints")
    dims = () if paths == ("member0",) else (paths or (str(default_checkpoint("dim")),))
    for p in dims:  # every path, up front: one line naming the first that is missing
        if not Path(p).is_file():
            raise CLIError(f"--dim-model {p}: no such file")
    if len(set(dims)) != len(dims):
        raise CLIError("--dim-model names a checkpoint twice")
    for flag, p in (("--model", args.model), *(("--dim-model", p) for p in dims)):
        try:
            load_checkpoint(p)  # refused here, in one line, before any scene is scored
        except CheckpointError as e:
            raise CLIError(f"{flag} {e}") from None
    dim = (dims[0] if len(dims) == 1 else list(dims)) if dims else None
    cfg = OfflineConfig(n_plans=args.plans, max_scenes=args.max_scenes, seed=args.seed)
    try:
        summary = eval_offline(args.model, args.data, [d for d in (args.ood or "").split(",") if d], args.out, cfg, progress=not args.quiet, dim_model=dim)
    except ValueError as e:
        raise CLIError(str(e).splitlines()[0]) from None
    print(format_tables(summary))
    if args.out:
        extra = "separation_dim.csv, " if summary.get("separation_dim") else ""
        print(f"\nwrote {args.out}: run.json, scenes.parquet (and .csv); report/: forecasting.csv, separation.csv, density.csv, {extra}table.txt, summary.json, " + ", ".join(Path(p).name for p in summary.get("plots", [])) + f" (rip report {args.out} rebuilds report/)")
    return 0


#: rip drive's agent options, one per AgentSpec field they set (rip_core.cli.flags)
DRIVE_FLAGS = (
    Flag("planner", f"{', '.join(PLANNER_NAMES)} (learned agents; default %(default)s)"),
    Flag("checkpoint", "checkpoint for learned agents (default: the shipped model)", name="--model", metavar="FILE"),
    Flag("epsilon", "goal tolerance eps in metres (default %(default)s)"),
    Flag("seed", "seed of the world and the planner (default %(default)s)"),
)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rip", description="ripdash: Robust Imitative Planning (RIP/AdaRIP) on highway-env.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("tasks", help="list the CARNOVEL-HE tasks, one 'ID FAMILY' a line")
    s.add_argument("select", nargs="?", default="all", help="all (default), ood, a family name, or comma-separated ids")
    s.add_argument("--describe", action="store_true", help="append each task's description")
    s.set_defaults(func=cmd_tasks)

    s = sub.add_parser("render", help="draw a task's map, route and spawn to a PNG")
    s.add_argument("task", help="task id, e.g. Roundabouts1-v0 (see `rip tasks`)")
    s.add_argument("--out", required=True, help="output .png path")
    s.add_argument("--seed", type=int, default=0, help="seed for traffic spawn (and the route on Town)")
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("drive", help="drive one episode and print its summary")
    s.add_argument("--task", required=True, help="task id, e.g. Town-v0")
    s.add_argument("--agent", default="autopilot", help=f"{', '.join(AGENT_NAMES)} (default %(default)s)")
    add_config_flags(s, AgentSpec, DRIVE_FLAGS)
    s.add_argument("--goal", default=DEFAULT_GOAL, choices=GOAL_LIKELIHOODS, help="goal likelihood log p(G|y) (default %(default)s): route (a Gaussian tube around the chords between the route goals, plus a pull toward the furthest one), lane (flat inside the route lanes' centre-line corridor, a penalty for leaving it, progress toward the furthest goal; the prior decides more, but rip-wcm collides more on Town with the shipped models) or points (the paper's final position near one of the route goals)")
    s.add_argument("--reach", type=float, default=None, help="progress tolerance toward the furthest goal, metres (default "
                   + ", ".join(f"{v:g} for {k}" for k, v in DEFAULT_REACH.items() if v is not None) + "; 0 = none)")
    s.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    s.add_argument("--plot", metavar="FILE", help="draw the driven path over the map to a PNG")
    s.set_defaults(func=cmd_drive)

    s = sub.add_parser("collect", help="record autopilot demonstrations (x, y) as shards; DAgger with --learner")
    s.add_argument("--episodes", type=int, default=None, help="episodes to drive (per iteration with --iterations)")
    s.add_argument("--workers", type=int, default=1)
    s.add_argument("--out", required=True, help="output folder (resumable: finished shards are skipped)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--tasks", default="Town-v0", help="tasks to drive (default Town-v0; OOD tasks are for evaluation only)")
    s.add_argument("--val-fraction", type=float, default=0.1, help="share of episodes held out for validation")
    s.add_argument("--perturb", type=float, default=0.0, help="steering perturbations per second (DART-style recovery data; samples keep only clean-expert futures; default 0)")
    s.add_argument("--perturb-accel", type=float, default=0.0, metavar="RATE", help="throttle perturbations per second: 1-2.5 s of +1-2 m/s2 on the expert's acceleration, so the car closes in on leaders too fast and the clean expert's braking is recorded (samples keep only clean-expert futures; default 0)")
    s.add_argument("--episode-offset", type=int, default=0, metavar="N", help="stored episode ids start at N (unique ids for --aggregate; default 0)")
    s.add_argument("--learner", metavar="FILE", help="DAgger: this dim/ensemble checkpoint drives (mixed with the autopilot by --beta) and the autopilot labels the states it visits with forked clean 4 s futures")
    s.add_argument("--learner-agent", default="", metavar="NAME", help="the learned agent that drives (default: dim for a dim checkpoint, rip-wcm for an ensemble)")
    s.add_argument("--beta", default="0.5", metavar="B[,B2...]", help="probability that the autopilot drives each decision interval; one per iteration, the last repeated (default %(default)s)")
    s.add_argument("--label-every", type=int, default=2, metavar="N", help="label every N-th decision with a forked autopilot future (default %(default)s)")
    s.add_argument("--focus", type=float, default=0.0, metavar="M", help="also label every decision at which the autopilot sees a leader closer than M metres (the states learned planners crash in; default 0 = off)")
    s.add_argument("--iterations", type=int, default=None, metavar="N", help="DAgger rounds: collect with the learner, aggregate with --aggregate BASE and the earlier rounds, retrain the learner (its checkpoint's recipe); OUT/iter-i/{new,data,learner.pt}")
    s.add_argument("--aggregate", nargs="+", metavar="DIR", help="without --learner: join these complete collections into --out (hashed as one dataset); with --iterations: the base data")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_collect)

    s = sub.add_parser("train", help="train an imitative model (ensemble, MC dropout) or the CIL baseline")
    if argv and argv[0] == "train":  # its options come from TrainConfig, whose module imports torch
        from .train import add_train_arguments

        add_train_arguments(s)
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("eval-offline", help="offline forecasting table (NLL, minADE, minFDE) and uncertainty separation")
    s.add_argument("--model", required=True, help="checkpoint (.pt) from `rip train`")
    s.add_argument("--data", required=True, help="Town demonstrations folder (its val split is used)")
    s.add_argument("--ood", default="", help="comma-separated folders of OOD demonstrations (`rip collect --tasks ood`)")
    s.add_argument("--out", default=None, help="folder for CSV tables, summary.json and plots")
    s.add_argument("--dim-model", action="append", metavar="FILE[,FILE...]", help="the DIM baseline's checkpoint (default: the shipped rip_core/assets/dim.pt); 'member0' uses the ensemble's member 0. Several (comma-separated or repeated; e.g. DIMs trained with other seeds): one method each, dim@0, dim@1, ..., scored on the same scenes with the same planner seeds; the tables give DIM as their mean with the seed SE, then each seed's row (rip report DIR rebuilds them)")
    s.add_argument("--plans", type=int, default=50, help="N plans per scene (default 50, as in the paper)")
    s.add_argument("--max-scenes", type=int, default=300, help="scenes per dataset (Town val, each OOD family)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_eval_offline)

    # Commands that live beside what they run. Each module keeps its top level free of
    # heavy imports and defines ``register(sub)`` adding its sub-parsers. Other packages
    # add commands through the "ripdash.commands" entry-point group (the dashboard's
    # serve/export/replay: ``app.cli:register`` in pyproject.toml), so rip_core never
    # names the web package.
    for module in _PLUGINS:
        importlib.import_module(module).register(sub)
    from importlib.metadata import entry_points

    for ep in entry_points(group="ripdash.commands"):
        ep.load()(sub)
    return p


_PLUGINS = ("rip_core.cli.bench", "rip_core.cli.adarip")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (CLIError, RipError) as e:
        print(f"rip {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
