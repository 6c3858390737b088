"""Value calibration (evaluation/value_calibration.py): the figures on hand-made episodes, the long
road that changes nothing in the first 100 steps, and a real evaluation that reports them."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from eval_helpers import new_agent, save_run_checkpoint
from rpf.actors.environment_loop import EpisodeResult, StepRecord, run_episode
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import EnvConfig, load_config
from rpf.evaluation.evaluator import CheckpointEvaluator
from rpf.evaluation.value_calibration import (
    VALUE_ROAD_M,
    discounted,
    earliest_reversals,
    step_values,
    value_env_config,
)
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.acting_checkpoint import read_acting_checkpoint

REPO = Path(__file__).resolve().parents[1]


def _episode(q: list[list[float]], rewards: list[float], lane_changes: list[int]) -> EpisodeResult:
    steps = [StepRecord(t, 0, False, 20.0, math.nan, math.nan, r, [], q_members=np.array(qm), lane_change=lc)
             for t, (qm, r, lc) in enumerate(zip(q, rewards, lane_changes))]
    return EpisodeResult(seed=1, ret=sum(rewards), length=len(steps), collision=False, off_road=False,
                         lane_changes=sum(bool(x) for x in lane_changes), near_time_gap=0, near_emergency_brake=0,
                         steps=steps)


def test_the_figures_on_hand_made_episodes():
    assert discounted([1.0, 1.0, 1.0], 0.5) == 1.75
    # two members offset by 20 everywhere, one state-dependent wobble; values 90..130 against a bound of 100
    q = [[90.0, 110.0], [95.0, 115.0], [110.0, 130.0], [95.0, 115.0]]
    ep = _episode(q, [0.5, 0.5, 0.5, 0.5], [1, 0, 0, 0])
    v = step_values([ep], 0.99, 4)
    assert v["q_chosen_mean"] == pytest.approx(107.5) and v["q_realised_value"] == pytest.approx(50.0)
    assert v["q_above_bound_share"] == pytest.approx(5 / 8)          # 110, 115, 110, 130, 115 > 100
    assert v["member_offset_std"] == pytest.approx(10.0)              # levels 97.5 and 117.5
    assert v["member_offset_share"] == pytest.approx(1.0)             # all of the spread is the offset
    # lane changes at t = 0 (left), 4 (right: the earliest reversal), 8 (right: the same way), 13 (left: later)
    lcs = [0] * 14
    lcs[0], lcs[4], lcs[8], lcs[13] = 1, -1, -1, 1
    ep = _episode([[1.0]] * 14, [1.0] * 14, lcs)
    assert earliest_reversals([ep], 4) == 1
    assert step_values([ep], 0.99, 4)["lane_change_earliest_reversal_share"] == pytest.approx(1 / 4)


def test_the_long_road_changes_nothing_in_the_first_100_steps():
    long_cfg = value_env_config(EnvConfig(), 460)
    assert long_cfg.road_length == VALUE_ROAD_M and long_cfg.max_steps == 460
    assert value_env_config(EnvConfig(), 0) == EnvConfig()
    ck = read_acting_checkpoint(REPO / "results" / "models" / "rpf_seed0.pt")
    runs = []
    for cfg in (EnvConfig(), long_cfg):
        env = HighwayEnv(cfg)
        try:
            runs.append([run_episode(env, PolicyActor(ck.net, "greedy"), seed=s, max_steps=100)
                         for s in TEST_SEEDS[:3]])
        finally:
            env.close()
    for a, b in zip(*runs):
        assert [s.action for s in a.steps] == [s.action for s in b.steps] and a.ret == b.ret and a.length == 100


def test_a_greedy_evaluation_reports_the_value_calibration(tmp_path):
    run = tmp_path / "run"
    cfg = load_config(None, [f"run_dir={run}", "eval.n_episodes=3", "eval.value_episodes=2", "eval.value_horizon=150"])
    rpf = save_run_checkpoint(run, new_agent("rpf", seed=1), 50_000)
    dqn = save_run_checkpoint(run, new_agent("dqn", seed=2), 100_000)
    ev = CheckpointEvaluator(cfg, tmp_path / "cache")
    try:
        s, d, safe = ev.evaluate(rpf, "greedy"), ev.evaluate(dqn, "greedy"), ev.evaluate(rpf, "safe", 1.0)
    finally:
        ev.close()
    for summary in (s, d):
        assert summary["value_reference_episodes"] == 2 and summary["value_reference_horizon"] == 150
        assert math.isfinite(summary["value_predicted_mean"]) and math.isfinite(summary["value_reference_mean"])
        assert summary["n_steps"] <= 3 * 100                             # the test episodes kept their 100 steps
    assert s["value_predicted_member_min"] < s["value_predicted_member_max"]      # ten members
    assert d["value_predicted_member_min"] == d["value_predicted_member_max"] == d["value_predicted_mean"]
    assert "overestimation_ratio" not in safe and "q_chosen_mean" in safe          # the reference: greedy only
