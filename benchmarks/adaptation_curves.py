"""AdaRIP adaptation curves that can be trusted (issue 12, item 5), in one command.

1. Calibrate tau (``rip calibrate --method miss``): drive rip-wcm on validation episodes of
   the CALIBRATION tasks (by default even-indexed ones, disjoint from the adaptation tasks)
   and take the largest tau whose miss rate on their infractions is <= --miss-rate.
2. Adapt (``rip adapt``) on the ADAPTATION tasks (by default odd-indexed, one per OOD
   family) with that tau, labels from expert-driven horizons only, once per update schedule
   (--modes: per query = Algorithm 2, per episode), scoring each point on --trials held-out
   episodes of the task and --town-trials of Town (the same seeds for every n and schedule).
3. Write the tables, the plot, the paired per-query minus per-episode comparison, the run
   times and a plain check of the issue's figure ("success rises from 0 to 50 demonstrations
   on at least 3 of 4 families, and Town success stays >= 90 %").

The work is split into jobs (one calibration episode; the n = 0 trials of one task; the
n > 0 points of one task and schedule) run by ``--workers`` processes with one torch thread
each; every finished job is stored under OUT/jobs/, so an interrupted run resumes where it
stopped (``--fresh`` starts over). Every number comes from the same library functions as
``rip calibrate`` / ``rip adapt`` with the same seeds; the equivalent commands are written
to OUT/commands.txt.

    nice -n 5 .venv/bin/python benchmarks/adaptation_curves.py                 # the published run
    .venv/bin/python benchmarks/adaptation_curves.py --small                     # a ~2 min check
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CAL_TASKS = "Town-v0,AbnormalTurns4-v0,BusyTown2-v0,Hills0-v0,Roundabouts2-v0"  # even indices
ADAPT_TASKS = "AbnormalTurns1-v0,BusyTown1-v0,Hills1-v0,Roundabouts1-v0"  # odd indices, one per OOD family
SMALL = dict(cal_tasks="Town-v0,Roundabouts2-v0", cal_episodes=1, cal_max_seconds=15.0, tasks="Roundabouts1-v0", demos="0,3,6", trials=2, town_trials=1, max_seconds=12.0, ft_steps=5, adapt_episodes=2)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="adaptation_curves.py", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog="Outputs in --out: calibration.json, calibration_scores.json, adaptation.csv/.json/.png, paired.csv/.json, timings.json, summary.md, commands.txt, jobs/.")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default benchmarks/adaptation/curves; with --small out/adaptation-curves-small)")
    p.add_argument("--small", action="store_true", help="a tiny run to check the pipeline (1 task, 2 trials, short episodes); its numbers mean nothing")
    p.add_argument("--workers", type=int, default=2, help="parallel processes, one torch thread each (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the planner, the updates and the episode seed blocks (default %(default)s)")
    p.add_argument("--cal-tasks", default=CAL_TASKS, help="calibration tasks (default: even-indexed, %(default)s)")
    p.add_argument("--cal-episodes", type=int, default=2, help="calibration episodes per task, seeds 900000 + 1000 * seed + i (default %(default)s)")
    p.add_argument("--cal-max-seconds", type=float, default=60.0, help="cap on simulated seconds per calibration episode (default %(default)s)")
    p.add_argument("--miss-rate", type=float, default=0.1, help="target miss rate of tau (default %(default)s)")
    p.add_argument("--tau", type=float, default=None, help="skip the calibration and use this tau")
    p.add_argument("--tasks", default=ADAPT_TASKS, help="adaptation tasks (default: odd-indexed, %(default)s)")
    p.add_argument("--demos", default="0,10,20,50", help="numbers of online demonstrations (default %(default)s)")
    p.add_argument("--trials", type=int, default=10, help="held-out task episodes per point (default %(default)s)")
    p.add_argument("--town-trials", type=int, default=10, help="held-out Town episodes per point (default %(default)s)")
    p.add_argument("--town-demos", default=None, help="the n > 0 at which Town is evaluated (default: every n; e.g. 50 to save time)")
    p.add_argument("--modes", default="query,episode", help="update schedules, comma-separated, of query/episode/at-n (default %(default)s)")
    p.add_argument("--label-rule", default="expert", choices=("expert", "driven"), help="default %(default)s")
    p.add_argument("--max-seconds", type=float, default=None, help="cap on simulated seconds of adaptation and evaluation episodes (default: none, the task's own time limit)")
    p.add_argument("--adapt-episodes", type=int, default=20, help="at most this many adaptation episodes per task and schedule (default %(default)s)")
    p.add_argument("--ft-steps", type=int, default=60, help="fine-tune steps per update (default %(default)s)")
    p.add_argument("--agent", default="rip-wcm")
    p.add_argument("--planner", default="gradient")
    p.add_argument("--fresh", action="store_true", help="ignore finished jobs in OUT/jobs (default: resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.small:
        for k, v in SMALL.items():
            if getattr(a, k) == p.get_default(k):
                setattr(a, k, v)
    a.out = Path(a.out or ("out/adaptation-curves-small" if a.small else "benchmarks/adaptation/curves")).resolve()
    try:
        a.demos_list = sorted({int(x) for x in a.demos.split(",") if x.strip()})
        a.town_demos_list = None if a.town_demos is None else sorted({int(x) for x in a.town_demos.split(",") if x.strip()})
    except ValueError:
        p.error(f"--demos/--town-demos: expected comma-separated integers, got {a.demos!r} / {a.town_demos!r}")
    a.modes_list = [m.strip() for m in a.modes.split(",") if m.strip()]
    bad = [m for m in a.modes_list if m not in ("query", "episode", "at-n")]
    if bad or not a.modes_list:
        p.error(f"--modes: expected query, episode and/or at-n, got {a.modes!r}")
    if not a.demos_list or a.demos_list[0] < 0 or a.trials < 1 or a.town_trials < 0 or a.workers < 1:
        p.error("--demos must be counts >= 0, --trials >= 1, --town-trials >= 0, --workers >= 1")
    return a


# ----------------------------------------------------------------------------- jobs (in workers)

_MODEL = {}


def _setup(job: dict):
    """The worker's model, agent factory, config and replay (loaded once per process)."""
    from rip_core.adarip import AdaRIPConfig
    from rip_core.agents import AgentSpec, load_agent
    from rip_core.bench import adaptation as X
    from rip_core.learn.checkpoint import default_checkpoint, load_model

    key = (job["agent"], job["planner"], job["seed"])
    if key not in _MODEL:
        path = default_checkpoint("ensemble")
        loaded = load_model(path)
        spec = AgentSpec(job["agent"], checkpoint=str(path), planner=job["planner"], planner_kwargs={}, seed=job["seed"])
        _MODEL.clear()
        _MODEL[key] = (loaded, spec)
    loaded, spec = _MODEL[key]
    make_rip = lambda: load_agent(spec, loaded)  # noqa: E731
    cfg = None
    replay = None
    if job["kind"] != "cal":
        cfg = AdaRIPConfig(tau=job["tau"], query="autopilot", update="manual", label_rule=job["label_rule"], steps=job["ft_steps"], seed=job["seed"])
        if job["kind"] == "adapt":
            if "replay" not in _MODEL:
                _MODEL["replay"] = X.load_replay("data/town", cfg.replay_pool, seed=job["seed"])
            replay = _MODEL["replay"]
    return make_rip, cfg, replay


