"""AdaRIP (rip_core/adarip.py): expert queries gated by u(y*), hand-back hysteresis, labels,
the batched few-shot update, tau calibration and the `rip calibrate` / `rip adapt` commands.

Real components throughout: the shipped ensemble (copied before fine-tuning), the simulator,
the autopilot. The one stand-in is a scripted RIP agent for the hysteresis test, which is
pure logic on a sequence of u values.
"""

from __future__ import annotations

import json
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from rip_core.adarip import (
    AdaRIPAgent,
    AdaRIPConfig,
    AdaRIPError,
    AutopilotExpert,
    PersonExpert,
    infraction_scores,
    miss_rate,
    query_rate,
    tau_for_miss_rate,
    tau_for_query_rate,
)
from rip_core.loop.types import PlanResult


@pytest.fixture(scope="module")
def loaded():
    torch.set_num_threads(1)
    from rip_core.learn.checkpoint import load_model

    return load_model()


def state(model) -> dict:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


# ----------------------------------------------------------------------------- experts


def test_person_expert_rejects_bad_input_and_maps_the_rest():
    p = PersonExpert()
    p.begin()
    assert not p.answered and p.control(None) is None  # no answer yet
    for bad in [(math.nan, 0.0), (0.0, math.inf), (1.5, 0.0), (0.0, -1.01), ("fast", 0.0), (None, 0.0)]:
        with pytest.raises(ValueError, match="throttle|steer"):
            p.set_input(*bad)
    assert not p.answered  # rejected input does not count as an answer
    p.set_input(1.0, -1.0)
    assert p.answered
    acc, steer = p.control(None)
    assert acc == pytest.approx(3.0) and steer == pytest.approx(-math.pi / 4)  # the EgoVehicle's ranges
    p.set_input(-1.0, 0.5)
    acc, steer = p.control(None)
    assert acc == pytest.approx(-6.0) and steer == pytest.approx(math.pi / 8)
    with pytest.raises(ValueError):
        p.set_input(0.2, math.nan)
    assert p.control(None) == (acc, steer)  # a bad input keeps the previous one
    p.begin()  # a new query waits for a fresh answer
    assert not p.answered and p.control(None) is None
    # answers arrive from another thread (the web server)
    th = threading.Thread(target=lambda: [p.set_input(0.1 * (i % 10), 0.0) for i in range(200)])
    th.start()
    th.join()
    assert p.answered and p.inputs == 202


# ----------------------------------------------------------------------------- calibration


def test_tau_calibration_on_hand_made_scores():
    u = np.arange(1, 101, dtype=float)  # 1..100
    assert tau_for_query_rate(u, 0.05) == pytest.approx(np.quantile(u, 0.95)) == pytest.approx(95.05)
    assert query_rate(u, tau_for_query_rate(u, 0.05)) == pytest.approx(0.05)
    assert query_rate(u, tau_for_query_rate(u, 0.2)) == pytest.approx(0.2)
    # infractions at t = 10 and 30; u ramps before the first, is flat before the second
    t = np.arange(0, 40, 0.5)
    uu = np.full_like(t, 0.1)
    uu[(t > 7) & (t <= 10)] = 5.0
    uu[t == 25.0] = 9.0  # 5 s before the second infraction: outside the 4 s window
    s = infraction_scores(t, uu, [10.0, 30.0])
    assert s.tolist() == [5.0, pytest.approx(0.1)]
    scores = np.array([3.0, 1.0, 2.0, 5.0, 4.0, 6.0, 8.0, 7.0, 10.0, 9.0])
    tau = tau_for_miss_rate(scores, 0.2)  # 2 of 10 may be missed: the two lowest
    assert 2.0 <= tau < 3.0 and miss_rate(scores, tau) == pytest.approx(0.2)
    assert miss_rate(scores, tau_for_miss_rate(scores, 0.0)) == 0.0 and tau_for_miss_rate(scores, 0.0) < 1.0
    assert miss_rate(scores, tau_for_miss_rate(scores, 0.55)) == pytest.approx(0.5)
    assert tau_for_miss_rate(scores, 1.0) == 10.0
    with pytest.raises(AdaRIPError):
        tau_for_miss_rate([], 0.1)
    with pytest.raises(AdaRIPError):
        tau_for_query_rate(u, 1.5)


