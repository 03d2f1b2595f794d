"""A person's driving input on the server: a held key must keep arriving (after 250 ms
without a message every key counts as released), and a released throttle slows the car
(rolling resistance and drag) in the real simulator instead of holding its speed."""

from __future__ import annotations

import time

import pytest

from rip_core.adarip import PersonExpert
from rip_core.world.env import World


def test_released_throttle_slows_the_car_and_silence_releases_the_keys():
    w = World("Town-v0")
    w.reset(4)
    p = PersonExpert()
    p.begin()
    p.set_input(1.0, 0.0)
    for _ in range(15):  # 1.5 s of full throttle, the input kept fresh
        p.set_input(1.0, 0.0)
        p.step_started()
        acc, steer = p.control(w)
        assert acc == pytest.approx(3.0)
        w.step(acc, steer)
    v_top = w.ego.speed
    assert v_top > 4.0
    # the key is still "held" (last message throttle 1), but nothing came for 300 ms
    time.sleep(0.3)
    p.step_started()
    acc, steer = p.control(w)
    assert acc < 0 and steer == 0.0  # released: the car coasts down
    # a person who lets go explicitly: throttle 0 is sent and kept fresh; speed falls every step
    speeds = []
    for _ in range(50):
        p.set_input(0.0, 0.0)
        p.step_started()
        w.step(*p.control(w))
        speeds.append(w.ego.speed)
    assert all(b < a for a, b in zip(speeds, speeds[1:]))
    assert v_top - speeds[-1] > 1.0, (v_top, speeds[-1])  # 5 s of coasting lose more than 1 m/s
    assert p.history[-1][1:] == (0.0, 0.0) and len(p.history) == 66
