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

The work is split into jobs run by ``--workers`` processes with one torch thread each: one
calibration episode; one task's adaptation under one schedule (its model versions saved);
one version's held-out trials on one task. Task after task, its adaptations and the
scores that decide the figure (n = 0 and the largest n, on the task and on Town) run
first; the intermediate points of every task after them. Every finished job is stored
under --work, so an interrupted run resumes where it stopped (``--fresh`` starts over), and
``--stop-at HH:MM`` starts no job after that time and writes what is done. Every number
comes from the library functions ``rip calibrate`` / ``rip adapt`` use, with the same
seeds; the equivalent commands are written to OUT/commands.txt.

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
ADAPT_TASKS = "Roundabouts1-v0,AbnormalTurns1-v0,BusyTown1-v0,Hills1-v0"  # odd indices, one per OOD family (jobs run in this order)
SMALL = dict(cal_method="quantile", cal_tasks="Town-v0,Roundabouts2-v0", cal_episodes=1, cal_max_seconds=15.0, tasks="Roundabouts1-v0", demos="0,3,6", trials=2, town_trials=1, max_seconds=12.0, ft_steps=5, adapt_episodes=2)


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="adaptation_curves.py", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter, epilog="Outputs in --out: calibration.json, calibration_scores.json, adaptation.csv/.json/.png, paired.csv/.json, timings.json, summary.md, commands.txt.")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default benchmarks/adaptation/curves; with --small out/adaptation-curves-small)")
    p.add_argument("--small", action="store_true", help="a tiny run to check the pipeline (1 task, 2 trials, short episodes); its numbers mean nothing")
    p.add_argument("--workers", type=int, default=2, help="parallel processes, one torch thread each (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the planner, the updates and the episode seed blocks (default %(default)s)")
    p.add_argument("--cal-tasks", default=CAL_TASKS, help="calibration tasks (default: even-indexed, %(default)s)")
    p.add_argument("--cal-episodes", type=int, default=2, help="calibration episodes per task, seeds 900000 + 1000 * seed + i (default %(default)s)")
    p.add_argument("--cal-max-seconds", type=float, default=60.0, help="cap on simulated seconds per calibration episode (default %(default)s)")
    p.add_argument("--miss-rate", type=float, default=0.1, help="target miss rate of tau (default %(default)s)")
    p.add_argument("--cal-method", default="miss", choices=("miss", "quantile"), help="miss: the largest tau missing at most --miss-rate of the calibration episodes' infractions; quantile: the 95 %% quantile of u on their Town decisions (--small: a few short episodes may have no infraction) (default %(default)s)")
    p.add_argument("--tau", type=float, default=None, help="skip the calibration and use this tau")
    p.add_argument("--tasks", default=ADAPT_TASKS, help="adaptation tasks (default: odd-indexed, %(default)s)")
    p.add_argument("--demos", default="0,10,20,50", help="numbers of online demonstrations (default %(default)s)")
    p.add_argument("--trials", type=int, default=10, help="held-out task episodes per point (default %(default)s)")
    p.add_argument("--town-trials", type=int, default=10, help="held-out Town episodes per point (default %(default)s)")
    p.add_argument("--town-demos", default=None, help="the n > 0 at which Town is evaluated (default: every n; e.g. 50 to save time)")
    p.add_argument("--modes", default="query,episode", help="update schedules, comma-separated, of query/episode/at-n (default %(default)s)")
    p.add_argument("--label-rule", default="expert", choices=("expert", "driven"), help="default %(default)s")
    p.add_argument("--max-seconds", type=float, default=None, help="cap on simulated seconds of adaptation and evaluation episodes (default: none, the task's own time limit)")
    p.add_argument("--adapt-episodes", type=int, default=40, help="at most this many adaptation episodes per task and schedule (default %(default)s; adaptation stops once the buffer holds the largest n)")
    p.add_argument("--min-query-s", type=float, default=4.0, help="a query lasts at least this long (simulated s). The default, the 4 s label horizon, makes every query yield at least one expert-labelled demonstration unless the episode ends first; with 0 the expert hands back as soon as u has been below tau/2 for 1 s, and on BusyTown1 49 queries gave no demonstration at all (default %(default)s)")
    p.add_argument("--ft-steps", type=int, default=60, help="fine-tune steps per update (default %(default)s)")
    p.add_argument("--agent", default="rip-wcm")
    p.add_argument("--planner", default="gradient")
    p.add_argument("--work", default=None, metavar="DIR", help="finished jobs and adapted models, for resuming (default out/adaptation-curves-work[-small])")
    p.add_argument("--fresh", action="store_true", help="redo the jobs stored in --work (default: resume)")
    p.add_argument("--stop-at", default=None, metavar="HH:MM", help="start no job after this UTC time; then write the tables of what is done (the rest says 'not driven')")
    p.add_argument("--assemble-only", action="store_true", help="run nothing: write the tables from the jobs stored in --work")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    if a.small:
        for k, v in SMALL.items():
            if getattr(a, k) == p.get_default(k):
                setattr(a, k, v)
    a.out = Path(a.out or ("out/adaptation-curves-small" if a.small else "benchmarks/adaptation/curves")).resolve()
    a.work = Path(a.work or ("out/adaptation-curves-work-small" if a.small else "out/adaptation-curves-work")).resolve()
    if a.stop_at is not None:
        try:
            h, m = (int(x) for x in a.stop_at.split(":"))
            assert 0 <= h < 24 and 0 <= m < 60
        except (ValueError, AssertionError):
            p.error(f"--stop-at: expected HH:MM (UTC), got {a.stop_at!r}")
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