def run_job(job: dict) -> dict:
    """One job in a worker: its result is also written to job['path'] (resume)."""
    import torch

    from rip_core.bench import adaptation as X

    os.chdir(job["root"])
    torch.set_num_threads(1)
    q = job.pop("queue", None)
    tick = (lambda k=1: q.put(k)) if q is not None else None
    t0 = time.time()
    make_rip, cfg, replay = _setup(job)
    if job["kind"] == "cal":
        with torch.no_grad():
            result = X.drive_scores(make_rip(), job["task"], job["episode_seed"], job["max_seconds"])
        if tick:
            tick(1)
    else:
        exp = X.AdaptExperiment(task=job["task"], demos=tuple(job["demos"]), trials=job["trials"], town_trials=job["town_trials"], adapt_episodes=job["adapt_episodes"], max_seconds=job["max_seconds"], seed=job["seed"], update=job["update"], town_demos=None if job["town_demos"] is None else tuple(job["town_demos"]))
        result = X.run_adaptation(exp, make_rip, cfg, replay=replay, progress=tick)
    out = {"job": job, "result": result, "seconds": round(time.time() - t0, 1), "pid": os.getpid()}
    tmp = Path(job["path"] + ".tmp")
    tmp.write_text(json.dumps(out, default=_jsonable))
    tmp.replace(job["path"])
    return out


