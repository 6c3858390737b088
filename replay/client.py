"""Clients of the replay service: ReplayWriter (actors), BatchIterator (learner), status.

Insert protocol (at-least-once on the wire, exactly-once in the buffer): a writer numbers
its messages 1, 2, ... and keeps each until the service acknowledges it stored.  `add`
blocks while `window` messages are unstored, which is how a rate-limited service holds
fast actors back without dropping their data.  The service stores only the next expected
seq per writer (duplicates dropped, gaps nacked); a writer resends what the service has
not received `resend_s` after sending, everything unstored after `resend_s` of silence
(service down or restarted), and on a nack or a new service_id at once.

Sample protocol: the learner grants credits (SampleCreditMsg: received so far + window);
the service pushes batches while sent - received < window.  Credits are re-sent every
`credit_period_s`, so a lost credit or a restarted service only costs that long.
"""
from __future__ import annotations

import collections
import logging
import secrets
import threading
import time
import weakref
from collections.abc import Callable

import numpy as np

from rpf.common.config import RunConfig, update_plan
from rpf.replay.batch_slots import BatchSlots, host_id
from rpf.wire.batches import FIELD_DTYPES, SampledBatch, Transitions
from rpf.wire.keys import Keys
from rpf.wire.messages import (
    InsertAckMsg,
    SampleCreditMsg,
    SampledBatchMsg,
    SampledSlotMsg,
    StatusMsg,
    TransitionsMsg,
    WireError,
    decode,
    encode,
)
from rpf.wire.shards import shard_of
from rpf.wire.transport import PublishError, Transport

log = logging.getLogger(__name__)


