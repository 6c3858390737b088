"""The replay service's durable state: snapshots (the whole buffer, at message boundaries) and
recovery (snapshot, then the write-ahead log after it: replay/wal.py), as a part of
ReplayService (replay/service.py) kept in its own file; and the counters and per-writer
sequence numbers that both the protocol and the snapshots hold."""
from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rpf.common.config import RunConfig, membership_p, replay_entropy, update_plan
from rpf.replay.buffer import ReplayBuffer
from rpf.replay.rate_limiter import RateLimiter
from rpf.replay.snapshot import SnapshotError, load_replay_state, save_replay_state
from rpf.replay.wal import WALError, WriteAheadLog, read_records
from rpf.wire.messages import TransitionsMsg, WireError, decode

log = logging.getLogger("rpf.replay")


@dataclass
class ReplayCounters:
    """Every counter of the service in one place (status queries, Prometheus)."""
    messages_stored: int = 0
    batches_sent: int = 0
    batch_messages: int = 0      # Zenoh messages that announced or carried them (a slot run is one)
    duplicates: int = 0          # resent messages already received
    gaps: int = 0                # messages ahead of the next expected seq (writer resends)
    skipped_seqs: int = 0        # seqs a writer reported stored that this instance never saw
    overload: int = 0            # dropped because too many messages were queued (resent later)
    rejected: dict[str, int] = field(default_factory=dict)   # bad insert messages by WireError reason
    rejected_credits: dict[str, int] = field(default_factory=dict)   # bad sample credits, by reason
    rejected_control: dict[str, int] = field(default_factory=dict)   # bad control messages, by reason
    insert_wait_s: float = 0.0   # inserter blocked by the rate limiter
    sample_wait_s: float = 0.0   # credit available but the rate limiter said wait
    snapshots: int = 0
    snapshot_failures: int = 0   # snapshots that could not be written (disk full, read-only)
    snapshot_bytes: int = 0
    snapshot_s: float = 0.0
    snapshot_hold_s: float = 0.0           # of which inserts and samples were held (the copy)
    restored_inserts: int = 0


@dataclass
class WriterState:
    received: int = 0
    stored: int = 0             # acknowledged as stored
    last_seen: float = 0.0
    in_buffer: int = 0          # every message up to this seq is wholly in the buffer (what a snapshot records)


