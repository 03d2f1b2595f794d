"""AdaRIP curves: update schedules (per query = Algorithm 2, per episode,
at n), labels from expert-driven horizons only, the paired per-query vs per-episode
comparison, and the command-line refusals. Small versions of what
benchmarks/adaptation_curves.py publishes; real simulator, shipped ensemble, autopilot."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from rip_core.adarip import AdaRIPAgent, AdaRIPConfig, AdaRIPError, AutopilotExpert
from rip_core.bench import adaptation
from rip_core.names import ADAPT_UPDATE_MODES, LABEL_RULES

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def loaded():
    import torch

    torch.set_num_threads(1)
    from rip_core.learn.checkpoint import load_model

    return load_model()


def fast_rip(loaded, seed: int = 0):
    """rip-wcm with a small sample planner (4 samples per member): cheap decisions."""
    from rip_core.plan.agent import make_agent

    return lambda: make_agent("rip-wcm", loaded, seed=seed, planner="sample", samples_per_member=4)


def test_the_cli_modes_are_the_library_modes():
    assert AdaRIPConfig().label_rule == LABEL_RULES[0] == "expert"  # labels from expert-driven horizons by default
    for mode in ADAPT_UPDATE_MODES:  # every mode the CLI offers (rip_core.names) the library takes
        adaptation.AdaptExperiment(task="Hills1-v0", update=mode)
    with pytest.raises(AdaRIPError, match="update must be one of"):
        adaptation.AdaptExperiment(task="Hills1-v0", update="sometimes")


# ----------------------------------------------------------------------------- labels


def test_expert_label_rule_drops_horizons_that_rip_partly_drove(loaded, one_thread):
    """Same drive twice (the queries come from tau = 0 and hand-backs at fixed steps, so
    both agents drive identically): 'driven' labels every expert decision, 'expert' only
    those whose whole 4 s horizon the autopilot drove."""
    from rip_core.loop.episode import Episode
    from rip_core.world.control import Tracker

    buffers, episodes = {}, {}
    for rule in ("driven", "expert"):
        cfg = AdaRIPConfig(tau=0.0, tau_exit=0.0, query="autopilot", update="manual", label_rule=rule)
        agent = AdaRIPAgent(fast_rip(loaded)(), AutopilotExpert(), cfg)
        ep = Episode("Town-v0", agent, seed=2, tracker=Tracker())
        for i in range(70):  # 7 s; u > 0 = tau: every RIP decision queries at once
            if i == 46:  # hand back: RIP drives one decision (steps 46, 47), then asks again
                agent.hand_back()
            ep.step()
        buffers[rule] = [round(float(o.t), 3) for o, _ in agent.buffer]
        episodes[rule] = ep
    a, b = episodes["driven"], episodes["expert"]
    assert [r.driver for r in a.records] == [r.driver for r in b.records]
    rip_steps = [r.step for r in a.records if not r.expert]
    assert rip_steps, "the hand-backs let RIP drive some steps"
    H = 40  # 4 s at 10 Hz

    def t_of(step):
        return round(float(a.records[step].t) - 0.1, 3)  # the decision's time (before its step)

    labelled = [r.step for r in a.records if r.decision and r.expert and r.step + H <= len(a.records)]
    partly = [s for s in labelled if any(s <= k < s + H for k in rip_steps)]
    whole = [s for s in labelled if s not in partly]
    assert partly and whole
    assert sorted(buffers["driven"]) == sorted(t_of(s) for s in labelled)
    assert sorted(buffers["expert"]) == sorted(t_of(s) for s in whole)  # exactly the partly-RIP ones are dropped


def _queries(agent) -> list[tuple[float, float]]:
    """(start, end) of every query from the agent's decision log; end = the first RIP
    decision after it (None while it still runs)."""
    spans, cur = [], None
    for d in agent.decisions:
        if d["mode"] == "query" and cur is None:
            cur = [d["t"], None]
        elif d["mode"] == "rip" and cur is not None:
            cur[1] = d["t"]
            spans.append(tuple(cur))
            cur = None
    return spans + ([tuple(cur)] if cur else [])


def test_a_minimum_query_length_turns_every_query_into_a_demonstration(loaded, one_thread):
    """With the expert label rule, a query handed back within 4 s gives no demonstration
    (its decisions' horizons end in RIP's driving). min_query_s = 4 (the label horizon;
    ``rip adapt --min-query-s``, the curves script's default) keeps the expert on for at
    least that long, so every query that ends before the episode gives one or more."""
    from rip_core.loop.episode import Episode
    from rip_core.world.control import Tracker

    got = {}
    for mq in (0.0, 4.0):
        # tau = the median u of this planner on this drive: many queries, short ones
        cfg = AdaRIPConfig(tau=3.3, tau_exit=3.3, min_handback_s=0.2, min_query_s=mq, query="autopilot", update="manual", label_rule="expert")
        agent = AdaRIPAgent(fast_rip(loaded)(), AutopilotExpert(), cfg)
        ep = Episode("Roundabouts1-v0", agent, seed=5, tracker=Tracker())
        for _ in range(160):  # 16 s
            if ep.done:
                break
            ep.step()
        got[mq] = (_queries(agent), len(agent.buffer))
    short = [q for q in got[0.0][0] if q[1] is not None and q[1] - q[0] < 4.0 - 1e-6]
    assert short, f"the drive must have queries shorter than the horizon: {got[0.0][0]}"
    ended = [q for q in got[4.0][0] if q[1] is not None]
    assert ended and all(e - s >= 4.0 - 1e-6 for s, e in ended), got[4.0][0]
    assert got[4.0][1] >= len(ended) > 0  # at least one demonstration per finished query
    assert got[4.0][1] > got[0.0][1]


# ----------------------------------------------------------------------------- update schedules


def schedule_run(loaded, update: str, demos=(3, 8)):
    exp = adaptation.AdaptExperiment(task="Roundabouts1-v0", demos=demos, trials=1, town_trials=0, adapt_episodes=2, max_seconds=9.0, update=update)
    # tau = the median u of this planner on this drive (measured 3.3; quartiles 1.6, 7.7):
    # many short queries, each handed back after two decisions below tau
    cfg = AdaRIPConfig(tau=3.3, tau_exit=3.3, min_handback_s=0.2, query="autopilot", update="manual", label_rule="driven", steps=2, replay_ratio=0.0)
    return adaptation.run_adaptation(exp, fast_rip(loaded), cfg)


@pytest.fixture(scope="module")
def schedules(loaded):
    import torch

    torch.set_num_threads(1)
    return {m: schedule_run(loaded, m) for m in ADAPT_UPDATE_MODES}


def test_update_modes_give_different_version_schedules(schedules):
    at_n, per_q, per_ep = schedules["at-n"], schedules["query"], schedules["episode"]
    # at n: one update exactly when the buffer first holds n, on those n
    assert [v["buffer_size"] for v in at_n["versions"]] == [3, 8]
    assert [(r["demos"], r["buffer_size"], r["model_version"]) for r in at_n["rows"]] == [(3, 3, 1), (8, 8, 2)]
    # per episode: versions only at an episode's end (step None), on the whole buffer
    assert per_ep["versions"] and all(v["step"] is None for v in per_ep["versions"])
    assert [v["buffer_size"] for v in per_ep["versions"]] == sorted({a["buffer_size"] for a in per_ep["adaptation"]})[: len(per_ep["versions"])]
    # per query: updates inside the episode, after queries, more of them than per episode
    assert any(v["step"] is not None for v in per_q["versions"]) and len(per_q["versions"]) > len(per_ep["versions"])
    assert [v["version"] for v in per_q["versions"]] == list(range(1, len(per_q["versions"]) + 1))
    for res in (per_q, per_ep):
        sizes = [v["buffer_size"] for v in res["versions"]]
        assert sizes == sorted(sizes)
        for r in res["rows"]:
            if r["reached"]:  # point n = the FIRST version trained on >= n demonstrations
                first = next(v for v in res["versions"] if v["buffer_size"] >= r["demos"])
                assert (r["model_version"], r["buffer_size"]) == (first["version"], first["buffer_size"])
        # points sharing a version were driven once: one evaluation per (version, seed)
        assert len(res["evaluation"]) == len({r["model_version"] for r in res["rows"] if r["reached"]})
    # every schedule scores on the same held-out seed
    assert {r["seeds"][0] for s in schedules.values() for r in s["rows"] if r["reached"]} == {adaptation.EVAL_SEED_BASE}


def test_paired_difference_of_two_schedules_on_shared_seeds():
    def row(update, n, succ, seeds=(1, 2, 3, 4), version=1):
        return {"task": "T", "eval_task": "T", "update": update, "demos": n, "reached": True, "model_version": version, "buffer_size": n + 2, "seeds": list(seeds), "seed_success": list(succ)}

    q = [row("query", 10, [1, 1, 0, 1]), row("query", 20, [0, 0, 0, 0]), {"task": "T", "eval_task": "T", "update": "query", "demos": 50, "reached": False}]
    e = [row("episode", 10, [0, 1, 1, 0]), row("episode", 20, [0, 0, 0, 0], seeds=(9,)), row("episode", 50, [1, 1, 1, 1])]
    out = adaptation.paired_update_difference(q, e)
    assert len(out) == 1  # n = 20 shares no seed, n = 50 not reached by per-query
    d = out[0]
    assert (d["demos"], d["a"], d["b"], d["pairs"]) == (10, "query", "episode", 4)
    assert d["diff"] == pytest.approx(0.25) and (d["a_better"], d["b_better"], d["ties"]) == (2, 1, 1)
    assert d["diff_se"] == pytest.approx(np.std([1, 0, -1, 1], ddof=1) / 2)
    assert (d["success_a"], d["success_b"]) == (0.75, 0.5)


# ----------------------------------------------------------------------------- command line


def test_rip_adapt_refuses_bad_schedules_and_label_rules(tmp_path, capsys):
    from rip_core.cli import main

    for bad in (["--update", "sometimes"], ["--label-rule", "mine"], ["--town-demos", "x"], ["--min-query-s", "-1"]):
        code = main(["adapt", "--task", "Hills1-v0", "--out", str(tmp_path / "x"), *bad])
        err = capsys.readouterr().err
        assert code == 2 and err.strip().count("\n") == 0 and err.startswith("rip adapt: error:"), (bad, err)
        assert bad[0] in err and bad[1] in err
    assert not (tmp_path / "x").exists()  # refused before anything ran


def test_the_curves_script_explains_itself_and_refuses_bad_modes():
    r = subprocess.run([sys.executable, "benchmarks/adaptation_curves.py", "--help"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 0 and "--small" in r.stdout and "--modes" in r.stdout and "even-indexed" in r.stdout
    r = subprocess.run([sys.executable, "benchmarks/adaptation_curves.py", "--modes", "query,sometimes"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "--modes" in r.stderr.splitlines()[-1]
