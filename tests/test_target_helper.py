"""The target helper (learner/target_helper.py): a real spawned helper process on real
shared-memory batch slots computes the same target outputs as the learner's own pass, and the
learner never uses an output for another batch, for older target weights, or from a dead helper."""
from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
import torch

from learner_helpers import make_batch
from rpf.common.config import AgentConfig
from rpf.learner.agent import EnsembleAgent
from rpf.learner.process import init_learner_process
from rpf.learner.target_helper import TargetHelper, supported
from rpf.policy.legal_actions import legal
from rpf.replay.batch_slots import BatchSlots

pytestmark = [pytest.mark.skipif(not supported(), reason="the helper runs on x86-64 only"),
              pytest.mark.slow]                  # real helper processes (make test-fast leaves them out)
K, B, SLOTS = 3, 8, 4


@pytest.fixture(scope="module", autouse=True)
def _process():
    init_learner_process(AgentConfig(torch_threads=1))      # the settings the helper uses too


def put(slots: BatchSlots, seq: int, seed: int):
    """Write batch `seq` into its slot, as the replay service does; returns the batch."""
    batch = make_batch(K, B, seed)
    v = slots.views(seq % SLOTS)
    for name in ("obs", "next_obs", "action", "reward", "terminated", "weight_version", "index"):
        v[name][...] = getattr(batch, name)
    v["counters"][:] = (seq, 0, 0, 0, 1)
    return batch


def wait_given(helper: TargetHelper, slot: int, seq: int, timeout: float = 60.0, take: bool = True):
    """Wait until the helper stored batch seq's outputs; then take them as the learner does."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if helper.share.outputs_for(slot, seq, helper._version) is not None:   # noqa: SLF001
            if not take:
                return None
            out = helper.outputs(slot, seq)
            assert out is not None
            return out
        time.sleep(0.01)
    raise AssertionError(f"the helper gave no outputs for batch {seq} in {timeout} s")


@pytest.fixture
def setup():
    agent = EnsembleAgent(AgentConfig(algo="rpf", n_members=K, target_update_period=3), seed=1)
    slots = BatchSlots.create(K, B, SLOTS)
    helper = TargetHelper(agent, slots)
    yield agent, slots, helper
    helper.close()
    slots.close()


def test_helper_outputs_equal_the_learners_own_pass_and_updates_stay_identical(setup):
    """The same updates with and without the helper: bitwise the same weights, through target
    syncs (every 3 updates here), each given output equal to the pass the learner would run."""
    agent, slots, helper = setup
    alone = EnsembleAgent(AgentConfig(algo="rpf", n_members=K, target_update_period=3), seed=1)
    for seq in range(1, 9):
        batch = put(slots, seq, seed=seq)
        helper.notify(seq % SLOTS, seq)
        given = wait_given(helper, seq % SLOTS, seq)
        own = alone._passes_for(B)["target"].forward(alone._target_views, torch.from_numpy(batch.next_obs))  # noqa: SLF001
        assert torch.equal(given, own)
        legal_next = helper.legal_next(seq % SLOTS)       # the legal actions of s', also the helper's
        assert np.array_equal(legal_next, legal(batch.next_obs, 3))
        s1, s2 = agent.update(batch, target_outputs=given, legal_next=legal_next), alone.update(batch)
        assert np.array_equal(s1.td_target, s2.td_target) and s1.target_synced == s2.target_synced
        helper.sync()                                       # new target weights to the helper now
    assert torch.equal(agent.online.detach(), alone.online.detach())
    assert torch.equal(agent.target, alone.target)
    assert agent.target_given == 8 and alone.target_computed == 8


def test_no_output_for_another_batch_or_older_target_weights(setup):
    agent, slots, helper = setup
    put(slots, 5, seed=5)
    helper.notify(5 % SLOTS, 5)
    wait_given(helper, 1, 5, take=False)
    assert helper.share.outputs_for(1, 9, helper._version) is None   # noqa: SLF001 - batch 9, same slot
    assert helper.outputs(None, 5) is None                  # a batch that came over Zenoh
    agent.sync_target()                                     # new target weights
    helper.sync()
    assert helper.share.outputs_for(1, 5, helper._version) is None   # noqa: SLF001 - the old weights'
    helper.notify(1, 5)                                     # announced again: recomputed on the new
    assert torch.equal(wait_given(helper, 1, 5),
                       agent._passes_for(B)["target"].forward(agent._target_views,  # noqa: SLF001
                                                              torch.from_numpy(slots.views(1)["next_obs"].copy())))
    put(slots, 13, seed=13)                                 # a batch the learner took already: not computed
    helper.share.note_taken(13)
    helper.notify(1, 13)
    put(slots, 18, seed=18)                                 # the next note, in another slot
    helper.notify(2, 18)
    wait_given(helper, 2, 18, take=False)                   # notes are handled in order: 13 was skipped
    assert helper.share.stamps[1, 0] == 5


def test_a_batch_rewritten_before_the_helper_reads_it_is_not_stamped(setup):
    _, slots, helper = setup
    put(slots, 6, seed=6)
    put(slots, 10, seed=10)                                 # the same slot holds batch 10 by now
    helper.notify(2, 6)
    helper.notify(2, 10)
    wait_given(helper, 2, 10)
    assert helper.share.outputs_for(2, 6, helper._version) is None   # noqa: SLF001


def test_a_killed_helper_leaves_the_learner_computing_the_pass(setup):
    _, slots, helper = setup
    put(slots, 1, seed=1)
    helper.notify(1, 1)
    wait_given(helper, 1, 1)
    os.kill(helper.proc.pid, signal.SIGKILL)
    helper.proc.join(10)
    assert not helper.alive
    put(slots, 2, seed=2)
    for _ in range(3):                      # the pipe's broken end shows on a write
        helper.notify(2, 2)
    assert helper.outputs(2, 2) is None and helper.computed >= 1


def test_the_helper_exits_when_the_learner_closes_its_pipe(setup):
    _, slots, helper = setup
    put(slots, 1, seed=1)
    helper.notify(1, 1)
    wait_given(helper, 1, 1)                                # up and serving
    pid = helper.proc.pid
    helper.close()
    assert helper.proc.exitcode == 0
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_the_learner_worker_starts_the_helper_unless_configured_off(tmp_path):
    """learner.target_helper: on, the worker's helper serves its own batch slots; off, none runs;
    none beside a multi-threaded learner either (their threads would contend for the cores)."""
    from rpf.common.config import load_config
    from rpf.common.shutdown import ShutdownFlag
    from rpf.learner.learner_worker import LearnerWorker
    from rpf.wire.transport import free_tcp_port

    for i, (wanted, threads, on) in enumerate(((True, 1, True), (False, 1, False), (True, 2, False))):
        port = free_tcp_port()
        cfg = load_config(None, [f"run_dir={tmp_path / str(i)}", f"transport.replay_listen=tcp/127.0.0.1:{port}",
                                 f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
                                 f"transport.namespace=h{port}", "agent.n_members=3",
                                 f"learner.target_helper={str(wanted).lower()}", f"agent.torch_threads={threads}"])
        w = LearnerWorker(cfg, ShutdownFlag(install=False), resume=False)
        try:
            assert (w.target_helper is not None) is on
            assert w.status()["target_helper_alive"] is on
            if on:
                assert w.batches.on_slot == w.target_helper.notify
        finally:
            w.close()
        if on:
            assert not w.target_helper.alive
