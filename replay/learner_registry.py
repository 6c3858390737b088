"""The replay service's side of the sample protocol: learners, their credits, their path.

A learner is known by the id in its SampleCreditMsg.  Only the newest learner epoch is
served: a learner with a newer one drops the older ones' links, whose credits are then
refused (two learners of one run would otherwise split the samples).  A dropped link is closed
by the sampler thread, between two sends (`_pick`): the credit thread that supersedes it
must not undeclare a publisher, or unmap slots, that a send in progress is using.  Credits are idempotent (consumed so
far + window), so a lost or repeated credit does no harm and a restarted service
resynchronises from the next one; a learner silent for `expiry_s` is dropped.  A learner
that offers shared-memory slots on this host gets its batches there (batch_slots.py).
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from rpf.common.keys import Keys
from rpf.common.transport import Publisher, Transport
from rpf.common.wire import SampleCreditMsg
from rpf.replay.batch_slots import BatchSlots, host_id

log = logging.getLogger("rpf.replay")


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

    def close(self) -> None:
        self.publisher.close()
        if self.slots is not None:
            self.slots.close()


class LearnerRegistry:
    """Thread-safe; the sampler thread waits in `next_with_credit`."""

    def __init__(self, transport: Transport | None, keys: Keys, k: int, batch_size: int,
                 expiry_s: float = 10.0, with_prior: bool = False,
                 on_connect: Callable[[SampleCreditMsg], None] | None = None):
        self._transport, self._keys, self._k, self._b = transport, keys, k, batch_size
        self._with_prior, self._on_connect = with_prior, on_connect
        self._expiry = expiry_s
        self._links: dict[str, LearnerLink] = {}
        self._retired: list[LearnerLink] = []    # superseded, closed by the sampler in _pick
        self.epoch = 0                       # the newest learner epoch seen
        self._cv = threading.Condition()

    def on_credit(self, msg: SampleCreditMsg) -> bool:
        """False when refused: the credit of a learner superseded by a newer epoch."""
        with self._cv:
            if msg.epoch < self.epoch:
                return False
            if msg.epoch > self.epoch:
                self.epoch = msg.epoch
                for lid in [i for i, ln in self._links.items() if ln.epoch < msg.epoch]:
                    log.warning("learner %s superseded by %s (a newer learner epoch): no more batches to it",
                                lid, msg.learner_id)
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
                if self._transport is None or msg.epoch < self.epoch:   # (superseded meanwhile)
                    return msg.epoch >= self.epoch
                pub = self._transport.publisher(self._keys.replay_batch(msg.learner_id))
                ln = self._links[msg.learner_id] = LearnerLink(msg.learner_id, pub, epoch=msg.epoch)
                log.info("learner %s connected (window %d, %s updates)", msg.learner_id, msg.window,
                         msg.updates if msg.updates >= 0 else "unknown")
            ln.received, ln.window = max(ln.received, msg.received), msg.window
            ln.sent = max(ln.sent, ln.received)       # a restarted service resynchronises here
            ln.last_seen = time.monotonic()
            if msg.shm_name and not ln.shm_tried:
                ln.shm_tried = True
                ln.slots = self._attach(msg)
            if ln.slots is not None and ln.window >= ln.slots.n_slots:
                ln.window = ln.slots.n_slots - 1      # never overwrite a slot not yet read
            self._cv.notify_all()
        return True

    def _attach(self, msg: SampleCreditMsg) -> BatchSlots | None:
        if msg.host != host_id():
            return None
        try:
            slots = BatchSlots.attach(msg.shm_name, msg.shm_token, self._k, self._b, msg.n_slots,
                                      self._with_prior)
        except (OSError, ValueError) as e:
            log.warning("learner %s: shared-memory slots unusable (%s): batches go over Zenoh",
                        msg.learner_id, e)
            return None
        log.info("learner %s: batches through shared memory %s (%d slots)",
                 msg.learner_id, msg.shm_name, msg.n_slots)
        return slots

    def _pick(self) -> LearnerLink | None:
        """Sampler thread only: the link it returned last is no longer in use here."""
        for ln in self._retired:
            ln.close()
        self._retired.clear()
        now = time.monotonic()
        for lid in [i for i, ln in self._links.items() if now - ln.last_seen > self._expiry]:
            log.info("learner %s silent for %.0f s: dropped", lid, self._expiry)
            self._links.pop(lid).close()
        ready = [ln for ln in self._links.values() if ln.sent - ln.received < ln.window]
        return min(ready, key=lambda ln: ln.sent - ln.received) if ready else None

    def next_with_credit(self, timeout: float) -> LearnerLink | None:
        """The learner with the most free credit, waiting up to `timeout` s for one."""
        with self._cv:
            found = self._pick()
            if found is None and self._cv.wait(timeout):
                found = self._pick()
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
