"""Each reward term of SPEC §2 proved on a constructed scenario in real libsumo."""
from __future__ import annotations

import libsumo
import pytest

from rpf.common.config import EnvConfig
from rpf.highway.env import HighwayEnv
from rpf.highway.scenario import EgoSpec, Scenario, VehicleSpec

CFG = EnvConfig()
KEEP, ACCEL, BRAKE, HARD_BRAKE, LEFT, RIGHT = 0, 1, 2, 3, 4, 7


@pytest.fixture
def env():
    e = HighwayEnv(CFG)
    yield e
    e.close()


def start(env, ego, *vehicles):
    env.reset(options={"scenario": Scenario(ego=ego, vehicles=tuple(vehicles))})


def test_speed_reward_is_v0_over_25_with_speed_clipped(env):
    start(env, EgoSpec(0, 500.0, 20.0))
    for action, v in [(ACCEL, 21.0), (KEEP, 21.0), (BRAKE, 20.0), (HARD_BRAKE, 16.0)]:
        x_before = libsumo.vehicle.getPosition("ego")[0]
        _, r, term, trunc, info = env.step(action)
        assert r == pytest.approx(v / 25.0) and info["ego_speed"] == pytest.approx(v)
        assert libsumo.vehicle.getSpeed("ego") == pytest.approx(v)
        assert libsumo.vehicle.getPosition("ego")[0] - x_before == pytest.approx(v)   # over 1 s
        assert info["reward_terms"]["speed"] == pytest.approx(v / 25.0)
    start(env, EgoSpec(0, 500.0, 24.5))
    assert env.step(ACCEL)[1] == pytest.approx(1.0)          # clipped at 25
    start(env, EgoSpec(0, 500.0, 2.0))
    assert env.step(HARD_BRAKE)[1] == pytest.approx(0.0)     # clipped at 0


def test_sumo_does_not_alter_the_ego_speed(env):
    # a stopped car close ahead: SUMO would brake a car it drives; ours keeps accelerating
    start(env, EgoSpec(1, 500.0, 10.0), VehicleSpec(1, 540.0, 0.0, 0.1))
    _, _, _, _, info = env.step(ACCEL)
    assert info["ego_speed"] == pytest.approx(11.0)


def test_rear_ending_a_slow_car_collides_terminal(env):
    start(env, EgoSpec(1, 500.0, 25.0), VehicleSpec(1, 540.0, 5.0, 5.0))
    _, r1, term1, _, info1 = env.step(KEEP)        # 15 m gap: close, but no contact yet
    assert not term1 and not info1["collision"] and info1["near_collision"] == ["time_gap"]
    assert r1 == pytest.approx(1.0 - 10.0)
    _, r2, term2, trunc2, info2 = env.step(KEEP)
    assert term2 and not trunc2 and info2["collision"]
    assert info2["reward_terms"]["collision"] == -10.0
    assert r2 == pytest.approx(1.0 - 10.0)          # only r_col on the terminal step
    assert "ego" in libsumo.simulation.getCollidingVehiclesIDList()


def test_lane_change_into_a_car_alongside_collides(env):
    start(env, EgoSpec(1, 500.0, 25.0), VehicleSpec(2, 495.0, 25.0, 25.0))
    _, r, term, _, info = env.step(LEFT)       # 0.8 m across: bodies not touching yet
    assert not term and r == pytest.approx(1.0 - 1.0)
    _, r, term, _, info = env.step(KEEP)       # 1.6 m across: the bodies overlap
    assert term and info["collision"] and r == pytest.approx(1.0 - 10.0)


@pytest.mark.parametrize("lane, action", [(2, LEFT), (0, RIGHT), (2, LEFT + 1), (0, RIGHT + 2)])
def test_changing_lanes_out_of_the_road_is_terminal(env, lane, action):
    start(env, EgoSpec(lane, 500.0, 20.0))
    _, r, term, trunc, info = env.step(action)
    assert term and not trunc and info["off_road"] and not info["collision"]
    assert info["reward_terms"]["collision"] == -10.0 and info["lane_change_started"]
    assert r == pytest.approx(info["ego_speed"] / 25.0 - 1.0 - 10.0)


