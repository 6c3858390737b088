"""The learner's torch path (learner/device_update.py, `learner.device = "cuda"`), run on the CPU:
one step equals the reference (autograd + Adam), many steps follow the fast path, its checkpoints
load into a CPU learner; and asking for a GPU where there is none is a clear config error."""
from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from learner_helpers import make_batch
from rpf.common.cli import EXIT_BAD_CONFIG
from rpf.common.config import AgentConfig, ConfigError, load_config
from rpf.learner import network as net
from rpf.learner.agent import EnsembleAgent
from rpf.learner.checkpoint import load_checkpoint, save_checkpoint
from rpf.learner.device_update import check_device
from rpf.learner.reference import reference_step


def _prior_of(agent: EnsembleAgent, batch) -> np.ndarray:
    with torch.no_grad():
        p = [net.forward_members(agent.prior_params(), torch.from_numpy(x)) for x in (batch.obs, batch.next_obs)]
    return np.ascontiguousarray(torch.stack(p, dim=2).numpy())


@pytest.mark.parametrize("algo,given,legal", [("rpf", True, True), ("rpf", False, True), ("rpf", True, False),
                                              ("dqn", False, True)])
def test_one_torch_path_step_equals_the_reference(algo, given, legal):
    agent = EnsembleAgent(AgentConfig(algo=algo, n_members=3, legal_actions=legal), seed=1, torch_path=True)
    agent.target.add_(0.01)                       # target != online, to see who evaluates
    batch = make_batch(agent.k, 16, seed=2)
    ref = reference_step(agent, batch)            # learner/reference.py: plain torch, autograd, Adam
    if given:
        batch = dataclasses.replace(batch, prior=_prior_of(agent, batch))
    stats = agent.update(batch)
    assert stats.loss.shape == (agent.k,) and stats.td_target.shape == (agent.k, 16) and stats.updates == 1
    assert np.isclose(stats.loss.sum(), ref.loss, rtol=1e-5)
    torch.testing.assert_close(agent.online.grad, ref.grad, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(agent.online.detach(), ref.online, atol=1e-6, rtol=0)
    assert agent.prior_given == (1 if given and algo == "rpf" else 0)


def test_many_steps_follow_the_fast_path_through_target_syncs():
    """Same init, same batches: the two paths' weights stay together over 40 updates and four
    target syncs (float32, different summation orders: to 1e-4 relative)."""
    cfg = AgentConfig(n_members=4, target_update_period=10)
    fast, slow = EnsembleAgent(cfg, seed=3), EnsembleAgent(cfg, seed=3, torch_path=True)
    torch.testing.assert_close(fast.online.detach(), slow.online.detach(), atol=0, rtol=0)
    for i in range(40):
        batch = make_batch(4, 32, seed=100 + i)
        batch = dataclasses.replace(batch, prior=_prior_of(fast, batch))
        a, b = fast.update(batch), slow.update(batch)
        assert a.target_synced == b.target_synced
        np.testing.assert_allclose(a.loss, b.loss, rtol=1e-4, atol=1e-5)
    assert fast.updates == slow.updates == 40 and slow.target_version == fast.target_version == 4
    torch.testing.assert_close(slow.online.detach(), fast.online.detach(), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(slow.target, fast.target, rtol=1e-4, atol=1e-5)
    for name, v in slow.acting_state().items():
        np.testing.assert_allclose(v, fast.acting_state()[name], rtol=1e-4, atol=1e-5)


def test_a_torch_path_checkpoint_resumes_on_the_fast_path(tmp_path):
    cfg = AgentConfig(n_members=3)
    torch_agent = EnsembleAgent(cfg, seed=5, torch_path=True)
    for i in range(3):
        torch_agent.update(make_batch(3, 8, seed=i))
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, torch_agent, {"transitions": 3, "updates": 3})
    fast = EnsembleAgent(cfg, seed=9)
    load_checkpoint(path, fast)
    assert fast.updates == 3
    torch.testing.assert_close(fast.online.detach(), torch_agent.online.detach(), atol=0, rtol=0)
    batch = make_batch(3, 8, seed=7)
    a, b = fast.update(batch), torch_agent.update(batch)       # Adam's moments came along too
    torch.testing.assert_close(fast.online.detach(), torch_agent.online.detach(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.loss, b.loss, rtol=1e-5)


def test_asking_for_a_device_that_is_not_there_names_it():
    assert check_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="learner.device = 'tpu'"):
        check_device("tpu")
    with pytest.raises(ConfigError, match="learner.device"):
        load_config(None, ["learner.device=gpu"])
    if torch.cuda.is_available():
        assert check_device("cuda").type == "cuda"
        with pytest.raises(ValueError, match="GPU"):
            check_device(f"cuda:{torch.cuda.device_count()}")
    else:
        with pytest.raises(ValueError, match="learner.device = 'cuda'.*(without CUDA|sees no GPU)"):
            check_device("cuda")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this host has a GPU: a cuda learner would start")
def test_a_learner_asked_for_cuda_without_one_exits_with_a_config_error(tmp_path):
    out = subprocess.run([sys.executable, "-m", "rpf.learner.learner_worker", "--set", f"run_dir={tmp_path}",
                          "--set", "learner.device=cuda", "--set", "metrics.base_port=0"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == EXIT_BAD_CONFIG, out.stderr[-2000:]
    assert "learner.device = 'cuda'" in out.stderr and "set learner.device = 'cpu'" in out.stderr, out.stderr[-2000:]
