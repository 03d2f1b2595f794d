"""A session's settings and what it builds from them: ``SessionConfig``, the loaded
checkpoints (``ModelCache``) and the agent (``agent_spec``)."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

#: 16 samples per member -> 80 candidates at K = 5 (benchmarks/bench_dashboard.py times a decision)
DEFAULT_PLANNER = "sample"
#: simulated seconds on each stage of the Demo's tour (at most)
DEMO_SECONDS = 25.0
#: the Demo's shortest query (simulated s): one plan horizon, the span a demonstration's label needs
DEMO_MIN_QUERY_S = 4.0


@dataclass
class SessionConfig:
    task: str = "Town-v0"
    seed: int = 0
    agent: str = "rip-wcm"
    operator: str | None = None  # override of the agent's aggregation operator
    planner: str = DEFAULT_PLANNER
    K: int | None = None  # ensemble members used (None: all of the model's)
    tau: float | None = None  # None: rip_core.adarip.DEFAULT_TAUS[planner]
    query: str = "human"  # off | human | autopilot
    rate_hz: float = 5.0  # decisions per second when running (5 = real time)
    samples_per_member: int = 16  # sample/hybrid planners
    adapt_steps: int = 60  # optimiser steps of "Adapt now"
    demo: bool = False  # the Demo's tour (TourSession): DEMO_TOUR, then a summary
    demo_seconds: float = DEMO_SECONDS  # simulated seconds per demo stage (at most)
    name: str | None = None  # recording folder name (default: date + id)
    record: bool = True
    buffer_cap: int | None = None  # AdaRIP buffer cap (None: rip_core.adarip.DEFAULT_BUFFER_CAP); `rip serve --adarip-buffer`
    buffer_policy: str = "oldest"  # past the cap: oldest | reservoir
    record_candidates: int | None = None  # candidates kept per recorded step (None: all); `rip serve --record-candidates`
    keep_crashes: bool = False  # AdaRIP's buffer keeps a person's decisions that drove into a crash (AdaRIPConfig.keep_crashes)


#: the Town replay of AdaRIP's updates (sessions share it): autopilot episodes of Town-v0
#: collected in memory once, with the steering perturbations of the shipped models' data
#: (DART-style, 0.2 a second), episode seeds ``REPLAY_SEED * 100003 + i`` (apart from the
#: training collection and AdaRIP's seed blocks). Without replay the update forgets Town
#: (benchmarks/adaptation/README.md, "The update").
REPLAY_EPISODES = 4
REPLAY_SEED = 4
REPLAY_PERTURB = 0.2


class ModelCache:
    """Loaded checkpoints, one per path (a session deep-copies what it adapts), and the
    Town replay AdaRIP's updates mix in (``replay()``, collected once on first use;
    ``replay_episodes=0``: none)."""

    def __init__(self, default_path: str | None = None, replay_episodes: int | None = None) -> None:
        self.default_path = default_path
        self.replay_episodes = REPLAY_EPISODES if replay_episodes is None else int(replay_episodes)
        self._models: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._replay_lock = threading.Lock()
        self._replay: Any = None
        self._prefetch: threading.Thread | None = None

    def replay(self):
        """The Town demonstrations AdaRIP replays (``rip_core.learn.data.Demonstrations``),
        collected on the first call (the autopilot drives ``replay_episodes`` Town
        episodes; later calls wait for it, then share it); None with ``replay_episodes=0``."""
        if self.replay_episodes <= 0:
            return None
        with self._replay_lock:
            if self._replay is None:
                import tempfile

                from rip_core.bench.adaptation import load_replay
                from rip_core.learn.data import collect
                from rip_core.world.expert import AutopilotConfig

                with tempfile.TemporaryDirectory(prefix="ripdash-replay-") as tmp:
                    collect(tmp, self.replay_episodes, workers=1, seed=REPLAY_SEED, val_fraction=0.0, progress=False, autopilot=AutopilotConfig(perturb_rate=REPLAY_PERTURB))
                    self._replay = load_replay(tmp, 2048, seed=0)
            return self._replay

    def prefetch_replay(self) -> None:
        """Start collecting the replay in the background (a session that may adapt soon);
        one collecting thread at a time, however many sessions start meanwhile."""
        with self._lock:
            if self.replay_episodes <= 0 or self._replay is not None or (self._prefetch is not None and self._prefetch.is_alive()):
                return
            self._prefetch = threading.Thread(target=self.replay, name="town-replay", daemon=True)
            self._prefetch.start()

    def get(self, kind: str = "ensemble"):
        from rip_core.learn.checkpoint import default_checkpoint, load_model

        path = str(self.default_path) if (self.default_path and kind == "ensemble") else str(default_checkpoint(kind))
        with self._lock:
            if path not in self._models:
                self._models[path] = load_model(path)
            return self._models[path]


def agent_spec(cfg: SessionConfig):
    """The session's ``rip_core.agents.AgentSpec``: a learned agent runs inside AdaRIP
    (a person, or the autopilot, as expert), with tau calibrated per planner
    (``rip_core.adarip.DEFAULT_TAUS``) unless the session sets one."""
    from rip_core.adarip import DEFAULT_TAUS, AdaRIPConfig
    from rip_core.agents import AgentSpec
    from rip_core.names import RIP_AGENT_NAMES

    name = cfg.agent.strip().lower()
    kw = {"samples_per_member": cfg.samples_per_member} if cfg.planner in ("sample", "hybrid") else {}
    ada = None
    if name in RIP_AGENT_NAMES:
        tau = cfg.tau if cfg.tau is not None else DEFAULT_TAUS.get(cfg.planner, DEFAULT_TAUS["gradient"])
        # the Demo's queries last at least one plan horizon, so that each one leaves
        # demonstrations for the tour's update (a shorter query labels nothing)
        min_query = DEMO_MIN_QUERY_S if cfg.demo else 0.0
        ada = AdaRIPConfig(query=cfg.query, update="manual", steps=cfg.adapt_steps, seed=cfg.seed, tau=tau, min_query_s=min_query, keep_crashes=cfg.keep_crashes, **buffer_kwargs(cfg))
    return AgentSpec(name, planner=cfg.planner, planner_kwargs=kw, seed=cfg.seed, operator=cfg.operator, K=cfg.K, adarip=ada)


def buffer_kwargs(cfg: SessionConfig) -> dict:
    """The session's AdaRIP buffer cap and policy (``rip serve --adarip-buffer``)."""
    from rip_core.adarip import DEFAULT_BUFFER_CAP

    return {"buffer_cap": cfg.buffer_cap if cfg.buffer_cap is not None else DEFAULT_BUFFER_CAP, "buffer_policy": cfg.buffer_policy}