# ----------------------------------------------------------------------------- hysteresis


class ScriptedRIP:
    """Returns PlanResults whose u follows a script (the rest of the record is a dummy plan)."""

    kind = "planner"
    name = "scripted"
    model = None
    ego_norm = None

    def __init__(self, us):
        self.us = list(us)
        self.i = 0

    def reset(self, world=None):
        self.i = 0

    def plan(self, obs):
        u = self.us[self.i]
        self.i += 1
        plan = np.zeros((8, 2), np.float32)
        return PlanResult(plan[None], np.zeros((5, 1), np.float32), np.zeros(1, np.float32), 0, plan, float(u), np.zeros(5, np.float32))


def drive_script(us, config, dt=0.2):
    agent = AdaRIPAgent(ScriptedRIP(us), expert=AutopilotExpert(), config=config)
    drivers = [agent.plan(SimpleNamespace(t=i * dt)) and agent.driver for i in range(len(us))]
    return agent, drivers


def test_hand_back_only_after_u_stays_below_tau_exit_for_the_hold_time():
    cfg = AdaRIPConfig(tau=1.0, tau_exit=0.5, min_handback_s=1.0, update="manual")
    # decisions every 0.2 s: RIP, RIP, spike (query), then u flickers around tau_exit, then stays low
    us = [0.1, 0.2, 2.0, 0.4, 0.6, 0.3, 0.3, 0.8, 0.9, 0.4, 0.3, 0.2, 0.2, 0.3, 0.1, 0.1, 0.1, 0.1]
    agent, drivers = drive_script(us, cfg)
    assert drivers[:2] == ["rip", "rip"] and drivers[2] == "autopilot"
    # below tau_exit from decision 9 (t=1.8) on: hand-back at t >= 2.8, decision 14; never earlier
    assert drivers[3:14] == ["autopilot"] * 11, drivers
    assert drivers[14:] == ["rip"] * 4
    assert agent.counters["queries"] == 1  # one query despite the flicker (0.6, 0.8, 0.9 < tau)
    assert [d["driver"] for d in agent.decisions] == drivers
    # tau_exit defaults to tau / 2; a u between tau_exit and tau neither queries nor hands back
    assert AdaRIPConfig(tau=2.0).tau_exit == 1.0
    agent, drivers = drive_script([0.9, 1.1, 0.9, 0.9, 0.9, 0.9, 0.9, 0.9], AdaRIPConfig(tau=1.0, min_handback_s=0.4))
    assert drivers == ["rip"] + ["autopilot"] * 7
    # query off: never asks
    agent, drivers = drive_script([5.0] * 5, AdaRIPConfig(tau=1.0, query="off"))
    assert drivers == ["rip"] * 5 and agent.counters["queries"] == 0


def test_manual_takeover_and_person_waiting():
    cfg = AdaRIPConfig(tau=1.0, query="human", update="manual")
    person = PersonExpert()
    agent = AdaRIPAgent(ScriptedRIP([0.1, 0.1, 0.1, 3.0, 3.0]), expert=person, config=cfg)
    agent.plan(SimpleNamespace(t=0.0))
    assert agent.driver == "rip" and agent.follow_plan and not agent.waiting
    agent.take_over()  # the person grabs the wheel: effective at once, u ignored
    assert not agent.follow_plan and agent.waiting and agent.driver == "fallback"
    agent.plan(SimpleNamespace(t=0.2))
    assert agent.driver == "fallback"
    person.set_input(0.5, 0.0)
    assert not agent.waiting
    agent.plan(SimpleNamespace(t=0.4))
    assert agent.driver == "person"
    agent.hand_back()  # effective at the next decision (the Tracker needs a fresh plan)
    assert not agent.follow_plan
    agent.plan(SimpleNamespace(t=0.6))  # u = 3, but the hand-back decision is RIP's
    assert agent.driver == "rip" and agent.follow_plan
    agent.plan(SimpleNamespace(t=0.8))  # u = 3 again: now RIP asks the person (query mode human)
    assert agent.waiting and agent.driver == "fallback" and not agent.follow_plan
    assert agent.counters["takeovers"] == 1 and agent.counters["queries"] == 1


