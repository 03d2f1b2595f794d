"""`rip bench` and `rip report` (registered by ``rip_core.cli``: light imports only here)."""

from __future__ import annotations

import argparse
import os

from ..errors import CLIError

PROFILE_NAMES = ("smoke", "full")


def _cli_error(msg: str) -> CLIError:
    return CLIError(msg)


def _parse_opt(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise _cli_error(f"--planner-opt {text!r}: expected KEY=VALUE, e.g. steps=8")
    k, v = text.split("=", 1)
    for cast in (int, float):
        try:
            return k.strip(), cast(v)
        except ValueError:
            pass
    return k.strip(), v


def cmd_bench(args) -> int:
    from ..bench.executors import EXECUTORS
    from ..bench.runner import PROFILES, BenchConfig, parse_seeds, run_bench

    if args.profile not in PROFILE_NAMES:
        raise _cli_error(f"unknown --profile {args.profile!r}; valid profiles: {', '.join(PROFILE_NAMES)}")
    if args.executor not in EXECUTORS:
        raise _cli_error(f"unknown --executor {args.executor!r}; valid executors: {', '.join(EXECUTORS)}")
    prof = PROFILES[args.profile]
    from ..world.tasks import task_ids

    sel = args.tasks if args.tasks is not None else prof["tasks"]
    if isinstance(sel, str):
        try:
            tasks = [t.split("/", 1)[-1] for t in task_ids(sel)]
        except KeyError as e:
            raise _cli_error(str(e).strip("'\"")) from None
    else:
        tasks = list(sel)
    methods = [m for m in args.methods.split(",")] if args.methods is not None else list(prof["methods"])
    if args.seeds is not None and args.trials is not None:
        raise _cli_error("--seeds and --trials: give one (with --seeds, the trials are its seeds)")
    if args.planner_opt:
        planner_kwargs = dict(_parse_opt(o) for o in args.planner_opt)
    elif args.planner != "gradient":
        planner_kwargs = {}  # the profile's sizes are the gradient planner's
    else:
        planner_kwargs = dict(prof["planner_kwargs"])
    max_seconds = prof["max_seconds"] if args.max_seconds is None else (None if args.max_seconds == 0 else args.max_seconds)
    if args.max_seconds is not None and args.max_seconds < 0:
        raise _cli_error(f"--max-seconds must be >= 0 (0: no cut), got {args.max_seconds}")
    cfg = BenchConfig(
        tasks=tuple(tasks),
        methods=tuple(methods),
        trials=prof["trials"] if args.trials is None else args.trials,
        seed=args.seed,
        max_seconds=max_seconds,
        planner=args.planner,
        planner_kwargs=planner_kwargs,
        checkpoint=args.model,
        cil_checkpoint=tuple(args.cil_model) if args.cil_model else None,
        dim_checkpoint=tuple(args.dim_model) if args.dim_model else None,
        scene_seeds=parse_seeds(args.seeds) if args.seeds is not None else None,
    ).validate()
    if any(m not in ("autopilot", "cil") for m in cfg.methods):
        from ..plan.planners import make_planner

        try:
            make_planner(cfg.planner, **cfg.planner_kwargs)
        except (TypeError, ValueError) as e:
            raise _cli_error(f"--planner {cfg.planner} {cfg.planner_kwargs or ''}: {e}".replace("\n", " ")) from None
    from ..bench.runner import checkpoint_list
    from ..learn.checkpoint import CheckpointError, load_checkpoint

    for flag, opt in (("--model", args.model), ("--dim-model", args.dim_model), ("--cil-model", args.cil_model)):
        for path in checkpoint_list(opt):  # refused here, in one line, not in every worker's episode
            try:
                load_checkpoint(path)
            except CheckpointError as e:
                raise _cli_error(f"{flag} {e}") from None
    out = args.out or os.path.join("out", f"bench-{args.profile}")
    workers = args.workers if args.workers is not None else (1 if args.executor == "serial" else max(1, os.cpu_count() or 1))
    s = run_bench(cfg, out, executor=args.executor, workers=workers, address=args.address, progress=not args.quiet, title=args.title)
    rate = f", {s.episodes_per_minute:.1f} episodes/min" if s.ran else ""
    print(f"rip bench: ran {s.ran} episodes ({s.failed} failed), skipped {s.skipped} already done, {s.jobs} in the run; {s.wall_s:.1f} s{rate}")
    print(f"tables in {out}: episodes.parquet, steps.parquet, episodes.csv; next: rip report {out}")
    return 0


def cmd_report(args) -> int:
    from ..bench import publish

    if args.archive is not None:
        if args.dir is not None or args.readme is not None:
            raise _cli_error("--archive FOLDER is a command of its own: give no DIR or --readme with it")
        try:
            dest = publish.archive_run(args.archive, args.replaced_by)
        except publish.RunFolderError as e:
            raise _cli_error(str(e)) from None
        print(f"moved {args.archive} to {dest} (run.json: archived; {publish.read_run(dest)['replaced_by']}); next: rip report --readme README.md")
        return 0
    if args.replaced_by is not None:
        raise _cli_error("--replaced-by goes with --archive FOLDER")
    if args.readme is not None:
        from pathlib import Path

        from ..bench.readme import replaced_runs, update_readme

        changed = update_readme(args.readme, check=args.check)
        if args.check:
            if changed:
                raise _cli_error(f"{args.readme}: its results block differs from the published runs; run `rip report --readme {args.readme}`")
            print(f"{args.readme}: the results block matches the published runs")
        else:
            print(f"{args.readme}: results block {'rewritten' if changed else 'unchanged'}")
        for folder, gone in replaced_runs(Path(args.readme).parent / "benchmarks"):
            models = ", ".join(f"{c['role']} {c['sha256'][:8]}" for c in gone)
            print(f"note: {folder} ran models that no longer ship ({models}); its section names them. Rerun it, or move it with `rip report --archive {folder}`")
        return 0
    if args.dir is None:
        raise _cli_error("give a run folder (rip report DIR) or --readme README.md")
    if args.n_boot < 2:
        raise _cli_error(f"--n-boot must be at least 2, got {args.n_boot}")
    if not args.horizon > 0:
        raise _cli_error(f"--horizon must be > 0, got {args.horizon}")
    kind = "bench"
    if os.path.isfile(os.path.join(args.dir, "run.json")):
        try:
            kind = publish.read_run(args.dir).get("kind", "bench")
        except publish.RunFolderError as e:
            raise _cli_error(str(e)) from None
    if kind == "offline":
        from ..bench.offline import report_from_folder

        out = args.out or os.path.join(args.dir, "report")
        s = report_from_folder(args.dir, out)
        extra = "separation_dim.csv, " if s.get("separation_dim") else ""
        print(f"wrote {out}: forecasting.csv, separation.csv, density.csv, {extra}table.txt, summary.json and the figures, from {args.dir}'s scenes.parquet")
        return 0
    if kind == "adaptation":
        from ..bench.adaptation import report_from_folder

        out = args.out or os.path.join(args.dir, "report")
        report_from_folder(args.dir, out)
        print(f"wrote {out}: adaptation.csv, paired.csv, summary.json, adaptation.png, from {args.dir}'s tables")
        return 0
    if kind == "calibration":
        from ..bench.adaptation import calibration_report

        out = args.out or os.path.join(args.dir, "report")
        s = calibration_report(args.dir, out)
        print(f"wrote {out}/summary.json: " + "; ".join(f"{r['planner']} tau {r['tau']:.4g} (misses {r['miss_rate']:.0%} of {r['infractions']} infractions)" for r in s["rows"]))
        return 0
    from ..bench.report import build_report

    paths = build_report(args.dir, args.out, n_boot=args.n_boot, seed=args.seed, horizon_s=args.horizon)
    print(f"wrote {os.path.dirname(paths['report.md'])}: " + ", ".join(os.path.basename(p) for p in paths.values()))
    return 0


def register(sub) -> None:
    s = sub.add_parser(
        "bench",
        help="run the CARNOVEL-HE benchmark (tasks x methods x trials) into parquet tables",
        description=(
            "Run every (task, method, trial) as one episode with its own seed (the same scenes for every method) and "
            "store per-episode and per-step tables in --out. Resumable: a rerun skips finished episodes and retries "
            "failed ones. Profiles: 'full' (default) = the paper's experiment (27 OOD tasks, 6 methods, 10 trials); "
            "'smoke' = 3 tasks of 3 families, dim/rip-wcm/autopilot, 1 trial, episodes cut at 10 s, small planner. "
            "Explicit flags override the profile."
        ),
    )
    s.add_argument("--profile", default="full", help="smoke | full (default full)")
    s.add_argument("--tasks", default=None, help="all | ood | a family (AbnormalTurns, BusyTown, Hills, Roundabouts, Town) | comma-separated ids (default: the profile's)")
    s.add_argument("--methods", default=None, help="comma-separated: cil, dim, rip-bcm, rip-ma, rip-wcm, rip-cvar, rip-mv, autopilot (default: the profile's)")
    s.add_argument("--trials", type=int, default=None, help="trials per (task, method) (default: the profile's; full: 10)")
    s.add_argument("--seed", type=int, default=0, help="base seed; trial k of a task gets a seed derived from (seed, task, k) (default 0)")
    s.add_argument("--seeds", default=None, metavar="A-B,C,...", help="trial k of every task runs on the k-th of these seeds instead of a derived one (e.g. the Town report seeds 1000-1009,2000-2009,6000-6019); --trials is their number")
    s.add_argument("--max-seconds", type=float, default=None, help="cut episodes after this many simulated seconds (0: no cut; default: the profile's, full: none)")
    s.add_argument("--planner", default="gradient", help="planner of the learned agents: gradient (default), sample, library, hybrid")
    s.add_argument("--planner-opt", action="append", metavar="KEY=VALUE", help="planner constructor option, repeatable (e.g. num_restarts=4, steps=4); replaces the profile's")
    s.add_argument("--model", default=None, help="ensemble checkpoint for the rip-* agents (default: the shipped one)")
    s.add_argument("--dim-model", action="append", metavar="FILE[,FILE...]", help="DIM checkpoint, one model (default: the shipped dim.pt; an ensemble here plans with its member 0). Several (comma-separated or repeated; e.g. DIMs trained with other seeds): one method each, dim@0, dim@1, ..., on the same scenes; rip report gives their mean with the seed SE")
    s.add_argument("--cil-model", action="append", metavar="FILE[,FILE...]", help="CIL checkpoint (default: the shipped one); several as for --dim-model (cil@0, cil@1, ...)")
    s.add_argument("--title", default=None, help="the run's name in run.json (the README's results block shows it)")
    s.add_argument("--executor", default="process", help="serial | process (default, a local process pool) | ray")
    s.add_argument("--workers", type=int, default=None, help="parallel workers (process pool size / local Ray CPUs; default: the CPU count)")
    s.add_argument("--address", default=None, help="Ray cluster address (or set RAY_ADDRESS); none: a local Ray")
    s.add_argument("--out", default=None, help="output folder (default: out/bench-PROFILE)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser(
        "report",
        help="paper-style tables (Markdown + CSV) and figures from a `rip bench` folder",
        description=(
            "Rebuild Table carnovel and the Appendix B tables (task-clustered bootstrap errors), paired per-scene differences with a sign test, "
            "the window-maximum detection score, the crash analysis over the 4-s window, the retention curve, the recovery score, Figure detection "
            "and a per-task success heatmap from the stored tables of DIR; every number also goes to summary.json. An offline or adaptation "
            "run folder gets its own tables and figures. --readme README.md regenerates the README's results block from the published runs."
        ),
    )
    s.add_argument("dir", nargs="?", default=None, help="a run folder: `rip bench --out` (also `rip eval-offline --out`, `rip adapt --out`: their own reports)")
    s.add_argument("--readme", default=None, metavar="README.md", help="rewrite README.md's results block (between its results markers) from the published runs under benchmarks/ (their report/summary.json)")
    s.add_argument("--check", action="store_true", help="with --readme: change nothing; exit 2 if the block differs from what the runs give")
    s.add_argument("--archive", default=None, metavar="FOLDER", help="move a published run of replaced models (benchmarks/NAME) to benchmarks/archive/NAME, its run.json marked archived; then rerun `rip report --readme README.md`")
    s.add_argument("--replaced-by", default=None, metavar="TEXT", help="with --archive: what replaced its models (default: the replaced checkpoints' hashes)")
    s.add_argument("--out", default=None, help="report folder (default: DIR/report)")
    s.add_argument("--n-boot", type=int, default=1000, help="bootstrap resamples for the standard errors (default 1000)")
    s.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    s.add_argument("--horizon", type=float, default=4.0, help="seconds ahead an infraction counts for the detection score (default 4, as in the paper)")
    s.set_defaults(func=cmd_report)
