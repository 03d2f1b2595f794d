"""The infraction monitor: collisions, leaving the road, lane invasion, wrong way.

Infractions are counted as events (a transition from legal to illegal), so a
car that sits in the wrong lane for ten seconds commits one wrong-way
infraction, not a hundred. Collisions and leaving the drivable area end the
episode; lane invasions and wrong-way driving are counted and driving goes on.
``vehicle.on_road`` false-alarms at lane joins and during lane changes, so the
road test is "on any lane within a margin" (``RoadMap.on_road``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..names import INFRACTION_KINDS
from .geometry import wrap

TERMINAL_KINDS = ("collision", "offroad")


@dataclass
class MonitorConfig:
    offroad_margin: float = 0.6  # metres beyond a lane edge before the centre counts as off road
    invasion_margin: float = 0.4  # metres beyond a same-direction lane's edge
    wrong_way_angle: float = 2.36  # rad (135 deg) against the lane direction
    wrong_way_time: float = 1.0  # seconds against the lane before it counts
    min_speed: float = 0.5  # m/s; slower cars commit no lane/way infractions


@dataclass
class Infraction:
    kind: str
    t: float
    position: tuple[float, float]


@dataclass
class Monitor:
    road_map: object
    config: MonitorConfig = field(default_factory=MonitorConfig)
    distance: float = 0.0
    infractions: list[Infraction] = field(default_factory=list)
    _last_pos: np.ndarray | None = None
    _invading: bool = False
    _wrong_since: float | None = None
    _wrong: bool = False

    def reset(self, position: np.ndarray) -> None:
        self.distance = 0.0
        self.infractions = []
        self._last_pos = np.array(position, dtype=float)
        self._invading = False
        self._wrong_since = None
        self._wrong = False

    def counts(self) -> dict[str, int]:
        out = {k: 0 for k in INFRACTION_KINDS}
        for inf in self.infractions:
            out[inf.kind] += 1
        return out

    @property
    def terminal(self) -> bool:
        return any(i.kind in TERMINAL_KINDS for i in self.infractions)

    def per_km(self) -> float:
        return len(self.infractions) / max(self.distance / 1000.0, 1e-3) if self.infractions else 0.0

    def update(self, ego, t: float) -> list[Infraction]:
        """Check the ego after a simulation step; returns the new infractions."""
        cfg = self.config
        pos = np.asarray(ego.position, dtype=float)
        if self._last_pos is not None:
            self.distance += float(np.linalg.norm(pos - self._last_pos))
        self._last_pos = pos.copy()
        new: list[Infraction] = []

        def add(kind):
            inf = Infraction(kind, float(t), (float(pos[0]), float(pos[1])))
            self.infractions.append(inf)
            new.append(inf)

        if ego.crashed and not any(i.kind == "collision" for i in self.infractions):
            add("collision")
        if not self.road_map.on_road(pos, cfg.offroad_margin) and not any(i.kind == "offroad" for i in self.infractions):
            add("offroad")
        # lanes around the ego: is it inside a lane that goes its way?
        same_dir_inside = False
        against_inside = False
        for _, lane, s, lat in self.road_map.lane_offsets(pos):
            if not (-1.0 <= s <= lane.length + 1.0):
                continue
            dh = abs(wrap(ego.heading - lane.heading_at(s)))
            inside = abs(lat) <= lane.width / 2 + cfg.invasion_margin
            if not inside:
                continue
            if dh < 1.05:
                same_dir_inside = True
            elif dh > cfg.wrong_way_angle:
                against_inside = True
        in_junction = self.road_map.in_junction(pos)
        moving = ego.speed > cfg.min_speed
        invading = moving and not same_dir_inside and not in_junction
        if invading and not self._invading:
            add("lane_invasion")
        self._invading = invading
        wrong = moving and against_inside and not same_dir_inside
        if wrong:
            if self._wrong_since is None:
                self._wrong_since = t
            if not self._wrong and t - self._wrong_since >= cfg.wrong_way_time:
                add("wrong_way")
                self._wrong = True
        else:
            self._wrong_since = None
            self._wrong = False
        return new