# ----------------------------------------------------------------------------- closed loop


def test_closed_loop_queries_autopilot_and_collects_its_driving(loaded):
    from rip_core.loop.episode import Episode, EpisodeConfig
    from rip_core.plan.agent import make_agent
    from rip_core.world.control import Tracker

    before = state(loaded.model)
    # tau 2.0: the shipped ensemble's u(y*) on this drive has median 1.1 and 90th percentile 6
    # label_rule "driven": every decision the autopilot drove is a demonstration (the
    # default "expert" keeps only whole expert horizons: tests/test_adapt_curves.py)
    agent = AdaRIPAgent(make_agent("rip-wcm", loaded, seed=0), config=AdaRIPConfig(tau=2.0, tau_exit=1.6, min_handback_s=0.6, update="query", steps=5, label_rule="driven"))
    ep = Episode("Roundabouts1-v0", agent, seed=11, tracker=Tracker(), config=EpisodeConfig(record_observations=True))
    ep.run(max_steps=120)  # 12 s
    drivers = [r.driver for r in ep.records]
    assert "autopilot" in drivers and "rip" in drivers
    c = agent.counters
    assert c["queries"] >= 1 and c["steps"] == 120 and c["expert_steps"] == drivers.count("autopilot")
    # the record carries the events: one query per query AdaRIP counted, each starting an intervention
    recs = ep.records
    assert sum(r.query for r in recs) == c["queries"] and all(r.intervention_start for r in recs if r.query)
    assert sum(r.intervention_start for r in recs) == sum(r.intervention_end for r in recs) + (recs[-1].driver != "rip")
    mv = [r.model_version for r in recs]
    assert all(r.tau == 2.0 for r in recs) and mv == sorted(mv) and mv[0] == 0
    assert c["intervention_rate"] == pytest.approx(drivers.count("autopilot") / 120)
    # every query starts at a decision whose u exceeded tau, while RIP was driving
    log = agent.decisions
    for prev, d in zip(log, log[1:]):
        if prev["driver"] == "rip" and d["driver"] == "autopilot":
            assert d["u"] > 2.0
    # the buffer holds the autopilot's decisions with the futures actually driven
    assert len(agent.buffer) >= 5 and c["buffer_size"] == len(agent.buffer)
    keep, y = ep.driven_plans()
    by_step = {ep.decision_steps[d]: y[j] for j, d in enumerate(keep)}
    expert_steps = [r.step for r in ep.records if r.decision and r.driver == "autopilot"]
    for (obs, plan), step in zip(agent.buffer, expert_steps):
        np.testing.assert_allclose(plan, by_step[step], atol=1e-5)
        np.testing.assert_allclose(ep.driven_label(step), plan, atol=1e-6)
    # update="query": each finished query's labels triggered an update -> new versions,
    # recorded per decision; the model the agent was built with is untouched
    assert c["updates"] >= 1 and agent.model_version == c["updates"] and agent.rip.model is not loaded.model
    versions = [d["model_version"] for d in log]
    assert versions == sorted(versions) and versions[0] == 0 and versions[-1] >= 1
    for k, v in state(loaded.model).items():
        assert torch.equal(v, before[k]), k


# ----------------------------------------------------------------------------- adaptation


