"""policy/fallbacks.py: the follow fallback reads the leader from a real observation and brakes
only as hard as Krauss' safe speed asks; a rule with it needs its action in the state."""
from __future__ import annotations

import numpy as np
import pytest

from rpf.common.config import EnvConfig
from rpf.highway.observation import build_observation
from rpf.policy import choose_action
from rpf.policy.fallbacks import fallback_action, follow_action, krauss_acceleration, leader
from rpf.policy.rules import SafeRule
from rpf.policy.spaces import SAFE_ACTION

ENV = EnvConfig()
PLUS, ZERO, MINUS, BRAKE = 1, 0, 2, 3            # the in-lane actions' indices (policy/spaces.ACTIONS)


def obs_with(v0: float, others: list[tuple[float, float, float]]) -> np.ndarray:
    """An observation of the ego at x = 1000 in lane 1 and (dx, lane, speed) others, from the env's
    own observation builder."""
    x = [1000.0] + [1000.0 + dx for dx, _, _ in others]
    y = [ENV.lane_width] + [lane * ENV.lane_width for _, lane, _ in others]
    v = [v0] + [s for _, _, s in others]
    return build_observation(x, y, v, [0.0] * len(x), ENV)


def test_the_leader_is_the_nearest_car_ahead_in_the_ego_lane():
    o = obs_with(20.0, [(80.0, 1, 15.0), (30.0, 0, 20.0), (-10.0, 1, 25.0), (150.0, 1, 10.0)])
    v0, v_l, gap = leader(o, ENV)
    assert v0 == pytest.approx(20.0, abs=1e-4) and v_l == pytest.approx(15.0, abs=1e-4)
    assert gap == pytest.approx(80.0 - ENV.car_length, abs=1e-3)
    assert leader(obs_with(20.0, [(30.0, 0, 20.0)]), ENV)[2] is None


def test_follow_brakes_only_as_hard_as_the_gap_asks():
    assert follow_action(obs_with(20.0, []), ENV) == PLUS                       # free road: speed up
    assert follow_action(obs_with(25.0, []), ENV) == ZERO                       # at the top speed
    assert follow_action(obs_with(20.0, [(150.0, 1, 20.0)]), ENV) == PLUS       # a far leader, same speed
    assert follow_action(obs_with(20.0, [(25.0, 1, 5.0)]), ENV) == BRAKE        # a slow car close ahead
    # closing on a 17 m/s car 34 m ahead: Krauss' safe speed 19.4 m/s asks -0.6 m/s^2, so -1, not -4
    assert krauss_acceleration(20.0, 34.0 - ENV.car_length, 17.0, ENV) == pytest.approx(-0.61, abs=0.01)
    assert follow_action(obs_with(20.0, [(34.0, 1, 17.0)]), ENV) == MINUS
    standing = np.array([0, 1, 0, 0, 4, 5, 4, 7, 8, 7])                        # -1 and -4 are 0 standing still
    assert fallback_action("brake", obs_with(0.0, []), ENV, standing) == 0
    with pytest.raises(ValueError, match="fallback must be one of"):
        fallback_action("pray", obs_with(20.0, []), ENV)


def test_a_rule_with_the_follow_fallback_takes_its_action():
    q = np.full((4, 10), 10.0)
    q[:, 5] = [30.0, 10.0, 30.0, 10.0]                                          # greedy 5, very uncertain
    rule = SafeRule("gate", 0.1, fallback="follow")
    d = choose_action(q, "safe", safe=rule, fallback_action=MINUS)
    assert (d.action, d.fell_back) == (MINUS, True)
    assert choose_action(q, "safe", safe=SafeRule("gate", 0.1)).action == SAFE_ACTION
    with pytest.raises(ValueError, match="fallback_action"):
        choose_action(q, "safe", safe=rule)
    with pytest.raises(ValueError, match="fallback must be one of"):
        SafeRule("gate", 0.1, fallback="driver")