_CACHE: dict = {}


def _loaded(job: dict):
    """The worker's shipped model and agent spec (loaded once per process)."""
    from rip_core.agents import AgentSpec
    from rip_core.learn.checkpoint import default_checkpoint, load_model

    key = (job["agent"], job["planner"], job["seed"])
    if key not in _CACHE:
        path = default_checkpoint("ensemble")
        _CACHE[key] = (load_model(path), AgentSpec(job["agent"], checkpoint=str(path), planner=job["planner"], planner_kwargs={}, seed=job["seed"]))
    return _CACHE[key]


def run_job(job: dict) -> dict:
    """One job in a worker; its output is also written to job['path'] (for resuming).

    cal:   one calibration episode (``drive_scores``: u per decision, infractions)
    adapt: ``adapt_online`` of one task and schedule; each version a point needs is saved
           (state dict) for the eval jobs
    eval:  ``evaluate_model`` of one version (or the shipped model) on one task's trials
    """
    import copy

    import torch

    from rip_core.adarip import AdaRIPConfig
    from rip_core.agents import load_agent
    from rip_core.bench import adaptation

    os.chdir(job["root"])
    torch.set_num_threads(1)
    q = job.pop("queue", None)
    tick = (lambda k=1: q.put(k)) if q is not None else None
    t0 = time.time()
    loaded, spec = _loaded(job)
    make_rip = lambda: load_agent(spec, loaded)  # noqa: E731
    if job["kind"] == "cal":
        with torch.no_grad():
            result = adaptation.drive_scores(make_rip(), job["task"], job["episode_seed"], job["max_seconds"])
        if tick:
            tick(1)
    elif job["kind"] == "adapt":
        cfg = AdaRIPConfig(tau=job["tau"], query="autopilot", update="manual", label_rule=job["label_rule"], steps=job["ft_steps"], seed=job["seed"], min_query_s=job.get("min_query_s", 0.0))
        if "replay" not in _CACHE:
            _CACHE["replay"] = adaptation.load_replay("data/town", cfg.replay_pool, seed=job["seed"])
        exp = adaptation.AdaptExperiment(task=job["task"], demos=tuple(job["demos"]), trials=1, adapt_episodes=job["adapt_episodes"], max_seconds=job["max_seconds"], seed=job["seed"], update=job["update"])
        ad = adaptation.adapt_online(exp, make_rip, cfg, replay=_CACHE["replay"], progress=tick)
        points = {}
        for n, (model, version, st) in ad["points"].items():
            f = Path(job["model_dir"]) / f"{_short(job['task'])}-{job['update']}-v{version}.pt"
            if not f.is_file():
                torch.save(model.state_dict(), f)
            points[str(n)] = {"version": version, "buffer_size": st["buffer_size"], "adapt_episodes": st["adapt_episodes"], "model_file": str(f)}
        result = {"points": points, "adaptation": ad["adaptation"], "versions": ad["versions"], "summary": ad["summary"]}
    else:
        model = loaded.model
        if job["model_file"]:
            model = copy.deepcopy(loaded.model)
            model.load_state_dict(torch.load(job["model_file"], weights_only=True))
            model.eval()
        result = adaptation.evaluate_model(make_rip, model, job["task"], job["episode_seeds"], job["max_seconds"], job["tau"], job["version"], job["buffer_size"], progress=tick)
    out = {"job": job, "result": result, "seconds": round(time.time() - t0, 1), "pid": os.getpid()}
    tmp = Path(job["path"] + ".tmp")
    tmp.write_text(json.dumps(out, default=_jsonable))
    tmp.replace(job["path"])
    return out