def test_adaptation_lowers_ood_u_and_keeps_town_nll(loaded, tmp_path):
    """Fine-tune a copy of the shipped ensemble on one OOD autopilot episode (+ Town replay):
    u of the expert's plans on a HELD-OUT episode of that task drops, Town validation NLL
    does not rise by more than TOWN_NLL_BOUND nats per plan."""
    from rip_core.learn.data import collect, load_demonstrations
    from rip_core.learn.train import to_tensors, evaluate
    from rip_core.plan.agent import make_agent

    task = "ripdash/AbnormalTurns4-v0"
    collect(tmp_path / "ood", episodes=2, seed=7, tasks=(task,), val_fraction=0.5, progress=False)
    collect(tmp_path / "town", episodes=3, seed=7, tasks=("ripdash/Town-v0",), val_fraction=0.34, progress=False)
    ood_tr, ood_va = load_demonstrations(tmp_path / "ood", "train"), load_demonstrations(tmp_path / "ood", "val")
    town_tr, town_va = load_demonstrations(tmp_path / "town", "train"), load_demonstrations(tmp_path / "town", "val")
    assert len(ood_tr) > 20 and len(ood_va) > 20 and len(town_va) > 50

    def expert_u(model, d) -> np.ndarray:
        td = to_tensors(d, loaded.normaliser, None)
        with torch.no_grad():
            ll = model.log_prob(td.raster, td.ego, td.y.unsqueeze(1))[..., 0]  # [K, N]
        return ll.double().var(0, unbiased=False).numpy()  # Eq. (var) per sample

    def town_nll(model) -> float:
        return float(np.mean(evaluate("ensemble", model, to_tensors(town_va, loaded.normaliser, None))))

    agent = AdaRIPAgent(make_agent("rip-wcm", loaded), config=AdaRIPConfig(update="manual", steps=60, replay_ratio=0.5, seed=0), replay=town_tr)
    for i in range(len(ood_tr)):
        agent.add_demonstration(ood_tr.observation(i), ood_tr.y[i])
    assert agent.update() == 1 and agent.model_version == 1
    base, adapted = agent.base_model, agent.rip.model
    u0, u1 = np.median(expert_u(base, ood_va)), np.median(expert_u(adapted, ood_va))
    assert u1 < 0.5 * u0, f"held-out OOD median u {u0:.3f} -> {u1:.3f}"
    n0, n1 = town_nll(base), town_nll(adapted)
    assert n1 <= n0 + TOWN_NLL_BOUND, f"Town val NLL {n0:.3f} -> {n1:.3f}"
    # the members stay distinct (own bootstraps): u on Town is not collapsed to zero
    assert np.median(expert_u(adapted, town_va)) > 1e-4
    # same seed, same data -> the same weights
    again = AdaRIPAgent(make_agent("rip-wcm", loaded), config=AdaRIPConfig(update="manual", steps=60, replay_ratio=0.5, seed=0), replay=town_tr)
    for i in range(len(ood_tr)):
        again.add_demonstration(ood_tr.observation(i), ood_tr.y[i])
    again.update()
    for k, v in state(adapted).items():
        assert torch.equal(v, again.rip.model.state_dict()[k]), k
    # a checkpoint of the adapted model loads and scores like it
    from rip_core.learn.checkpoint import load_model

    path = agent.save(tmp_path / "adapted.pt")
    back = load_model(path)
    np.testing.assert_allclose(expert_u(back.model, ood_va), expert_u(adapted, ood_va), rtol=1e-4, atol=1e-6)


#: nats per plan of Town validation NLL the update may lose (forgetting). Sharper densities
#: move more under the same 60 fine-tune steps, so a sharper model forgets more; the bound
#: sits above what the shipped ensemble loses, and follows a retraining only so far.
TOWN_NLL_BOUND = 2.5


