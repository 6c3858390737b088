"""results/max_bias.py, the registered max-bias test (docs/SPEC.md §6): the identity on made-up
ensembles, its hand-worked case, the verdict's outcomes, and real libsumo episodes (the
identity on recorded steps, a branch that takes pi's own action changes nothing)."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from eval_helpers import new_agent, save_run_checkpoint

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "results"))
import max_bias  # noqa: E402

from rpf.actors.environment_loop import run_episode  # noqa: E402
from rpf.actors.policy_actor import PolicyActor  # noqa: E402
from rpf.common.config import load_config  # noqa: E402
from rpf.evaluation.value_calibration import value_env_config  # noqa: E402
from rpf.highway.env import HighwayEnv  # noqa: E402
from rpf.highway.episode_seeds import TEST_SEEDS  # noqa: E402
from rpf.policy.acting_checkpoint import read_acting_checkpoint  # noqa: E402


def _random_episode(rng, n=40, k=5, a=9):
    q = rng.normal(50, 10, size=(n, k, a))
    legal = rng.random((n, a)) < 0.7
    legal[:, 0] = True
    action = np.array([rng.choice(np.flatnonzero(row)) for row in legal])
    return q, legal, action, rng.random(n)


def test_the_identity_holds_for_every_member():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, legal, action, reward = _random_episode(rng)
        d = max_bias.decompose(q, legal, action, reward, 0.99)
        np.testing.assert_allclose(d["A"] + d["B"] + d["T"], d["error"], rtol=0, atol=1e-9)
        assert np.all(d["gap"] >= 0)


def test_a_single_network_acting_greedily_has_no_max_term():
    rng = np.random.default_rng(4)
    q, legal, _, reward = _random_episode(rng, k=1)
    action = np.argmax(np.where(legal, q[:, 0], -np.inf), axis=1)
    d = max_bias.decompose(q, legal, action, reward, 0.99)
    assert d["B"][0] == 0.0 and np.all(d["gap"] == 0)
    np.testing.assert_allclose(d["A"] + d["T"], d["error"], atol=1e-9)


def test_a_hand_worked_case():
    # one member, two steps, two actions; pi takes action 0 at both, the member prefers 1 at t = 1
    q = np.array([[[10.0, 2.0]], [[4.0, 6.0]]])
    legal = np.ones((2, 2), bool)
    d = max_bias.decompose(q, legal, np.array([0, 0]), np.array([1.0, 2.0]), 0.5)
    # G = 1 + 0.5 * 2 = 2; delta_0 = 10 - 1 - 0.5 * 6 = 6; B = 0.5 * (6 - 4) = 1; T = 0.5 * (4 - 2) = 1
    assert float(d["G"]) == 2.0
    assert d["A"][0] == 6.0 and d["B"][0] == 1.0 and d["T"][0] == 1.0 and d["error"][0] == 8.0


def test_an_illegal_action_is_refused():
    q = np.zeros((2, 1, 3))
    legal = np.array([[True, False, True], [True, True, True]])
    with pytest.raises(ValueError, match="legal set"):
        max_bias.decompose(q, legal, np.array([1, 0]), np.zeros(2), 0.99)


def _summary(errors, bs, advs=(), gaps=()):
    rows = [{"G": 50.0, "error": e, "A": e - b, "B": b, "T": 0.0, "differs_share": 0.1} for e, b in zip(errors, bs)]
    draws = [{"adv": a, "gap": g} for a, g in zip(advs, gaps)]
    return max_bias.summarise(rows, draws, 10, "x")


def test_the_verdict_has_three_outcomes():
    rng = np.random.default_rng(5)
    e = rng.normal(10, 1, 60)
    mostly_max = _summary(e, 0.9 * e, advs=rng.normal(0.05, 0.02, 60), gaps=np.ones(60))
    assert mostly_max["s"] == pytest.approx(0.9) and mostly_max["verdict"] == "supported"
    mostly_residual = _summary(e, 0.2 * e, advs=rng.normal(0.05, 0.02, 60), gaps=np.ones(60))
    assert mostly_residual["verdict"] == "refuted"
    real_advantage = _summary(e, 0.9 * e, advs=rng.normal(0.9, 0.02, 60), gaps=np.ones(60))
    assert real_advantage["f_ci"][0] > 0.5 and real_advantage["verdict"] == "refuted"
    half = _summary(e, 0.5 * e + rng.normal(0, 2, 60), advs=rng.normal(0.05, 0.02, 60), gaps=np.ones(60))
    assert half["s_ci"][0] < 0.5 < half["s_ci"][1] and half["verdict"] == "not settled"
    assert _summary(e, 0.9 * e)["verdict"] == "not settled"          # no branches: f unknown
    assert _summary(-e, 0.9 * e)["verdict"].startswith("no overestimate")


def test_real_episodes_decompose_and_a_branch_on_pis_own_action_changes_nothing(tmp_path):
    """A random RPF ensemble on real libsumo: the identity on recorded steps, and the replay."""
    ckpt = save_run_checkpoint(tmp_path / "run", new_agent("rpf", seed=1), 1000)
    cfg = load_config(None, ["eval.value_horizon=40"])
    ck = read_acting_checkpoint(ckpt)
    env = HighwayEnv(value_env_config(cfg.env, cfg.eval.value_horizon))
    actor = PolicyActor(ck.net, "greedy", cfg.agent, legal_lanes=ck.legal_lanes)
    try:
        ep = max_bias.record(env, actor, TEST_SEEDS[0], 40)
        d = max_bias.decompose(ep.q, ep.legal, ep.action, ep.reward, cfg.agent.gamma)
        np.testing.assert_allclose(d["A"] + d["B"] + d["T"], d["error"], atol=1e-6)
        t = len(ep.action) // 2
        same = run_episode(env, max_bias.BranchActor(actor, t, int(ep.action[t]), ep.obs[t]), seed=ep.seed,
                           max_steps=40)
        assert [s.reward for s in same.steps] == ep.reward.tolist()
        with pytest.raises(RuntimeError, match="not the recorded one"):
            run_episode(env, max_bias.BranchActor(actor, t, int(ep.action[t]), ep.obs[t] + 1.0), seed=ep.seed,
                        max_steps=40)
        out = max_bias.analyse(cfg, ckpt, 2, control=True)
        (tmp_path / "out.json").write_text(json.dumps(out))
        assert max_bias.main(["--report", str(tmp_path / "out.json")]) == 0
        assert out["episodes"] == 2 and out["k"] == 10 and out["draws"] == 2    # a random ensemble disagrees
        for d in out["branches"]:
            assert d["t"] < max_bias.BRANCH_T_MAX and d["gap"] > 0 and np.isfinite(d["adv_random"])
        assert "mean_adv_random" in out and isinstance(out["verdict"], str)
    finally:
        env.close()


def test_question_one_is_the_slope_over_the_last_million():
    rows = {t: {"overestimation_ratio": str(1.0 + 0.1 * t / 1e6)} for t in range(3_000_000, 5_000_001, 50_000)}
    rows[4_500_000]["overestimation_ratio"] = "nan"                  # an evaluation without a reference
    slope, n = max_bias.ratio_slope(rows)
    assert slope == pytest.approx(0.1) and n == 20
    assert math.isnan(max_bias.ratio_slope({4_000_000: rows[4_000_000]})[0])
    text = max_bias.levels([REPO / "results" / "runs" / "grid5m" / "dqn_seed0"])
    assert "| dqn_seed0 | 21 |" in text
