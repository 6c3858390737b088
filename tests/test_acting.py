"""The policy room: uncertainty math and the action rules (policy/rules.py) on hand-made Q,
epsilon, the numpy acting network (policy/acting_network.py) against the torch one."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rpf.common.config import ALGOS, AgentConfig
from rpf.learner import network as net
from rpf.learner.agent import EnsembleAgent
from rpf.policy import (
    ActingNetwork,
    WeightsError,
    acting_state,
    check_rule_fits,
    choose_action,
    confidence,
    ensemble_stats,
    epsilon,
)
from rpf.policy.spaces import MASK, N_SLOTS, OBS_DIM, SAFE_ACTION, VEHICLES


def safe(q: np.ndarray, c_v_safe: float) -> tuple[int, bool]:
    d = choose_action(q, "safe", c_v_safe=c_v_safe)
    return d.action, d.fell_back


def eps_greedy(q_member: np.ndarray, eps: float, rng: np.random.Generator) -> int:
    return choose_action(q_member[None], "epsilon", eps=eps, rng=rng).action


def q_from(columns: dict[int, list[float]], k: int = 4, base: float = 10.0) -> np.ndarray:
    """[K, 10] Q with every action at `base` for all members unless given per member."""
    q = np.full((k, 10), base)
    for a, values in columns.items():
        q[:, a] = values
    return q


def test_stats_use_population_std_and_abs_mean():
    q = q_from({0: [9.0, 11.0, 9.0, 11.0], 1: [-9.0, -11.0, -9.0, -11.0]})
    mean, std, c_v = ensemble_stats(q)
    assert mean[0] == 10.0 and std[0] == 1.0 and c_v[0] == pytest.approx(0.1)
    assert mean[1] == -10.0 and c_v[1] == pytest.approx(0.1)          # |mean|
    assert c_v[2] == 0.0
    zero_mean = ensemble_stats(q_from({0: [-1.0, 1.0, -1.0, 1.0]}))[2][0]
    assert zero_mean == np.inf
    batch = np.stack([q, q * 2])
    assert ensemble_stats(batch)[2].shape == (2, 10)


def test_safe_rule_falls_back_when_every_action_is_uncertain():
    q = np.array([[10.0 + i for i in range(10)], [12.0 + i for i in range(10)]])   # every c_v >= 0.05
    assert safe(q, 0.02) == (SAFE_ACTION, True)


def test_safe_rule_prefers_the_best_certain_action_over_a_better_uncertain_one():
    q = q_from({5: [30.0, 10.0, 30.0, 10.0],          # mean 20, c_v 0.5: unsafe
                2: [15.0, 15.1, 14.9, 15.0],          # mean 15, c_v ~0.005: safe and best of the safe
                3: [5.0, 5.0, 5.0, 5.0]})
    assert choose_action(q, "greedy").action == 5 and choose_action(q, "safe", c_v_safe=0.02).greedy == 5
    assert safe(q, 0.02) == (2, False)
    # the threshold is strict: c_v == c_v_safe does not qualify
    c_v2 = ensemble_stats(q)[2][2]
    assert safe(q, c_v2)[0] != 2


def test_confidence_is_one_at_c_v_min_and_zero_at_c_v_safe():
    np.testing.assert_allclose(confidence(np.array([0.01, 0.015, 0.02, 0.03]), 0.01, 0.02), [1.0, 0.5, 0.0, -1.0])
    with pytest.raises(ValueError, match="must exceed"):
        confidence(0.1, 0.02, 0.01)


def test_epsilon_schedule_is_linear_then_flat():
    cfg = AgentConfig(algo="dqn")
    assert epsilon(0, cfg) == 1.0
    assert epsilon(500_000, cfg) == pytest.approx(0.525)
    assert epsilon(1_000_000, cfg) == pytest.approx(0.05)
    assert epsilon(3_000_000, cfg) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="step"):
        epsilon(-1, cfg)


def test_epsilon_greedy_extremes():
    rng = np.random.default_rng(0)
    q = np.arange(10.0)
    assert all(eps_greedy(q, 0.0, rng) == 9 for _ in range(50))
    counts = np.bincount([eps_greedy(q, 1.0, rng) for _ in range(5000)], minlength=10)
    assert counts.min() > 400 and counts.max() < 600                 # uniform
    with pytest.raises(ValueError, match="epsilon"):
        eps_greedy(q, 1.5, rng)


def _obs(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, OBS_DIM)).astype(np.float32)
    obs[:, MASK] = rng.random((n, N_SLOTS)) < 0.6
    obs[0, MASK] = 0.0
    obs[1, MASK] = 1.0
    return obs


@pytest.mark.parametrize("algo", ALGOS)
def test_acting_network_equals_the_torch_network_with_prior(algo):
    agent = EnsembleAgent(AgentConfig(algo=algo, n_members=4), seed=3)
    acting = ActingNetwork(agent.acting_state())
    obs = _obs(12, seed=1)
    with torch.no_grad():
        t = torch.from_numpy(obs)
        ref = net.forward_shared(agent.online_params(), t)
        if agent.has_prior:
            ref = ref + agent.beta * net.forward_shared(agent.prior_params(), t)
    for i in range(len(obs)):
        np.testing.assert_allclose(acting.q_values(obs[i]), ref[i].numpy(), atol=1e-4, rtol=1e-5)


def test_acting_network_ignores_absent_slots():
    acting = ActingNetwork(EnsembleAgent(AgentConfig(n_members=2)).acting_state())
    obs = _obs(4, seed=2)
    other = obs.copy()
    absent = np.repeat(other[:, MASK] == 0, 4, axis=1)
    other[:, VEHICLES] = np.where(absent, 0.77, other[:, VEHICLES])
    for i in range(len(obs)):
        np.testing.assert_array_equal(acting.q_values(obs[i]), acting.q_values(other[i]))


def test_acting_state_is_validated_with_the_bad_name():
    state = EnsembleAgent(AgentConfig(n_members=3)).acting_state()
    assert all(v.dtype == np.float32 and v.flags.c_contiguous for v in state.values())
    for mutate, match in ((lambda s: s.pop("prior.w2"), "missing.*prior.w2"),
                          (lambda s: s.update({"online.b3": np.zeros((3, 65), np.float32)}), "online.b3: shape"),
                          (lambda s: s.update({"online.w4": s["online.w4"].astype(np.float64)}),
                           "online.w4: expected a float32"),
                          (lambda s: s.update({"junk": np.zeros(1, np.float32)}), "unexpected.*junk")):
        bad = dict(state)
        mutate(bad)
        with pytest.raises(WeightsError, match=match):
            ActingNetwork(bad)
    acting = ActingNetwork(state)
    before = acting.q_values(_obs(2, 0)[1])
    with pytest.raises(WeightsError):
        acting.load({"beta": np.float32(50.0)})
    np.testing.assert_array_equal(acting.q_values(_obs(2, 0)[1]), before)   # old weights kept


def test_action_rules_on_a_real_network():
    cfg = AgentConfig(n_members=3)
    net_ = ActingNetwork(EnsembleAgent(cfg).acting_state())
    obs = _obs(3, seed=4)[2]
    q = net_.q_values(obs)
    assert choose_action(q, "member", member=1).action == int(np.argmax(q[1]))
    assert choose_action(q, "greedy").action == int(np.argmax(q.mean(0)))
    d = choose_action(q, "safe", c_v_safe=0.02)
    assert (d.action, d.fell_back) == safe(q, 0.02) and d.q is q
    assert choose_action(q[:1], "epsilon", eps=0.0, rng=np.random.default_rng(0)).action == int(np.argmax(q[0]))
    with pytest.raises(ValueError, match="member"):
        choose_action(q, "member", member=3)
    with pytest.raises(ValueError, match="random generator"):
        choose_action(q, "epsilon", eps=0.5)
    with pytest.raises(ValueError, match="action rule"):
        choose_action(q, "careful")


def test_rules_that_a_network_cannot_follow_are_refused_up_front():
    check_rule_fits("safe", 10, 0.02)
    with pytest.raises(ValueError, match="K >= 2"):
        check_rule_fits("safe", 1, 0.02)
    with pytest.raises(ValueError, match="c_v_safe"):
        check_rule_fits("greedy", 10, -1.0)
    with pytest.raises(ValueError, match="action rule"):
        check_rule_fits("careful", 10, 0.02)


def test_acting_state_from_flat_vectors_matches_the_learner_layout():
    agent = EnsembleAgent(AgentConfig(n_members=3), seed=5)
    state = acting_state(agent.online.detach().numpy(), agent.prior.numpy(), 3, agent.beta)
    ref = agent.acting_state()
    assert sorted(state) == sorted(ref)
    for name, arr in ref.items():
        np.testing.assert_array_equal(state[name], arr)
    with pytest.raises(WeightsError, match="expected"):
        acting_state(agent.online.detach().numpy()[:-1], None, 3, 0.0)
    with pytest.raises(WeightsError, match="prior"):
        acting_state(agent.online.detach().numpy(), None, 3, 50.0)


def test_every_decision_carries_the_greedy_action_and_the_legal_set():
    q = q_from({5: [30.0, 10.0, 30.0, 10.0], 2: [15.0, 15.1, 14.9, 15.0]})
    everything = np.arange(10)
    for rule, kw in (("member", {"member": 1}), ("greedy", {}), ("safe", {"c_v_safe": 0.02}),
                     ("epsilon", {"eps": 0.0, "rng": np.random.default_rng(0)})):
        d = choose_action(q, rule, **kw)
        assert d.greedy == 5 and d.legal.all() and d.q is q
        d = choose_action(q, rule, canon=np.where(everything == 5, 2, everything), **kw)   # 5 is 2 here
        assert d.greedy == 2 and not d.legal[5] and d.legal.sum() == 9 and d.action != 5


def test_the_safe_fallback_is_a_safes_legal_equivalent_and_the_same_with_every_action_legal():
    q = np.array([[10.0 + i for i in range(10)], [12.0 + i for i in range(10)]])   # every c_v >= 0.05
    assert safe(q, 0.02) == (SAFE_ACTION, True)
    standing = np.array([0, 1, 0, 0, 4, 5, 4, 7, 8, 7])       # -1 and -4 are 0 when standing still
    d = choose_action(q, "safe", c_v_safe=0.02, canon=standing)
    assert (d.action, d.fell_back) == (0, True)
    d = choose_action(q, "safe", c_v_safe=0.02, canon=np.arange(10))
    assert (d.action, d.fell_back) == (SAFE_ACTION, True)
