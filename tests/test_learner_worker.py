"""The learner process's bookkeeping that needs no running system (pure logic on its counters)."""
from __future__ import annotations

from rpf.learner.learner_worker import LearnerCounters, LearnerWorker


def _worker(**counters) -> LearnerWorker:
    w = LearnerWorker.__new__(LearnerWorker)      # only the counters: no transport, no agent
    w.c = LearnerCounters(**counters)
    return w


def test_final_checkpoint_is_judged_by_counters_not_by_an_existing_file():
    # resumed from ckpt at 50,000 transitions / 40,000 updates; nothing happened since
    assert not _worker(transitions=50_000, updates=40_000, last_checkpoint=50_000,
                       last_checkpoint_updates=40_000).unsaved()
    # updates went on while the transition count stayed (replay restarted empty): the same
    # checkpoint name must be written again, or those updates are lost on the next --resume
    assert _worker(transitions=50_000, updates=41_500, last_checkpoint=50_000,
                   last_checkpoint_updates=40_000).unsaved()
    assert _worker(transitions=50_300, updates=40_000, last_checkpoint=50_000,
                   last_checkpoint_updates=40_000).unsaved()
    assert not _worker().unsaved()                  # a learner that never did anything writes nothing
