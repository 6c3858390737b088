"""Out-of-distribution scenarios on real libsumo: exact placement, the paper's timings, reports."""
from __future__ import annotations

import json
import math

import libsumo
import numpy as np
import pytest

from eval_helpers import new_agent, save_run_checkpoint
from rpf.actors.environment_loop import run_episode
from rpf.actors.policy_actor import FunctionActor
from rpf.common.config import RunConfig
from rpf.evaluation.ood.suite import CASES, keep_lanes, run_ood_suite
from rpf.evaluation.outputs import read_csv
from rpf.highway.env import HighwayEnv
from rpf.highway.scenario import ONCOMING
from rpf.highway.sumo_net import ROAD_SPEED_LIMIT
from rpf.highway.trajectory import read_frame, road_layout, sumo_lane_centres
from rpf.policy.spaces import MASK, VEHICLES

CFG = RunConfig()


@pytest.fixture
def env():
    e = HighwayEnv(CFG.env)
    yield e
    e.close()


@pytest.mark.parametrize("name", sorted(CASES))
def test_scenario_places_every_vehicle_exactly(env, name):
    case = CASES[name]
    sc = case.scenario
    env.reset(options={"scenario": sc})
    keep_lanes(env.sumo, case.lane_changes_off)
    veh = libsumo.vehicle
    assert veh.getIDCount() == 1 + len(sc.vehicles)
    assert veh.getPosition("ego")[0] == pytest.approx(sc.ego.position, abs=1e-6)
    assert veh.getLaneIndex("ego") == sc.ego.lane and veh.getSpeed("ego") == pytest.approx(sc.ego.speed)
    for i, spec in enumerate(sc.vehicles):
        vid = f"v{i:02d}"
        assert veh.getPosition(vid)[0] == pytest.approx(spec.position, abs=1e-6), vid
        assert veh.getLaneIndex(vid) == spec.lane, vid
        assert veh.getRoadID(vid) == ("oncoming" if spec.direction == ONCOMING else "highway"), vid
        assert veh.getSpeed(vid) == pytest.approx(spec.speed, abs=1e-9), vid
        assert veh.getSpeedFactor(vid) * ROAD_SPEED_LIMIT == pytest.approx(spec.desired_speed), vid
        if i in case.lane_changes_off:
            assert veh.getLaneChangeMode(vid) == 0, vid
    # the road layout used for pictures matches SUMO's lane centres
    centres = sumo_lane_centres(env.sumo)
    layout = road_layout(CFG.env, sc.network)
    assert sorted(lane["y"] for lane in layout["lanes"]) == pytest.approx(sorted(centres.values()))


def Keep() -> FunctionActor:
    """Stay in lane at constant speed (action 0), no Q values."""
    return FunctionActor(lambda obs: 0, "keep")


def test_standstill_car_enters_the_sensor_range_at_t4_and_nobody_changes_lanes(env):
    case = CASES["standstill"]
    sc = case.scenario
    obs, _ = env.reset(options={"scenario": sc})
    keep_lanes(env.sumo, case.lane_changes_off)
    seen = []
    for _ in range(6):
        # the stopped car: same lane (dy = 0), standing (dv = -25/20, clipped to -1), dx > 0
        slots = obs[VEHICLES].reshape(25, 4)[obs[MASK] > 0.5]
        seen.append(bool(((slots[:, 1] == 0) & (slots[:, 2] == -1.0) & (slots[:, 0] > 0)).any()))
        obs, *_ = env.step(0)
    assert seen == [False] * 4 + [True] * 2
    for _ in range(6):
        env.step(0)
    lanes = [libsumo.vehicle.getLaneIndex(f"v{i:02d}") for i in range(1, 6)]
    assert lanes == [1] * 5
    assert libsumo.vehicle.getSpeed("v00") < 0.01


def test_speeding_car_keeps_55_m_per_s(env):
    res = run_episode(env, Keep(), scenario=CASES["speeding"].scenario, max_steps=4, record_frames=True)
    speeds = [next(r["v"] for r in f["vehicles"] if r["id"] == "v01") for f in res.frames]
    assert speeds == pytest.approx([55.0] * 5)
    assert next(r for r in res.frames[0]["vehicles"] if r["id"] == "v01")["desired"] == pytest.approx(55.0)


def test_oncoming_cars_drive_against_the_ego(env):
    res = run_episode(env, Keep(), scenario=CASES["oncoming"].scenario, max_steps=3, record_frames=True)
    onc = [r for r in res.frames[-1]["vehicles"] if r["direction"] < 0]
    assert len(onc) == 5 and all(r["v"] == pytest.approx(-25.0) for r in onc)
    assert all(r["y"] == pytest.approx(CFG.env.n_lanes * CFG.env.lane_width) for r in onc)
    assert read_frame(CFG.env, env.sumo)["vehicles"][0]["id"] == "ego"


def test_ood_suite_reports_collision_gap_and_cv_per_action(tmp_path):
    rpf = save_run_checkpoint(tmp_path / "rpf", new_agent("rpf", seed=5), 50_000)
    dqn = save_run_checkpoint(tmp_path / "dqn", new_agent("dqn", seed=6), 50_000)
    out = tmp_path / "ood"
    rows = run_ood_suite(CFG, rpf, dqn, out, cases=["standstill", "speeding"], steps=6)
    assert [(r["case"], r["agent"]) for r in rows] == [
        (c, a) for c in ("standstill", "speeding") for a in ("dqn", "rpf_greedy", "rpf_safe")]
    assert json.loads((out / "summary.json").read_text())[0]["case"] == "standstill"
    for r in rows:
        assert isinstance(r["collision"], bool) and 1 <= r["steps"] <= 6
        assert r["min_gap"] == min(r["min_gap_ahead"], r["min_gap_behind"]) and not math.isnan(r["min_gap"])
    full = json.loads((out / "standstill_rpf_safe.json").read_text())
    assert len(full["frames"]) == full["steps"] + 1 and full["frames"][0]["vehicles"][0]["id"] == "ego"
    steps = read_csv(out / "standstill_rpf_safe.csv")
    cv = np.array([[float(s[f"cv_{a}"]) for a in range(10)] for s in steps])
    # c_v of the legal actions (agent.legal_actions, the default); an action with an exact equivalent
    # in its state is not offered, its c_v not counted (nan)
    assert np.isfinite(cv).any(axis=1).all()
    fell_back = [bool(int(s["fell_back"])) for s in steps]
    assert fell_back == [bool((row[np.isfinite(row)] >= 0.02).all()) for row in cv]   # the safe rule, per step
    for s, row in zip(steps, cv):
        if not int(s["fell_back"]):
            assert row[int(s["action"])] < 0.02
    dqn_steps = read_csv(out / "standstill_dqn.csv")
    assert all(s["cv_0"] == "nan" for s in dqn_steps) and all(s["q_0"] != "nan" for s in dqn_steps)
    with pytest.raises(ValueError, match="K=1"):
        run_ood_suite(CFG, dqn, None, out, cases=["standstill"])
    with pytest.raises(ValueError, match="unknown OOD case"):
        run_ood_suite(CFG, rpf, None, out, cases=["tsunami"])