def test_following_closer_than_2_5_s_is_near_collision_not_terminal(env):
    # bumper gap 50 m at 25 m/s = 2.0 s
    start(env, EgoSpec(1, 500.0, 25.0), VehicleSpec(1, 554.8, 25.0, 25.0))
    for _ in range(3):
        _, r, term, trunc, info = env.step(KEEP)
        assert not term and not trunc and info["near_collision"] == ["time_gap"]
        assert r == pytest.approx(1.0 - 10.0)         # -10 once, although every step
    # bumper gap 65 m = 2.6 s: fine
    start(env, EgoSpec(1, 500.0, 25.0), VehicleSpec(1, 569.8, 25.0, 25.0))
    _, r, _, _, info = env.step(KEEP)
    assert info["near_collision"] == [] and r == pytest.approx(1.0)


def test_time_gap_counts_in_both_lanes_during_a_lane_change(env):
    # 40 m ahead in lane 2 only: no penalty while in lane 1, penalty once the ego straddles
    start(env, EgoSpec(1, 500.0, 25.0), VehicleSpec(2, 544.8, 25.0, 25.0))
    assert env.step(KEEP)[4]["near_collision"] == []
    _, r, _, _, info = env.step(LEFT)
    assert info["near_collision"] == ["time_gap"] and r == pytest.approx(1.0 - 1.0 - 10.0)


def test_cutting_in_front_of_a_faster_car_that_brakes_hard(env):
    ego, fast = EgoSpec(1, 500.0, 25.0), VehicleSpec(2, 464.0, 32.0, 32.0)   # 20 m behind the ego's rear
    start(env, ego, fast)
    events = [env.step(KEEP)[4]["near_collision"] for _ in range(4)]
    assert events == [[]] * 4                          # staying in lane: it just passes
    start(env, ego, fast)
    _, r1, _, _, info1 = env.step(LEFT)
    assert info1["near_collision"] == [] and r1 == pytest.approx(1.0 - 1.0)
    v_before = libsumo.vehicle.getSpeed("v00")
    _, r2, term, _, info2 = env.step(KEEP)
    assert v_before - libsumo.vehicle.getSpeed("v00") > 4.5
    assert "emergency_brake" in info2["near_collision"] and not term
    assert r2 == pytest.approx(1.0 - 10.0)


def test_lane_change_costs_1_takes_4_steps_and_cannot_be_aborted(env):
    start(env, EgoSpec(0, 500.0, 20.0))
    _, r, _, _, info = env.step(LEFT)
    assert r == pytest.approx(0.8 - 1.0) and info["lane_change_started"]
    ys = [libsumo.vehicle.getPosition("ego")[1]]
    states = [info["lane_changing"]]
    for _ in range(3):                                  # try to abort / change again: ignored
        obs, r, term, _, info = env.step(RIGHT)
        assert r == pytest.approx(0.8) and not info["lane_change_started"] and not term
        ys.append(libsumo.vehicle.getPosition("ego")[1])
        states.append(info["lane_changing"])
    assert ys == pytest.approx([-7.2, -6.4, -5.6, -4.8])   # lane 0 centre -8.0 to lane 1 centre -4.8
    assert states == [True, True, True, False] and obs[2] == 0.0
    assert libsumo.vehicle.getLaneIndex("ego") == 1
    _, r, _, _, info = env.step(RIGHT)                  # a new command after the 4 steps counts
    assert info["lane_change_started"] and r == pytest.approx(0.8 - 1.0)


def test_the_authors_rule_charges_every_lateral_command_mid_change_included():
    """env.lc_cost_mid_change (issue 25's arm L1): an ignored lateral command costs r_lc too, a
    stay command costs nothing, and the change itself goes on as it would."""
    env = HighwayEnv(EnvConfig(lc_cost_mid_change=True))
    try:
        start(env, EgoSpec(0, 500.0, 20.0))
        rewards = [env.step(a)[1] for a in (LEFT, RIGHT, KEEP, RIGHT)]
        assert rewards == pytest.approx([0.8 - 1.0, 0.8 - 1.0, 0.8, 0.8 - 1.0])
        assert libsumo.vehicle.getLaneIndex("ego") == 1      # the ignored commands changed nothing else
    finally:
        env.close()