def _jsonable(x):
    import numpy as np

    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


# ----------------------------------------------------------------------------- driver


def _short(t: str) -> str:
    return t.split("/")[-1]


def _run_jobs(jobs: list[dict], args, desc: str, total: int) -> list[dict]:
    """Run ``jobs`` (skipping those already stored, unless --fresh) in a process pool,
    with one progress bar over their episodes. -> their stored outputs, in job order."""
    import multiprocessing as mp

    from tqdm.auto import tqdm

    from rip_core.bench.executors import ProcessExecutor

    done, todo = {}, []
    for j in jobs:
        p = Path(j["path"])
        if p.is_file() and not args.fresh:
            try:
                stored = json.loads(p.read_text())
                if {k: v for k, v in stored["job"].items() if k != "path"} == {k: v for k, v in j.items() if k != "path"}:
                    done[j["name"]] = stored
                    continue
            except (ValueError, KeyError):
                pass
        todo.append(j)
    if done:
        print(f"{desc}: {len(done)} of {len(jobs)} jobs already done in {args.out / 'jobs'} (resuming; --fresh to redo)", file=sys.stderr)
    if todo:
        mgr = mp.get_context("spawn").Manager()
        q = mgr.Queue()
        bar = tqdm(total=total, initial=sum(_episodes(done[n]) for n in done), desc=desc, unit="ep", disable=args.quiet, dynamic_ncols=True, file=sys.stderr)
        stop = threading.Event()

        def drain():
            while not stop.is_set():
                try:
                    bar.update(q.get(timeout=0.5))
                except Exception:  # noqa: BLE001 - queue.Empty, or the manager going away
                    pass

        th = threading.Thread(target=drain, daemon=True)
        th.start()
        try:
            for out in ProcessExecutor(args.workers).run(run_job, [dict(j, queue=q) for j in todo]):
                done[out["job"]["name"]] = out
                bar.set_postfix_str(f"{out['job']['name']} {out['seconds']:.0f} s")
        finally:
            stop.set()
            th.join()
            bar.close()
            mgr.shutdown()
    return [done[j["name"]] for j in jobs]


def _episodes(stored: dict) -> int:
    r = stored["result"]
    if stored["job"]["kind"] == "cal":
        return 1
    return len(r["adaptation"]) + len(r["evaluation"])


