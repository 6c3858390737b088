"""The replay service's learner registry as pure logic (a recording stand-in for the transport);
the same behaviour over real Zenoh is in test_replay_service.py."""
from __future__ import annotations

from rpf.common.keys import Keys
from rpf.common.wire import SampleCreditMsg
from rpf.replay.learner_registry import LearnerRegistry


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
    assert reg.on_credit(credit("old", epoch=1))
    in_use = reg.next_with_credit(0.0)
    assert in_use is not None and in_use.learner_id == "old"
    assert reg.on_credit(credit("new", epoch=2))
    assert not in_use.publisher.closed               # the send in progress may still use it
    assert list(reg.describe()) == ["new"]
    reg.mark_sent(in_use)                             # the sampler finishes its send
    nxt = reg.next_with_credit(0.0)
    assert in_use.publisher.closed and nxt is not None and nxt.learner_id == "new"


def test_an_older_epochs_credit_is_refused_and_gets_no_link():
    reg = registry()
    assert reg.on_credit(credit("new", epoch=5))
    assert not reg.on_credit(credit("old", epoch=4))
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