class ReplayWriter:
    """Actor-side adder: `add(transitions)` sends one message, blocking on the ack window."""

    def __init__(self, transport: Transport, cfg: RunConfig, actor_id: int,
                 window: int | None = None, resend_s: float | None = None,
                 on_stored: Callable[[int, list[tuple[int, int]]], None] | None = None):
        self.actor_id = int(actor_id)
        self.window = int(window or cfg.replay.writer_window)
        self.resend_s = float(resend_s or cfg.replay.writer_resend_s)
        if self.window < 1:
            raise ValueError(f"writer window must be >= 1, got {self.window}")
        self.writer_id = secrets.randbits(62) | 1
        self._on_stored = on_stored             # (writer id, [(seq, rows)]) each ack covers (wire/audit.py)
        keys = Keys(cfg.transport.namespace)
        self._pub = transport.publisher(keys.replay_insert)
        self._cv = threading.Condition()
        self._unstored: collections.OrderedDict[int, list] = collections.OrderedDict()  # seq -> [t, sent_at]
        self._next_seq = 1
        self.received_seq = self.stored_seq = 0
        self._service_id: int | None = None
        self._last_ack = time.monotonic()
        self.resends = 0
        self.blocked_s = 0.0
        self._sub = transport.subscribe(keys.replay_ack(self.writer_id), self._on_ack)

    def _on_ack(self, raw: bytes) -> None:
        try:
            ack = decode(raw, InsertAckMsg, 4096)
        except WireError as e:
            log.warning("writer %d: bad ack ignored: %s", self.writer_id, e)
            return
        if ack.writer_id != self.writer_id:
            return
        with self._cv:
            now = time.monotonic()
            urgent = ack.nack
            if ack.service_id != self._service_id:
                urgent = urgent or self._service_id is not None   # a restarted service
                self._service_id, self.received_seq = ack.service_id, ack.received_seq
            else:
                self.received_seq = max(self.received_seq, ack.received_seq)
            self.stored_seq = max(self.stored_seq, ack.stored_seq)
            stored = []
            while self._unstored and next(iter(self._unstored)) <= self.stored_seq:
                seq, entry = self._unstored.popitem(last=False)
                stored.append((seq, len(entry[0])))
            if urgent:
                for seq, entry in self._unstored.items():
                    if seq > ack.received_seq and now - entry[1] > 0.2:
                        entry[1] = -1e9                 # due now
            self._last_ack = now
            if self._on_stored is not None:
                self._on_stored(self.writer_id, stored)   # under the lock: in ack order
            self._cv.notify_all()

    def _due(self) -> list[tuple[int, Transitions]]:
        """Messages to (re)send now; caller holds the lock and sends outside it."""
        now = time.monotonic()
        silent = now - self._last_ack > self.resend_s
        due = []
        for seq, entry in self._unstored.items():
            if now - entry[1] > self.resend_s and (silent or seq > self.received_seq):
                entry[1] = now
                due.append((seq, entry[0]))
        if due and silent:
            self._last_ack = now                       # wait a full period before the next round
        return due

    def _send(self, items: list[tuple[int, Transitions]]) -> None:
        with self._cv:
            base = next(iter(self._unstored), self._next_seq)
        for seq, t in items:
            self._pub.put(encode(TransitionsMsg(self.actor_id, seq, t, self.writer_id, min(base, seq))))

    def _wait(self, done, timeout: float | None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._cv:
                due = self._due()
                finished = done()
                if not (finished or due):
                    self._cv.wait(0.05)
                    finished = done()
            if due:                                     # resends go out even when not blocked
                self.resends += len(due)
                self._send(due)
            if finished:
                return True
            if deadline is not None and time.monotonic() > deadline:
                with self._cv:
                    return done()

    def add(self, transitions: Transitions, timeout: float | None = None) -> int:
        """Validate (BatchError on bad data; nothing sent), wait until fewer than `window`
        messages are unstored, send; returns the message's seq (0 for an empty batch).
        TimeoutError if the window does not open within `timeout` s (None: wait forever)."""
        t = transitions.validate()
        if len(t) == 0:
            return 0
        t0 = time.monotonic()
        if not self._wait(lambda: len(self._unstored) < self.window, timeout):
            raise TimeoutError(f"replay did not accept writer {self.writer_id}'s messages "
                               f"within {timeout} s ({len(self._unstored)} unstored)")
        self.blocked_s += time.monotonic() - t0
        with self._cv:
            seq = self._next_seq
            self._next_seq += 1
            self._unstored[seq] = [t, time.monotonic()]
        self._send([(seq, t)])
        return seq

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every sent message is stored; False on timeout."""
        return self._wait(lambda: not self._unstored, timeout)

    @property
    def unstored(self) -> int:
        return len(self._unstored)

    def close(self, flush_timeout: float | None = 10.0) -> bool:
        ok = self.flush(flush_timeout) if flush_timeout else not self._unstored
        self._sub.close()
        self._pub.close()
        return ok


class BatchIterator:
    """Learner-side iterator of SampledBatch [K, B, ...], `prefetch` batches kept in flight.

    Batches arrive through shared memory when the service runs on the same host (the
    learner offers slots; replay/batch_slots.py), else as SampledBatchMsg over Zenoh.
    Either way they are decoded/copied into private writable arrays on the Zenoh thread,
    so `next()` normally just pops a ready batch.  `wait_stats()`: how long it waited.

    `zero_copy` (the learner's choice): a shared-memory batch is not copied; `next()` returns
    views of its slot, valid until the following `next()` call.  Why it is safe: the credit
    rule keeps the service at most n_slots - 1 batches ahead of the last one taken, so the
    slot of the batch in use is rewritten only after the next one is taken.  Why: the copy
    (~330 KB per K=10 batch) ran on the Zenoh thread, competing with the update for the GIL.
    """

    def __init__(self, transport: Transport, cfg: RunConfig, prefetch: int | None = None,
                 learner_id: str | None = None, credit_period_s: float = 0.5, writable: bool = True,
                 shared_memory: bool = True, zero_copy: bool = False, start_updates: int = -1,
                 epoch: int = 0, on_slot: Callable[[int, int], None] | None = None):
        self.learner_id = learner_id or f"learner-{secrets.token_hex(4)}"
        self.prefetch = int(prefetch or cfg.replay.prefetch)
        if not 1 <= self.prefetch <= 1023:
            raise ValueError(f"prefetch must be in 1..1023, got {self.prefetch}")
        self._writable, self._zero_copy = writable, zero_copy
        self._start_updates = start_updates       # the learner's updates before its first batch (-1: unknown)
        self._epoch = epoch                       # the learner process's; the service serves the newest
        self._credit_every = max(1, self.prefetch // 4)
        self.shard = shard_of(cfg)                # batches of this learner shard's members (wire/shards.py)
        self._slots = (BatchSlots.create(self.shard.k, update_plan(cfg).batch_size, self.prefetch + 1,
                                         cfg.agent.beta != 0.0) if shared_memory else None)
        self._host = host_id()
        self.via: dict[str, int] = {"shm": 0, "zenoh": 0}   # batches received by each path
        keys = Keys(cfg.transport.namespace)
        self._cv = threading.Condition()
        self._ready: collections.deque[SampledBatchMsg | SampledSlotMsg] = collections.deque()
        self.consumed = 0
        self.rejected = 0
        self.last: SampledBatchMsg | None = None      # counters of the latest batch
        self.last_slot: int | None = None             # its shared-memory slot (None: came over Zenoh)
        # called as on_slot(slot, batch_seq) on the Zenoh thread when a batch is announced in a slot
        # (the learner's target helper starts on it: learner/target_helper.py)
        # (given here, it sees the first announcement too: the subscription starts below)
        self.on_slot: Callable[[int, int], None] | None = on_slot
        self.wait_s_total = 0.0
        self._waits: collections.deque[float] = collections.deque(maxlen=10_000)
        self._closed = threading.Event()
        self._credit_due = threading.Event()     # next() asks the credit thread for a credit now
        self._credit_pub = transport.publisher(keys.replay_credit)
        self._sub = transport.subscribe(keys.replay_batch(self.learner_id), self._on_batch)
        self._send_credit()
        self._credit_thread = threading.Thread(target=self._credit_loop, args=(credit_period_s,),
                                               name="replay-credit", daemon=True)
        self._credit_thread.start()
        # stop the credit thread at interpreter exit if close() was never called (a daemon
        # thread inside a Zenoh call when the interpreter finalises aborts the process)
        weakref.finalize(self, _stop_thread, self._closed, self._credit_due, self._credit_thread)

    def _on_batch(self, raw: bytes) -> None:
        try:
            msg = decode(raw, (SampledBatchMsg, SampledSlotMsg))
            if isinstance(msg, SampledSlotMsg):
                n_slots = self._slots.n_slots if self._slots else 0
                if msg.slot >= n_slots or msg.count > n_slots:
                    raise WireError("value_range", f"slots {msg.slot} (+{msg.count}) but this learner has "
                                    f"{n_slots} slots")
                self._on_slots(msg.each(n_slots))
                return
            else:
                self.via["zenoh"] += 1
                if self._writable:
                    b = msg.batch
                    msg.batch = SampledBatch(**{f: np.array(getattr(b, f)) for f in (*FIELD_DTYPES, "index")},
                                             prior=None if b.prior is None else np.array(b.prior))
        except WireError as e:
            self.rejected += 1
            log.warning("learner %s: bad batch dropped: %s", self.learner_id, e)
            return
        with self._cv:
            self._ready.append(msg)
            self._cv.notify_all()

    def _on_slots(self, announced: list[SampledSlotMsg]) -> None:
        """Batches announced in shared-memory slots: queued to be read in place (zero copy), or
        copied out now."""
        for msg in announced:
            if self.on_slot is not None:
                self.on_slot(msg.slot, msg.batch_seq)
        if self._zero_copy:
            self.via["shm"] += len(announced)
            with self._cv:                                           # read in next(), in place
                self._ready.extend(announced)
                self._cv.notify_all()
            return
        copies = []
        for msg in announced:
            try:
                batch, counters = self._slots.read(msg.slot)         # a private copy
            except ValueError:                                       # closing
                return
            if counters[0] != msg.batch_seq:
                self.rejected += 1
                log.warning("learner %s: bad batch dropped: slot %d holds batch %d, announced %d",
                            self.learner_id, msg.slot, counters[0], msg.batch_seq)
                continue
            copies.append(SampledBatchMsg(batch, *counters))
        self.via["shm"] += len(copies)
        with self._cv:
            self._ready.extend(copies)
            self._cv.notify_all()

    @property
    def slots(self) -> BatchSlots | None:
        """The shared-memory slots this learner offers (None: batches over Zenoh only)."""
        return self._slots

    def _send_credit(self) -> None:
        sl = self._slots
        self._credit_pub.put(encode(SampleCreditMsg(
            self.learner_id, self.consumed, self.prefetch, self._host if sl else "",
            sl.name if sl else "", sl.token if sl else "", sl.n_slots if sl else 0,
            self._start_updates + self.consumed if self._start_updates >= 0 else -1, self._epoch,
            self.shard.index, self.shard.count)))

    def _credit_loop(self, period: float) -> None:
        """Sends a credit when next() asks for one and every `period` s regardless.  Why a thread:
        a Zenoh put costs the learner's loop more than the rest of its batch handling together
        (py-spy of bench/bench_learner_loop.py, issue 38); here it runs beside the update."""
        while True:
            self._credit_due.wait(period)
            self._credit_due.clear()
            if self._closed.is_set():
                return
            try:
                self._send_credit()
            except PublishError as e:        # the session was closed under this iterator
                if not self._closed.is_set():
                    log.warning("learner %s: credits stop: %s", self.learner_id, e)
                return

    def next(self, timeout: float | None = None) -> SampledBatch | None:
        """The next batch, waiting up to `timeout` s (None: forever); None on timeout/close.
        With zero_copy a shared-memory batch is a view valid until the next call."""
        t0 = time.perf_counter()
        while True:
            with self._cv:
                if not self._cv.wait_for(lambda: self._ready or self._closed.is_set(), timeout) \
                        or not self._ready:
                    return None
                msg = self._ready.popleft()
                self.consumed += 1
                starving = not self._ready
            slot = None
            if isinstance(msg, SampledSlotMsg):
                slot = msg.slot
                msg = self._slot_batch(msg)
                if msg is None:
                    continue
            break
        waited = time.perf_counter() - t0
        self.wait_s_total += waited
        self._waits.append(waited)
        if starving or self.consumed % self._credit_every == 0:   # fewer messages, same slack
            self._credit_due.set()                                # sent by the credit thread
        self.last, self.last_slot = msg, slot
        return msg.batch

    def _slot_batch(self, msg: SampledSlotMsg) -> SampledBatchMsg | None:
        """Views of an announced slot as a SampledBatchMsg; None (counted) if the slot holds
        another batch than announced or the slots are closed."""
        try:
            views = self._slots.views(msg.slot)
        except (IndexError, AttributeError):                           # closed
            return None
        counters = tuple(int(x) for x in views["counters"])
        if counters[0] != msg.batch_seq:
            self.rejected += 1
            log.warning("learner %s: bad batch dropped: slot %d holds batch %d, announced %d",
                        self.learner_id, msg.slot, counters[0], msg.batch_seq)
            return None
        batch = SampledBatch(**{f: views[f] for f in (*FIELD_DTYPES, "index")},
                             prior=views["prior"] if self._slots.with_prior else None)
        return SampledBatchMsg(batch, *counters)

    def __iter__(self) -> BatchIterator:
        return self

    def __next__(self) -> SampledBatch:
        batch = self.next()
        if batch is None:
            raise StopIteration
        return batch

    def wait_stats(self) -> dict[str, float]:
        """Totals since start; mean/p99 over the last 10,000 `next()` calls (seconds)."""
        w = np.asarray(self._waits) if self._waits else np.zeros(1)
        return {"batches": self.consumed, "wait_s_total": self.wait_s_total,
                "wait_mean_s": float(w.mean()), "wait_p99_s": float(np.percentile(w, 99)),
                "ready": len(self._ready)}

    def close(self) -> None:
        self._closed.set()
        self._credit_due.set()
        with self._cv:
            self._cv.notify_all()
        self._sub.close()
        self._credit_thread.join(timeout=2)
        self._credit_pub.close()
        if self._slots is not None:
            self._slots.close()


def _stop_thread(flag: threading.Event, due: threading.Event, thread: threading.Thread) -> None:
    flag.set()
    due.set()
    thread.join(timeout=2)


def query_status(transport: Transport, key: str, timeout: float = 5.0) -> list[StatusMsg]:
    """All StatusMsg replies to a status query on `key` (undecodable replies are skipped)."""
    out = []
    for raw in transport.get(key, timeout=timeout):
        try:
            out.append(decode(raw, StatusMsg))
        except WireError as e:
            log.warning("bad status reply from %s: %s", key, e)
    return out


def replay_status(transport: Transport, cfg: RunConfig, timeout: float | None = None) -> dict | None:
    """The replay service's counters, or None if it did not answer within timeout."""
    replies = query_status(transport, Keys(cfg.transport.namespace).replay_status,
                           cfg.transport.query_timeout_s if timeout is None else timeout)
    return replies[0].counters if replies else None
