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


def test_the_run_transition_count_is_cumulative_across_replay_and_learner_restarts():
    from rpf.learner.learner_worker import RunTransitions

    c = RunTransitions()
    n = 0
    for inserts in (0, 100, 2500, 24_027):
        n = c.count(inserts, n, service_id=1)
    assert n == 24_027
    for inserts in (0, 10, 500):                   # replay restarted without a snapshot
        n = c.count(inserts, n, service_id=2)
    assert n == 24_027 + 500                       # continues, no freeze
    for inserts in (20_000, 20_100):               # restarted again, from a snapshot at 20,000
        n = c.count(inserts, n, service_id=3)
    assert n == 24_527 + 100                       # no jump either
    resumed = RunTransitions()                     # a learner resumed from its checkpoint at 24,627
    assert resumed.count(30_000, 24_627, 3) == 30_000              # replay went on meanwhile
    fresh_replay = RunTransitions()
    assert fresh_replay.count(40, 24_627, 4) == 24_627 and fresh_replay.count(140, 24_627, 4) == 24_727


def test_checkpoints_come_at_each_interval_and_after_an_interval_of_updates_without_one():
    from rpf.learner.learner_worker import CheckpointSchedule

    def run(schedule, steps):
        written = []
        for t, u in steps:
            if schedule.due(t, u):
                written.append((schedule.milestone(t), u))
                schedule.attempted(t, u)
        return written

    # updates in step with transitions: one checkpoint per multiple of 2,000, named by it
    s = CheckpointSchedule(2000, 1.0, 1000.0, transitions=0, updates=0)
    assert run(s, [(n, n) for n in range(0, 8001, 100)]) == [(2000, 2000), (4000, 4000), (6000, 6000), (8000, 8000)]
    # resumed at 5,000 transitions from a checkpoint of 3,000 updates: the limiter holds the
    # transitions at 5,200 while the learner redoes its updates; one more checkpoint comes after
    # 3,000 updates (interval + slack), named by the interval it belongs to, and then the next one
    s = CheckpointSchedule(2000, 1.0, 1000.0, transitions=5000, updates=3000)
    assert run(s, [(5200, u) for u in range(3000, 9100, 50)]) == [(4000, 6000), (4000, 9000)]
    assert run(s, [(6000, 9050)]) == [(6000, 9050)]
    # the limiter off: updates are not tied to transitions, checkpoints by transitions only
    s = CheckpointSchedule(2000, 0.0, 1000.0, transitions=0, updates=0)
    assert run(s, [(100, 10**6), (2100, 2 * 10**6)]) == [(2000, 2 * 10**6)]
