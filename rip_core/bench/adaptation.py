"""AdaRIP's experiments (``rip adapt``, ``rip calibrate``): validation scores, replay
data, the adaptation score of a task and its plot. The algorithm is ``rip_core.adarip``;
this is the harness that measures it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..adarip import AdaRIPAgent, AdaRIPConfig, AdaRIPError, AutopilotExpert
from ..names import ADAPT_UPDATE_MODES

#: Seed blocks (disjoint from `rip collect`'s ``seed * 100003 + i`` for the shipped data):
#: calibration episodes, adaptation episodes and held-out evaluation trials.
CALIBRATION_SEED_BASE = 900_000
ADAPT_SEED_BASE = 700_000
EVAL_SEED_BASE = 800_000


def seeds(base: int, seed: int, n: int) -> list[int]:
    """``n`` episode seeds of a block: ``base + 1000 * seed + i``."""
    return [int(base) + 1000 * int(seed) + i for i in range(int(n))]


def drive_scores(agent, task: str, seed: int, max_seconds: float | None = None, tracker=None) -> dict[str, Any]:
    """Drive one closed-loop episode with a planner agent; return its per-decision u(y*) and
    infractions: ``{"task", "seed", "t" [D], "u" [D], "infractions": [{"t", "kind"}], "summary"}``."""
    from ..loop.episode import Episode
    from ..world.control import Tracker

    ep = Episode(task, agent, seed=seed, tracker=tracker or Tracker())
    max_steps = None if max_seconds is None else int(round(max_seconds * ep.world.config.sim_hz))
    summary = ep.run(max_steps=max_steps)
    t, u, inf = [], [], []
    for r in ep.records:
        if r.decision and r.u is not None:
            t.append(round(r.t - 1.0 / ep.world.config.sim_hz, 6))  # the decision's time (before its step)
            u.append(r.u)
        for k in r.infractions:
            inf.append({"t": round(r.t, 6), "kind": k})
    return {"task": ep.world.task.short_id, "seed": int(seed), "t": t, "u": u, "infractions": inf, "summary": summary}


def chosen_plan_u(agent, demos, scenes: int | None = None, seed: int = 0, progress: bool = False) -> np.ndarray:
    """u(y*) of the agent's chosen plans on recorded scenes (offline, no simulator):
    a seeded subset of ``scenes`` observations of ``demos`` -> ``[S]``."""
    from tqdm.auto import tqdm

    n = len(demos.y)
    idx = np.arange(n)
    if scenes is not None and scenes < n:
        idx = np.sort(np.random.default_rng([int(seed), 4242]).choice(n, size=int(scenes), replace=False))
    agent.reset()
    out = []
    for i in tqdm(idx, desc="u of chosen plans", unit="scene", disable=not progress, dynamic_ncols=True):
        out.append(float(agent.plan(demos.observation(int(i))).u))
    return np.array(out, dtype=np.float64)


def load_replay(data_dir, n: int, seed: int = 0, split: str = "train"):
    """A seeded random subset of about ``n`` demonstrations of ``data_dir``'s split, read
    shard by shard (the whole Town set as float32 rasters would be ~1.06 GB)."""
    from ..learn.data import Demonstrations, iter_shards, load_meta

    meta = load_meta(data_dir)
    n_shards = max(1, len(meta["shards"][split]))
    per = -(-int(n) // n_shards)
    rng = np.random.default_rng([int(seed), 2718])
    parts = []
    for sh in iter_shards(data_dir, split):
        d = sh.demos
        k = min(per, len(d))
        if k:
            parts.append(d.subset(np.sort(rng.choice(len(d), size=k, replace=False))))
    if not parts:
        raise AdaRIPError(f"{data_dir}: no {split} demonstrations to replay")
    from dataclasses import fields as dc_fields

    kw = {f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in dc_fields(Demonstrations) if f.name != "purpose"}
    out = Demonstrations(**kw, purpose=parts[0].purpose)
    return out.subset(slice(0, int(n))) if len(out) > n else out


#: when the agent fine-tunes while adapting (``AdaptExperiment.update``, one of ``ADAPT_UPDATE_MODES``):
#:   "query"   after every query, once its labels are in (Algorithm 2; ``AdaRIPConfig.update="query"``)
#:   "episode" at the end of every adaptation episode with new demonstrations
#:   "at-n"    exactly when the buffer first holds n (n in ``demos``), on the first n


@dataclass
class AdaptExperiment:
    """``rip adapt``: the adaptation score of one task (Sec. 6).

    A *demonstration* is one labelled expert sample (x, y): a decision step at which AdaRIP
    queried the autopilot (u(y*) > tau) and the autopilot drove, with y its driven 4 s
    future (with ``label_rule="expert"``, only decisions whose whole 4 s the autopilot
    drove). AdaRIP (query "autopilot", hand-back hysteresis) drives adaptation episodes
    (seeds ``ADAPT_SEED_BASE`` block) collecting demonstrations and updating the ensemble
    online (each update starts from the previous version) on its ``update`` schedule:

    * ``"at-n"``: when the buffer first holds n (n in ``demos``), update on the first n;
      the point n is that version (trained on exactly n).
    * ``"query"`` / ``"episode"``: the agent updates on its own schedule (after every
      query, Algorithm 2; or at every episode's end) on its whole buffer; the point n is
      the FIRST version trained on a buffer of >= n demonstrations (its actual size is the
      row's ``buffer_size``; several n may share one version, it is then driven once).

    Each point's version, driving alone (no queries), is scored on ``trials`` held-out
    episodes of the task and ``town_trials`` of Town (seeds ``EVAL_SEED_BASE`` block, the
    same seeds for every n and every update mode: scores are paired). n = 0 is the model
    as loaded. If the adaptation episodes run out before a version reaches n, that n is
    reported as not reached (the row carries the count it had).
    """

    task: str
    demos: tuple[int, ...] = (0, 5, 10, 20, 50)
    trials: int = 10
    town_trials: int | None = None  # None: = trials; 0: no Town evaluation
    adapt_episodes: int = 20  # at most this many adaptation episodes
    max_seconds: float | None = None  # cap on simulated seconds per episode (a capped episode that has not arrived fails)
    seed: int = 0
    update: str = "query"  # one of ADAPT_UPDATE_MODES
    town_demos: tuple[int, ...] | None = None  # the n whose version Town evaluates (None: every n)

    def __post_init__(self) -> None:
        if self.update not in ADAPT_UPDATE_MODES:
            raise AdaRIPError(f"update must be one of {', '.join(ADAPT_UPDATE_MODES)}; got {self.update!r}")
        d = sorted(set(int(x) for x in self.demos))
        if not d or d[0] < 0:
            raise AdaRIPError(f"demos must be counts >= 0, got {self.demos}")
        self.demos = tuple(d)
        if self.trials < 1 or self.adapt_episodes < 0:
            raise AdaRIPError("trials must be >= 1 and adapt_episodes >= 0")
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise AdaRIPError(f"max_seconds must be > 0, got {self.max_seconds}")


def adapt_online(exp: AdaptExperiment, make_rip, config: AdaRIPConfig, replay=None, progress=None) -> dict[str, Any]:
    """The adaptation half of ``run_adaptation``: AdaRIP drives adaptation episodes,
    updating on ``exp.update``'s schedule, until every n of ``exp.demos`` has its version.
    -> ``{"points": {n: (model, version, state)}, "adaptation": [...], "versions": [...],
    "summary": {...}}`` (``state``: buffer size, adaptation episodes, update info)."""
    tick = progress or (lambda k=1: None)
    from ..loop.episode import Episode
    from ..world.control import Tracker

    at_n = exp.update == "at-n"
    cfg = AdaRIPConfig(**{**config.to_dict(), "update": "manual" if at_n else exp.update})
    agent = AdaRIPAgent(make_rip(), AutopilotExpert(), cfg, replay=replay)
    snapshots: dict[int, tuple[Any, int, dict]] = {}  # n -> (model, version, adaptation state)
    targets = [n for n in exp.demos]
    if targets and targets[0] == 0:
        snapshots[0] = (agent.rip.model, 0, {"buffer_size": 0, "adapt_episodes": 0})
        targets = targets[1:]
    schedule: list[dict[str, Any]] = []  # one entry per model version made while adapting
    seen = [0]

    def new_versions(i: int, step: int | None) -> None:
        """After a step / an episode's end: log a version the agent made (query/episode
        modes: at most one per call) and give it every target n its buffer reaches."""
        if agent.model_version == seen[0]:
            return
        if agent.model_version != seen[0] + 1:
            raise AdaRIPError(f"the agent made {agent.model_version - seen[0]} model versions in one step; expected at most one")
        seen[0] = agent.model_version
        info = agent.versions[-1]
        bs = int(info["buffer_size"])
        schedule.append({"version": agent.model_version, "buffer_size": bs, "adapt_episode": i, "step": step, "seconds": info.get("seconds")})
        while targets and bs >= targets[0]:
            snapshots[targets.pop(0)] = (agent.rip.model, agent.model_version, {"buffer_size": bs, "adapt_episodes": i + 1, "update": info})

    adapt_log = []
    for i, s in enumerate(seeds(ADAPT_SEED_BASE, exp.seed, exp.adapt_episodes)):
        if not targets:
            break
        ep = Episode(exp.task, agent, seed=s, tracker=Tracker())
        max_steps = None if exp.max_seconds is None else int(round(exp.max_seconds * ep.world.config.sim_hz))
        c0 = dict(agent.counters)
        steps = 0
        while not ep.done and (max_steps is None or steps < max_steps) and targets:
            ep.step()
            steps += 1
            while at_n and targets and len(agent.buffer) >= targets[0]:
                agent.update(targets[0])  # on the first n: the version's buffer_size is n, so new_versions gives it point n
                new_versions(i, steps - 1)
            new_versions(i, steps - 1)  # query mode: a version the agent made at this step
        if not targets:
            agent.cfg.update = "manual"  # every point has its model: no further fine-tune at the episode's end
        agent.end_episode()
        new_versions(i, None)  # episode mode: the version made at the episode's end (None)
        c = agent.counters
        d_steps = c["steps"] - c0["steps"]
        adapt_log.append(
            {
                "seed": s,
                "steps": d_steps,
                "queries": c["queries"] - c0["queries"],
                "expert_steps": c["expert_steps"] - c0["expert_steps"],
                "intervention_rate": (c["expert_steps"] - c0["expert_steps"]) / max(d_steps, 1),
                "labels": c["labels"] - c0["labels"],
                "buffer_size": len(agent.buffer),
                "model_version_end": agent.model_version,
                "summary": ep.summary(),
            }
        )
        tick(1)
    total_steps = sum(a["steps"] for a in adapt_log)
    summary = {
        "update": exp.update,
        "label_rule": cfg.label_rule,
        "adapt_episodes": len(adapt_log),
        "demos_collected": len(agent.buffer),
        "queries": agent.counters["queries"],
        "intervention_rate": sum(a["expert_steps"] for a in adapt_log) / max(total_steps, 1),
        "updates": agent.counters["updates"],
        "update_seconds": [v.get("seconds") for v in agent.versions[1:]],
    }
    return {"points": snapshots, "adaptation": adapt_log, "versions": schedule, "summary": summary}


def evaluate_model(make_rip, model, task: str, episode_seeds, max_seconds: float | None, tau: float, version: int = 0, buffer_size: int = 0, progress=None) -> list[dict[str, Any]]:
    """RIP with ``model``, driving alone (no queries), on held-out episodes of ``task``:
    one dict per seed (success, infractions, progress, duration, query rate = share of
    its decisions with u > ``tau``, median u)."""
    import torch

    tick = progress or (lambda k=1: None)
    rip = make_rip()
    rip.model = model
    res = []
    for s in episode_seeds:
        with torch.no_grad():
            out = drive_scores(rip, task, s, max_seconds)
        u = np.asarray(out["u"])
        res.append({"task": task, "seed": int(s), "model_version": int(version), "buffer_size": int(buffer_size), "success": bool(out["summary"]["success"]), "infractions": out["summary"]["infractions"], "progress": out["summary"]["progress"], "duration_s": out["summary"]["duration_s"], "query_rate": float(np.mean(u > tau)) if u.size else float("nan"), "u_median": float(np.median(u)) if u.size else float("nan")})
        tick(1)
    return res


def eval_sets(exp: AdaptExperiment, n: int) -> list[tuple[str, int]]:
    """(task, trials) evaluated at point n: the task, and Town unless skipped."""
    town_trials = exp.trials if exp.town_trials is None else exp.town_trials
    out = [(exp.task, exp.trials)]
    if town_trials and exp.task.split("/")[-1] != "Town-v0" and (exp.town_demos is None or n in exp.town_demos):
        out.append(("Town-v0", town_trials))
    return out


def run_adaptation(exp: AdaptExperiment, make_rip, config: AdaRIPConfig, replay=None, progress=None, base_cache: dict | None = None) -> dict[str, Any]:
    """Run one ``AdaptExperiment`` (``adapt_online``, then ``evaluate_model`` per point).
    ``make_rip()`` -> a fresh ``RIPAgent`` (the base model); ``progress(n_episodes)`` is
    called after each episode. ``base_cache``: a dict shared by the experiments of one
    run, so the unadapted model's (n = 0) Town trials are driven once, not once per task.
    ``config.update`` is overridden by ``exp.update``. Returns ``{"rows": [...],
    "adaptation": [...], "versions": [...], "evaluation": [...], "summary": {...}}``: one
    row per (n, evaluated task); ``versions`` is the update schedule (version, buffer
    size, adaptation episode and step it was made at; step None = at the episode's end)."""
    tick = progress or (lambda k=1: None)
    ad = adapt_online(exp, make_rip, config, replay=replay, progress=tick)
    snapshots = ad["points"]
    evaluations = []
    rows = []
    driven: dict[tuple[int, str], list[dict]] = {}  # (version, task) -> its trials (several n may share a version)
    for n in exp.demos:
        if n not in snapshots:
            for task, _ in eval_sets(exp, n):
                rows.append({"task": exp.task, "eval_task": task, "update": exp.update, "demos": n, "reached": False, "demos_collected": ad["summary"]["demos_collected"]})
            continue
        model, version, st = snapshots[n]
        for task, trials in eval_sets(exp, n):
            key = (task, trials, exp.seed, exp.max_seconds)
            if (version, task) in driven:
                res = driven[(version, task)]
            else:
                if version == 0 and base_cache is not None and key in base_cache:
                    res = [dict(r) for r in base_cache[key]]
                    tick(len(res))
                else:
                    res = evaluate_model(make_rip, model, task, seeds(EVAL_SEED_BASE, exp.seed, trials), exp.max_seconds, config.tau, version, st["buffer_size"], progress=tick)
                    if version == 0 and base_cache is not None:
                        base_cache[key] = [dict(r) for r in res]
                driven[(version, task)] = res
                evaluations.extend(res)
            rows.append(score_row(exp, task, n, version, st, res))
    return {"rows": rows, "adaptation": ad["adaptation"], "versions": ad["versions"], "evaluation": evaluations, "summary": ad["summary"]}


def score_row(exp: AdaptExperiment, task: str, n: int, version: int, state: dict, res: list[dict]) -> dict[str, Any]:
    """One point of a curve: the success of one model version on one task's trials
    (``seed_success``: per held-out seed, in seed order, for paired comparisons)."""
    from .stats import bootstrap_se

    succ = np.array([r["success"] for r in res], dtype=float)
    return {
        "task": exp.task,
        "eval_task": task,
        "update": exp.update,
        "demos": n,
        "reached": True,
        "model_version": version,
        "buffer_size": int(state["buffer_size"]),
        "adapt_episodes": state["adapt_episodes"],
        "trials": len(res),
        "success_rate": float(succ.mean()),
        "success_se": bootstrap_se(succ, seed=exp.seed),
        "infractions_mean": float(np.mean([r["infractions"] for r in res])),
        "progress_mean": float(np.mean([r["progress"] for r in res])),
        "query_rate": float(np.nanmean([r["query_rate"] for r in res])),
        "u_median": float(np.nanmedian([r["u_median"] for r in res])),
        "seeds": [int(r["seed"]) for r in res],
        "seed_success": [int(bool(r["success"])) for r in res],
    }


def paired_update_difference(rows_a: list[dict], rows_b: list[dict]) -> list[dict[str, Any]]:
    """Paired difference of success, schedule A minus schedule B (e.g. per-query minus
    per-episode), per (task, evaluated task, n) reached by both: over the held-out seeds
    both drove, d_j = success_A(j) - success_B(j) in {-1, 0, 1}; mean, standard error
    (sample std of d / sqrt(m); 0 for m = 1), and the sign counts (A better, B better, tie)."""
    def key(r):
        return (r["task"], r["eval_task"], int(r["demos"]))

    b = {key(r): r for r in rows_b if r.get("reached")}
    out = []
    for ra in rows_a:
        rb = b.get(key(ra))
        if not ra.get("reached") or rb is None:
            continue
        sa = dict(zip(ra["seeds"], ra["seed_success"]))
        sb = dict(zip(rb["seeds"], rb["seed_success"]))
        common = [s for s in ra["seeds"] if s in sb]
        if not common:
            continue
        d = np.array([sa[s] - sb[s] for s in common], dtype=float)
        out.append(
            {
                "task": ra["task"],
                "eval_task": ra["eval_task"],
                "demos": int(ra["demos"]),
                "a": ra["update"],
                "b": rb["update"],
                "buffer_size_a": ra["buffer_size"],
                "buffer_size_b": rb["buffer_size"],
                "success_a": float(np.mean([sa[s] for s in common])),
                "success_b": float(np.mean([sb[s] for s in common])),
                "pairs": len(common),
                "diff": float(d.mean()),
                "diff_se": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0,
                "a_better": int((d > 0).sum()),
                "b_better": int((d < 0).sum()),
                "ties": int((d == 0).sum()),
            }
        )
    return out


#: line colours of the update schedules (the task solid, Town dashed in the same colour family)
_MODE_STYLE = {"query": ("tab:red", "tab:blue", "o"), "episode": ("tab:orange", "tab:cyan", "s"), "at-n": ("tab:purple", "tab:green", "^")}


def plot_adaptation(rows: list[dict], path, title: str = "") -> None:
    """Success rate vs online expert demonstrations, one panel per task (Figure
    adaptation-scores): the task (solid, bootstrap s.e. bars over the held-out trials)
    and Town (dashed: the cost in distribution), one line pair per update schedule. x is
    the number of demonstrations the evaluated version was trained on (``buffer_size``:
    n itself for "at-n", the first version's buffer >= n otherwise)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    modes = list(dict.fromkeys(r.get("update", "at-n") for r in rows))
    if not tasks:
        raise AdaRIPError("no scored points to plot")
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.8 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for mode in modes:
            c_task, c_town, marker = _MODE_STYLE.get(mode, ("tab:gray", "tab:gray", "x"))
            for ev, ls, colour in ((task, "-", c_task), ("Town-v0", "--", c_town)):
                rr = [r for r in rows if r["task"] == task and r["eval_task"] == ev and r.get("update", "at-n") == mode and r.get("reached")]
                pts = {}
                for r in rr:  # several n may share a version: one point per version
                    pts.setdefault(int(r.get("buffer_size", r["demos"])), r)
                if not pts:
                    continue
                x = sorted(pts)
                label = ev.split("/")[-1] + (f" ({mode})" if len(modes) > 1 else "")
                ax.errorbar(x, [pts[k]["success_rate"] for k in x], yerr=[pts[k]["success_se"] for k in x], fmt=marker, ls=ls, color=colour, capsize=3, label=label)
        ax.set_title(task.split("/")[-1])
        ax.set_xlabel("demonstrations trained on")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axes[0][0].set_ylabel("success rate")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