def calibrate(args, common: dict) -> dict:
    import subprocess

    from rip_core.bench import adaptation as X

    tasks = [t.strip() for t in args.cal_tasks.split(",") if t.strip()]
    overlap = {_short(t).removesuffix("-v0") for t in tasks} & {_short(t).removesuffix("-v0") for t in args.tasks.split(",")}
    if overlap:
        print(f"warning: calibration and adaptation tasks overlap: {', '.join(sorted(overlap))}", file=sys.stderr)
    jobs = []
    for t in tasks:
        for s in X.seeds(X.CALIBRATION_SEED_BASE, args.seed, args.cal_episodes):
            jobs.append(dict(common, kind="cal", name=f"cal-{_short(t)}-{s}", task=t, episode_seed=s, max_seconds=args.cal_max_seconds, path=str(args.out / "jobs" / f"cal-{_short(t)}-{s}.json")))
    t0 = time.time()
    outs = _run_jobs(jobs, args, "calibration episodes", len(jobs))
    scores = {"episodes": [o["result"] for o in outs], "town_val_u": None, "agent": args.agent, "planner": args.planner, "model": "shipped", "seed": args.seed}
    sf = args.out / "calibration_scores.json"
    sf.write_text(json.dumps(scores, default=_jsonable))
    r = subprocess.run([sys.executable, "-m", "rip_core.cli", "calibrate", "--scores", str(sf), "--method", "miss", "--miss-rate", str(args.miss_rate), "--json"], capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"rip calibrate failed: {r.stderr.strip()}")
    cal = json.loads(r.stdout)
    infr = [{"task": e["task"], "seed": e["seed"], **i} for e in scores["episodes"] for i in e["infractions"]]
    cal.update(
        tasks=tasks,
        episodes_per_task=args.cal_episodes,
        max_seconds=args.cal_max_seconds,
        seeds=X.seeds(X.CALIBRATION_SEED_BASE, args.seed, args.cal_episodes),
        infraction_list=infr,
        successes={_short(e["task"]) + f"/{e['seed']}": bool(e["summary"]["success"]) for e in scores["episodes"]},
        command=f"rip calibrate --tasks {','.join(tasks)} --method miss --miss-rate {args.miss_rate} --episodes {args.cal_episodes} --max-seconds {args.cal_max_seconds:g} --seed {args.seed} --save-scores {sf.name}",
        recompute=f"rip calibrate --scores {sf.name} --method miss --miss-rate {args.miss_rate}",
        seconds_wall=round(time.time() - t0, 1),
        seconds_cpu=round(sum(o["seconds"] for o in outs), 1),
    )
    (args.out / "calibration.json").write_text(json.dumps(cal, indent=1, default=_jsonable))
    return cal


def adapt(args, common: dict, tau: float) -> tuple[list[dict], list[dict]]:
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    pos = [n for n in args.demos_list if n > 0]
    base = dict(common, tau=tau, label_rule=args.label_rule, ft_steps=args.ft_steps, adapt_episodes=args.adapt_episodes, max_seconds=args.max_seconds, town_demos=None)
    jobs, total = [], 0
    if 0 in args.demos_list:  # n = 0: the shipped model, shared by every schedule (and Town by every task)
        for t in tasks:
            jobs.append(dict(base, kind="base", name=f"base-{_short(t)}", task=t, demos=[0], trials=args.trials, town_trials=0, update="at-n", path=str(args.out / "jobs" / f"base-{_short(t)}.json")))
            total += args.trials
        if args.town_trials:
            jobs.append(dict(base, kind="base", name="base-Town-v0", task="Town-v0", demos=[0], trials=args.town_trials, town_trials=0, update="at-n", path=str(args.out / "jobs" / "base-Town-v0.json")))
            total += args.town_trials
    if pos:
        for t in tasks:
            for m in args.modes_list:
                jobs.append(dict(base, kind="adapt", name=f"adapt-{_short(t)}-{m}", task=t, demos=pos, trials=args.trials, town_trials=args.town_trials, update=m, town_demos=args.town_demos_list, path=str(args.out / "jobs" / f"adapt-{_short(t)}-{m}.json")))
                town_n = len(pos) if args.town_demos_list is None else len([n for n in pos if n in args.town_demos_list])
                total += 3 + len(pos) * args.trials + town_n * args.town_trials  # ~3 adaptation episodes
    # the longest jobs first, so the two workers finish together
    jobs.sort(key=lambda j: (j["kind"] != "adapt", j["name"]))
    outs = _run_jobs(jobs, args, "adaptation episodes", total)
    return jobs, outs


