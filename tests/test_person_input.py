"""A person's driving input on the server: a held key must keep arriving (after 250 ms
without a message every key counts as released), and a released throttle slows the car
(rolling resistance and drag) in the real simulator instead of holding its speed."""

from __future__ import annotations

import time

import pytest

from rip_core.adarip import PersonConfig, PersonExpert
from rip_core.world.env import World


def _drive(p: PersonExpert, w: World, throttle: float, steps: int) -> list[float]:
    """``steps`` control steps of the real simulator with ``throttle`` held (the input kept
    fresh, straight on) -> the speed after each."""
    speeds = []
    for _ in range(steps):
        p.set_input(throttle, 0.0)
        p.step_started()
        w.step(*p.control(w))
        speeds.append(w.ego.speed)
    return speeds


def test_released_throttle_slows_the_car_and_silence_releases_the_keys():
    w = World("Town-v0")
    w.reset(4)
    p = PersonExpert(PersonConfig(speed_margin=None))  # full throttle throughout (the cap: the next test)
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
    speeds = _drive(p, w, 0.0, 50)
    assert all(b < a for a, b in zip(speeds, speeds[1:]))
    assert v_top - speeds[-1] > 1.0, (v_top, speeds[-1])  # 5 s of coasting lose more than 1 m/s
    assert p.history[-1][1:] == (0.0, 0.0) and len(p.history) == 66


def test_the_throttle_obeys_the_lanes_speed_limit():
    """Held W settles at the lane's limit plus 10 % and stays there; coming from a faster
    road into a slower lane (a roundabout's ring: 7 m/s) the held throttle slows the car
    to that lane's cap, while the brake stays the person's."""
    w = World("Town-v0")
    w.reset(4)  # a straight road ahead for 8 s at the limit
    p = PersonExpert()
    cap = p.speed_cap(w)
    assert cap == pytest.approx(w.ego.lane.speed_limit * 1.1) and cap == pytest.approx(9.9)
    speeds = _drive(p, w, 1.0, 80)
    assert not w.done
    assert max(speeds) <= cap + 1e-6 and min(speeds[-30:]) > cap - 0.05, speeds[-30:]  # reaches the cap and stays
    assert PersonExpert(PersonConfig(speed_margin=None)).speed_cap(w) is None
    # on a 7 m/s ring at 9.9 m/s: W held slows the car, by at most cap_brake
    r = World("Roundabouts1-v0")
    r.reset(0)
    while r.ego.lane.speed_limit > 7.0:
        p.set_input(1.0, 0.0)
        p.step_started()
        r.step(*p.control(r))
    v0 = r.ego.speed
    p.step_started()
    acc, _ = p.control(r)
    assert v0 > p.speed_cap(r) + 0.5 and acc == pytest.approx(-p.cfg.cap_brake)
    p.set_input(-1.0, 0.0)  # the brake is never capped
    p.step_started()
    assert p.control(r)[0] < -p.cfg.brake_max


def test_an_all_zero_input_answers_nothing():
    """A query or takeover waits for a key: the page's neutral input (no key down) does
    not answer it; ``let_go`` does, on purpose (a hand-back with no answer yet)."""
    p = PersonExpert()
    p.begin()
    p.set_input(0.0, 0.0)
    assert not p.answered and p.control() is None
    p.set_input(0.0, -1.0)  # steering is an answer
    assert p.answered
    p.begin()
    p.let_go()
    assert p.answered and p.control() == (0.0, 0.0)


def test_a_query_answered_with_a_key_is_the_persons_until_hand_back(tmp_path):
    """A person answers AdaRIP's query with S: from then on the wheel is theirs, whatever
    u does (the query's hysteresis would have handed back: u stayed below tau_exit for
    longer than min_handback_s), until they hand back."""
    from app.session import LiveSession, ModelCache, SessionConfig

    s = LiveSession(SessionConfig(task="Town-v0", seed=0, samples_per_member=2, query="human", tau=15.0, record=False), ModelCache(), tmp_path)
    try:
        while not s.ada.waiting:
            s.step_decision()
        assert s.ada.mode == "query" and not s.state()["person_took_over"]
        seq = s.control_seq
        s.set_input(-1.0, 0.0)  # S: brake
        below = longest = 0
        for _ in range(50):  # 10 s: the shipped ensemble's u at a standstill jumps between about 1 and 12
            s.step_decision()
            s.set_input(-1.0, 0.0)
            assert s.ada.driver == "person" and s.state()["person_took_over"]
            below = below + 1 if s.ada.decisions[-1]["u"] < s.ada.cfg.tau_exit else 0
            longest = max(longest, below)
        assert longest * 0.2 > s.ada.cfg.min_handback_s, "u never stayed below tau_exit: the test shows nothing"
        assert s.control_seq > seq and s.ada.counters["queries"] == 1
        s.hand_back()
        s.step_decision()
        assert s.ada.driver == "rip" and s.mode == "paused" and not s.state()["person_took_over"]
    finally:
        s.close()


def test_a_persons_crash_stays_out_of_the_buffer_unless_kept(tmp_path):
    """Full throttle straight on leaves the road (Town seed 5, after about 4 s): the
    decisions with the crash in their 4 s are not demonstrations in AdaRIP's buffer (only
    the first one's 4 s ended before it), and the event log says so; with keep_crashes
    they all go in."""
    from app.session import LiveSession, ModelCache, SessionConfig

    got = {}
    for keep in (False, True):
        s = LiveSession(SessionConfig(task="Town-v0", seed=5, samples_per_member=1, query="off", keep_crashes=keep, record=False), ModelCache(), tmp_path)
        try:
            s.take_over()
            while not s.episode.done:
                s.set_input(1.0, 0.0)
                s.step_decision()
                s.pause()
            assert s.last_end["why"] == "offroad" and s.last_end["driver"] == "person"
            got[keep] = (len(s.ada.buffer), s.ada.counters["crash_labels"], [e for e in s.events if e["kind"] == "crash_labels"])
        finally:
            s.close()
    (n0, dropped, ev), (n1, dropped1, ev1) = got[False], got[True]
    assert n0 <= 1 and dropped >= 10 and len(ev) == 1 and f"{dropped} decisions" in ev[0]["what"]
    assert n1 == n0 + dropped and dropped1 == 0 and not ev1