def _jsonable(x):
    """The JSON fallback of ``rip adapt``'s files (one rule for both)."""
    from rip_core.cli.adarip import json_default

    return json_default(x)


# ----------------------------------------------------------------------------- driver


def _short(t: str) -> str:
    return t.split("/")[-1]


def _episodes(stored: dict) -> int:
    k = stored["job"]["kind"]
    r = stored["result"]
    return 1 if k == "cal" else len(r["adaptation"]) if k == "adapt" else len(r)


def _est(job: dict) -> int:
    """Episodes a job will drive (for the progress bar; adaptation: a guess of 4)."""
    return 1 if job["kind"] == "cal" else 4 if job["kind"] == "adapt" else len(job["episode_seeds"])


def _stored(job: dict, args) -> dict | None:
    p = Path(job["path"])
    if args.fresh or not p.is_file():
        return None
    try:
        out = json.loads(p.read_text())
    except ValueError:
        return None
    skip = ("path", "priority", "order")  # where a job stands in the queue is not what it computes
    same = {k: v for k, v in out.get("job", {}).items() if k not in skip} == {k: v for k, v in job.items() if k not in skip}
    return out if same else None


def _deadline(args) -> float | None:
    if not args.stop_at:
        return None
    import datetime as dt

    h, m = (int(x) for x in args.stop_at.split(":"))
    now = dt.datetime.now(dt.timezone.utc)
    t = now.replace(hour=h, minute=m, second=0, microsecond=0)
    return t.timestamp() if t > now else (t + dt.timedelta(days=1)).timestamp()