def assemble(args, outs: list[dict]) -> dict:
    """Rows per (task, schedule, n, evaluated task); n = 0 rows come from the base jobs
    (the same shipped model for every schedule)."""
    base = {o["job"]["task"]: o["result"]["rows"][0] for o in outs if o["job"]["kind"] == "base"}
    rows, results = [], {}
    for o in outs:
        if o["job"]["kind"] != "adapt":
            continue
        t, m = o["job"]["task"], o["job"]["update"]
        results[f"{_short(t)}/{m}"] = {k: o["result"][k] for k in ("summary", "versions", "adaptation")}
        if 0 in args.demos_list:
            for ev in (t, "Town-v0"):
                b = base.get(ev) or base.get(_short(ev))
                if b is not None:
                    rows.append(dict(b, task=t, eval_task=ev, update=m))
        rows.extend(o["result"]["rows"])
    return {"rows": rows, "results": results}


def paired(args, rows: list[dict]) -> list[dict]:
    from rip_core.bench.adaptation import paired_update_difference

    out = []
    if "query" in args.modes_list and "episode" in args.modes_list:
        out += paired_update_difference([r for r in rows if r["update"] == "query" and r["demos"] > 0], [r for r in rows if r["update"] == "episode" and r["demos"] > 0])
    # the adaptation score itself, paired on the same seeds: point n minus n = 0, per schedule
    for m in args.modes_list:
        zero = [dict(r, update=f"{m}, n=0", demos=n) for r in rows if r["update"] == m and r["demos"] == 0 for n in args.demos_list if n > 0]
        out += paired_update_difference([dict(r, update=m) for r in rows if r["update"] == m and r["demos"] > 0], zero)
    return out


def pct(v) -> str:
    return "-" if v is None else f"{100 * v:.0f} %"


