"""rpf-replay: the replay service process (`python -m rpf.replay.service`).

Threads: Zenoh callbacks decode and validate inserts (bad ones are counted by reason and
dropped, nothing stored changes) and queue them in writer order; one inserter thread
stores them as the rate limiter allows, then acknowledges (writers block on their ack
window, so fast actors are held back instead of losing data); one sampler thread draws
[K, B] batches and pushes them to each learner against its credits (the learner always
has `prefetch` batches in flight or waiting); the main thread snapshots on an interval and
on SIGTERM/SIGINT, and sends heartbeat acks.  Protocol details: replay/client.py.  An
insert is acknowledged once it is in the write-ahead log; snapshot and recovery:
replay/persistence.py.
Once it serves, the process writes its readiness marker run_dir/status/replay.ready (pid,
endpoints; the contract: deploy/wait_ready.py) for the launcher, and removes it when it stops.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import logging
import os
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path

from rpf.common.cli import EXIT_BAD_CONFIG, config_error, config_parser, parse_config
from rpf.common.config import ConfigError, RunConfig, membership_p, replay_entropy, update_plan
from rpf.common.logs import RateLimitedLog, setup_logging
from rpf.common.metric_names import REPLAY
from rpf.common.metrics import MetricsError, ProcessMetrics
from rpf.common.readiness import clear_ready, mark_ready
from rpf.common.role_lock import RoleLock, RoleLockError
from rpf.common.run_dir import RunDir
from rpf.common.shutdown import ShutdownFlag
from rpf.replay import sample_kernels
from rpf.replay.buffer import ReplayBuffer
from rpf.replay.learner_registry import LearnerRegistry
from rpf.replay.persistence import DurableState, ReplayCounters, WriterState
from rpf.replay.rate_limiter import RateLimiter
from rpf.replay.snapshot import SnapshotError
from rpf.replay.wal import WALError, WriteAheadLog, segments
from rpf.wire.batches import Transitions
from rpf.wire.fields import REASONS
from rpf.wire.keys import Keys
from rpf.wire.messages import (
    ControlMsg,
    InsertAckMsg,
    SampleCreditMsg,
    SampledBatchMsg,
    SampledSlotMsg,
    StatusMsg,
    TransitionsMsg,
    WireError,
    bind_run,
    decode,
    encode,
)
from rpf.wire.shards import Shard
from rpf.wire.transport import Subscription, Transport

log = logging.getLogger("rpf.replay")
LEARNER_EXPIRY_S = 10.0
WRITER_EXPIRY_S = 24 * 3600.0        # a writer idle this long is dropped from the dedupe table
HEARTBEAT_S = 1.0
SLOT_RUN = 8                         # batches announced at most per SampledSlotMsg (one Zenoh put)


class ReplayService(DurableState):
    """The buffer, its rate limiter and the insert/sample protocol; Zenoh optional (tests)."""

    def __init__(self, cfg: RunConfig, restore: bool = True):
        r = cfg.replay
        if r.learning_starts > r.capacity:
            raise ConfigError(f"replay.learning_starts {r.learning_starts} > capacity {r.capacity}")
        plan = update_plan(cfg)            # learner.update_every: the batch and the ratio per update
        self.cfg, self.k, self.batch_size = cfg, cfg.agent.k, plan.batch_size
        self.keys = Keys(cfg.transport.namespace)
        self.snapshot_path = Path(r.snapshot_path) if r.snapshot_path else RunDir(cfg.run_dir).snapshot
        self.service_id = secrets.randbits(62)
        self.counters = ReplayCounters()
        self.limiter = RateLimiter(plan.updates_per_insert, max(1, r.learning_starts), r.error_buffer,
                                   cfg.learner.shards)
        # RPF: every slot keeps the prior outputs its actor sent (wire/batches.py)
        self.with_prior = cfg.agent.beta != 0.0
        self.buffer = ReplayBuffer(r.capacity, self.k, membership_p(cfg), replay_entropy(cfg.seed),
                                   with_prior=self.with_prior)
        self._insert_chunk = self.limiter.insert_chunk()
        self._data = threading.Lock()          # buffer + limiter records + counters
        self._message_lock = threading.Lock()  # held while one message is being stored (snapshots wait)
        self._cv = threading.Condition()       # writers, pending queue, learners
        self._writers: dict[int, WriterState] = {}
        self._pending: collections.deque[tuple[int, int, Transitions, bytes]] = collections.deque()
        self.learners = LearnerRegistry(None, self.keys, self.k, self.batch_size, LEARNER_EXPIRY_S, self.with_prior,
                                        self._learner_connected, cfg.learner.shards, self.limiter.set_live)
        self._transport: Transport | None = None
        self._subs: list[Subscription] = []
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._snapshot_requested = threading.Event()
        self._rlog = RateLimitedLog(log)
        self.failed: str | None = None          # why the service stopped by itself (exit 1)
        self.wal_dir = self.snapshot_path.parent / "wal"
        # until the first learner connects: True when this service starts from nothing (a fresh
        # run, or a snapshot and log that are gone); see _learner_connected
        self._nothing_restored = True
        if restore and (self.snapshot_path.exists() or segments(self.wal_dir)):
            self.restore()
            self._nothing_restored = False
        elif not restore:
            self._set_aside_old_state()
        self.wal = WriteAheadLog(self.wal_dir, r.wal_fsync) if r.wal else None
        if r.prefault:
            log.info("buffer memory touched in %.2f s", self.buffer.prefault())

    def _set_aside_old_state(self) -> None:
        """A fresh buffer (--no-restore): the old snapshot goes to `<name>.discarded` and the old
        log is deleted, so a crash before this buffer's first snapshot cannot bring them back
        mixed with the new log."""
        if self.snapshot_path.exists():
            aside = self.snapshot_path.with_name(self.snapshot_path.name + ".discarded")
            os.replace(self.snapshot_path, aside)
            log.warning("not restoring: the old snapshot is kept as %s", aside)
        old = segments(self.wal_dir)
        for _, p in old:
            p.unlink()
        if old:
            log.warning("not restoring: %d old log segments deleted from %s", len(old), self.wal_dir)

    # ------------------------------------------------------------------ inserts
    def handle_insert(self, raw: bytes) -> None:
        """One insert message (Zenoh callback thread): validate, dedupe, queue."""
        try:
            msg = decode(raw, TransitionsMsg, self.cfg.replay.max_message_bytes)
            self._check_prior(msg.transitions.prior)
        except WireError as e:
            with self._cv:
                self.counters.rejected[e.reason] = self.counters.rejected.get(e.reason, 0) + 1
            self._rlog.warning(e.reason, "rejected insert message: %s", e)
            return
        nack = False
        with self._cv:
            w = self._writers.setdefault(msg.writer_id, WriterState())
            w.last_seen = time.monotonic()
            if msg.base_seq - 1 > w.received:            # writer knows these are stored
                self.counters.skipped_seqs += msg.base_seq - 1 - w.received
                w.received = w.stored = msg.base_seq - 1
                w.in_buffer = max(w.in_buffer, w.stored)
            if msg.seq <= w.received:
                self.counters.duplicates += 1
            elif msg.seq > w.received + 1:
                self.counters.gaps += 1
                nack = True
            elif len(self._pending) >= self.cfg.replay.max_pending:
                self.counters.overload += 1
            else:
                w.received = msg.seq
                self._pending.append((msg.writer_id, msg.seq, msg.transitions, raw))
                self._cv.notify_all()
                return
            ack = InsertAckMsg(msg.writer_id, self.service_id, w.received, w.stored, nack)
        self._send_ack(ack)

    def _check_prior(self, prior) -> None:
        if self.with_prior and prior is None:
            raise WireError("missing_field", f"field 'prior' missing: this run (K={self.k}, beta="
                                             f"{self.cfg.agent.beta}) stores the prior outputs of every transition")
        if not self.with_prior and prior is not None:
            raise WireError("unknown_field", "field 'prior': this run has no prior (beta = 0)")
        if prior is not None and prior.shape[1] != self.k:
            raise WireError("shape", f"field 'prior': {prior.shape[1]} members, this run has K={self.k}")

    def process_one(self, timeout: float = 0.1) -> bool:
        """Store the oldest queued message (waiting on the rate limiter); False if none."""
        return self.process_pending(timeout, 1) > 0

    def process_pending(self, timeout: float = 0.1, max_messages: int = 64) -> int:
        """Store up to max_messages queued messages in order, waiting on the rate limiter;
        one ack per writer at the end (or before a wait), so a busy queue costs few acks."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._pending, timeout):
                return 0
            batch = [self._pending.popleft() for _ in range(min(max_messages, len(self._pending)))]
        acks: dict[int, int] = {}
        for i, (writer_id, seq, t, raw) in enumerate(batch):
            if self._stop.is_set():                    # not started: leave them unacknowledged
                with self._cv:
                    self._pending.extendleft(reversed(batch[i:]))
                batch = batch[:i]
                break
            with self._message_lock:                   # a snapshot sees all of a message or none
                self._store_message(writer_id, seq, t, raw, acks)
            acks[writer_id] = seq
        self._ack_stored(acks)
        return len(batch)

    def _store_message(self, writer_id: int, seq: int, t: Transitions, raw: bytes, acks: dict[int, int]) -> None:
        """Insert one message, in parts where the rate limiter allows only part of it now; once
        whole, append it to the write-ahead log (acks wait for the log's sync)."""
        done = 0
        while done < len(t):
            if acks and self.limiter.insertable(len(t) - done) == 0:
                self._ack_stored(acks)             # do not hold earlier acks while blocked
            t0 = time.monotonic()
            n = self.limiter.await_insertable(len(t) - done, timeout=0.2, at_least=self._insert_chunk)
            if n == 0 and self._stop.is_set():
                n = len(t) - done          # finishing this message beats losing or duplicating it
            with self._data:
                self.counters.insert_wait_s += time.monotonic() - t0
                if n:
                    part = t if (done, n) == (0, len(t)) else t.slice(done, done + n)
                    self.limiter.record_insert(n, self.buffer.add(part, writer_id, seq, done))
            done += n
        with self._data, self._cv:             # the snapshot's order: _data, then _cv
            self.counters.messages_stored += 1
            if self.wal is not None:
                self.wal.append(raw)
            w = self._writers.get(writer_id)
            if w is not None:
                w.in_buffer = max(w.in_buffer, seq)

    def _ack_stored(self, acks: dict[int, int]) -> None:
        if self.wal is not None and acks:
            with self._data:
                self.wal.sync()                    # durable before anyone is told it is stored
        with self._cv:
            out = []
            for writer_id, seq in acks.items():
                w = self._writers[writer_id]
                w.stored = max(w.stored, seq)
                out.append(InsertAckMsg(writer_id, self.service_id, w.received, w.stored))
        acks.clear()
        for ack in out:
            self._send_ack(ack)

    def _send_ack(self, ack: InsertAckMsg) -> None:
        if self._transport is not None:
            self._transport.put(self.keys.replay_ack(ack.writer_id), encode(ack))

    def _heartbeat(self) -> None:
        """Tell writers whose messages wait on the rate limiter that they are held, not lost."""
        with self._cv:
            acks = [InsertAckMsg(i, self.service_id, w.received, w.stored)
                    for i, w in self._writers.items() if w.received > w.stored]
            idle = time.monotonic() - WRITER_EXPIRY_S          # forget long-gone writers
            for i in [i for i, w in self._writers.items() if w.received == w.stored and w.last_seen < idle]:
                del self._writers[i]
        for ack in acks:
            self._send_ack(ack)

    # ------------------------------------------------------------------ samples
    def handle_credit(self, raw: bytes) -> None:
        try:
            msg = decode(raw, SampleCreditMsg, 4096)
        except WireError as e:
            with self._cv:
                self.counters.rejected_credits[e.reason] = self.counters.rejected_credits.get(e.reason, 0) + 1
            self._rlog.warning("credit-" + e.reason, "rejected credit message: %s", e)
            return
        refused = self.learners.on_credit(msg)
        if refused is not None:
            with self._cv:
                self.counters.rejected_credits[refused] = self.counters.rejected_credits.get(refused, 0) + 1
            if refused == "shards":
                self._rlog.warning("credit-shards", "credit of learner %s refused: it is shard %d of %d, this run "
                                   "has learner.shards = %d", msg.learner_id, msg.shard, msg.shards,
                                   self.learners.shards)
            else:
                self._rlog.warning("credit-superseded", "credit of learner %s (epoch %d) refused: learner epoch %d "
                                   "of shard %d is newer", msg.learner_id, msg.epoch,
                                   self.learners.epochs[msg.shard], msg.shard)

    def _learner_connected(self, msg: SampleCreditMsg) -> None:
        """A learner (new, restarted, or met again by a restarted service): the rate limiter's
        samples become its update count (SampleCreditMsg.updates)."""
        if msg.updates < 0:
            return
        with self._data:
            if self._nothing_restored and msg.updates > 0:      # a replay that lost a running run's data
                self._nothing_restored = False
                counted = self.limiter.rebase(msg.updates, msg.shard)
                log.warning("learner %s has %d updates but this replay started empty (no snapshot, no log): %d "
                            "inserts counted as done and gone; the learner trains again once replay holds %d "
                            "transitions",
                            msg.learner_id, msg.updates, counted, self.limiter.min_size)
                return
            self._nothing_restored = False
            change = self.limiter.reconcile_samples(msg.updates, msg.shard)
        if change:
            log.info("learner %s has %d updates: rate limiter's samples%s %+d", msg.learner_id, msg.updates,
                     f" of shard {msg.shard}" if self.limiter.shards > 1 else "", change)

    def sample_batch(self, out: dict | None = None, shard: Shard | None = None) -> SampledBatchMsg | None:
        """Draw one [K, B] batch if the rate limiter and the buffer allow it now (into `out`,
        a shared-memory slot, when given: its counters too); `shard`: of its members only
        ([K/N, B]), counted as that shard's sample."""
        index, members = (0, None) if shard is None else (shard.index, (shard.lo, shard.hi))
        with self._data:
            if not (self.limiter.can_sample(1, index) and self.buffer.ready()):
                return None
            batch = self.buffer.gather(self.buffer.sample_indices(self.batch_size, members), out,
                                       0 if shard is None else shard.lo)
            self.limiter.record_sample(1, index)
            self.counters.batches_sent += 1
            msg = SampledBatchMsg(batch, self.counters.batches_sent, self.buffer.inserts,
                                  self.limiter.shard_samples[index], self.buffer.size, self.service_id)
        if out is not None:
            out["counters"][:] = (msg.batch_seq, msg.inserts, msg.samples, msg.size, msg.service_id)
        return msg

    def _sampler_loop(self) -> None:
        def may_sample(ln) -> bool:
            return self.limiter.can_sample(1, ln.shard.index if ln.shard is not None else 0)

        while not self._stop.is_set():
            ln = self.learners.next_with_credit(0.1, may_sample if self.limiter.shards > 1 else None)
            if ln is None:
                continue
            t0 = time.monotonic()
            allowed = self.limiter.await_can_sample(0.1, ln.shard.index if ln.shard is not None else 0)
            if ln.slots is not None and allowed:
                sent = self._fill_slots(ln)
            else:
                msg = self.sample_batch(shard=ln.shard) if allowed else None
                sent = 0 if msg is None else 1
                if msg is not None:
                    self.learners.mark_sent(ln, 1)
                    with self._data:
                        self.counters.batch_messages += 1
                    ln.publisher.put(encode(msg))
                    del msg
            if sent == 0:
                if allowed:                    # limiter allows but some member is still empty
                    self._stop.wait(0.01)
                with self._data:
                    self.counters.sample_wait_s += time.monotonic() - t0

    def _fill_slots(self, ln) -> int:
        """Gather batches into the learner's next free slots, as many as its credit and the rate
        limiter allow now (at most SLOT_RUN), and announce them in one message."""
        n_slots, first_slot = ln.slots.n_slots, ln.sent % ln.slots.n_slots
        room = min(SLOT_RUN, ln.window - (ln.sent - ln.received))
        first_seq, n = None, 0
        while n < room:
            msg = self.sample_batch(ln.slots.views((first_slot + n) % n_slots), ln.shard)
            if msg is None:
                break
            first_seq = msg.batch_seq if first_seq is None else first_seq
            del msg                                   # holds views of a shared-memory slot
            n += 1
        if n:
            # counted as sent before the put: a learner that consumes them and credits back before
            # the count went up would otherwise see them counted twice (LearnerRegistry.on_credit)
            self.learners.mark_sent(ln, n)
            with self._data:
                self.counters.batch_messages += 1
            ln.publisher.put(encode(SampledSlotMsg(first_seq, first_slot, n)))
        return n

    def _inserter_loop(self) -> None:
        # at stop the message in progress is finished; queued ones stay unacknowledged, so
        # their writers resend them to the next service instance (no loss, no duplicate)
        while not self._stop.is_set():
            try:
                self.process_pending(0.1)
            except OSError as e:        # the log cannot be written (disk full, read-only): stop
                self.failed = (f"cannot write the write-ahead log in {self.wal_dir} ({e}); stopping: nothing "
                               f"that is not in the log was acknowledged, writers resend it")
                log.error("%s", self.failed)
                return

    # ------------------------------------------------------------------ status, snapshots
    def status(self) -> dict:
        with self._data, self._cv:
            c = dataclasses.asdict(self.counters)
            c.update(size=self.buffer.size, capacity=self.buffer.capacity, k=self.k,
                     p_add=self.buffer.p_add, inserts=self.buffer.inserts,
                     samples=self.limiter.samples, shard_samples=list(self.limiter.shard_samples),
                     member_sizes=self.buffer.member_count.tolist(),
                     bytes_per_transition=self.buffer.bytes_per_transition,
                     learning_started=self.limiter.can_sample(1) or self.limiter.samples > 0,
                     ratio_error=self.limiter.error, pending=len(self._pending),
                     writers=len(self._writers), learners=self.learners.describe(),
                     service_id=self.service_id, snapshot_path=str(self.snapshot_path))
        return c

    def start(self, transport: Transport) -> None:
        self._transport = transport
        self.learners = LearnerRegistry(transport, self.keys, self.k, self.batch_size, LEARNER_EXPIRY_S,
                                        self.with_prior, self._learner_connected, self.cfg.learner.shards,
                                        self.limiter.set_live)
        self._subs = [transport.subscribe(self.keys.replay_insert, self.handle_insert),
                      transport.subscribe(self.keys.replay_credit, self.handle_credit),
                      transport.queryable(self.keys.replay_status,
                                          lambda _req: encode(StatusMsg("replay", self.status()))),
                      transport.subscribe(self.keys.control, self.handle_control)]
        for fn in (self._inserter_loop, self._sampler_loop):
            th = threading.Thread(target=self._fails_service, args=(fn,), name=fn.__name__.strip("_"), daemon=True)
            th.start()
            self._threads.append(th)

    def _fails_service(self, loop: Callable[[], None]) -> None:
        """A worker loop that dies of an unexpected error stops the service (exit 1) instead
        of leaving it up and silently serving nothing."""
        try:
            loop()
        except Exception as e:  # any error: the loop is gone, so the process must not look healthy
            self.failed = self.failed or f"{loop.__name__.strip('_')} failed: {type(e).__name__}: {e}"
            log.exception("%s", self.failed)

    def handle_control(self, raw: bytes) -> None:
        """ControlMsg 'snapshot' (the learner sends it with each checkpoint): noted for the main
        loop (not this Zenoh thread), which snapshots on it only without a write-ahead log."""
        try:
            msg = decode(raw, ControlMsg, 1 << 16)
        except WireError as e:
            with self._cv:
                self.counters.rejected_control[e.reason] = self.counters.rejected_control.get(e.reason, 0) + 1
            self._rlog.warning("control", "rejected a control message: %s", e)
            return
        if msg.command == "snapshot":
            self._snapshot_requested.set()

    def run(self, shutdown: ShutdownFlag) -> None:
        """Main loop until shutdown: heartbeats every second, snapshots every interval and,
        without a write-ahead log, when the learner asks (ControlMsg 'snapshot', with each
        checkpoint).  With the log every acknowledged insert is already durable, so a request
        adds nothing a restart needs: a full buffer's snapshot writes ~0.9 GB in 15-18 s, and
        one per checkpoint (every ~2 min of a run) cost the run's throughput for nothing."""
        interval = self.cfg.replay.snapshot_interval_s
        next_snapshot = time.monotonic() + interval if interval > 0 else float("inf")
        while not shutdown.wait(HEARTBEAT_S) and self.failed is None:
            self._heartbeat()
            asked = self._snapshot_requested.is_set() and self.wal is None
            if asked or time.monotonic() >= next_snapshot:
                self._snapshot_requested.clear()
                self.snapshot(abandon=lambda: bool(shutdown))
                next_snapshot = time.monotonic() + interval

    def stop(self, snapshot: bool = True) -> None:
        for sub in self._subs:
            sub.close()
        self._subs = []
        self._stop.set()
        self.limiter.cancel()
        for th in self._threads:
            th.join(timeout=30)
        self.learners.close()
        if snapshot and self.failed is None:
            self.snapshot(copy=False)          # nothing inserts or samples any more
        if self.wal is not None:
            try:
                self.wal.close()
            except OSError as e:        # what it could not write was never acknowledged
                log.error("closing the write-ahead log in %s: %s", self.wal_dir, e)


