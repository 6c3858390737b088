"""EnsembleAgent: the Double-DQN update against autograd, member independence, prior, target, learning."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from learner_helpers import make_batch
from rpf.common.config import AgentConfig
from rpf.learner import network as net
from rpf.learner.agent import EnsembleAgent
from rpf.learner.process import init_learner_process
from rpf.learner.reference import reference_step
from rpf.policy import ActingNetwork, ensemble_stats, spaces
from rpf.policy.spaces import MASK, OBS_DIM
from rpf.wire.batches import BatchError, SampledBatch


@pytest.mark.parametrize("algo,given", [("rpf", True), ("rpf", False), ("dqn", False)])
def test_update_gradient_and_step_equal_autograd_and_adam(algo, given):
    cfg = AgentConfig(algo=algo, n_members=3)
    agent = EnsembleAgent(cfg, seed=1)
    agent.target.add_(0.01)                       # target != online, to see who evaluates
    agent.load_state_dict(agent.state_dict())
    batch = make_batch(agent.k, 16, seed=2)
    ref = reference_step(agent, batch)              # learner/reference.py: the step with autograd
    if given:
        batch = dataclasses.replace(batch, prior=_prior_of(agent, batch))
    stats = agent.update(batch)
    assert stats.loss.shape == (agent.k,)
    assert np.isclose(stats.loss.sum(), ref.loss, rtol=1e-5)
    torch.testing.assert_close(agent.online.grad, ref.grad, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(agent.online.detach(), ref.online, atol=1e-6, rtol=0)


def test_member_gradient_depends_only_on_its_own_batch():
    agent = EnsembleAgent(AgentConfig(n_members=4))
    batch = make_batch(4, 8, seed=3)
    agent.update(batch)
    before = net.views(agent.online.grad.clone(), 4)
    agent.load_state_dict(EnsembleAgent(AgentConfig(n_members=4)).state_dict())
    changed = dataclasses.replace(batch, obs=batch.obs.copy(), reward=batch.reward.copy())
    changed.obs[2] = make_batch(4, 8, seed=4).obs[2]
    changed.reward[2] += 1.0
    agent.update(changed)
    after = net.views(agent.online.grad, 4)
    for name in spaces.LAYER_SHAPES:
        for k in (0, 1, 3):
            assert torch.equal(before[name][k], after[name][k]), (name, k)
        assert not torch.equal(before[name][2], after[name][2]), name


def test_prior_is_never_trained_and_target_moves_only_at_sync():
    cfg = AgentConfig(n_members=3, target_update_period=3)
    agent = EnsembleAgent(cfg)
    assert all(p is agent.online for g in agent.optimizer.param_groups for p in g["params"])
    assert not agent.prior.requires_grad
    prior0, target0 = agent.prior.clone(), agent.target.clone()
    for i in range(1, 7):
        stats = agent.update(make_batch(3, 8, seed=10 + i))
        assert torch.equal(agent.prior, prior0)
        assert stats.target_synced == (i % 3 == 0)
        if i % 3:
            assert torch.equal(agent.target, target0)
        else:
            assert not torch.equal(agent.target, target0)
            assert torch.equal(agent.target, agent.online.detach())
            target0 = agent.target.clone()


def test_terminal_transition_target_is_the_reward():
    agent = EnsembleAgent(AgentConfig(n_members=2))
    batch = make_batch(2, 8, seed=5, p_terminal=0.5)
    y = agent.update(batch).td_target
    term = batch.terminated
    assert term.any() and (~term).any()
    np.testing.assert_array_equal(y[term], batch.reward[term])
    assert np.all(np.abs(y[~term] - batch.reward[~term]) > 1e-3)     # bootstraps elsewhere


def test_bad_batches_are_refused_with_the_field_named():
    agent = EnsembleAgent(AgentConfig(n_members=2))
    with pytest.raises(BatchError, match="K=3"):
        agent.update(make_batch(3, 4, seed=0))
    bad = make_batch(2, 4, seed=0)
    bad.reward = bad.reward.astype(np.float64)
    with pytest.raises(BatchError, match="reward"):
        agent.update(bad)
    before = agent.online.detach().clone()
    for value in (-1, 10):
        bad = make_batch(2, 4, seed=0)
        bad.action[1, 2] = value                     # the loss kernel indexes unchecked: refused first
        with pytest.raises(BatchError, match="action"):
            agent.update(bad)
    assert torch.equal(agent.online.detach(), before) and agent.updates == 0


def test_constructing_an_agent_leaves_process_wide_settings_alone():
    """Threads and the like are the process entry's (process.init_learner_process), not the agent's."""
    before = torch.get_num_threads()
    other = 2 if before == 1 else 1
    EnsembleAgent(AgentConfig(n_members=1, torch_threads=other))
    assert torch.get_num_threads() == before
    with pytest.raises(ValueError, match="algo"):
        EnsembleAgent(AgentConfig(algo="ppo"))


def _prior_of(agent: EnsembleAgent, batch) -> np.ndarray:
    """[K, B, 2, 10] p_k(s), p_k(s') of member k's own transitions, by the reference forward."""
    with torch.no_grad():
        p_s, p_n = (net.forward_members(agent.prior_params(), torch.from_numpy(x)) for x in (batch.obs, batch.next_obs))
    return np.ascontiguousarray(torch.stack((p_s, p_n), dim=2).numpy())


def test_prior_outputs_sent_with_the_batch_give_the_update_of_the_computed_ones():
    computed, given = EnsembleAgent(AgentConfig(n_members=3), seed=4), EnsembleAgent(AgentConfig(n_members=3), seed=4)
    for i in range(3):
        batch = make_batch(3, 8, seed=30 + i)
        a = computed.update(batch)
        b = given.update(dataclasses.replace(batch, prior=_prior_of(given, batch)))
        np.testing.assert_allclose(b.loss, a.loss, rtol=1e-5)
        np.testing.assert_allclose(b.td_target, a.td_target, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(given.online.detach(), computed.online.detach(), atol=1e-6, rtol=1e-5)
    assert (computed.prior_computed, computed.prior_given) == (3, 0)
    assert (given.prior_computed, given.prior_given) == (0, 3)


def test_prior_outputs_are_used_as_given_and_checked():
    agent = EnsembleAgent(AgentConfig(n_members=2))
    batch = make_batch(2, 8, seed=33, p_terminal=0.0)
    prior = _prior_of(agent, batch)
    prior[:, :, 1] += 0.5                      # p(s') shifted: the target moves by gamma * beta * 0.5
    y_shifted = EnsembleAgent(AgentConfig(n_members=2)).update(dataclasses.replace(batch, prior=prior)).td_target
    y = EnsembleAgent(AgentConfig(n_members=2)).update(batch).td_target
    np.testing.assert_allclose(y_shifted - y, 0.99 * 50.0 * 0.5, rtol=1e-4)
    with pytest.raises(BatchError, match="prior"):
        agent.update(dataclasses.replace(batch, prior=prior[:1]))


def _cluster(rng: np.random.Generator, n: int, centre: float) -> np.ndarray:
    o = np.zeros((n, OBS_DIM), np.float32)
    o[:, :3] = rng.normal(centre, 0.05, (n, 3))
    o[:, 3:7] = rng.normal(centre, 0.05, (n, 4))       # one vehicle
    o[:, MASK.start] = 1.0
    return np.clip(o, -1, 1)


@pytest.fixture
def learner_process():
    """The learner process's setup (one thread, denormals flushed: 13x faster here than torch's
    defaults in this test), undone afterwards for the tests that follow in this process."""
    threads, flushed = torch.get_num_threads(), (torch.tensor([1e-30]) * torch.tensor([1e-10])).item() == 0.0
    init_learner_process(AgentConfig(torch_threads=1))
    yield
    torch.set_num_threads(threads)
    torch.set_flush_denormal(flushed)


@pytest.mark.slow
def test_ensemble_learns_known_values_and_is_uncertain_off_its_data(learner_process):
    """One-step MDP: every transition is terminal with reward 5 + a, so Q(s, a) = 5 + a.
    Each member trains on its own disjoint set of states from one cluster; afterwards Q fits
    on held-out states of that cluster and c_v is larger on a far-away cluster."""
    k, b, n_per_member = 5, 32, 64
    cfg = AgentConfig(n_members=k, prior_scale=3.0, lr=3e-3)
    agent = EnsembleAgent(cfg)
    rng = np.random.default_rng(0)
    data = _cluster(rng, k * n_per_member, -0.3).reshape(k, n_per_member, OBS_DIM)
    for _ in range(2500):
        idx = rng.integers(0, n_per_member, (k, b))
        obs = np.take_along_axis(data, idx[..., None], axis=1)
        action = rng.integers(0, 10, (k, b))
        agent.update(SampledBatch(obs=obs, action=action, reward=(5.0 + action).astype(np.float32), next_obs=obs,
                                  terminated=np.ones((k, b), bool), weight_version=np.zeros((k, b), np.int64),
                                  index=idx + n_per_member * np.arange(k)[:, None]))
    acting = ActingNetwork(agent.acting_state())
    inside = np.stack([acting.q_values(o) for o in _cluster(rng, 50, -0.3)])
    outside = np.stack([acting.q_values(o) for o in _cluster(rng, 50, 0.7)])
    np.testing.assert_allclose(inside.mean(axis=1), np.broadcast_to(5.0 + np.arange(10), (50, 10)), atol=0.3)
    c_in, c_out = ensemble_stats(inside)[2].mean(), ensemble_stats(outside)[2].mean()
    assert c_in < 0.01 and c_out > 5 * c_in, (c_in, c_out)


def test_init_learner_process_sets_threads_and_flush_denormal():
    def flushes() -> bool:
        return (torch.tensor([1e-30]) * torch.tensor([1e-10])).item() == 0.0    # 1e-40 is a float32 denormal

    threads, flushed = torch.get_num_threads(), flushes()
    try:
        torch.set_flush_denormal(False)
        init_learner_process(AgentConfig(torch_threads=1))
        assert torch.get_num_threads() == 1 and flushes()
        with pytest.raises(ValueError, match="torch_threads"):
            init_learner_process(AgentConfig(torch_threads=0))
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(flushed)


LEARNER_LIFE = """
import sys
sys.path.insert(0, sys.argv[1])
from learner_helpers import make_batch
from rpf.common.config import AgentConfig
from rpf.learner.agent import EnsembleAgent
from rpf.learner.checkpoint import load_checkpoint, save_checkpoint
from rpf.learner.process import init_learner_process, skip_dynamo_import
init_learner_process(AgentConfig(torch_threads=1))
agent = EnsembleAgent(AgentConfig(n_members=3), seed=1)
for i in range(3):
    agent.update(make_batch(agent.k, 16, seed=i))
