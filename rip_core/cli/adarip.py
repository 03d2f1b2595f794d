"""`rip calibrate` and `rip adapt` (AdaRIP, paper Sec. 5-6). A CLI plug-in: ``register(sub)``.

Only argparse-level imports at the top; torch and the simulator load inside the commands.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

from ..errors import CLIError
from ..names import ADAPT_UPDATE_MODES, FINETUNE_DEMOS, FINETUNE_PARTS, LABEL_RULES, PLANNER_NAMES, RIP_AGENT_NAMES

DEFAULT_DATA = "data/town"
#: the Town pool built on first use in DEFAULT_DATA (``ensure_town_pool``): 16 clean
#: autopilot episodes, 4 of them validation; episode seeds 300009-300024 (``--seed 3``),
#: apart from the training collection (0-199), the report seeds (100-109, 1000-1009) and
#: AdaRIP's adaptation / held-out / calibration seed blocks (700000+, 800000+, 900000+)
POOL_EPISODES = 16
POOL_SEED = 3
POOL_VAL_FRACTION = 0.25
DEFAULT_CAL_TASKS = "Town-v0,AbnormalTurns4-v0,BusyTown2-v0,Hills1-v0,Roundabouts1-v0"


def _cli_error(msg: str) -> CLIError:
    return CLIError(msg)


def _floats(text: str, what: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise _cli_error(f"{what}: expected comma-separated numbers, got {text!r}") from None


def _ints(text: str, what: str) -> list[int]:
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise _cli_error(f"{what}: expected comma-separated integers, got {text!r}") from None
    if not out or min(out) < 0:
        raise _cli_error(f"{what}: expected integers >= 0, got {text!r}")
    return out


def _tasks(text: str) -> list[str]:
    from ..world.tasks import task_ids

    try:
        ids = task_ids(text)
    except (KeyError, ValueError) as e:
        raise _cli_error(str(e).strip("'\"")) from None
    if not ids:
        raise _cli_error(f"no tasks match {text!r} (see `rip tasks`)")
    return ids


def ensure_town_pool(data: str, episodes: int = POOL_EPISODES, quiet: bool = False, workers: int = 2) -> str:
    """Build the Town demonstrations pool on first use: when ``data`` is the default
    folder (``data/town``, relative to the working directory) and holds no complete
    collection, let the autopilot collect ``episodes`` Town episodes into it (a progress
    bar on stderr; an interrupted collection resumes). Any other folder is the user's and
    is left as it is (a missing one is reported by the caller). -> ``data``."""
    p = Path(data)
    if Path(os.path.normpath(data)) != Path(DEFAULT_DATA):
        return data
    meta = p / "meta.json"
    if meta.is_file():
        try:
            if json.loads(meta.read_text()).get("complete"):
                return data
        except ValueError:
            pass
    if episodes < 2:
        raise _cli_error(f"--pool-episodes must be >= 2 (a train and a validation episode), got {episodes}")
    from ..learn.data import DataError, collect

    print(f"{data}: no Town demonstrations yet; collecting a pool of {episodes} autopilot episodes (seed {POOL_SEED}; once, about {episodes * 25 // max(1, workers) // 60 + 1} min on 2 quiet cores; an interrupted run resumes)", file=sys.stderr)
    try:
        collect(p, episodes, workers=workers, seed=POOL_SEED, val_fraction=POOL_VAL_FRACTION, progress=not quiet)
    except DataError as e:
        raise _cli_error(f"{data}: {e} (move the folder away, or pass another --data/--replay)") from None
    return data


def _planner_kwargs(args) -> dict:
    kw = {}
    if args.planner in ("gradient", "hybrid"):
        if args.restarts is not None:
            kw["num_restarts"] = args.restarts
        if args.opt_steps is not None:
            kw["steps"] = args.opt_steps
    elif args.restarts is not None or args.opt_steps is not None:
        raise _cli_error("--restarts/--opt-steps apply to the gradient and hybrid planners only")
    return kw


def _rip_factory(args):
    """-> (make_rip() building a fresh RIPAgent on the loaded model, LoadedModel)."""
    from ..agents import AgentSpec, load_agent
    from ..learn.checkpoint import CheckpointError, default_checkpoint, load_model

    if args.agent not in RIP_AGENT_NAMES:
        raise _cli_error(f"--agent must be a RIP agent ({', '.join(RIP_AGENT_NAMES)}), got {args.agent!r}")
    path = args.model or default_checkpoint("ensemble")
    try:
        loaded = load_model(path)
    except CheckpointError as e:
        raise _cli_error(str(e)) from None
    if loaded.kind != "ensemble":
        raise _cli_error(f"--model {path}: AdaRIP needs an ensemble checkpoint, this one is {loaded.kind}")
    spec = AgentSpec(args.agent, checkpoint=str(path), planner=args.planner, planner_kwargs=_planner_kwargs(args), seed=args.seed)

    def make_rip():
        try:
            return load_agent(spec, loaded)
        except ValueError as e:
            raise _cli_error(str(e)) from None

    make_rip()  # fail early on a bad agent/planner
    return make_rip, loaded


def _add_agent_options(s) -> None:
    s.add_argument("--agent", default="rip-wcm", help="RIP agent whose u(y*) is thresholded (default %(default)s)")
    s.add_argument("--model", default=None, metavar="FILE", help="ensemble checkpoint (default: the shipped rip_core/assets/ensemble.pt)")
    s.add_argument("--planner", default="gradient", choices=PLANNER_NAMES, help="planner (default %(default)s, the paper's; 'sample' and 'library' are several times faster)")
    s.add_argument("--restarts", type=int, default=None, metavar="N", help="gradient/hybrid planner: parallel restarts (default 10)")
    s.add_argument("--opt-steps", type=int, default=None, metavar="N", help="gradient/hybrid planner: Adam steps per decision (default 12)")
    s.add_argument("--threads", type=int, default=1, help="torch CPU threads (default %(default)s: the machine is shared)")
    s.add_argument("--seed", type=int, default=0, help="seed of the planner and of the episode seed blocks (default %(default)s)")
    s.add_argument("--pool-episodes", type=int, default=POOL_EPISODES, metavar="N", help=f"episodes of the Town pool collected into {DEFAULT_DATA} on first use, when that default folder is empty (default %(default)s)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")


# ----------------------------------------------------------------------------- calibrate


def cmd_calibrate(args) -> int:
    import numpy as np
    import torch
    from tqdm.auto import tqdm

    from .. import adarip
    from ..bench import adaptation

    from ..bench.publish import Clock

    clock = Clock()
    torch.set_num_threads(max(1, args.threads))
    if args.publish and args.method != "miss":
        raise _cli_error("--publish needs --method miss (the published tau is the miss-rate one, from the validation episodes)")
    if not 0.0 <= args.alpha <= 1.0:
        raise _cli_error(f"--alpha must be in [0, 1], got {args.alpha}")
    if not 0.0 <= args.miss_rate <= 1.0:
        raise _cli_error(f"--miss-rate must be in [0, 1], got {args.miss_rate}")
    need_id = args.method in ("quantile", "both") and args.id_source == "scenes"
    need_ep = args.method in ("miss", "both") or args.id_source == "episodes"
    if args.id_source == "episodes" and "Town-v0" not in args.tasks and not args.scores:
        raise _cli_error("--id-source episodes needs Town-v0 among --tasks (its closed-loop u is the in-distribution sample)")
    scores = None
    if args.scores:
        p = Path(args.scores)
        if not p.is_file():
            raise _cli_error(f"--scores {p}: no such file")
        try:
            scores = json.loads(p.read_text())
            scores["episodes"], scores.get("town_val_u")
        except (ValueError, KeyError, TypeError):
            raise _cli_error(f"--scores {p}: not a scores file written by `rip calibrate --save-scores`") from None
    else:
        scores = {"episodes": [], "town_val_u": None}
    make_rip = None
    if (need_id and scores.get("town_val_u") is None) or (need_ep and not scores["episodes"] and not args.scores):
        make_rip, loaded = _rip_factory(args)
        scores.update(agent=args.agent, planner=args.planner, model=str(args.model or "shipped"), seed=args.seed)
    if need_id and scores.get("town_val_u") is None:
        from ..learn.data import DataError, load_demonstrations

        ensure_town_pool(args.data, args.pool_episodes, args.quiet)
        try:
            val = load_demonstrations(args.data, "val")
        except DataError as e:
            raise _cli_error(f"--data: {e} (collect Town demonstrations with `rip collect --episodes 20 --out {args.data}`)") from None
        with torch.no_grad():
            u = adaptation.chosen_plan_u(make_rip(), val, scenes=args.scenes, seed=args.seed, progress=not args.quiet)
        scores["town_val_u"] = u.tolist()
        scores["town_val"] = {"data": str(args.data), "scenes": len(u)}
    if need_ep and not scores["episodes"]:
        if args.scores:
            raise _cli_error(f"--scores {args.scores}: holds no validation episodes for --method {args.method}")
        tasks = _tasks(args.tasks)
        jobs = [(t, s) for t in tasks for s in adaptation.seeds(adaptation.CALIBRATION_SEED_BASE, args.seed, args.episodes)]
        rip = make_rip()
        for task, s in tqdm(jobs, desc="validation episodes", unit="ep", disable=args.quiet, dynamic_ncols=True):
            with torch.no_grad():
                scores["episodes"].append(adaptation.drive_scores(rip, task, s, args.max_seconds))
    if args.save_scores:
        Path(args.save_scores).parent.mkdir(parents=True, exist_ok=True)
        Path(args.save_scores).write_text(json.dumps(scores))
    if args.publish:
        from ..bench import publish
        from ..learn.checkpoint import default_checkpoint

        try:
            summary = adaptation.publish_calibration(
                args.publish, scores, planner=scores.get("planner") or args.planner, checkpoint_path=args.model or default_checkpoint("ensemble"),
                calibration={"method": "miss", "miss_rate": args.miss_rate, "window_s": args.window}, command=publish.command_line(),
                seed=args.seed, episodes=args.episodes, wall_s=clock.wall_s, cpu_s=clock.cpu_s, scores_from=args.scores,
            )  # fmt: skip
        except publish.RunFolderError as e:
            raise _cli_error(str(e)) from None
        print(f"published to {args.publish}: " + "; ".join(f"{r['planner']} tau {r['tau']:.4g}" for r in summary["rows"]))
    out: dict = {"method": args.method}
    id_u = np.asarray(scores.get("town_val_u") or [], dtype=float)
    inf_scores = np.concatenate([adarip.infraction_scores(e["t"], e["u"], [i["t"] for i in e["infractions"]], args.window) for e in scores["episodes"]]) if scores["episodes"] else np.zeros(0)
    ep_u = np.concatenate([np.asarray(e["u"], float) for e in scores["episodes"]]) if scores["episodes"] else np.zeros(0)
    town_ep_u = np.concatenate([np.asarray(e["u"], float) for e in scores["episodes"] if e["task"].startswith("Town")] or [np.zeros(0)])
    taus = {}
    if args.id_source == "episodes":
        id_u = town_ep_u
        if id_u.size == 0:
            raise _cli_error("--id-source episodes: no Town episodes among the validation episodes")
    if args.method in ("quantile", "both"):
        taus["quantile"] = adarip.tau_for_query_rate(id_u, args.alpha)
    if args.method in ("miss", "both"):
        if inf_scores.size == 0:
            raise _cli_error(f"no infractions in {len(scores['episodes'])} validation episodes: nothing to calibrate a miss rate on (add --tasks, --episodes, or use --method quantile)")
        taus["miss"] = adarip.tau_for_miss_rate(inf_scores, args.miss_rate)
    tau = min(taus.values())
    out.update(
        tau=tau,
        taus=taus,
        alpha=args.alpha,
        target_miss_rate=args.miss_rate,
        expected_query_rate_in_distribution=adarip.query_rate(id_u, tau) if id_u.size else None,
        query_rate_validation_episodes=adarip.query_rate(ep_u, tau) if ep_u.size else None,
        query_rate_town_episodes=adarip.query_rate(town_ep_u, tau) if town_ep_u.size else None,
        miss_rate=adarip.miss_rate(inf_scores, tau) if inf_scores.size else None,
        infractions=int(inf_scores.size),
        episodes=len(scores["episodes"]),
        id_source=args.id_source,
        id_samples=int(id_u.size),
        window_s=args.window,
        agent=scores.get("agent"),
        planner=scores.get("planner"),
        model=scores.get("model"),
    )
    if args.json:
        print(json.dumps(out))
        return 0

    def pct(v):
        return "n/a" if v is None or v != v else f"{100 * v:.1f} %"

    how = f"quantile: {taus['quantile']:.4g}; miss: {taus['miss']:.4g}; chosen: the lower, so both targets hold" if len(taus) == 2 else ("the (1 - alpha) quantile of in-distribution u" if "quantile" in taus else "the largest tau meeting the target miss rate")
    print(f"tau = {tau:.4g}   ({how})")
    if id_u.size:
        where = "Town validation scenes (offline)" if args.id_source == "scenes" else "decisions of the closed-loop Town episodes"
        print(f"  expected query rate in distribution: {pct(out['expected_query_rate_in_distribution'])} of {id_u.size} {where} (u of {out['agent']}'s chosen plans" + (f"; target alpha {pct(args.alpha)})" if "quantile" in taus else ")"))
    if ep_u.size:
        print(f"  query rate on the {len(scores['episodes'])} validation episodes: {pct(out['query_rate_validation_episodes'])} of {ep_u.size} decisions" + (f" (Town episodes: {pct(out['query_rate_town_episodes'])})" if town_ep_u.size else ""))
    if inf_scores.size:
        print(f"  miss rate: {pct(out['miss_rate'])} of {inf_scores.size} infractions not preceded by u > tau within {args.window:g} s (target {pct(args.miss_rate)})")
    else:
        print("  miss rate: n/a (no validation episodes driven; use --method both or miss)")
    return 0


# ----------------------------------------------------------------------------- adapt

ADAPT_FIELDS = ("task", "eval_task", "update", "demos", "reached", "model_version", "buffer_size", "adapt_episodes", "trials", "success_rate", "success_se", "infractions_mean", "progress_mean", "query_rate", "u_median", "demos_collected")


def cmd_adapt(args) -> int:
    import numpy as np
    import torch
    from tqdm.auto import tqdm

    from .. import adarip
    from ..bench import adaptation

    torch.set_num_threads(max(1, args.threads))
    if args.from_recordings is not None:
        return _adapt_from_recordings(args)
    if not args.task:
        raise _cli_error("--task is required (or --from-recordings DIR to adapt offline on recorded demonstrations)")
    tasks = _tasks(args.task)
    # checked here, not by argparse choices: a bad value gets one line, not a usage block
    if args.update not in ADAPT_UPDATE_MODES:
        raise _cli_error(f"--update must be one of {', '.join(ADAPT_UPDATE_MODES)}, got {args.update!r}")
    if args.label_rule not in LABEL_RULES:
        raise _cli_error(f"--label-rule must be one of {', '.join(LABEL_RULES)}, got {args.label_rule!r}")
    demos = _ints(args.demos, "--demos")
    town_demos = None if args.town_demos is None else tuple(_ints(args.town_demos, "--town-demos"))
    if args.trials < 1:
        raise _cli_error(f"--trials must be >= 1, got {args.trials}")
    if args.max_seconds is not None and args.max_seconds <= 0:
        raise _cli_error(f"--max-seconds must be > 0, got {args.max_seconds}")
    if not args.min_query_s >= 0:
        raise _cli_error(f"--min-query-s must be >= 0 seconds, got {args.min_query_s}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise _cli_error(f"--out {out}: exists and is not a folder")
    try:
        config = adarip.AdaRIPConfig(
            tau=args.tau if args.tau is not None else adarip.default_tau(args.planner),
            tau_exit=args.tau_exit,
            min_handback_s=args.min_handback_s,
            min_query_s=args.min_query_s,
            query="autopilot",
            update="manual",  # run_adaptation sets the schedule from --update
            label_rule=args.label_rule,
            steps=args.ft_steps,
            batch_size=args.ft_batch,
            lr=args.ft_lr,
            replay_ratio=args.replay_ratio if args.replay != "none" else 0.0,
            seed=args.seed,
            **{k: v for k, v in (("demos", args.ft_demos), ("l2sp", args.ft_l2sp), ("part", args.ft_part)) if v is not None},
        )
        exps = [adaptation.AdaptExperiment(task=t, demos=tuple(demos), trials=args.trials, town_trials=args.town_trials, adapt_episodes=args.adapt_episodes, max_seconds=args.max_seconds, seed=args.seed, update=args.update, town_demos=town_demos) for t in tasks]
    except adarip.AdaRIPError as e:
        raise _cli_error(str(e)) from None
    make_rip, loaded = _rip_factory(args)
    replay = _replay(args, config)
    out.mkdir(parents=True, exist_ok=True)
    def expected(e) -> int:  # at most this many episodes (fewer when points share a version or adaptation stops early)
        town = (e.trials if e.town_trials is None else e.town_trials) if not e.task.endswith("Town-v0") else 0
        return e.adapt_episodes + len(e.demos) * e.trials + town * len([n for n in e.demos if e.town_demos is None or n in e.town_demos])

    from ..bench.publish import Clock

    bar = tqdm(total=sum(expected(e) for e in exps), desc="adapt episodes", unit="ep", disable=args.quiet, dynamic_ncols=True)
    clock = Clock()
    t0 = clock.t0
    results = {}
    rows = []
    base_cache: dict = {}  # the unadapted model's Town trials, shared by the tasks
    try:
        for e in exps:
            bar.set_postfix(task=e.task.split("/")[-1])
            n0 = bar.n
            res = adaptation.run_adaptation(e, make_rip, config, replay=replay, progress=lambda k=1: bar.update(k), base_cache=base_cache)
            bar.total -= expected(e) - (bar.n - n0)  # adaptation stopped early, or points shared a version
            bar.refresh()
            results[e.task] = res
            rows.extend(res["rows"])
    finally:
        bar.close()
    meta = {
        "command": "rip " + " ".join(sys.argv[1:]),
        "config": config.to_dict(),
        "experiments": [vars(e) | {"demos": list(e.demos)} for e in exps],
        "agent": args.agent,
        "planner": args.planner,
        "planner_kwargs": _planner_kwargs(args),
        "model": str(args.model or "shipped"),
        "replay": None if replay is None else {"data": args.replay, "samples": len(replay.y)},
        "seconds": round(time.time() - t0, 1),
        "threads": args.threads,
        "demonstration": "one labelled expert sample (x, y): a decision step the queried autopilot drove, y = its driven 4 s future",
    }
    from ..bench import publish

    evaluations = [e for res in results.values() for e in res["evaluation"]]
    logs = [(e.task, e.update, results[e.task]["adaptation"]) for e in exps]
    record = publish.run_record(
        "adaptation", command=meta["command"], checkpoints=[publish.checkpoint("ensemble", loaded.path, methods=[args.agent])],
        seeds={"seed": args.seed, "blocks": {"adaptation": adaptation.ADAPT_SEED_BASE, "evaluation": adaptation.EVAL_SEED_BASE}, "per_episode": "base + 1000 * seed + i (rip_core.bench.adaptation.seeds); the episodes table's seed column"},
        trials=args.trials, wall_s=clock.wall_s, cpu_s=clock.cpu_s, tau=config.tau, config=config.to_dict(), experiments=meta["experiments"],
        agent=args.agent, planner=args.planner, planner_kwargs=_planner_kwargs(args), replay=meta["replay"], town_trials=args.town_trials,
    )  # fmt: skip
    adaptation.write_run_folder(out, record, rows, evaluations, logs)
    for res in results.values():  # the JSON keeps the numbers; the steps are in steps.parquet
        for e in res["evaluation"]:
            e.pop("steps", None)
        for a in res["adaptation"]:
            a.pop("step_table", None)
    (out / "adaptation.json").write_text(json.dumps({"meta": meta, "rows": rows, "results": results}, indent=1, default=json_default))
    with open(out / "adaptation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=ADAPT_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})
    adaptation.plot_adaptation(rows, out / "adaptation.png", title=f"AdaRIP ({args.agent}, {args.planner}), tau={config.tau:g}, update per {args.update}, labels {args.label_rule}; {args.trials} trials, seed {args.seed}")
    if args.json:
        print(json.dumps({"rows": rows, "out": str(out)}, default=json_default))
        return 0
    for task, res in results.items():
        s = res["summary"]
        print(f"{task.split('/')[-1]}: {s['demos_collected']} demonstrations from {s['queries']} queries in {s['adapt_episodes']} adaptation episodes (intervention rate {100 * s['intervention_rate']:.1f} %), {s['updates']} updates (per {args.update})")
        for r in res["rows"]:
            if r["reached"]:
                print(f"  n={r['demos']:>3}  {r['eval_task'].split('/')[-1]:<20} v{r['model_version']} on {r['buffer_size']:>3} demos  success {r['success_rate']:.2f} +- {r['success_se']:.2f} ({r['trials']} trials)  query rate {100 * r['query_rate']:.1f} %  infractions/ep {r['infractions_mean']:.2f}")
            else:
                print(f"  n={r['demos']:>3}  {r['eval_task'].split('/')[-1]:<20} not reached ({r['demos_collected']} demonstrations collected)")
    print(f"wrote {out / 'adaptation.csv'}, {out / 'adaptation.json'}, {out / 'adaptation.png'} and the run's tables (run.json, episodes.parquet, steps.parquet; rip report {out}) in {meta['seconds']:.0f} s")
    return 0


def _replay(args, config):
    """The replay demonstrations of --replay (the Town pool, built on first use), or None."""
    if args.replay == "none" or config.replay_ratio <= 0:
        return None
    from .. import adarip
    from ..bench import adaptation
    from ..learn.data import DataError

    ensure_town_pool(args.replay, args.pool_episodes, args.quiet)
    try:
        return adaptation.load_replay(args.replay, config.replay_pool, seed=args.seed)
    except (DataError, adarip.AdaRIPError) as e:
        raise _cli_error(f"--replay: {e} (pass --replay none to adapt without replay)") from None


def _adapt_from_recordings(args) -> int:
    """AdaRIP's update, offline: the demonstrations recorded in --from-recordings (a
    person's dashboard drives; a recording, a folder of them, or a LeRobot export) go into
    the buffer and fine-tune the ensemble as the dashboard's Adapt would; the adapted
    checkpoint is written to --out."""
    import numpy as np

    from .. import adarip
    from ..recording import RecordingError, recorded_demonstrations

    out = Path(args.out)
    if out.suffix != ".pt":
        raise _cli_error(f"--out must name the adapted checkpoint (a .pt file) with --from-recordings, got {out}")
    if out.exists() and out.is_dir():
        raise _cli_error(f"--out {out}: is a folder")
    if args.label_rule not in LABEL_RULES:
        raise _cli_error(f"--label-rule must be one of {', '.join(LABEL_RULES)}, got {args.label_rule!r}")
    try:
        demos = recorded_demonstrations(args.from_recordings, label_rule=args.label_rule)
        config = adarip.AdaRIPConfig(update="manual", label_rule=args.label_rule, steps=args.ft_steps, batch_size=args.ft_batch, lr=args.ft_lr,
                                     replay_ratio=args.replay_ratio if args.replay != "none" else 0.0, seed=args.seed)
    except (RecordingError, adarip.AdaRIPError) as e:
        raise _cli_error(str(e)) from None
    make_rip, _loaded = _rip_factory(args)
    agent = adarip.AdaRIPAgent(make_rip(), expert=None, config=config, replay=_replay(args, config))
    try:
        for i in range(len(demos)):
            agent.add_demonstration(demos.observation(i), demos.y[i])
    except adarip.AdaRIPError as e:
        raise _cli_error(f"--from-recordings {args.from_recordings}: {e}") from None
    version = agent.update()
    out.parent.mkdir(parents=True, exist_ok=True)
    agent.save(out)
    v = agent.versions[-1]
    summary = {"checkpoint": str(out), "demonstrations": len(demos), "episodes": int(len(np.unique(demos.episode))), "tasks": sorted(set(demos.task.tolist())),
               "model_version": version, "steps": v["steps"], "loss_first": float(np.mean(v["loss_first"])), "loss_last": float(np.mean(v["loss_last"])), "n_replay": v["n_replay"]}
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {out}: the ensemble fine-tuned on {summary['demonstrations']} recorded demonstrations ({summary['episodes']} episodes, {', '.join(summary['tasks'])}) "
              f"+ {summary['n_replay']} replay, {summary['steps']} steps, mean member loss {summary['loss_first']:.3f} -> {summary['loss_last']:.3f}")
    return 0


def json_default(x):
    """``json.dumps``' fallback for the adapt files: numpy scalars and arrays as numbers, the rest as text."""
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


