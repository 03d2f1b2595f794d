"""The autopilot expert (the paper's CARLA autopilot; Assumption 1).

It drives the ego along its route with privileged state: pure-pursuit route
following, highway-env's IDM law for gap keeping against the nearest car in
its path corridor, curve- and limit-aware speed, and explicit yielding at
junction crossings, merges and roundabout entries (the same right-of-way rules
as traffic, ``RouteDriver``). Its safety look-ahead is analytic: it predicts the
cars around it at constant velocity over the next seconds and brakes if its own
path would meet one, instead of deep-copying the simulator to look ahead (too slow
for every decision).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .traffic import GRAVITY, DriverParams, RouteDriver


@dataclass
class AutopilotConfig:
    cruise: float = 9.0  # m/s, capped by lane speed limits and curves
    lat_acc: float = 1.8  # m/s2 in curves
    time_wanted: float = 1.6  # s
    safety_horizon: float = 2.5  # s of constant-velocity prediction
    safety_radius: float = 2.6  # m between centres that counts as a predicted contact
    # Recovery data (DART-style): with this probability per control step a short steering
    # perturbation starts; the steps it touches are listed in ``Autopilot.perturbed`` so a
    # recorder keeps only samples whose future was driven by the clean expert.
    perturb_rate: float = 0.0  # perturbations started per second
    perturb_steer: float = 0.12  # rad, largest steering offset
    perturb_duration: tuple[float, float] = (0.4, 0.9)  # s
    # Longitudinal recovery data: with this rate per second a throttle perturbation starts
    # that adds ``perturb_accel`` x U(0.5, 1) m/s2 to the expert's acceleration for
    # ``perturb_accel_duration`` seconds, so the car closes in on leaders and stops
    # faster than the expert would; the clean expert's braking afterwards is the label.
    # Only forward pushes: the learned planners' failure is keeping their speed into a
    # slower car, not slowing down too much. Its own random stream: rate 0 leaves the
    # steering perturbations (and so earlier collections) exactly as they were.
    perturb_accel_rate: float = 0.0  # perturbations started per second
    perturb_accel: float = 2.0  # m/s2, largest acceleration offset
    perturb_accel_duration: tuple[float, float] = (1.0, 2.5)  # s


class _Pulse:
    """One kind of DART-style perturbation: with ``rate`` per second a pulse starts that
    lasts U(``duration``) seconds at an offset of U(``low``, 1) x ``scale``; ``__call__``
    -> this control step's offset, or None outside a pulse."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.left = 0  # control steps the current pulse still lasts
        self.value = 0.0

    def __call__(self, rate: float, duration: tuple[float, float], low: float, scale: float, dt: float) -> float | None:
        if self.left <= 0 and self.rng.random() < rate * dt:
            self.left = int(round(self.rng.uniform(*duration) / dt))
            self.value = float(self.rng.uniform(low, 1.0) * scale)
        if self.left > 0:
            self.left -= 1
            return self.value
        return None


class Autopilot:
    """``act(world) -> (acceleration, steering)`` with privileged world state."""

    name = "autopilot"
    kind = "direct"  # controls the car itself (no tracker)

    def __init__(self, config: AutopilotConfig | None = None):
        self.cfg = config or AutopilotConfig()
        self.driver = RouteDriver(DriverParams(time_wanted=self.cfg.time_wanted, lat_acc=self.cfg.lat_acc, stop_offset=2.0, yield_margin=2.0))
        self.reset()  # drivable before an episode's reset(world), as after reset(None)

    def reset(self, world=None) -> None:
        self.driver = RouteDriver(self.driver.p)
        seed = 0 if world is None or world.seed is None else int(world.seed)
        # each perturbation kind draws from its own stream, so one's rate leaves the other's draws as they were
        self._steer_pulse = _Pulse(np.random.default_rng([seed, 7919]))
        self._accel_pulse = _Pulse(np.random.default_rng([seed, 7927]))
        self._step = 0
        self.perturbed: set[int] = set()  # control-step indices driven with a perturbation

    def _safety_brake(self, world) -> float | None:
        """Predict the next seconds at constant velocity; brake if our path meets a car."""
        ego = world.ego
        cfg = self.cfg
        ts = np.arange(0.25, cfg.safety_horizon + 1e-9, 0.25)  # [S]
        my = world.route.position_at(ego.s + np.maximum(ego.speed, 0.5) * ts)  # our own path at our speed
        worst = None
        for o in world.traffic():
            if np.linalg.norm(o.position - ego.position) > 40.0:
                continue
            vel = o.speed * np.array([np.cos(o.heading), np.sin(o.heading)])
            theirs = o.position[None, :] + ts[:, None] * vel[None, :]
            d = np.linalg.norm(theirs - my, axis=1)
            hit = np.nonzero(d < cfg.safety_radius)[0]
            if len(hit):
                t_hit = ts[hit[0]]
                # they are (about to be) in front of us: brake to stop before the meeting point
                gap = max(ego.speed * t_hit - 4.0, 0.05)
                worst = gap if worst is None else min(worst, gap)
        return worst

    def control(self, world) -> tuple[float, float]:
        ego = world.ego
        stops = []
        brake_gap = self._safety_brake(world)
        if brake_gap is not None:
            stops.append(brake_gap)
        # stop at the destination
        stops.append(max(world.dest_s - ego.s + 4.0, 0.05))
        acc = self.driver.acceleration(ego, world.road.vehicles, world.road_map, world.dt, self.cfg.cruise, tuple(stops))
        # privileged slope compensation (gravity along the grade)
        if not world.road_map.flat:
            acc += GRAVITY * world.road_map.grade(ego.position, ego.heading)
        steer = RouteDriver.steering(ego)
        cfg = self.cfg
        if cfg.perturb_rate > 0:
            steer += self._perturb(self._steer_pulse, cfg.perturb_rate, cfg.perturb_duration, -1.0, cfg.perturb_steer, world.dt)
        if cfg.perturb_accel_rate > 0:
            acc += self._perturb(self._accel_pulse, cfg.perturb_accel_rate, cfg.perturb_accel_duration, 0.5, cfg.perturb_accel, world.dt)
        self._step += 1
        return float(acc), float(steer)

    def _perturb(self, pulse: "_Pulse", rate: float, duration: tuple[float, float], low: float, scale: float, dt: float) -> float:
        """This control step's offset from the perturbation stream ``pulse`` (0 outside a
        perturbation); a perturbed step goes into ``perturbed``."""
        offset = pulse(rate, duration, low, scale, dt)
        if offset is None:
            return 0.0
        self.perturbed.add(self._step)
        return offset
