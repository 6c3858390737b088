"""Checkpoints: an exact resume, atomic writes, clear errors for corrupt or mismatched files."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from learner_helpers import make_batch
from rpf.common.config import ALGOS, AgentConfig
from rpf.learner.agent import EnsembleAgent
from rpf.learner.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint


def trained(cfg: AgentConfig, n: int = 3) -> EnsembleAgent:
    agent = EnsembleAgent(cfg)
    for i in range(n):
        agent.update(make_batch(agent.k, 8, seed=i))
    return agent


@pytest.mark.parametrize("algo", ALGOS)
def test_round_trip_reproduces_the_next_update_bit_for_bit(tmp_path, algo):
    cfg = AgentConfig(algo=algo, n_members=3, target_update_period=4)
    agent = trained(cfg)
    torch.manual_seed(123)
    np.random.seed(7)
    path = tmp_path / "learner.pt"
    save_checkpoint(path, agent, extra={"transitions": 1234, "by_actor": {"a0": [1, 2]}})
    expected_draws = (torch.rand(3), np.random.rand(3))
    next_batches = [make_batch(agent.k, 8, seed=100 + i) for i in range(2)]
    expected = [agent.update(b) for b in next_batches]          # the 1st one (update 4) syncs the target
    expected_online, expected_target = agent.online.detach().clone(), agent.target.clone()

    torch.manual_seed(0)
    np.random.seed(0)
    resumed = EnsembleAgent(cfg, seed=99)                        # other init: all of it must be loaded
    extra = load_checkpoint(path, resumed)
    assert extra == {"transitions": 1234, "by_actor": {"a0": [1, 2]}}
    assert torch.equal(torch.rand(3), expected_draws[0]) and np.array_equal(np.random.rand(3), expected_draws[1])
    got = [resumed.update(b) for b in next_batches]
    assert [g.updates for g in got] == [e.updates for e in expected] == [4, 5]
    for g, e in zip(got, expected):
        np.testing.assert_array_equal(g.loss, e.loss)
        assert g.target_synced == e.target_synced
    assert torch.equal(resumed.online.detach(), expected_online)
    assert torch.equal(resumed.target, expected_target)
    if agent.has_prior:
        assert torch.equal(resumed.prior, agent.prior)
    assert not list(tmp_path.glob(".*tmp*"))                     # no temporary file left behind


def test_mismatched_checkpoints_name_what_differs(tmp_path):
    path = tmp_path / "c.pt"
    save_checkpoint(path, trained(AgentConfig(n_members=3), n=1))
    with pytest.raises(CheckpointError, match="k: checkpoint 3, agent 4"):
        load_checkpoint(path, EnsembleAgent(AgentConfig(n_members=4)))
    with pytest.raises(CheckpointError, match="algo: checkpoint 'rpf', agent 'dqn'"):
        load_checkpoint(path, EnsembleAgent(AgentConfig(algo="dqn", n_members=3)))
    with pytest.raises(CheckpointError, match="beta: checkpoint 50.0, agent 10.0"):
        load_checkpoint(path, EnsembleAgent(AgentConfig(n_members=3, prior_scale=10.0)))
    data = read_checkpoint(path)
    data["agent"]["layer_shapes"]["w2"] = [32, 64]
    data["agent"]["online"] = data["agent"]["online"][:-5]
    torch.save(data, path)
    with pytest.raises(CheckpointError, match="layer shapes.*online weights"):
        load_checkpoint(path, EnsembleAgent(AgentConfig(n_members=3)))


def test_corrupt_or_foreign_files_raise_checkpoint_error(tmp_path):
    agent = EnsembleAgent(AgentConfig(n_members=2))
    good = tmp_path / "good.pt"
    save_checkpoint(good, agent)
    raw = good.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(raw[: len(raw) // 2])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    for path, match in ((truncated, "corrupt"), (garbage, "corrupt"), (foreign, "format"),
                        (tmp_path / "missing.pt", "does not exist")):
        with pytest.raises(CheckpointError, match=match):
            load_checkpoint(path, agent)


def test_failed_save_leaves_the_old_checkpoint_intact(tmp_path):
    agent = trained(AgentConfig(n_members=2), n=1)
    path = tmp_path / "c.pt"
    save_checkpoint(path, agent, extra={"n": 1})
    before = path.read_bytes()
    with pytest.raises(CheckpointError, match="extra.bad"):
        save_checkpoint(path, agent, extra={"bad": object()})
    assert path.read_bytes() == before
    assert load_checkpoint(path, EnsembleAgent(AgentConfig(n_members=2))) == {"n": 1}
