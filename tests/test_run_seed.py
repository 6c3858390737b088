"""SPEC §5: one run seed sets every random stream of a run, and the DQN baseline's replay is
a plain memory (every transition in its data)."""
from __future__ import annotations

import numpy as np
import torch

from replay_helpers import numbered
from rpf.actors.actor_worker import next_training_seed, training_actor
from rpf.common.config import RunConfig, agent_seed, load_config, membership_p
from rpf.learner.agent import EnsembleAgent
from rpf.replay.service import ReplayService


def _cfg(tmp_path, *overrides: str) -> RunConfig:
    return load_config(None, [f"run_dir={tmp_path}", "replay.capacity=2000", "replay.learning_starts=100",
                              "agent.n_members=4", *overrides])


def _streams(tmp_path, seed: int) -> tuple:
    """What every random stream of a run produces first, for run seed `seed`."""
    cfg = _cfg(tmp_path / str(seed), f"seed={seed}")
    agent = EnsembleAgent(cfg.agent, seed=agent_seed(cfg.seed))
    actor = training_actor(cfg, actor_id=1)
    episode_seeds = [next_training_seed(actor) for _ in range(5)]
    svc = ReplayService(cfg, restore=False)
    svc.buffer.add(numbered(0, 500, cfg.agent.k))
    return agent.online.detach().clone(), agent.prior.clone(), episode_seeds, svc.buffer.bits(np.arange(500)), \
        svc.buffer.sample_indices(8)


def test_the_run_seed_sets_every_stream_and_only_it(tmp_path):
    a, again, b = _streams(tmp_path / "a", 0), _streams(tmp_path / "b", 0), _streams(tmp_path / "c", 1)
    for x, y in zip(a, again):                       # the same seed: the same run
        assert torch.equal(x, y) if isinstance(x, torch.Tensor) else np.array_equal(x, y)
    for x, y in zip(a, b):                           # another seed: every stream differs
        assert not (torch.equal(x, y) if isinstance(x, torch.Tensor) else np.array_equal(x, y))


def test_dqn_replay_holds_every_transition_rpf_half(tmp_path):
    dqn, rpf = _cfg(tmp_path / "d", "agent.algo=dqn"), _cfg(tmp_path / "r")
    assert membership_p(dqn) == 1.0 and membership_p(rpf) == rpf.replay.p_add == 0.5
    for cfg, share in ((dqn, (1.0, 1.0)), (rpf, (0.45, 0.55))):
        svc = ReplayService(cfg, restore=False)
        svc.buffer.add(numbered(0, 2000, cfg.agent.k if svc.with_prior else None))
        frac = svc.buffer.member_count / svc.buffer.size
        assert share[0] <= frac.min() and frac.max() <= share[1], frac


def test_an_actor_that_joins_a_run_under_way_does_not_replay_its_first_episodes():
    """A restarted (or resumed) actor process: its stream depends on the run's transition count
    when it joined, so it does not play again the episode seeds its first process began with
    (the chaos test found such repeats as identical transitions in replay)."""
    from rpf.common.config import actor_entropy
    assert actor_entropy(0, 0) == actor_entropy(0, 0, 0) == [0, 0, 0]       # a first start: as always
    streams = {tuple(np.random.default_rng(actor_entropy(0, 0, n)).integers(2**31, size=5)) for n in (0, 5000, 5001)}
    assert len(streams) == 3
