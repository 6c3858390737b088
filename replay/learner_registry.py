"""The replay service's side of the sample protocol: learners, their credits, their path.

A learner is known by the id in its SampleCreditMsg.  Only the newest learner epoch of each
shard (wire/shards.py) is served: a learner with a newer one drops the older ones' links of
its shard, whose credits are then refused (two learners of one shard would otherwise split its
samples); a credit naming another shard count than the run's is refused too.  Each link is
served batches of its shard's members only.  A dropped link is closed
by the sampler thread, between two sends (`_pick`): the credit thread that supersedes it
must not undeclare a publisher, or unmap slots, that a send in progress is using.  Credits are idempotent (consumed so
far + window), so a lost or repeated credit does no harm and a restarted service
resynchronises from the next one; a learner silent for `expiry_s` is dropped.  A dropped
learner that credits again (it was stopped, not gone: a VM pause, SIGSTOP) gets a link that goes
on from the old link's batches sent: it may still hold announced slots it has not read, and a link
that started again at its consumed count would write over them and, its count then always ahead of
the slots it reads, over every later one too (each batch dropped as "not the one announced").  A shard with no
learner for `expiry_s` (none since this service started, or since its last was dropped) is not
live, and `on_shard_live(shard, False)` says so; its next learner's credit makes it live again
(the rate limiter's live shards: replay/rate_limiter.py).  A learner
that offers shared-memory slots on this host gets its batches there (batch_slots.py).
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from rpf.replay.batch_slots import BatchSlots, host_id
from rpf.wire.keys import Keys
from rpf.wire.messages import SampleCreditMsg
from rpf.wire.shards import Shard
from rpf.wire.transport import Publisher, Transport

log = logging.getLogger("rpf.replay")
MAX_REMEMBERED = 64                      # dropped learners whose batches sent are kept for their return


@dataclass
class LearnerLink:
    learner_id: str
    publisher: Publisher
    received: int = 0
    window: int = 1
    sent: int = 0
    last_seen: float = 0.0
    slots: BatchSlots | None = None      # shared-memory path when co-located
    shm_tried: bool = False
    epoch: int = 0
    shard: Shard | None = None           # its members (lo, hi): set when the link is made

    def close(self) -> None:
        self.publisher.close()
        if self.slots is not None:
            self.slots.close()


class LearnerRegistry:
    """Thread-safe; the sampler thread waits in `next_with_credit`."""

    def __init__(self, transport: Transport | None, keys: Keys, k: int, batch_size: int,
                 expiry_s: float = 10.0, with_prior: bool = False,
                 on_connect: Callable[[SampleCreditMsg], None] | None = None, shards: int = 1,
                 on_shard_live: Callable[[int, bool], None] | None = None):
        self._transport, self._keys, self._k, self._b = transport, keys, k, batch_size
        self._with_prior, self._on_connect = with_prior, on_connect
        self._expiry = expiry_s
        self.shards = shards
        self._links: dict[str, LearnerLink] = {}
        self._retired: list[LearnerLink] = []    # superseded, closed by the sampler in _pick
        self._dropped_sent: dict[str, int] = {}  # a silent learner's batches sent, for its return
        self.epochs = [0] * shards           # the newest learner epoch seen, per shard
        self._on_shard_live = on_shard_live
        self.live = [True] * shards          # a learner of the shard seen within expiry_s
        self._shard_seen = [time.monotonic()] * shards
        self._cv = threading.Condition()

    @property
    def epoch(self) -> int:
        return max(self.epochs)

    def on_credit(self, msg: SampleCreditMsg) -> str | None:
        """None when accepted, else why refused: 'superseded' (a newer epoch of its shard serves) or
        'shards' (the credit names another shard count than the run's)."""
        if msg.shards != self.shards:
            return "shards"
        with self._cv:
            newest = self.epochs[msg.shard]
            if msg.epoch < newest:
                return "superseded"
            if msg.epoch > newest:
                self.epochs[msg.shard] = msg.epoch
                for lid in [i for i, ln in self._links.items()
                            if ln.epoch < msg.epoch and ln.shard is not None and ln.shard.index == msg.shard]:
                    log.warning("learner %s superseded by %s (a newer learner epoch of shard %d): no more batches "
                                "to it", lid, msg.learner_id, msg.shard)
                    self._retired.append(self._links.pop(lid))
                    self._cv.notify_all()             # the sampler closes it
            known = msg.learner_id in self._links
        if not known and self._transport is not None and self._on_connect is not None:
            # before the link exists, so no batch is sent to it yet; outside this lock, which
            # the service's status() takes under its own
            self._on_connect(msg)
        with self._cv:
            ln = self._links.get(msg.learner_id)
            if ln is None:
                if msg.epoch < self.epochs[msg.shard]:             # superseded meanwhile
                    return "superseded"
                if self._transport is None:
                    return None
                pub = self._transport.publisher(self._keys.replay_batch(msg.learner_id))
                shard = Shard(msg.shard, self.shards, self._k)
                ln = self._links[msg.learner_id] = LearnerLink(msg.learner_id, pub, epoch=msg.epoch, shard=shard,
                                                               sent=self._dropped_sent.pop(msg.learner_id, 0))
                log.info("learner %s connected (%s, window %d, %s updates)", msg.learner_id,
                         shard if shard.sharded else "all members", msg.window,
                         msg.updates if msg.updates >= 0 else "unknown")
            ln.received, ln.window = max(ln.received, msg.received), msg.window
            ln.sent = max(ln.sent, ln.received)       # a restarted service resynchronises here
            ln.last_seen = self._shard_seen[msg.shard] = time.monotonic()
            if not self.live[msg.shard]:
                self._set_live(msg.shard, True)
            if msg.shm_name and not ln.shm_tried:
                ln.shm_tried = True
                ln.slots = self._attach(msg, ln.shard.k if ln.shard is not None else self._k)
            if ln.slots is not None and ln.window >= ln.slots.n_slots:
                ln.window = ln.slots.n_slots - 1      # never overwrite a slot not yet read
            self._cv.notify_all()
        return None

    def _attach(self, msg: SampleCreditMsg, k: int) -> BatchSlots | None:
        if msg.host != host_id():
            return None
        try:
            slots = BatchSlots.attach(msg.shm_name, msg.shm_token, k, self._b, msg.n_slots,
                                      self._with_prior)
        except (OSError, ValueError) as e:
            log.warning("learner %s: shared-memory slots unusable (%s): batches go over Zenoh",
                        msg.learner_id, e)
            return None
        log.info("learner %s: batches through shared memory %s (%d slots)",
                 msg.learner_id, msg.shm_name, msg.n_slots)
        return slots

    def _pick(self, eligible: Callable[[LearnerLink], bool] | None = None) -> LearnerLink | None:
        """Sampler thread only: the link it returned last is no longer in use here.  Among the
        links with credit, those `eligible` (whose shard the rate limiter lets sample now) first:
        a shard that is ahead must not hold up the others' batches."""
        for ln in self._retired:
            ln.close()
        self._retired.clear()
        now = time.monotonic()
        for lid in [i for i, ln in self._links.items() if now - ln.last_seen > self._expiry]:
            log.info("learner %s silent for %.0f s: dropped", lid, self._expiry)
            gone = self._links.pop(lid)
            gone.close()
            self._dropped_sent[lid] = gone.sent
            while len(self._dropped_sent) > MAX_REMEMBERED:             # oldest first
                self._dropped_sent.pop(next(iter(self._dropped_sent)))
        for i in range(self.shards):
            if self.live[i] and now - self._shard_seen[i] > self._expiry:
                self._set_live(i, False)
        ready = [ln for ln in self._links.values() if ln.sent - ln.received < ln.window]
        if eligible is not None and len(ready) > 1:
            ready = [ln for ln in ready if eligible(ln)] or ready
        return min(ready, key=lambda ln: ln.sent - ln.received) if ready else None

    def _set_live(self, shard: int, live: bool) -> None:
        """Lock held."""
        self.live[shard] = live
        if self.shards > 1:
            log.info("shard %d %s", shard, "is live again" if live else
                     f"has had no learner for {self._expiry:.0f} s: it no longer holds back inserts")
        if self._on_shard_live is not None:
            self._on_shard_live(shard, live)

    def next_with_credit(self, timeout: float,
                         eligible: Callable[[LearnerLink], bool] | None = None) -> LearnerLink | None:
        """The learner with the most free credit, waiting up to `timeout` s for one."""
        with self._cv:
            found = self._pick(eligible)
            if found is None and self._cv.wait(timeout):
                found = self._pick(eligible)
            return found

    def mark_sent(self, ln: LearnerLink, n: int = 1) -> None:
        with self._cv:
            ln.sent += n

    def describe(self) -> dict[str, str]:
        with self._cv:
            return {i: "shm" if ln.slots else "zenoh" for i, ln in self._links.items()}

    def close(self) -> None:
        with self._cv:
            for ln in [*self._links.values(), *self._retired]:
                ln.close()
            self._links.clear()
            self._retired.clear()
