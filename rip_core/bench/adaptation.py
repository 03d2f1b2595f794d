"""AdaRIP's experiments (``rip adapt``, ``rip calibrate``): validation scores, replay
data, the adaptation score of a task and its plot. The algorithm is ``rip_core.adarip``;
this is the harness that measures it (moved out of ``adarip.py`` section 6)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..adarip import AdaRIPAgent, AdaRIPConfig, AdaRIPError, AutopilotExpert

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
    shard by shard (the whole Town set as float32 rasters would be ~850 MB)."""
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


@dataclass
class AdaptExperiment:
    """``rip adapt``: the adaptation score of one task (Sec. 6).

    A *demonstration* is one labelled expert sample (x, y): a decision step at which AdaRIP
    queried the autopilot (u(y*) > tau) and the autopilot drove, with y its driven 4 s
    future. AdaRIP (query "autopilot", hand-back hysteresis) drives adaptation episodes
    (seeds ``ADAPT_SEED_BASE`` block) collecting demonstrations; when the buffer first
    holds n of them (n in ``demos``), the ensemble is updated on the first n (online: each
    update starts from the previous one) and that version is evaluated: RIP alone (no
    queries) drives ``trials`` held-out episodes of the task and of Town (seeds
    ``EVAL_SEED_BASE`` block, the same seeds for every n). n = 0 is the model as loaded.
    If the adaptation episodes run out before n demonstrations, that n is reported as
    not reached (the row carries the count it had).
    """

    task: str
    demos: tuple[int, ...] = (0, 5, 10, 20, 50)
    trials: int = 10
    town_trials: int | None = None  # None: = trials; 0: no Town evaluation
    adapt_episodes: int = 20  # at most this many adaptation episodes
    max_seconds: float | None = None  # cap on simulated seconds per episode (a capped episode that has not arrived fails)
    seed: int = 0

    def __post_init__(self) -> None:
        d = sorted(set(int(x) for x in self.demos))
        if not d or d[0] < 0:
            raise AdaRIPError(f"demos must be counts >= 0, got {self.demos}")
        self.demos = tuple(d)
        if self.trials < 1 or self.adapt_episodes < 0:
            raise AdaRIPError("trials must be >= 1 and adapt_episodes >= 0")
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise AdaRIPError(f"max_seconds must be > 0, got {self.max_seconds}")