class DurableState:
    """Snapshot and restore of a ReplayService (attributes set by ReplayService.__init__)."""
    cfg: RunConfig
    buffer: ReplayBuffer
    limiter: RateLimiter
    counters: ReplayCounters
    wal: WriteAheadLog | None
    _writers: dict[int, WriterState]
    _data: threading.Lock
    _cv: threading.Condition
    _message_lock: threading.Lock

    def snapshot(self, wait_s: float = 60.0, copy: bool = True, abandon: Callable[[], bool] | None = None) -> int:
        """`write_snapshot`, but a snapshot that cannot be written (a full or read-only disk) is
        logged with its path and counted, and the service serves on: the previous snapshot and
        the log since it (not deleted until a snapshot is on disk) still hold everything."""
        try:
            return self.write_snapshot(wait_s, copy, abandon)
        except OSError as e:
            with self._data:
                self.counters.snapshot_failures += 1
            log.error("snapshot %s not written (%s); the previous snapshot and the log since it are kept",
                      self.snapshot_path, e)
            return 0

    def write_snapshot(self, wait_s: float = 60.0, copy: bool = True, abandon: Callable[[], bool] | None = None) -> int:
        """Write buffer, masks, counters, RNG and protocol state atomically; returns bytes (0 when
        a message being stored did not finish within wait_s: the rate limiter holds it, the
        learner being away; the next interval tries again).

        Consistent at message boundaries: a message stored in part is not in it (it waits for
        the inserter to finish the message), and each writer's sequence number is the last
        message wholly in the buffer, not the last acknowledged one (acks go out in groups), so
        after a restore the writers' resends add exactly what the snapshot lacks.

        copy=False (at stop, the inserter and sampler joined): the buffer is written as it is,
        without the copy that lets a running service go on while the file is written.
        `abandon`: checked while waiting for the message; True skips the snapshot at once (a
        SIGTERM while the rate limiter holds a message, the learner gone: the stop's own snapshot
        follows, instead of this wait outlasting the supervisor's patience)."""
        t0 = time.monotonic()
        staging = self._staging() if copy else {}  # allocated and touched outside the lock (page faults)
        while not self._message_lock.acquire(timeout=min(0.5, wait_s)):
            stopping = abandon is not None and abandon()
            if stopping or time.monotonic() - t0 > wait_s:
                log.warning("snapshot skipped: a message has waited %.0f s on the rate limiter%s",
                            time.monotonic() - t0, " (stopping)" if stopping else "")
                return 0
        try:
            with self._data:
                t_lock = time.monotonic()
                with self._cv:
                    writers = {i: w.in_buffer for i, w in self._writers.items()}
                    counters = dataclasses.asdict(self.counters)
                # A copy (a memcpy into memory touched beforehand: ~0.2 s for a full 500k buffer) and
                # the write outside the lock: writing and hashing ~1 GB under it stopped sampling and
                # inserts for 3-4 s, and copying into fresh memory (page faults) for 2-9 s.
                meta, limiter = self.buffer.state_meta(), self.limiter.state()
                arrays = {}
                for name, src in self.buffer.state_arrays().items():
                    dst = staging.get(name)
                    if not copy:
                        arrays[name] = src
                    elif dst is not None and len(dst) >= len(src):
                        arrays[name] = dst[:len(src)]
                        np.copyto(arrays[name], src)
                    else:
                        arrays[name] = src.copy()
                wal_next = self.wal.rotate() if self.wal is not None else 0    # the log from here on
                held = time.monotonic() - t_lock
        finally:
            self._message_lock.release()
        nbytes = save_replay_state(self.snapshot_path, meta, arrays, limiter, writers, counters, wal_next)
        del arrays, staging
        if self.wal is not None:
            with self._data:
                self.wal.drop_before(wal_next)      # the snapshot on disk holds those
        with self._data:
            self.counters.snapshots += 1
            self.counters.snapshot_bytes, self.counters.snapshot_s = nbytes, time.monotonic() - t0
            self.counters.snapshot_hold_s = held
        log.info("snapshot %s: %d transitions, %.1f MB in %.2f s (inserts and samples held %.2f s)",
                 self.snapshot_path, int(meta["size"]), nbytes / 1e6, time.monotonic() - t0, held)
        return nbytes

    def _staging(self, margin: int = 100_000) -> dict[str, np.ndarray]:
        """Arrays for a snapshot's copy of the buffer, for its size now plus `margin` rows (what
        arrives before the lock is taken), every page touched."""
        n = min(self.buffer.capacity, self.buffer.size + margin)
        out = {}
        for name, src in self.buffer.state_arrays().items():
            a = np.empty((n, *src.shape[1:]), src.dtype)
            a.reshape(-1).view(np.uint8)[::4096] = 0
            out[name] = a
        return out

    def restore(self) -> None:
        """Load the snapshot whole (if any), then store again what the write-ahead log holds
        after it; or raise SnapshotError / WALError and keep the empty buffer."""
        r = self.cfg.replay
        buf = ReplayBuffer(r.capacity, self.k, membership_p(self.cfg), replay_entropy(self.cfg.seed),
                           with_prior=self.with_prior)
        limiter = RateLimiter(update_plan(self.cfg).updates_per_insert, max(1, r.learning_starts), r.error_buffer,
                              self.cfg.learner.shards)
        restored, writers, wal_next = ReplayCounters(), {}, 0
        if self.snapshot_path.exists():
            buf, limiter_state, writers, counters, wal_next = load_replay_state(
                self.snapshot_path, r.capacity, self.k, membership_p(self.cfg), self.with_prior)
            try:
                limiter.load_state(limiter_state)
                restored = ReplayCounters(**counters)
            except (KeyError, TypeError, ValueError) as e:
                raise SnapshotError(f"{self.snapshot_path}: snapshot state rejected: {e!r}") from None
        restored.restored_inserts = buf.inserts
        ws = {i: WriterState(s, s, time.monotonic(), s) for i, s in writers.items()}
        replayed = 0
        for raw in read_records(self.wal_dir, wal_next):
            try:
                msg = decode(raw, TransitionsMsg, max(r.max_message_bytes, len(raw)), check_run=False)
                self._check_prior(msg.transitions.prior)
            except WireError as e:
                raise WALError(f"{self.wal_dir}: a logged message does not decode: {e}") from None
            w = ws.setdefault(msg.writer_id, WriterState())
            if msg.seq <= w.in_buffer:
                continue
            limiter.record_insert(len(msg.transitions), buf.add(msg.transitions, msg.writer_id, msg.seq))
            w.received = w.stored = w.in_buffer = msg.seq
            w.last_seen = time.monotonic()
            restored.messages_stored += 1
            replayed += 1
        self.buffer, self.limiter, self.counters, self._writers = buf, limiter, restored, ws
        self._insert_chunk = self.limiter.insert_chunk()
        log.info("restored %s: %d transitions (%d inserted in all), %d messages from the write-ahead log",
                 self.snapshot_path if self.snapshot_path.exists() else "(no snapshot)", buf.size, buf.inserts,
                 replayed)