def build_parser() -> argparse.ArgumentParser:
    parser = config_parser("rpf-replay", __doc__.splitlines()[0])
    parser.add_argument("--no-restore", action="store_true", help="ignore an existing snapshot")
    return parser


def with_every_reason(status: dict) -> dict:
    """The status with every rejection reason (wire/fields.REASONS) counted, zeros included, so
    that each reason's Prometheus series exists before its first rejection."""
    out = dict(status)
    for key in ("rejected", "rejected_credits", "rejected_control"):
        out[key] = {r: 0 for r in REASONS} | status[key]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, cfg = parse_config(parser, argv)
    if cfg is None:
        return EXIT_BAD_CONFIG
    setup_logging("replay", cfg.log_level)
    bind_run(cfg.run_id)                # every message stamped with, and checked for, this run
    shutdown = ShutdownFlag()
    try:
        lock = RoleLock(RunDir(cfg.run_dir), "replay")
    except RoleLockError as e:
        log.error("cannot start: %s", e)
        return 1
    metrics = ProcessMetrics("replay", cfg.metrics)
    try:
        metrics.serve()                          # first: a taken port fails before a long restore
        t0 = time.perf_counter()
        sample_kernels.warm_up()                 # compiled once per machine, then from numba's cache
        log.info("sampling kernels loaded in %.2f s", time.perf_counter() - t0)
        service = ReplayService(cfg, restore=cfg.replay.restore and not args.no_restore)
    except ConfigError as e:                     # a cross-field check of the replay section
        return config_error(parser, e)
    except (SnapshotError, WALError, ValueError) as e:
        log.error("cannot start: %s", e)
        return 2
    except MetricsError as e:
        log.error("cannot start: %s", e)
        return 1
    metrics.add(lambda: with_every_reason(service.status()), REPLAY)
    run_dir = RunDir(cfg.run_dir)
    transport = Transport.for_role(cfg.transport, "replay")
    try:
        service.start(transport)
        log.info("listening on %s (namespace %r, K=%d, capacity %d, %d B/transition)",
                 cfg.transport.replay_listen, cfg.transport.namespace, service.k,
                 cfg.replay.capacity, service.buffer.bytes_per_transition)
        mark_ready(run_dir, "replay", {"listen": cfg.transport.replay_listen, "namespace": cfg.transport.namespace,
                            "service_id": service.service_id})
        service.run(shutdown)
        log.info("%s: stopping", shutdown.signal_name or service.failed or "shutdown")
        clear_ready(run_dir, "replay")                          # no longer serving: the snapshot follows
        service.stop(snapshot=True)
    finally:
        clear_ready(run_dir, "replay")
        transport.close()
        metrics.close()
    lock.release()
    if service.failed is not None:
        return 1
    return shutdown.exit_code()            # a service never finishes: stopped by a signal


if __name__ == "__main__":
    raise SystemExit(main())