def write_summary(args, cal: dict | None, tau: float, asm: dict, pairs: list[dict], timings: dict) -> str:
    rows = asm["rows"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    L = []
    if cal:
        L += ["## Calibration", "", f"`{cal['command']}` (then `{cal['recompute']}`)", "",
              f"tau = **{tau:.4g}**: {cal['infractions']} infractions in {cal['episodes']} episodes, miss rate {pct(cal['miss_rate'])} (target {pct(args.miss_rate)}); query rate {pct(cal['query_rate_validation_episodes'])} of the validation decisions, {pct(cal['query_rate_town_episodes'])} of the Town ones. Wall time {cal['seconds_wall']:.0f} s.", ""]
    L += ["## Curves", "", "Success over the held-out trials (bootstrap s.e.); `buffer` = demonstrations the evaluated version was trained on (v = model version).", ""]
    L += ["| task | schedule | n | buffer (v) | task success | task query rate | Town success | Town query rate |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for t in tasks:
        for m in args.modes_list:
            for n in args.demos_list:
                rt = next((r for r in rows if r["task"] == t and r["update"] == m and r["demos"] == n and r["eval_task"] == t), None)
                rw = next((r for r in rows if r["task"] == t and r["update"] == m and r["demos"] == n and r["eval_task"] == "Town-v0"), None)
                if rt is None:
                    continue
                if not rt.get("reached"):
                    L.append(f"| {_short(t)} | {m} | {n} | not reached ({rt['demos_collected']}) | | | | |")
                    continue
                town = f"{rw['success_rate']:.2f} +- {rw['success_se']:.2f} ({rw['trials']})" if rw and rw.get("reached") else "-"
                townq = pct(rw["query_rate"]) if rw and rw.get("reached") else "-"
                L.append(f"| {_short(t)} | {m} | {n} | {rt['buffer_size']} (v{rt['model_version']}) | {rt['success_rate']:.2f} +- {rt['success_se']:.2f} ({rt['trials']}) | {pct(rt['query_rate'])} | {town} | {townq} |")
    L += ["", "Adaptation (per schedule): queries, demonstrations, updates, episodes, intervention rate while adapting.", "", "| task | schedule | queries | demonstrations | updates (buffer sizes) | episodes | intervention rate |", "|---|---|---:|---:|---|---:|---:|"]
    for k, r in asm["results"].items():
        s = r["summary"]
        L.append(f"| {k.split('/')[0]} | {k.split('/')[1]} | {s['queries']} | {s['demos_collected']} | {s['updates']} ({', '.join(str(v['buffer_size']) for v in r['versions'])}) | {s['adapt_episodes']} | {pct(s['intervention_rate'])} |")
    if pairs:
        L += ["", "## Paired differences (same held-out seeds)", "", "d = success(A) - success(B) per seed; mean +- s.e. over the seeds; signs: A better / B better / ties.", "", "| task | evaluated on | n | A | B | buffer A / B | success A / B | d +- s.e. | signs |", "|---|---|---:|---|---|---:|---:|---:|---|"]
        for p in pairs:
            L.append(f"| {_short(p['task'])} | {_short(p['eval_task'])} | {p['demos']} | {p['a']} | {p['b']} | {p['buffer_size_a']} / {p['buffer_size_b']} | {p['success_a']:.2f} / {p['success_b']:.2f} | {p['diff']:+.2f} +- {p['diff_se']:.2f} | {p['a_better']} / {p['b_better']} / {p['ties']} |")
    # the issue's figure
    nmax = max(args.demos_list)
    L += ["", f"## Against the figure: success rises from 0 to {nmax} demonstrations on >= 3 of 4 families; Town stays >= 90 %", ""]
    for m in args.modes_list:
        rises, town_min, fams = 0, 1.0, []
        for t in tasks:
            r0 = next((r for r in rows if r["task"] == t and r["update"] == m and r["demos"] == 0 and r["eval_task"] == t and r.get("reached")), None)
            r1 = next((r for r in rows if r["task"] == t and r["update"] == m and r["demos"] == nmax and r["eval_task"] == t and r.get("reached")), None)
            if r0 is None or r1 is None:
                fams.append(f"{_short(t)} not reached")
                continue
            up = r1["success_rate"] > r0["success_rate"]
            rises += up
            pr = next((p for p in pairs if p["task"] == t and p["eval_task"] == t and p["demos"] == nmax and p["a"] == m and p["b"].endswith("n=0")), None)
            sig = f", paired {pr['diff']:+.2f} +- {pr['diff_se']:.2f}" if pr else ""
            fams.append(f"{_short(t)} {r0['success_rate']:.2f} -> {r1['success_rate']:.2f}{sig}")
            for r in rows:
                if r["task"] == t and r["update"] == m and r["eval_task"] == "Town-v0" and r.get("reached"):
                    town_min = min(town_min, r["success_rate"])
        held = rises >= 3 and town_min >= 0.9
        L.append(f"- per {m}: rises on {rises} of {len(tasks)} ({'; '.join(fams)}); lowest Town success {town_min:.2f}. **{'Holds' if held else 'Fails'}**.")
    L += ["", "## Run time", "", f"Wall {timings['wall_s'] / 60:.1f} min with {args.workers} worker processes (1 torch thread each); CPU time in jobs {timings['job_cpu_s'] / 60:.1f} min; {timings['episodes']} episodes, {timings['job_cpu_s'] / max(timings['episodes'], 1):.1f} s each on average.", ""]
    return "\n".join(L)


def main(argv=None) -> int:
    args = parse(argv)
    os.chdir(ROOT)
    t0 = time.time()
    (args.out / "jobs").mkdir(parents=True, exist_ok=True)
    from rip_core.cli.adarip import ensure_town_pool

    ensure_town_pool("data/town", quiet=args.quiet)  # the replay pool, once, before the workers
    common = dict(root=str(ROOT), agent=args.agent, planner=args.planner, seed=args.seed)
    cal = None
    if args.tau is None:
        cal = calibrate(args, common)
        tau = float(cal["tau"])
        print(f"tau = {tau:.4g} (miss rate {pct(cal['miss_rate'])} of {cal['infractions']} infractions; query rate {pct(cal['query_rate_validation_episodes'])} of validation decisions, {pct(cal['query_rate_town_episodes'])} on Town)", file=sys.stderr)
    else:
        tau = float(args.tau)
    t1 = time.time()
    jobs, outs = adapt(args, common, tau)
    asm = assemble(args, outs)
    rows = asm["rows"]
    pairs = paired(args, rows)
    from rip_core.bench.adaptation import plot_adaptation
    from rip_core.cli.adarip import ADAPT_FIELDS

    timings = {
        "wall_s": round(time.time() - t0, 1),
        "calibration_wall_s": round(t1 - t0, 1),
        "adaptation_wall_s": round(time.time() - t1, 1),
        "job_cpu_s": round(sum(o["seconds"] for o in outs) + (cal["seconds_cpu"] if cal else 0), 1),
        "episodes": sum(_episodes(o) for o in outs) + (cal["episodes"] if cal else 0),
        "workers": args.workers,
        "jobs": {o["job"]["name"]: {"seconds": o["seconds"], "episodes": _episodes(o)} for o in outs},
        "note": "a resumed run counts the stored jobs' seconds as they were measured",
    }
    meta = {"argv": sys.argv[1:], "tau": tau, "calibration": cal, "label_rule": args.label_rule, "modes": args.modes_list, "trials": args.trials, "town_trials": args.town_trials, "town_demos": args.town_demos_list, "max_seconds": args.max_seconds, "agent": args.agent, "planner": args.planner, "seed": args.seed, "timings": timings}
    (args.out / "adaptation.json").write_text(json.dumps({"meta": meta, "rows": rows, "results": asm["results"], "paired": pairs}, indent=1, default=_jsonable))
    with open(args.out / "adaptation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=ADAPT_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})
    pf = ["task", "eval_task", "demos", "a", "b", "buffer_size_a", "buffer_size_b", "success_a", "success_b", "pairs", "diff", "diff_se", "a_better", "b_better", "ties"]
    with open(args.out / "paired.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=pf, extrasaction="ignore")
        w.writeheader()
        for p in pairs:
            w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in p.items()})
    (args.out / "paired.json").write_text(json.dumps(pairs, indent=1, default=_jsonable))
    (args.out / "timings.json").write_text(json.dumps(timings, indent=1))
    plot_adaptation(rows, args.out / "adaptation.png", title=f"AdaRIP ({args.agent}, {args.planner}), tau={tau:.4g} (calibrated on {args.cal_tasks if cal else 'given'}), labels {args.label_rule}; {args.trials} task / {args.town_trials} Town trials; solid: task, dashed: Town")
    cmds = []
    if cal:
        cmds.append(cal["command"])
    tl = ",".join(t.strip() for t in args.tasks.split(",") if t.strip())
    for m in args.modes_list:
        cmds.append(f"rip adapt --task {tl} --demos {args.demos} --trials {args.trials} --town-trials {args.town_trials} --tau {tau!r} --update {m} --label-rule {args.label_rule} --adapt-episodes {args.adapt_episodes} --ft-steps {args.ft_steps} --seed {args.seed}" + (f" --max-seconds {args.max_seconds:g}" if args.max_seconds else "") + (f" --town-demos {args.town_demos}" if args.town_demos else "") + f" --out out/adapt-{m}")
    (args.out / "commands.txt").write_text("# the same numbers, one process each (this script runs their episodes in parallel jobs)\n" + "\n".join(cmds) + "\n")
    md = write_summary(args, cal, tau, asm, pairs, timings)
    (args.out / "summary.md").write_text(md + "\n")
    print(md)
    print(f"\nwrote {args.out} in {timings['wall_s'] / 60:.1f} min", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
