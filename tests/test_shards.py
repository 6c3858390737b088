"""Learner shards (issue 27) as logic: member ranges, the flat weights' slices, the update of
N = 2 shards against N = 1 bit for bit, checkpoints assembled and resharded, replay's per-shard
sampling and limiter, the actors' assembly of the shards' weights.  Over real processes and
Zenoh: test_training_e2e.py::test_sharded_run_*."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from rpf.actors.weights_client import WeightsClient
from rpf.common.config import AgentConfig, ConfigError, RunConfig, validate
from rpf.common.run_dir import RunDir
from rpf.learner.agent import EnsembleAgent
from rpf.learner.checkpoint import CheckpointError, assemble_complete, load_checkpoint, save_checkpoint
from rpf.learner.process import init_learner_process
from rpf.policy.spaces import flat_size
from rpf.replay.buffer import ReplayBuffer
from rpf.replay.rate_limiter import RateLimiter
from rpf.wire.keys import Keys
from rpf.wire.messages import WeightsMsg, encode
from rpf.wire.shards import Shard, join_members, parse_shard_spec, select_members
from tests.learner_helpers import make_batch
from tests.replay_helpers import numbered


@pytest.fixture(scope="module", autouse=True)
def _learner_process():
    init_learner_process(AgentConfig())      # as in the learner process (one thread, denormals flushed)


def test_members_split_contiguously_and_cover_the_ensemble():
    assert [(s.lo, s.hi) for s in (Shard(i, 3, 10) for i in range(3))] == [(0, 3), (3, 6), (6, 10)]
    assert Shard(0, 1, 10).name == "learner" and Shard(1, 2, 10).name == "learner-1"
    assert parse_shard_spec("1/2") == (1, 2)
    for bad in ("2/2", "1", "a/b", "-1/2"):
        with pytest.raises(ValueError, match="--shard"):
            parse_shard_spec(bad)
    with pytest.raises(ValueError, match="at least one"):
        Shard(0, 11, 10)
    cfg = RunConfig()
    cfg.learner.shards = 11
    with pytest.raises(ConfigError, match="learner.shards"):
        validate(cfg)
    cfg.learner.shards, cfg.learner.shard = 2, 2
    with pytest.raises(ConfigError, match="learner.shard "):
        validate(cfg)


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_select_and_join_members_are_inverse(kind):
    flat = np.arange(flat_size(10), dtype=np.float32)
    if kind == "torch":
        flat = torch.from_numpy(flat)
    parts = [select_members(flat, 10, s.lo, s.hi) for s in (Shard(i, 3, 10) for i in range(3))]
    assert [len(p) for p in parts] == [flat_size(3), flat_size(3), flat_size(4)]
    back = join_members(parts, [3, 3, 4])
    assert (back == flat).all()


def _shards(cfg: AgentConfig, n: int, seed: int = 3) -> list[EnsembleAgent]:
    return [EnsembleAgent(cfg, seed=seed, shard=Shard(i, n, cfg.k)) for i in range(n)]


def _part(batch, lo: int, hi: int):
    return dataclasses.replace(batch, **{f.name: getattr(batch, f.name)[lo:hi] for f in dataclasses.fields(batch)
                                         if getattr(batch, f.name) is not None})


def test_two_shards_give_bitwise_the_member_weights_of_one_learner_after_the_same_batches():
    """The issue's check: N = 1 and N = 2 from the same seed, each member fed the same batches,
    end with bitwise equal member weights, targets and Adam moments (syncs included)."""
    cfg = AgentConfig(n_members=10, target_update_period=5)
    whole, shards = EnsembleAgent(cfg, seed=3), _shards(cfg, 2)
    for sh in shards:                                   # the init: the whole ensemble's draw, sliced
        assert torch.equal(sh.online.detach(), select_members(whole.online.detach(), 10, sh.shard.lo, sh.shard.hi))
        assert torch.equal(sh.prior, select_members(whole.prior, 10, sh.shard.lo, sh.shard.hi))
    for i in range(12):
        batch = make_batch(10, 16, seed=50 + i)
        whole.update(batch)
        for sh in shards:
            sh.update(_part(batch, sh.shard.lo, sh.shard.hi))
    joined = join_members([sh.online.detach() for sh in shards], [5, 5])
    assert torch.equal(joined, whole.online.detach())
    assert torch.equal(join_members([sh.target for sh in shards], [5, 5]), whole.target)
    for name in ("exp_avg", "exp_avg_sq"):
        mine = join_members([sh.optimizer.state[sh.online][name] for sh in shards], [5, 5])
        assert torch.equal(mine, whole.optimizer.state[whole.online][name]), name


def test_shard_checkpoints_assemble_into_one_that_resumes_an_unsharded_learner_and_back(tmp_path):
    cfg = AgentConfig(n_members=10, target_update_period=4)
    run = RunDir(tmp_path)
    run.shard_checkpoints.mkdir(parents=True)
    whole, shards = EnsembleAgent(cfg, seed=3), _shards(cfg, 2)
    batches = [make_batch(10, 8, seed=200 + i) for i in range(6)]
    for b in batches[:3]:
        whole.update(b)
        for sh in shards:
            sh.update(_part(b, sh.shard.lo, sh.shard.hi))
    save_checkpoint(run.shard_checkpoint(50_000, 0, 2), shards[0], {"transitions": 50_000, "updates": 3})
    assert assemble_complete(run, 2) == []                    # one part of two: nothing yet
    save_checkpoint(run.shard_checkpoint(50_000, 1, 2), shards[1], {"transitions": 50_010, "updates": 3})
    assert assemble_complete(run, 2) == [run.checkpoint(50_000)]
    assert assemble_complete(run, 2) == []                    # done once
    # an unsharded learner resumes from the assembled one, and its next updates are the same bits
    resumed = EnsembleAgent(cfg, seed=99)
    extra = load_checkpoint(run.checkpoint(50_000), resumed)
    assert extra["assembled_from"] == [run.shard_checkpoint(50_000, i, 2).name for i in range(2)]
    for b in batches[3:]:
        whole.update(b)
        resumed.update(b)
    assert torch.equal(resumed.online.detach(), whole.online.detach())
    assert torch.equal(resumed.target, whole.target)
    # resharding: a shard resumes its members from a whole ensemble's checkpoint
    save_checkpoint(tmp_path / "whole.pt", whole, {"transitions": 1})
    for i, n in ((1, 2), (2, 3)):
        sh = EnsembleAgent(cfg, seed=7, shard=Shard(i, n, 10))
        load_checkpoint(tmp_path / "whole.pt", sh)
        assert torch.equal(sh.online.detach(), select_members(whole.online.detach(), 10, sh.shard.lo, sh.shard.hi))
        assert sh.updates == whole.updates
    # a part is not a model to act on, nor another shard's to resume
    from rpf.policy.acting_checkpoint import read_acting_checkpoint
    with pytest.raises(CheckpointError, match="one learner shard's part"):
        read_acting_checkpoint(run.shard_checkpoint(50_000, 1, 2))
    with pytest.raises(CheckpointError, match="members"):
        load_checkpoint(run.shard_checkpoint(50_000, 1, 2), EnsembleAgent(cfg, shard=Shard(0, 2, 10)))


def test_each_shard_samples_its_own_members_with_their_own_prior_outputs():
    buf = ReplayBuffer(2000, 10, 0.5, seed=4, with_prior=True)
    buf.add(numbered(0, 1500, 10))
    ref = ReplayBuffer(2000, 10, 0.5, seed=4, with_prior=True)
    ref.add(numbered(0, 1500, 10))
    for members in ((0, 5), (5, 10), (3, 4)):
        idx = buf.sample_indices(32, members)
        assert idx.shape == (members[1] - members[0], 32)
        assert np.array_equal(idx, ref.sample_indices_reference(32, members))
        bits = buf.bits(idx.reshape(-1)).reshape(*idx.shape, 10)
        for row, k in enumerate(range(*members)):
            assert bits[row, :, k].all()                      # every slot is in its member's set
        got, want = buf.gather(idx, member0=members[0]), ref.gather_reference(idx, member0=members[0])
        for name in ("obs", "prior", "action", "index"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        assert (got.prior[:, :, 1, 0] == np.arange(*members)[:, None]).all()     # member k's own outputs
        assert (got.prior[:, :, 0, 0] == got.reward).all()                      # of its own transitions


def test_the_limiter_counts_a_sample_when_every_shard_has_had_it():
    rl = RateLimiter(1.0, 10, 5.0, shards=2)
    rl.record_insert(20)
    while rl.can_sample(1, 0):
        rl.record_sample(1, 0)
    assert rl.shard_samples == [15, 0] and rl.samples == 0    # shard 0 at its bound, shard 1 not started
    assert rl.insertable(100) == 0                             # inserts wait for the slowest shard
    for _ in range(15):
        rl.record_sample(1, 1)
    assert rl.samples == 15 and rl.insertable(100) == 10       # (max_diff 15 + 15 samples) - 20 inserts
    assert rl.reconcile_samples(3, shard=1) == -12 and rl.samples == 3
    state = rl.state()
    back = RateLimiter(1.0, 10, 5.0, shards=2)
    back.load_state(state)
    assert back.shard_samples == [15, 3]
    other = RateLimiter(1.0, 10, 5.0, shards=3)                # another shard count: every shard at samples
    other.load_state(state)
    assert other.shard_samples == [3, 3, 3]
    old = RateLimiter(1.0, 10, 5.0, shards=2)                  # a snapshot from before shards
    old.load_state({"inserts": 20, "deletes": 0, "samples": 7})
    assert old.shard_samples == [7, 7]


class _Inboxes:
    """The transport as far as WeightsClient needs it before a message comes (tests call apply)."""
    def inbox(self, key, latest_only=False):
        return self

    def close(self):
        pass


class _Actor:
    def __init__(self):
        self.version, self.weights, self.global_steps = -1, None, 0
        from rpf.policy.threshold import Threshold
        self.threshold = Threshold(0.02, "paper", "")

    def set_weights(self, version, weights):
        self.version, self.weights = version, weights


def _weights_msg(shard: Shard, version: int, origin: int = 1) -> bytes:
    w = {"online.w1": np.full((shard.k, 4, 32), shard.index, np.float32), "beta": np.array(50.0, np.float32)}
    return encode(WeightsMsg(version, "rpf", shard.k, w, 1000 + version, origin, member0=shard.lo,
                             k_total=shard.k_total))


def test_actors_assemble_the_shards_parts_and_hold_a_mix_whose_parts_are_too_far_apart():
    actor = _Actor()
    client = WeightsClient(_Inboxes(), Keys("t"), actor, shards=2, k=10, max_shard_lag=100)
    s0, s1 = Shard(0, 2, 10), Shard(1, 2, 10)
    assert not client.apply(_weights_msg(s0, 10))            # one part: nothing to act on yet
    assert actor.weights is None
    assert client.apply(_weights_msg(s1, 20))
    assert actor.weights["online.w1"].shape == (10, 4, 32) and actor.version == 10
    assert (actor.weights["online.w1"][:5] == 0).all() and (actor.weights["online.w1"][5:] == 1).all()
    assert client.acting_versions == [10, 20]
    assert not client.apply(_weights_msg(s1, 500))           # 490 updates ahead of shard 0: held
    assert client.held == 1 and client.acting_versions == [10, 20]
    assert client.apply(_weights_msg(s0, 450))               # within the bound again
    assert client.acting_versions == [450, 500]
    assert not client.apply(_weights_msg(s0, 440, origin=0))   # an older epoch of shard 0: refused
    assert client.rejected_by_reason == {"superseded": 1}
    assert not client.apply(_weights_msg(s0, 5, origin=2))   # a restarted shard 0 (resumed: fewer updates)...
    assert client.held == 2                                   # ...is held until it catches up
    bad = encode(WeightsMsg(1, "rpf", 4, {}, member0=0, k_total=10))
    assert not client.apply(bad) and client.rejected_by_reason["value_range"] == 1
    whole = encode(WeightsMsg(1, "rpf", 10, {}))             # an unsharded learner's, in a 2-shard run
    assert not client.apply(whole) and client.rejected_by_reason["value_range"] == 2


def test_each_shard_listens_on_its_own_port_and_actors_connect_to_all():
    from rpf.common.config import TransportConfig
    from rpf.wire.transport import role_endpoints, shard_endpoints
    assert shard_endpoints(["tcp/127.0.0.1:7448", "tls/host:7448", "tcp/0.0.0.0:0"], 2) == \
        ["tcp/127.0.0.1:7450", "tls/host:7450", "tcp/0.0.0.0:0"]
    t = TransportConfig(replay_listen=["tcp/h:7447"], learner_listen=["tcp/h:7448"], connect=["tcp/x:1"])
    assert role_endpoints(t, "learner", 1, 2) == (["tcp/h:7449"], ["tcp/h:7447", "tcp/x:1"])
    assert role_endpoints(t, "actor", shards=2) == ([], ["tcp/h:7447", "tcp/h:7448", "tcp/h:7449", "tcp/x:1"])


def test_rpf_train_starts_every_shard_and_rpf_learner_assembles_a_copied_set(tmp_path):
    from rpf.deploy.launcher import child_specs, services
    from rpf.learner.learner_worker import main as learner_main
    cfg = RunConfig()
    cfg.learner.shards = 3
    specs = {s.name: s.argv for s in child_specs(cfg, tmp_path / "c.toml", 1, False)}
    assert services(cfg) == ["replay", "learner", "learner-1", "learner-2"]
    assert "learner.shard=2" in specs["learner-2"] and not any("learner.shard=" in a for a in specs["learner"])
    # parts copied from shards on other hosts: --assemble makes the whole ensemble's checkpoint
    agent_cfg = AgentConfig(n_members=10)
    run = RunDir(tmp_path / "run")
    run.shard_checkpoints.mkdir(parents=True)
    for sh in _shards(agent_cfg, 2):
        save_checkpoint(run.shard_checkpoint(100, sh.shard.index, 2), sh, {"transitions": 100, "updates": 0})
    assert learner_main(["--assemble", "--shard", "0/2", "--set", f"run_dir={run.root}"]) == 0
    assert run.latest_checkpoint() == run.checkpoint(100)


def test_a_shard_that_finished_first_does_not_keep_the_others_from_their_end():
    """The chaos run's deadlock (bench_chaos.py, CI): after a replay restart the shards' counts of
    the run differed by 33; shard 1 reached total_transitions first and exited with the fewest
    samples, and inserts, bounded by the slowest shard, stopped for good, with shard 0 at its
    sample bound 30 short of its end.  A shard with no learner (set_live False) no longer bounds
    inserts; with none live, all do, as before."""
    rl = RateLimiter(1.0, 10, 5.0, shards=2)
    rl.record_insert(30)
    for _ in range(25):
        rl.record_sample(1, 0)                                  # shard 0 at its bound: 30 - 5
    for _ in range(15):
        rl.record_sample(1, 1)                                  # shard 1 behind, and then it is gone
    assert not rl.can_sample(1, 0) and rl.insertable(100) == 0  # the deadlock: nobody can move
    rl.set_live(1, False)
    assert rl.samples == 25 and rl.insertable(100) == 10        # shard 0's count alone bounds inserts
    rl.record_insert(10)
    assert rl.can_sample(1, 0)                                  # and shard 0 trains on to its end
    rl.set_live(0, False)
    assert rl.samples == 15 and rl.insertable(100) == 0         # nobody there: every shard counts
    rl.set_live(1, True)
    assert rl.samples == 15 and "live=[False, True]" in repr(rl)