# ----------------------------------------------------------------------------- register


def register(sub) -> None:
    s = sub.add_parser(
        "calibrate",
        help="calibrate AdaRIP's query threshold tau on u(y*) (target query rate and/or miss rate)",
        description=(
            "Calibrate tau, the AdaRIP query threshold on u(y*) = Var_k log q_k(y*|x). "
            "quantile: tau = the (1 - alpha) quantile of u of the agent's chosen plans on Town validation scenes "
            "(offline, no simulator), so a share alpha of in-distribution decisions would query. "
            "miss: drive the agent closed loop on validation episodes and pick the largest tau such that at most "
            "--miss-rate of the infractions are NOT preceded by u > tau within --window seconds (the paper's "
            "detection window). both: the lower of the two. Prints tau, the expected query rate and the miss rate."
        ),
    )
    s.add_argument("--method", choices=("quantile", "miss", "both"), default="quantile", help="default %(default)s (cheap: offline)")
    s.add_argument("--alpha", type=float, default=0.05, help="target query rate in distribution for --method quantile (default %(default)s)")
    s.add_argument("--miss-rate", type=float, default=0.1, help="target share of infractions not preceded by u > tau (default %(default)s)")
    s.add_argument("--window", type=float, default=4.0, help="seconds before an infraction in which u > tau counts as a detection (default %(default)s)")
    s.add_argument("--id-source", choices=("scenes", "episodes"), default="scenes", help="in-distribution u for --method quantile: 'scenes' = the agent's chosen plans on recorded Town validation scenes (offline, cheap; the expert's states), 'episodes' = the decisions of closed-loop Town validation episodes (the agent's own states) (default %(default)s)")
    s.add_argument("--data", default=DEFAULT_DATA, metavar="DIR", help="Town demonstrations (its val split; default %(default)s)")
    s.add_argument("--scenes", type=int, default=400, help="Town validation scenes to plan on (a seeded subset; default %(default)s)")
    s.add_argument("--tasks", default=DEFAULT_CAL_TASKS, help="validation tasks for --method miss/both (default: Town and the paper's hardest task of each family; for adaptation curves pick tasks disjoint from those you adapt on, as benchmarks/adaptation_curves.py does with even-indexed ones)")
    s.add_argument("--episodes", type=int, default=2, help="validation episodes per task (seeds 900000 + 1000 * seed + i; default %(default)s)")
    s.add_argument("--max-seconds", type=float, default=None, help="cap on simulated seconds per validation episode")
    s.add_argument("--scores", default=None, metavar="FILE", help="reuse recorded scores (from --save-scores) instead of planning/driving")
    s.add_argument("--save-scores", default=None, metavar="FILE", help="write the scores (u per decision, infraction times) as JSON")
    s.add_argument("--publish", default=None, metavar="DIR", help="with --method miss: write the scores as a published calibration run folder (run.json, the scores, report/summary.json); a second planner calibrated into the same DIR joins it")
    s.add_argument("--json", action="store_true", help="print the result as one JSON line")
    _add_agent_options(s)
    s.set_defaults(func=cmd_calibrate)

    s = sub.add_parser(
        "adapt",
        help="AdaRIP adaptation score: success rate vs number of online expert demonstrations (Figure adaptation-scores)",
        description=(
            "The adaptation score (paper Sec. 6). A DEMONSTRATION is one labelled expert sample (x, y): a decision "
            "step at which AdaRIP queried the autopilot because u(y*) > tau, with y the 4 s the autopilot then "
            "drove. AdaRIP drives adaptation episodes of the task (seeds 700000 + 1000 * seed + i) collecting them; "
            "when it holds n (each n of --demos) the ensemble is fine-tuned on those n (+ Town replay) and that "
            "version, driving alone without queries, is scored on --trials held-out episodes of the task and of "
            "Town (seeds 800000 + 1000 * seed + j, the same for every n; Town shows the cost in distribution). "
            "Writes adaptation.csv, adaptation.json and adaptation.png (success rate with bootstrap standard "
            "errors) to --out, with the run's tables (run.json, episodes.parquet, steps.parquet: rip report --out rebuilds the curves from them)."
        ),
    )
    s.add_argument("--task", default=None, help="task id(s), comma-separated, or a family name (see `rip tasks`); required unless --from-recordings")
    s.add_argument("--from-recordings", default=None, metavar="DIR", help="adapt offline instead: fine-tune on the demonstrations recorded in DIR (a dashboard recording, a folder of them, or a LeRobot export; --label-rule picks them) and write the adapted checkpoint to --out FILE.pt")
    s.add_argument("--demos", default="0,5,10,20,50", help="numbers of online demonstrations to score (default %(default)s)")
    s.add_argument("--trials", type=int, default=10, help="held-out episodes of the task per point (default %(default)s)")
    s.add_argument("--town-trials", type=int, default=None, help="held-out Town episodes per point (default: --trials; 0 = skip Town)")
    s.add_argument("--town-demos", default=None, metavar="N,N", help="evaluate Town only at these n (default: at every n of --demos)")
    s.add_argument("--out", required=True, metavar="DIR", help="output folder (with --from-recordings: the adapted checkpoint, a .pt file)")
    s.add_argument("--update", default=ADAPT_UPDATE_MODES[0], metavar="{" + ",".join(ADAPT_UPDATE_MODES) + "}", help="when the agent fine-tunes while adapting: 'query' after every query (Algorithm 2), 'episode' at every episode's end, 'at-n' exactly when the buffer first holds n, on those n; for query/episode the point n is the first version trained on >= n demonstrations (default %(default)s)")
    s.add_argument("--label-rule", default=LABEL_RULES[0], metavar="{" + ",".join(LABEL_RULES) + "}", help="'expert': a demonstration only from a decision whose whole 4 s horizon the expert drove; 'driven': every expert-driven decision, RIP's driving after a hand-back included (default %(default)s)")
    s.add_argument("--adapt-episodes", type=int, default=20, help="at most this many adaptation episodes per task (default %(default)s)")
    s.add_argument("--max-seconds", type=float, default=None, help="cap on simulated seconds per episode (capped episodes that have not arrived count as failures)")
    s.add_argument("--tau", type=float, default=None, help="query threshold (default: the planner's calibrated tau, rip_core.adarip.DEFAULT_TAUS: gradient 6.684, sample 25.83)")
    s.add_argument("--tau-exit", type=float, default=None, help="hand-back threshold (default tau / 2)")
    s.add_argument("--min-handback-s", type=float, default=1.0, help="u must stay below tau-exit this long before RIP drives again (default %(default)s)")
    s.add_argument("--min-query-s", type=float, default=0.0, help="a query lasts at least this long, whatever u does (simulated s; 4 = the label horizon, so that with --label-rule expert every query yields a demonstration unless the episode ends first; default %(default)s)")
    s.add_argument("--ft-steps", type=int, default=60, help="fine-tune steps per update (default %(default)s)")
    s.add_argument("--ft-batch", type=int, default=32, help="fine-tune samples per member per step (default %(default)s)")
    s.add_argument("--ft-lr", type=float, default=3e-4, help="fine-tune learning rate (default %(default)s)")
    s.add_argument("--ft-demos", default=None, choices=FINETUNE_DEMOS, help="'shared': every member on all the demonstrations; 'bootstrap': member k on its own bootstrap of them (the paper's Alg. 1 line 3) (default: rip_core.adarip.AdaRIPConfig's)")
    s.add_argument("--ft-part", default=None, choices=tuple(FINETUNE_PARTS), help="which weights the update moves: all, encoder (raster and ego encoder), decoder (GRU decoder and heads), heads (output heads only) (default: rip_core.adarip.AdaRIPConfig's)")
    s.add_argument("--ft-l2sp", type=float, default=None, help="pull toward the weights before the update, L2-SP (0 = off; default: rip_core.adarip.AdaRIPConfig's)")
    s.add_argument("--replay", default=DEFAULT_DATA, metavar="DIR", help="original demonstrations to replay against forgetting (default %(default)s; 'none' = no replay)")
    s.add_argument("--replay-ratio", type=float, default=0.5, help="share of each fine-tune batch from replay (default %(default)s)")
    s.add_argument("--json", action="store_true", help="print the rows as one JSON line")
    _add_agent_options(s)
    s.set_defaults(func=cmd_adapt)