def test_update_recipes_shared_demonstrations_and_the_l2sp_pull(loaded):
    """The update's two settings, on the autopilot's drive of an OOD scene: every member
    on all of B ("shared") agrees more on the shown decisions than members on their own
    bootstraps of B; the L2-SP pull keeps the weights near those before the update."""
    from rip_core.learn.train import to_tensors
    from rip_core.loop.episode import Episode, EpisodeConfig
    from rip_core.plan.agent import make_agent
    from rip_core.world.expert import Autopilot

    ep = Episode("AbnormalTurns4-v0", Autopilot(), seed=3, config=EpisodeConfig(record_observations=True))
    ep.run(max_steps=100)  # 10 s
    keep, y = ep.driven_plans()
    assert len(keep) >= 25

    def adapted(**kw):
        agent = AdaRIPAgent(make_agent("rip-wcm", loaded), config=AdaRIPConfig(update="manual", steps=40, replay_ratio=0.0, seed=0, **kw))
        for j, d in enumerate(keep):
            agent.add_demonstration(ep.observations[d], y[j])
        agent.update()
        return agent.rip.model, agent.versions[-1]

    shown = SimpleNamespace(raster=np.stack([ep.observations[d].raster for d in keep]), ego=np.stack([ep.observations[d].ego for d in keep]), command=np.zeros(len(keep), np.int64), y=y)
    td = to_tensors(shown, loaded.normaliser, None)

    def u_shown(model) -> float:
        with torch.no_grad():
            ll = model.log_prob(td.raster, td.ego, td.y.unsqueeze(1))[..., 0]  # [K, N]
        return float(np.median(ll.double().var(0, unbiased=False).numpy()))

    def moved(model) -> float:  # || theta - theta_0 || over every weight
        with torch.no_grad():
            return math.sqrt(sum(float((a - b).pow(2).sum()) for a, b in zip(model.parameters(), loaded.model.parameters())))

    boot, info_b = adapted(demos="bootstrap")
    shared, info_s = adapted(demos="shared")
    pulled, info_p = adapted(demos="shared", l2sp=1e4)
    assert (info_b["demos"], info_s["demos"], info_p["l2sp"]) == ("bootstrap", "shared", 1e4)
    assert u_shown(shared) < u_shown(boot), (u_shown(shared), u_shown(boot))
    assert u_shown(shared) < u_shown(loaded.model)
    assert moved(pulled) < 0.5 * moved(shared), (moved(pulled), moved(shared))
    # part: the update moves only the weights it names, and the rest keeps its values exactly
    base = dict(loaded.model.named_parameters())
    for part, prefixes in (("decoder", ("h0_fc.", "gru.", "mu_head.", "scale_head.")), ("heads", ("mu_head.", "scale_head."))):
        model, info = adapted(demos="shared", part=part)
        assert info["part"] == part
        for name, p in model.named_parameters():
            assert p.requires_grad, name  # the adapted model's next update may move it
            if name.startswith(prefixes):
                assert not torch.equal(p, base[name]), (part, name)
            else:
                assert torch.equal(p, base[name]), (part, name)
        assert u_shown(model) < u_shown(loaded.model), part
    with pytest.raises(AdaRIPError, match="part"):
        AdaRIPConfig(part="wheels")
    with pytest.raises(AdaRIPError, match="demos"):
        AdaRIPConfig(demos="some")
    with pytest.raises(AdaRIPError, match="l2sp"):
        AdaRIPConfig(l2sp=-1.0)


def test_update_needs_data_and_config_errors():
    agent = AdaRIPAgent(ScriptedRIP([0.0]), config=AdaRIPConfig(update="manual"))
    with pytest.raises(AdaRIPError, match="buffer is empty"):
        agent.update()
    with pytest.raises(AdaRIPError, match="query"):
        AdaRIPConfig(query="sometimes")
    with pytest.raises(AdaRIPError, match="update"):
        AdaRIPConfig(update=0)
    with pytest.raises(AdaRIPError, match="tau_exit"):
        AdaRIPConfig(tau=1.0, tau_exit=2.0)
    with pytest.raises(AdaRIPError, match="plan"):
        agent.add_demonstration(SimpleNamespace(raster=None, ego=None), np.zeros((8, 3)))
    with pytest.raises(AdaRIPError, match="plan"):
        agent.add_demonstration(SimpleNamespace(raster=None, ego=None), np.full((8, 2), np.nan))


# ----------------------------------------------------------------------------- the CLI


def rip(*args: str, cwd=None, timeout: float = 240):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "rip_core.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=cwd)


def rip_main(capsys, *args: str):
    """`rip ARGS` in this process (fast: torch is loaded once) -> (exit code, stdout, stderr)."""
    from rip_core.cli import main

    code = main(list(args))
    out = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)