def test_lane_change_state_in_observation(env):
    start(env, EgoSpec(1, 500.0, 20.0), VehicleSpec(0, 600.0, 20.0, 20.0))
    signs = [env.step(RIGHT if k == 0 else KEEP)[0][2] for k in range(5)]
    assert signs == [-1.0, -1.0, -1.0, 0.0, 0.0]


def test_time_out_is_truncation_not_termination(env):
    start(env, EgoSpec(1, 500.0, 25.0))
    for k in range(1, 101):
        _, r, term, trunc, info = env.step(KEEP)
        assert not term and r == pytest.approx(1.0) and info["step"] == k
        assert trunc == (k == 100)
    with pytest.raises(RuntimeError, match="ended at step 100"):
        env.step(KEEP)


def episodes_digest(env, seeds, stay_on_road: bool) -> str:
    """sha256 over every observation, reward, flag and info of seeded episodes under a seeded
    random policy (`stay_on_road`: a lateral action that would leave the road becomes the
    same acceleration in lane, so episodes run into traffic, lane changes and time-outs)."""
    import hashlib

    import numpy as np
    rng, h = np.random.default_rng(0), hashlib.sha256()
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        h.update(obs.tobytes())
        done = False
        while not done:
            a = int(rng.integers(10))
            lane = round((float(obs[0]) + 1.0) / 2.0 * (CFG.n_lanes - 1))
            if stay_on_road and ((a in (4, 5, 6) and lane == CFG.n_lanes - 1) or (a >= 7 and lane == 0)):
                a = (0, 1, 2)[(a - 4) % 3]
            obs, r, term, trunc, info = env.step(a)
            h.update(obs.tobytes())
            # info's "action" and "sumo_drove" (the sumo fallback's) came after the pins: left out,
            # so the pins still say the env moves exactly as before
            h.update(repr((r, term, trunc, sorted((k, v) for k, v in info.items()
                                                  if k not in ("action", "sumo_drove")))).encode())
            done = term or trunc
    return h.hexdigest()[:16]


def test_episodes_are_pinned(env):
    """Pins the env's whole output (observations bit for bit, rewards, infos) on seeded
    episodes, so a speed-up that changes behaviour fails here.  Recorded with libsumo 1.28.0
    on the env before its speed-ups (unchanged by them); re-recorded when the surrounding cars
    took the authors' LC2013 parameters (SPEC §5: lcKeepRight 0, lcSpeedGainRight 1).  Another
    SUMO version may move vehicles differently: then re-record, after checking why."""
    assert episodes_digest(env, range(200), stay_on_road=False) == PINNED_RANDOM_POLICY
    assert episodes_digest(env, range(20), stay_on_road=True) == PINNED_ON_ROAD_POLICY


PINNED_RANDOM_POLICY = "760a3d31b0366aac"
PINNED_ON_ROAD_POLICY = "49aa4670ba5c6d52"


def test_other_drivers_use_the_authors_lane_change_parameters(env):
    """SPEC §5: no pull to the right and the same wish to overtake on either side, for the
    surrounding cars and the SUMO-driver ego alike (SUMO's defaults are 1 and 0.1)."""
    env.reset(seed=1)
    for vehicle in ("v00", "v24"):
        assert libsumo.vehicle.getParameter(vehicle, "laneChangeModel.lcKeepRight") == "0.00"
        assert libsumo.vehicle.getParameter(vehicle, "laneChangeModel.lcSpeedGainRight") == "1.00"
    env.close()
    sumo_ego = HighwayEnv(CFG, ego_driver="sumo")
    try:
        sumo_ego.reset(seed=1)
        assert libsumo.vehicle.getParameter("ego", "laneChangeModel.lcKeepRight") == "0.00"
        assert libsumo.vehicle.getParameter("ego", "laneChangeModel.lcSpeedGainRight") == "1.00"
    finally:
        sumo_ego.close()