def run_adaptation(exp: AdaptExperiment, make_rip, config: AdaRIPConfig, replay=None, progress=None, base_cache: dict | None = None) -> dict[str, Any]:
    """Run one ``AdaptExperiment``. ``make_rip()`` -> a fresh ``RIPAgent`` (the base model);
    ``progress(n_episodes)`` is called after each episode. ``base_cache``: a dict shared by
    the experiments of one run, so the unadapted model's (n = 0) Town trials are driven
    once, not once per task. Returns ``{"rows": [...], "adaptation": [...],
    "evaluation": [...], "summary": {...}}``: one row per (n, evaluated task)."""
    import torch

    from .metrics import bootstrap_se
    from ..loop.episode import Episode
    from ..world.control import Tracker

    tick = progress or (lambda k=1: None)
    cfg = AdaRIPConfig(**{**config.to_dict(), "update": "manual"})
    agent = AdaRIPAgent(make_rip(), AutopilotExpert(), cfg, replay=replay)
    snapshots: dict[int, tuple[Any, int, dict]] = {}  # n -> (model, version, adaptation state)
    targets = [n for n in exp.demos]
    if targets and targets[0] == 0:
        snapshots[0] = (agent.rip.model, 0, {"buffer_size": 0, "adapt_episodes": 0})
        targets = targets[1:]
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
            while targets and len(agent.buffer) >= targets[0]:
                n = targets.pop(0)
                v = agent.update(n)
                snapshots[n] = (agent.rip.model, v, {"buffer_size": n, "adapt_episodes": i + 1, "update": agent.versions[-1]})
        agent.end_episode()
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
    evaluations = []
    rows = []
    town_trials = exp.trials if exp.town_trials is None else exp.town_trials
    eval_sets = [(exp.task, exp.trials)] + ([("Town-v0", town_trials)] if town_trials and exp.task.split("/")[-1] != "Town-v0" else [])
    for n in exp.demos:
        if n not in snapshots:
            for task, _ in eval_sets:
                rows.append({"task": exp.task, "eval_task": task, "demos": n, "reached": False, "demos_collected": len(agent.buffer)})
            continue
        model, version, st = snapshots[n]
        rip = make_rip()
        rip.model = model
        for task, trials in eval_sets:
            res = []
            key = (task, trials, exp.seed, exp.max_seconds)
            if version == 0 and base_cache is not None and key in base_cache:
                res = [dict(r) for r in base_cache[key]]
                tick(len(res))
            for s in seeds(EVAL_SEED_BASE, exp.seed, trials) if not res else ():
                with torch.no_grad():
                    out = drive_scores(rip, task, s, exp.max_seconds)
                u = np.asarray(out["u"])
                res.append({"task": task, "seed": s, "demos": n, "model_version": version, "success": bool(out["summary"]["success"]), "infractions": out["summary"]["infractions"], "progress": out["summary"]["progress"], "duration_s": out["summary"]["duration_s"], "query_rate": float(np.mean(u > cfg.tau)) if u.size else float("nan"), "u_median": float(np.median(u)) if u.size else float("nan")})
                tick(1)
            if version == 0 and base_cache is not None:
                base_cache[key] = [dict(r) for r in res]
            evaluations.extend(res)
            succ = np.array([r["success"] for r in res], dtype=float)
            rows.append(
                {
                    "task": exp.task,
                    "eval_task": task,
                    "demos": n,
                    "reached": True,
                    "model_version": version,
                    "adapt_episodes": st["adapt_episodes"],
                    "trials": len(res),
                    "success_rate": float(succ.mean()),
                    "success_se": bootstrap_se(succ, seed=exp.seed),
                    "infractions_mean": float(np.mean([r["infractions"] for r in res])),
                    "progress_mean": float(np.mean([r["progress"] for r in res])),
                    "query_rate": float(np.nanmean([r["query_rate"] for r in res])),
                    "u_median": float(np.nanmedian([r["u_median"] for r in res])),
                }
            )
    total_steps = sum(a["steps"] for a in adapt_log)
    summary = {
        "adapt_episodes": len(adapt_log),
        "demos_collected": len(agent.buffer),
        "queries": agent.counters["queries"],
        "intervention_rate": sum(a["expert_steps"] for a in adapt_log) / max(total_steps, 1),
        "updates": agent.counters["updates"],
        "update_seconds": [v.get("seconds") for v in agent.versions[1:]],
    }
    return {"rows": rows, "adaptation": adapt_log, "evaluation": evaluations, "summary": summary}


def plot_adaptation(rows: list[dict], path, title: str = "") -> None:
    """Success rate vs online expert demonstrations, one panel per task (Figure
    adaptation-scores): the task (solid, bootstrap s.e. bars) and Town (dashed: the cost
    in distribution)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.6 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for ev, style, colour in ((task, "-o", "tab:red"), ("Town-v0", "--s", "tab:blue")):
            rr = [r for r in rows if r["task"] == task and r["eval_task"] == ev and r.get("reached")]
            if not rr:
                continue
            x = [r["demos"] for r in rr]
            ax.errorbar(x, [r["success_rate"] for r in rr], yerr=[r["success_se"] for r in rr], fmt=style, color=colour, capsize=3, label=ev.split("/")[-1])
        ax.set_title(task.split("/")[-1])
        ax.set_xlabel("online expert demonstrations")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    axes[0][0].set_ylabel("success rate")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
