"""The replay service's learner registry as pure logic (a recording stand-in for the transport);
the same behaviour over real Zenoh is in test_replay_service.py."""
from __future__ import annotations

from rpf.replay import learner_registry
from rpf.replay.learner_registry import LearnerRegistry
from rpf.wire.keys import Keys
from rpf.wire.messages import SampleCreditMsg


class RecordingPublisher:
    def __init__(self, key: str):
        self.key, self.closed = key, False

    def close(self) -> None:
        self.closed = True


class RecordingTransport:
    def publisher(self, key: str) -> RecordingPublisher:
        return RecordingPublisher(key)


def credit(learner_id: str, epoch: int, received: int = 0) -> SampleCreditMsg:
    return SampleCreditMsg(learner_id, received, 2, epoch=epoch)


def registry() -> LearnerRegistry:
    return LearnerRegistry(RecordingTransport(), Keys("t"), k=2, batch_size=4)


def test_a_superseded_link_in_the_samplers_hands_is_closed_only_at_its_next_pick():
    """The credit thread supersedes the link the sampler is sending on; undeclaring its
    publisher then made the send raise and killed the sampler thread (CI, 3 in 25 runs)."""
    reg = registry()
    assert reg.on_credit(credit("old", epoch=1)) is None
    in_use = reg.next_with_credit(0.0)
    assert in_use is not None and in_use.learner_id == "old"
    assert reg.on_credit(credit("new", epoch=2)) is None
    assert not in_use.publisher.closed               # the send in progress may still use it
    assert list(reg.describe()) == ["new"]
    reg.mark_sent(in_use)                             # the sampler finishes its send
    nxt = reg.next_with_credit(0.0)
    assert in_use.publisher.closed and nxt is not None and nxt.learner_id == "new"


def test_an_older_epochs_credit_is_refused_and_gets_no_link():
    reg = registry()
    assert reg.on_credit(credit("new", epoch=5)) is None
    assert reg.on_credit(credit("old", epoch=4)) == "superseded"
    assert list(reg.describe()) == ["new"]


def test_close_closes_links_and_superseded_ones_not_yet_picked():
    reg = registry()
    reg.on_credit(credit("a", epoch=1))
    a = reg.next_with_credit(0.0)
    reg.on_credit(credit("b", epoch=2))
    b = reg.next_with_credit(0.0)
    reg.on_credit(credit("c", epoch=3))
    reg.close()
    assert a.publisher.closed and b.publisher.closed and reg.describe() == {}


def test_credit_window_bounds_the_batches_in_flight():
    reg = registry()
    reg.on_credit(credit("l", epoch=1))
    for _ in range(2):
        ln = reg.next_with_credit(0.0)
        reg.mark_sent(ln)
    assert reg.next_with_credit(0.0) is None          # window 2, nothing consumed
    reg.on_credit(credit("l", epoch=1, received=1))
    assert reg.next_with_credit(0.0) is not None


def shard_credit(learner_id: str, epoch: int, shard: int, shards: int = 2) -> SampleCreditMsg:
    return SampleCreditMsg(learner_id, 0, 2, epoch=epoch, shard=shard, shards=shards)


def test_epochs_supersede_per_shard_and_each_link_knows_its_members():
    reg = LearnerRegistry(RecordingTransport(), Keys("t"), k=10, batch_size=4, shards=2)
    assert reg.on_credit(shard_credit("s0", 1, 0)) is None
    assert reg.on_credit(shard_credit("s1", 5, 1)) is None       # a newer epoch of shard 1: shard 0 stays
    assert sorted(reg.describe()) == ["s0", "s1"]
    assert reg.on_credit(shard_credit("s1-old", 4, 1)) == "superseded"
    assert reg.on_credit(shard_credit("s0-new", 2, 0)) is None    # supersedes s0 only
    assert sorted(reg.describe()) == ["s0-new", "s1"]
    links = {ln.learner_id: ln for ln in reg._links.values()}     # noqa: SLF001
    assert (links["s0-new"].shard.lo, links["s0-new"].shard.hi) == (0, 5)
    assert (links["s1"].shard.lo, links["s1"].shard.hi) == (5, 10)


def test_a_credit_of_another_shard_count_is_refused():
    reg = LearnerRegistry(RecordingTransport(), Keys("t"), k=10, batch_size=4, shards=2)
    assert reg.on_credit(shard_credit("x", 1, 0, shards=3)) == "shards"
    assert reg.on_credit(credit("whole", 1)) == "shards"            # an unsharded learner in a 2-shard run
    assert reg.describe() == {}


def test_a_shard_the_limiter_holds_does_not_hold_up_the_others():
    reg = LearnerRegistry(RecordingTransport(), Keys("t"), k=10, batch_size=4, shards=2)
    reg.on_credit(shard_credit("s0", 1, 0))
    reg.on_credit(shard_credit("s1", 1, 1))
    for _ in range(2):                                              # s0 is ahead: only s1 may sample
        ln = reg.next_with_credit(0.0, eligible=lambda ln: ln.shard.index == 1)
        assert ln.learner_id == "s1"
        reg.mark_sent(ln)
    # s1's window is full: the one with credit is picked even if not eligible (the sampler waits on it)
    assert reg.next_with_credit(0.0, eligible=lambda ln: ln.shard.index == 1).learner_id == "s0"


def test_a_shard_without_a_learner_for_the_expiry_is_not_live_until_its_next_credit(monkeypatch):
    """The rate limiter's live shards (replay/rate_limiter.py): a shard is live while one of its
    learners was heard within expiry_s, counted from the service's start for one never heard."""
    clock = [100.0]
    monkeypatch.setattr(learner_registry.time, "monotonic", lambda: clock[0])
    changes = []
    reg = LearnerRegistry(RecordingTransport(), Keys("t"), k=10, batch_size=4, expiry_s=10.0, shards=2,
                          on_shard_live=lambda shard, live: changes.append((shard, live)))
    reg.on_credit(shard_credit("s0", 1, 0))
    assert reg.next_with_credit(0.0).learner_id == "s0" and changes == [] and reg.live == [True, True]
    clock[0] = 106.0
    reg.on_credit(shard_credit("s0", 1, 0))                     # s0 keeps crediting; s1 never comes
    clock[0] = 110.5
    reg.next_with_credit(0.0)
    assert changes == [(1, False)] and reg.live == [True, False]
    clock[0] = 116.5
    assert reg.next_with_credit(0.0) is None                    # s0 silent too: dropped, not live
    assert changes == [(1, False), (0, False)] and reg.describe() == {}
    reg.on_credit(shard_credit("s1", 2, 1))                     # a learner of shard 1 (re)starts
    assert changes[-1] == (1, True) and reg.live == [False, True]