def schedule(jobs: list[dict], args, desc: str, expand=None) -> dict[str, dict]:
    """Run ``jobs`` on ``args.workers`` processes, lowest ``priority`` first; a finished
    job may add jobs (``expand(job, out) -> [jobs]``: an adaptation's eval jobs). Jobs
    stored by an earlier run with the same spec are taken as done (resume). After
    ``--stop-at`` no job starts. -> {name: output} of every job done."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from tqdm.auto import tqdm

    from rip_core.bench.executors import init_worker

    expand = expand or (lambda j, o: [])
    pending = list(jobs)
    done: dict[str, dict] = {}
    skipped: list[str] = []
    bar = tqdm(total=sum(_est(j) for j in jobs), desc=desc, unit="ep", disable=args.quiet, dynamic_ncols=True, file=sys.stderr)
    resumed = 0

    def finish(job, out):
        done[job["name"]] = out
        new = expand(job, out)
        bar.total += sum(_est(j) for j in new) + _episodes(out) - _est(job)
        pending.extend(new)

    def take_stored():
        nonlocal resumed
        again = True
        while again:
            again = False
            for j in list(pending):
                out = _stored(j, args)
                if out is not None:
                    pending.remove(j)
                    resumed += 1
                    bar.update(_episodes(out))
                    finish(j, out)
                    again = True

    take_stored()
    if resumed:
        print(f"{desc}: {resumed} jobs already done in {args.work} (resumed; --fresh to redo them)", file=sys.stderr)
    stop = _deadline(args)
    if pending and not args.assemble_only:
        ctx = mp.get_context("spawn")
        mgr = ctx.Manager()
        q = mgr.Queue()
        alive = threading.Event()
        alive.set()

        def drain():
            while alive.is_set():
                try:
                    bar.update(q.get(timeout=0.5))
                except Exception:  # noqa: BLE001 - queue.Empty, or the manager going away
                    pass

        th = threading.Thread(target=drain, daemon=True)
        th.start()
        running = {}
        try:
            with ProcessPoolExecutor(max_workers=args.workers, mp_context=ctx, initializer=init_worker) as pool:
                while pending or running:
                    while pending and len(running) < args.workers and (stop is None or time.time() < stop):
                        pending.sort(key=lambda j: (j["priority"], j["order"]))
                        j = pending.pop(0)
                        running[pool.submit(run_job, dict(j, queue=q))] = j
                    if not running:
                        break
                    fin, _ = wait(list(running), return_when=FIRST_COMPLETED)
                    for f in fin:
                        j = running.pop(f)
                        out = f.result()
                        bar.set_postfix_str(f"{j['name']} {out['seconds']:.0f} s", refresh=False)
                        finish(j, out)
        finally:
            alive.clear()
            th.join()
            mgr.shutdown()
    skipped = [j["name"] for j in pending]
    bar.close()
    if skipped:
        why = "--assemble-only" if args.assemble_only else f"--stop-at {args.stop_at}"
        print(f"{desc}: {len(skipped)} jobs not run ({why}): {', '.join(skipped)}", file=sys.stderr)
    return done


def calibrate(args, common: dict) -> dict:
    import subprocess

    from rip_core.bench import adaptation

    tasks = [t.strip() for t in args.cal_tasks.split(",") if t.strip()]
    overlap = {_short(t) for t in tasks} & {_short(t) for t in args.tasks.split(",")}
    if overlap:
        print(f"warning: calibration and adaptation tasks overlap: {', '.join(sorted(overlap))}", file=sys.stderr)
    jobs = []
    for t in tasks:
        for s in adaptation.seeds(adaptation.CALIBRATION_SEED_BASE, args.seed, args.cal_episodes):
            jobs.append(dict(common, kind="cal", name=f"cal-{_short(t)}-{s}", priority=0, order=len(jobs), task=t, episode_seed=s, max_seconds=args.cal_max_seconds, path=str(args.work / f"cal-{_short(t)}-{s}.json")))
    t0 = time.time()
    done = schedule(jobs, args, "calibration episodes")
    if len(done) < len(jobs):
        raise SystemExit(f"the calibration is incomplete ({len(done)} of {len(jobs)} episodes stored): run it to the end, or pass --tau")
    outs = [done[j["name"]] for j in jobs]
    scores = {"episodes": [o["result"] for o in outs], "town_val_u": None, "agent": args.agent, "planner": args.planner, "model": "shipped", "seed": args.seed}
    sf = args.out / "calibration_scores.json"
    sf.write_text(json.dumps(scores, default=_jsonable))
    rule = ["--method", "miss", "--miss-rate", str(args.miss_rate)] if args.cal_method == "miss" else ["--method", "quantile", "--id-source", "episodes"]
    r = subprocess.run([sys.executable, "-m", "rip_core.cli", "calibrate", "--scores", str(sf), *rule, "--json"], capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise SystemExit(f"rip calibrate failed: {r.stderr.strip()}")
    cal = json.loads(r.stdout)
    cal.update(
        tasks=tasks,
        episodes_per_task=args.cal_episodes,
        max_seconds=args.cal_max_seconds,
        seeds=adaptation.seeds(adaptation.CALIBRATION_SEED_BASE, args.seed, args.cal_episodes),
        infraction_list=[{"task": e["task"], "seed": e["seed"], **i} for e in scores["episodes"] for i in e["infractions"]],
        successes={f"{_short(e['task'])}/{e['seed']}": bool(e["summary"]["success"]) for e in scores["episodes"]},
        command=f"rip calibrate --tasks {','.join(tasks)} {' '.join(rule)} --episodes {args.cal_episodes} --max-seconds {args.cal_max_seconds:g} --seed {args.seed} --save-scores {sf.name}",
        recompute=f"rip calibrate --scores {sf.name} {' '.join(rule)}",
        seconds_wall=round(time.time() - t0, 1),
        seconds_cpu=round(sum(o["seconds"] for o in outs), 1),
    )
    (args.out / "calibration.json").write_text(json.dumps(cal, indent=1, default=_jsonable))
    return cal


def adapt(args, common: dict, tau: float) -> dict[str, dict]:
    """Adaptation jobs (one per task and schedule) and eval jobs (the shipped model's
    n = 0 trials at once; each adapted version's when its adaptation job is done), by
    priority: the n = 0 and n = max points (the figure's claim) before the others."""
    from rip_core.bench import adaptation

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    pos = [n for n in args.demos_list if n > 0]
    nmax = max(args.demos_list)
    base = dict(common, tau=tau, max_seconds=args.max_seconds)
    jobs: list[dict] = []
    task_seeds = adaptation.seeds(adaptation.EVAL_SEED_BASE, args.seed, args.trials)
    town_seeds = adaptation.seeds(adaptation.EVAL_SEED_BASE, args.seed, args.town_trials)

    def ev(task, eval_task, mode, version, buffer_size, model_file, n):
        # task by task: its adaptations, its n = 0 and n = max trials (and Town's), so a run
        # stopped early has whole families; the intermediate n of every task after them
        is_town = _short(eval_task) == "Town-v0" and _short(task) != "Town-v0"
        i = tasks.index(task)
        if version == 0:
            pri = 15 if is_town else 10 * i + 1
        elif n == nmax:
            pri = 10 * i + 2 + is_town
        else:
            pri = 100 * (1 + is_town) + 10 * i
        name = f"eval-{_short(eval_task)}-base" if version == 0 else f"eval-{_short(eval_task)}-by-{_short(task)}-{mode}-v{version}"
        return dict(base, kind="eval", name=name, priority=pri, order=-n if version else 0, task=eval_task, episode_seeds=town_seeds if is_town else task_seeds, version=version, buffer_size=buffer_size, model_file=model_file, path=str(args.work / f"{name}.json"))

    if 0 in args.demos_list:
        for t in tasks:
            jobs.append(ev(t, t, "-", 0, 0, None, 0))
        if args.town_trials:
            jobs.append(ev(tasks[0], "Town-v0", "-", 0, 0, None, 0))
    if pos:
        for i, t in enumerate(tasks):
            for m in args.modes_list:
                jobs.append(dict(base, kind="adapt", name=f"adapt-{_short(t)}-{m}", priority=10 * i, order=len(jobs), task=t, update=m, demos=pos, label_rule=args.label_rule, ft_steps=args.ft_steps, adapt_episodes=args.adapt_episodes, **({"min_query_s": args.min_query_s} if args.min_query_s else {}), model_dir=str(args.work / "models"), path=str(args.work / f"adapt-{_short(t)}-{m}.json")))

    def expand(job, out):
        if job["kind"] != "adapt":
            return []
        new, seen = [], set()
        for n in sorted((int(k) for k in out["result"]["points"]), reverse=True):
            p = out["result"]["points"][str(n)]
            for et in [job["task"]] + (["Town-v0"] if args.town_trials and (args.town_demos_list is None or n in args.town_demos_list) else []):
                if (p["version"], et) not in seen:
                    seen.add((p["version"], et))
                    new.append(ev(job["task"], et, job["update"], p["version"], p["buffer_size"], p["model_file"], n))
        return new

    return schedule(jobs, args, "adaptation episodes", expand)


def assemble(args, done: dict[str, dict]) -> dict:
    """Rows per (task, schedule, n, evaluated task) from the stored jobs; n = 0 rows are
    the shipped model's (the same for every schedule). A point whose version was made but
    not driven (the run stopped) is a row with ``evaluated`` False."""
    from types import SimpleNamespace

    from rip_core.bench.adaptation import score_row

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    pos = [n for n in args.demos_list if n > 0]
    rows, results = [], {}

    def evrow(task, mode, eval_task, n, name, state):
        out = done.get(name)
        if out is None:
            return {"task": task, "eval_task": eval_task, "update": mode, "demos": n, "reached": True, "evaluated": False, "model_version": state["version"], "buffer_size": state["buffer_size"]}
        exp = SimpleNamespace(task=task, update=mode, seed=args.seed)
        return dict(score_row(exp, eval_task, n, state["version"], state, out["result"]), evaluated=True)

    for t in tasks:
        for m in args.modes_list:
            if 0 in args.demos_list:
                for et in [t] + (["Town-v0"] if args.town_trials else []):
                    rows.append(evrow(t, m, et, 0, f"eval-{_short(et)}-base", {"version": 0, "buffer_size": 0, "adapt_episodes": 0}))
            a = done.get(f"adapt-{_short(t)}-{m}")
            if a is None:
                for n in pos:
                    rows.append({"task": t, "eval_task": t, "update": m, "demos": n, "reached": False, "evaluated": False, "demos_collected": None, "note": "adaptation not run"})
                continue
            r = a["result"]
            results[f"{_short(t)}/{m}"] = {k: r[k] for k in ("summary", "versions", "adaptation")}
            for n in pos:
                p = r["points"].get(str(n))
                if p is None:
                    rows.append({"task": t, "eval_task": t, "update": m, "demos": n, "reached": False, "evaluated": False, "demos_collected": r["summary"]["demos_collected"]})
                    continue
                for et in [t] + (["Town-v0"] if args.town_trials and (args.town_demos_list is None or n in args.town_demos_list) else []):
                    rows.append(evrow(t, m, et, n, f"eval-{_short(et)}-by-{_short(t)}-{m}-v{p['version']}", p))
    return {"rows": rows, "results": results}


def paired(args, rows: list[dict]) -> list[dict]:
    """Per-query minus per-episode at each n > 0, and each schedule's point n minus n = 0,
    on the held-out seeds both drove."""
    from rip_core.bench.adaptation import paired_update_difference

    ok = [r for r in rows if r.get("evaluated")]
    out = []
    if "query" in args.modes_list and "episode" in args.modes_list:
        out += paired_update_difference([r for r in ok if r["update"] == "query" and r["demos"] > 0], [r for r in ok if r["update"] == "episode" and r["demos"] > 0])
    for m in args.modes_list:
        zero = [dict(r, update=f"{m}, n=0", demos=n) for r in ok if r["update"] == m and r["demos"] == 0 for n in args.demos_list if n > 0]
        out += paired_update_difference([r for r in ok if r["update"] == m and r["demos"] > 0], zero)
    return out


def pct(v) -> str:
    return "-" if v is None or v != v else f"{100 * v:.0f} %"


def _cell(r) -> str:
    if r is None:
        return "-"
    if not r.get("reached"):
        return f"not reached ({r.get('demos_collected')} demos)" if r.get("demos_collected") is not None else "not run"
    if not r.get("evaluated", True):
        return "not driven (time)"
    return f"{r['success_rate']:.2f} +- {r['success_se']:.2f}"


def write_summary(args, cal: dict | None, tau: float, asm: dict, pairs: list[dict], timings: dict) -> str:
    rows = asm["rows"]
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    nmax = max(args.demos_list)

    def find(t, m, n, et):
        return next((r for r in rows if r["task"] == t and r["update"] == m and r["demos"] == n and r["eval_task"] == et), None)

    L = []
    if cal:
        L += ["## Calibration", "", f"`{cal['command']}` (then `{cal['recompute']}`)", "",
              f"tau = **{tau:.4g}**: {cal['infractions']} infractions in {cal['episodes']} episodes, miss rate {pct(cal['miss_rate'])} (target {pct(args.miss_rate)}); query rate {pct(cal['query_rate_validation_episodes'])} of the validation decisions, {pct(cal['query_rate_town_episodes'])} of the Town ones. Wall time {cal['seconds_wall']:.0f} s" + (" (an earlier invocation, stored in calibration.json; this one took tau from --tau)." if cal.get("reused") else "."), ""]
    L += ["## Curves", "", f"Design: labels `{args.label_rule}`, every query lasts >= {args.min_query_s:g} s, at most {args.adapt_episodes} adaptation episodes per task and schedule, {args.ft_steps} fine-tune steps per update.", "", f"Success over {args.trials} held-out task trials and {args.town_trials} Town trials (bootstrap s.e.); `buffer (v)`: demonstrations the evaluated model version v was trained on; a point n whose buffer never reached n is left out.", ""]
    L += ["| task | schedule | n | buffer (v) | task success | task query rate | Town success | Town query rate |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for t in tasks:
        for m in args.modes_list:
            for n in args.demos_list:
                rt, rw = find(t, m, n, t), find(t, m, n, "Town-v0")
                if rt is None:
                    continue
                bv = f"{rt['buffer_size']} (v{rt['model_version']})" if rt.get("reached") else "-"
                tq = pct(rt.get("query_rate")) if rt.get("evaluated") else "-"
                wq = pct(rw.get("query_rate")) if rw and rw.get("evaluated") else "-"
                L.append(f"| {_short(t)} | {m} | {n} | {bv} | {_cell(rt)} | {tq} | {_cell(rw)} | {wq} |")
    L += ["", "Adaptation: queries, demonstrations, updates (the buffer size of each version), adaptation episodes, share of control steps the expert drove.", "", "| task | schedule | queries | demonstrations | updates (buffer sizes) | episodes | intervention rate |", "|---|---|---:|---:|---|---:|---:|"]
    for k, r in asm["results"].items():
        s = r["summary"]
        L.append(f"| {k.split('/')[0]} | {k.split('/')[1]} | {s['queries']} | {s['demos_collected']} | {s['updates']} ({', '.join(str(v['buffer_size']) for v in r['versions'])}) | {s['adapt_episodes']} | {pct(s['intervention_rate'])} |")
    if pairs:
        L += ["", "## Paired differences (same held-out seeds)", "", "d = success(A) - success(B) per seed; mean +- s.e. over the seeds (sample std / sqrt(pairs)); signs: A better / B better / ties.", "", "| task | evaluated on | n | A | B | buffer A / B | success A / B | d +- s.e. | signs |", "|---|---|---:|---|---|---:|---:|---:|---|"]
        for p in pairs:
            L.append(f"| {_short(p['task'])} | {_short(p['eval_task'])} | {p['demos']} | {p['a']} | {p['b']} | {p['buffer_size_a']} / {p['buffer_size_b']} | {p['success_a']:.2f} / {p['success_b']:.2f} | {p['diff']:+.2f} +- {p['diff_se']:.2f} | {p['a_better']} / {p['b_better']} / {p['ties']} |")
    L += ["", f"## Against the figure: success rises from 0 to {nmax} demonstrations on >= 3 of 4 families; Town stays >= 90 %", ""]
    for m in args.modes_list:
        rises, fams, towns = 0, [], []
        for t in tasks:
            r0, r1 = find(t, m, 0, t), find(t, m, nmax, t)
            if not (r0 and r1 and r0.get("evaluated") and r1.get("evaluated")):
                fams.append(f"{_short(t)}: no n={nmax} score ({_cell(r1)})")
                continue
            rises += r1["success_rate"] > r0["success_rate"]
            pr = next((p for p in pairs if p["task"] == t and p["eval_task"] == t and p["demos"] == nmax and p["a"] == m and p["b"].endswith("n=0")), None)
            sig = f" (paired {pr['diff']:+.2f} +- {pr['diff_se']:.2f})" if pr else ""
            fams.append(f"{_short(t)} {r0['success_rate']:.2f} -> {r1['success_rate']:.2f}{sig}")
            towns += [r["success_rate"] for r in rows if r["task"] == t and r["update"] == m and r["eval_task"] == "Town-v0" and r.get("evaluated")]
        town_min = min(towns) if towns else None
        scored = sum("no n=" not in f for f in fams)
        need = min(3, len(tasks))
        if (town_min is not None and town_min < 0.9) or rises + (len(tasks) - scored) < need:
            verdict = "Fails"
        elif scored < len(tasks) or town_min is None:
            verdict = f"Not decided: {scored} of {len(tasks)} families scored{'' if town_min is not None else ', no Town score'}"
        else:
            verdict = "Holds" if rises >= need else "Fails"
        L.append(f"- per {m}: success rises on {rises} of {scored} scored families ({'; '.join(fams)}); lowest Town success {'-' if town_min is None else f'{town_min:.2f}'}. **{verdict}**.")
    L += ["", "## Run time", "", f"Wall {timings['wall_s'] / 60:.1f} min with {args.workers} worker processes (1 torch thread each; calibration {timings['calibration_wall_s'] / 60:.1f} min); {timings['job_s'] / 60:.1f} min summed over the jobs; {timings['episodes']} episodes.", ""]
    return "\n".join(L)


def main(argv=None) -> int:
    args = parse(argv)
    os.chdir(ROOT)
    t0 = time.time()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.work / "models").mkdir(parents=True, exist_ok=True)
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
        stored = args.out / "calibration.json"  # a stored calibration of this very tau: report it (not rerun)
        if stored.exists():
            try:
                prev = json.loads(stored.read_text())
            except ValueError:
                prev = None
            if prev and prev.get("tau") == tau:
                cal = dict(prev, reused=True)
    t1 = time.time()
    done = adapt(args, common, tau)
    asm = assemble(args, done)
    rows = asm["rows"]
    pairs = paired(args, rows)
    from rip_core.bench.adaptation import plot_adaptation
    from rip_core.cli.adarip import ADAPT_FIELDS

    timings = {
        "wall_s": round(time.time() - t0, 1),
        "calibration_wall_s": round(t1 - t0, 1),
        "adaptation_wall_s": round(time.time() - t1, 1),
        "job_s": round(sum(o["seconds"] for o in done.values()) + (cal["seconds_cpu"] if cal and not cal.get("reused") else 0), 1),
        "episodes": sum(_episodes(o) for o in done.values()) + (cal["episodes"] if cal and not cal.get("reused") else 0),
        "workers": args.workers,
        "jobs": {k: {"seconds": o["seconds"], "episodes": _episodes(o)} for k, o in done.items()},
        "note": "wall time of this invocation; a resumed run counts the stored jobs' seconds as measured then",
    }
    meta = {"argv": sys.argv[1:], "tau": tau, "calibration": cal, "label_rule": args.label_rule, "min_query_s": args.min_query_s, "adapt_episodes": args.adapt_episodes, "modes": args.modes_list, "demos": args.demos_list, "trials": args.trials, "town_trials": args.town_trials, "town_demos": args.town_demos_list, "max_seconds": args.max_seconds, "agent": args.agent, "planner": args.planner, "seed": args.seed, "timings": timings}
    (args.out / "adaptation.json").write_text(json.dumps({"meta": meta, "rows": rows, "results": asm["results"], "paired": pairs}, indent=1, default=_jsonable))
    with open(args.out / "adaptation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(ADAPT_FIELDS) + ["evaluated"], extrasaction="ignore")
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
    if any(r.get("evaluated") for r in rows):
        plot_adaptation([r for r in rows if r.get("evaluated")], args.out / "adaptation.png", title=f"AdaRIP ({args.agent}, {args.planner}), tau={tau:.4g}, labels {args.label_rule}, queries >= {args.min_query_s:g} s; {args.trials} task / {args.town_trials} Town trials per point; solid: task, dashed: Town")
    cmds = []
    if cal:
        cmds.append(cal["command"])
    tl = ",".join(t.strip() for t in args.tasks.split(",") if t.strip())
    for m in args.modes_list:
        cmds.append(f"rip adapt --task {tl} --demos {args.demos} --trials {args.trials} --town-trials {args.town_trials} --tau {tau!r} --update {m} --label-rule {args.label_rule} --adapt-episodes {args.adapt_episodes} --min-query-s {args.min_query_s:g} --ft-steps {args.ft_steps} --seed {args.seed}" + (f" --max-seconds {args.max_seconds:g}" if args.max_seconds else "") + (f" --town-demos {args.town_demos}" if args.town_demos else "") + f" --out out/adapt-{m}")
    (args.out / "commands.txt").write_text("# the same numbers, one process each (benchmarks/adaptation_curves.py runs these episodes as parallel jobs)\n" + "\n".join(cmds) + "\n")
    md = write_summary(args, cal, tau, asm, pairs, timings)
    (args.out / "summary.md").write_text(md + "\n")
    print(md)
    print(f"\nwrote {args.out} in {timings['wall_s'] / 60:.1f} min", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