save_checkpoint(sys.argv[2], agent, {"updates": 3})
load_checkpoint(sys.argv[2], EnsembleAgent(AgentConfig(n_members=3), seed=2))
print(skip_dynamo_import(), "torch._dynamo" in sys.modules)
"""


def test_a_learners_life_never_imports_torch_dynamo(tmp_path):
    """init_learner_process keeps torch.optim from importing torch._dynamo (process.skip_dynamo_import):
    through an agent's construction, its updates and a checkpoint saved and loaded, in a fresh
    interpreter.  If a torch release wraps its optimizer differently this fails, naming it."""
    out = subprocess.run([sys.executable, "-c", LEARNER_LIFE, str(Path(__file__).parent), str(tmp_path / "c.pt")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["4", "False"], out.stdout + out.stderr[-2000:]


def test_given_legal_actions_must_fit_the_batch_and_change_nothing_when_right():
    from rpf.policy.legal_actions import legal
    a, b = EnsembleAgent(AgentConfig(n_members=3), seed=4), EnsembleAgent(AgentConfig(n_members=3), seed=4)
    batch = make_batch(3, 8, seed=5)
    with pytest.raises(BatchError, match="legal actions of s'"):
        a.update(batch, legal_next=np.ones((3, 8, 9), bool))
    with pytest.raises(BatchError, match="legal actions of s'"):
        EnsembleAgent(AgentConfig(n_members=3, legal_actions=False)).update(batch, legal_next=np.ones((3, 8, 10), bool))
    s1, s2 = a.update(batch, legal_next=legal(batch.next_obs, 3)), b.update(batch)
    assert np.array_equal(s1.td_target, s2.td_target)
    assert torch.equal(a.online.detach(), b.online.detach())
