"""The CIL baseline's recovery augmentation (``rip_core.learn.baselines.perturb_batch``):
a raster resampled for a moved ego must be what the simulator's observer renders from
there, and the bent plan must start at the new pose and end on the expert's path."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rip_core.learn.baselines import perturb_batch, perturb_raster, recovery_plan
from rip_core.world.env import World
from rip_core.world.tasks import get_task


@pytest.fixture(scope="module")
def scene():
    w = World(get_task("Town-v0"))
    w.reset(1002)
    for _ in range(30):
        w.step(0.5, 0.0)
    pos, hd = w.ego.position.copy(), float(w.ego.heading)
    return w, pos, hd, w.observer.raster(pos, hd, w.road.vehicles, w.ego)


@pytest.mark.parametrize("lat,yaw_deg", [(1.0, 0.0), (0.0, 8.0), (-1.3, -6.0), (0.5, 10.0)])
def test_resampled_raster_matches_the_observer_from_the_moved_pose(scene, lat, yaw_deg):
    w, pos, hd, r0 = scene
    yaw = math.radians(yaw_deg)
    moved = pos + lat * np.array([-np.sin(hd), np.cos(hd)])
    truth = w.observer.raster(moved, hd + yaw, w.road.vehicles, w.ego)
    got = perturb_raster(torch.tensor(r0)[None], torch.tensor([lat]), torch.tensor([yaw]))[0].numpy()
    for ch, name in enumerate(("drivable", "markings", "vehicles")):
        unchanged = np.mean(r0[ch] == truth[ch])
        agree = np.mean(got[ch] == truth[ch])
        # measured 0.96-1.00 (re-quantisation at cell edges, the view's border); the
        # unmoved raster agrees 0.86-0.99, so the resampling really moves the view
        assert agree >= 0.95, (name, agree)
        if ch < 2:
            assert agree > unchanged, (name, agree, unchanged)


def test_recovery_plan_starts_at_the_new_pose_and_rejoins_the_path():
    y = torch.tensor([[[4.0 * (k + 1), 0.0] for k in range(8)]])  # straight ahead at 8 m/s
    left = recovery_plan(y, torch.tensor([1.0]), torch.tensor([0.0]))[0]
    assert abs(left[0, 1] + 0.1) < 0.05  # starts beside the path (the ego is 1 m left of it)
    assert torch.allclose(left[4:, 1], torch.full((4,), -1.0), atol=1e-5)  # back on it after 20 m
    assert torch.all(left[1:, 1] <= left[:-1, 1] + 1e-6)  # steadily back, no overshoot
    turned = recovery_plan(y, torch.tensor([0.0]), torch.tensor([math.radians(8.0)]))[0]
    # in the turned frame the expert's path runs at -8 degrees; the plan ends on it
    end = turned[-1]
    assert abs(math.atan2(float(end[1]), float(end[0])) + math.radians(8.0)) < 0.01
    assert float(turned[0, 1]) > -4.0 * math.tan(math.radians(8.0))  # first keeps its heading


def test_perturb_batch_moves_a_share_and_leaves_stopped_cars():
    g = torch.Generator().manual_seed(0)
    B = 200
    raster = torch.zeros(B, 4, 64, 64)
    raster[:, 0, :, 28:36] = 1.0  # a road straight ahead
    y = torch.tensor([[4.0 * (k + 1), 0.0] for k in range(8)]).repeat(B, 1, 1)
    y[:20] = 0.1  # stopped: never moved sideways
    r2, y2 = perturb_batch(raster, y, g, share=0.5)
    moved = (y2 - y).abs().flatten(1).amax(1) > 1e-4
    assert not moved[:20].any()
    assert 0.35 < float(moved[20:].float().mean()) < 0.65
    assert torch.equal(r2[~moved], raster[~moved]) and not torch.equal(r2[moved], raster[moved])
    again = perturb_batch(raster, y, torch.Generator().manual_seed(0), share=0.5)
    assert torch.equal(again[0], r2) and torch.equal(again[1], y2)  # seeded