def test_rip_calibrate_on_recorded_scores(tmp_path, capsys):
    # 10 infractions whose 4 s windows peak at u = 1..10; Town scenes u = 0.01..1.00
    episodes = []
    for i in range(10):
        t = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        u = [0.0, 0.0, float(i + 1), 0.0, 0.0, 0.0]
        episodes.append({"task": "Hills1-v0", "seed": i, "t": t, "u": u, "infractions": [{"t": 5.0, "kind": "offroad"}]})
    episodes.append({"task": "Town-v0", "seed": 99, "t": [0.0, 0.2, 0.4, 0.6], "u": [0.1, 0.2, 0.3, 20.0], "infractions": []})
    f = tmp_path / "scores.json"
    f.write_text(json.dumps({"episodes": episodes, "town_val_u": [i / 100 for i in range(1, 101)], "agent": "rip-wcm"}))
    r = rip("calibrate", "--scores", str(f), "--method", "miss", "--miss-rate", "0.2", "--json")  # as a user runs it
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert 2.0 <= out["tau"] < 3.0 and out["miss_rate"] == pytest.approx(0.2) and out["infractions"] == 10
    assert out["query_rate_town_episodes"] == pytest.approx(0.25)
    r = rip_main(capsys, "calibrate", "--scores", str(f), "--method", "both", "--alpha", "0.1", "--miss-rate", "0.2")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("tau = 0.901 ") and "10.0 % of 100 Town validation scenes" in r.stdout and "miss rate: 0.0 % of 10 infractions" in r.stdout
    r = rip_main(capsys, "calibrate", "--scores", str(f), "--id-source", "episodes", "--alpha", "0.25", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["tau"] == pytest.approx(np.quantile([0.1, 0.2, 0.3, 20.0], 0.75))
    bad = rip_main(capsys, "calibrate", "--scores", str(tmp_path / "missing.json"))
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "no such file" in bad.stderr
    bad = rip_main(capsys, "calibrate", "--data", str(tmp_path / "nodata"), "--scenes", "3")
    assert bad.returncode == 2 and "rip collect" in bad.stderr


def test_rip_adapt_small_run_writes_curves(tmp_path, capsys):
    out = tmp_path / "adapt"
    args = ["adapt", "--task", "Roundabouts1-v0", "--demos", "0,3", "--trials", "1", "--town-trials", "1", "--max-seconds", "5", "--adapt-episodes", "1", "--tau", "0.05", "--planner", "sample", "--ft-steps", "5", "--replay", "none", "--out", str(out), "--quiet"]
    r = rip(*args)
    assert r.returncode == 0, r.stderr
    import csv

    rows = list(csv.DictReader(open(out / "adaptation.csv")))
    assert [(x["eval_task"], x["demos"], x["reached"]) for x in rows] == [("ripdash/Roundabouts1-v0", "0", "True"), ("Town-v0", "0", "True"), ("ripdash/Roundabouts1-v0", "3", "True"), ("Town-v0", "3", "True")]
    assert [x["model_version"] for x in rows] == ["0", "0", "1", "1"]
    for x in rows:
        assert 0.0 <= float(x["success_rate"]) <= 1.0 and x["trials"] == "1"
    data = json.loads((out / "adaptation.json").read_text())
    res = data["results"]["ripdash/Roundabouts1-v0"]
    assert res["summary"]["queries"] >= 1 and res["summary"]["demos_collected"] >= 3 and 0 < res["summary"]["intervention_rate"] <= 1
    assert data["meta"]["config"]["tau"] == 0.05 and "labelled expert sample" in data["meta"]["demonstration"]
    assert (out / "adaptation.png").stat().st_size > 5000
    assert "n=  3" in r.stdout or "wrote" in r.stdout
    for bad in (["--task", "Nowhere-v0"], ["--planner", "library"], ["--demos", "a,b"], ["--trials", "0"], ["--tau", "-1"], ["--replay", str(tmp_path / "none-here")]):
        b = rip_main(capsys, "adapt", "--task", "Hills1-v0", "--out", str(tmp_path / "x"), *bad)
        assert b.returncode == 2 and b.stderr.startswith("rip adapt: error:") and b.stderr.strip().count("\n") == 0, (bad, b.stderr)
