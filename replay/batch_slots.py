"""Shared-memory batch slots: the fast path from the replay service to a co-located learner.

Over Zenoh a [10, 32] batch costs ~337 KB of copies per hop (gather, msgpack, Zenoh
tx, Zenoh's own shared-memory pool on one host (TCP elsewhere), Zenoh rx, bytes, decode);
on a 2-core machine that CPU, not bandwidth, caps delivery.  Why not zenoh.shm's
ShmProvider instead: in zenoh-python 1.10 its buffers have no buffer protocol, so a batch
can be neither gathered into one nor read from one in place (encode, copy in, copy out,
decode remain); bench/bench_shm.py measured it at 0.66-0.71x these slots' batches/s.

When learner and service share a host (same boot id, and the segment opens with the right
token), the learner creates a ring of S slots, the service gathers each batch straight into
slot (seq % S) and sends only a small SampledSlotMsg over Zenoh.  Credits keep
sent - consumed < window <= S - 1, so the service never writes a slot the learner has not
copied out yet.  Anything else: the wire path.
"""
from __future__ import annotations

import secrets
import socket
import threading
from multiprocessing import resource_tracker, shared_memory

import numpy as np

from rpf.policy.spaces import N_ACTIONS, OBS_DIM
from rpf.wire.batches import FIELD_DTYPES, PRIOR_DTYPE, SampledBatch

_MAGIC = 0x5250465F534C4F54            # "RPF_SLOT"
_HEADER = 128                          # magic, k, b, n_slots, with_prior (int64); 32-byte token at 64
_FIELDS = (*FIELD_DTYPES, "index")
_CREATED: set[str] = set()             # segments made by this process


def host_id() -> str:
    """Same value for processes of one kernel boot on one host (shared /dev/shm is then
    likely; the token check decides)."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            boot = f.read().strip()
    except OSError:
        boot = "unknown"
    return f"{socket.gethostname()}/{boot}"


def _layout(k: int, b: int, with_prior: bool) -> tuple[dict[str, tuple[int, np.dtype, tuple[int, ...]]], int]:
    """Per-slot offsets: counters int64[5] (batch_seq, inserts, samples, size, service_id), then arrays."""
    table, off = {"counters": (0, np.dtype(np.int64), (5,))}, 64
    for name in _FIELDS + (("prior",) if with_prior else ()):
        dt = PRIOR_DTYPE if name == "prior" else FIELD_DTYPES.get(name, np.dtype(np.int64))
        shape = ((k, b, OBS_DIM) if name in ("obs", "next_obs") else
                 (k, b, 2, N_ACTIONS) if name == "prior" else (k, b))
        table[name] = (off, dt, shape)
        off += -(-int(np.prod(shape)) * dt.itemsize // 64) * 64      # 64-byte aligned
    return table, off


class BatchSlots:
    """A ring of n_slots [K, B] batches in one shared-memory segment."""

    def __init__(self, shm: shared_memory.SharedMemory, k: int, b: int, n_slots: int, owner: bool,
                 with_prior: bool = False):
        self._shm, self.k, self.b, self.n_slots, self.owner = shm, k, b, n_slots, owner
        self.name, self.with_prior = shm.name, with_prior
        self._table, self._slot_bytes = _layout(k, b, with_prior)
        self._views = [self._slot_views(i) for i in range(n_slots)]
        # numpy keeps no buffer export on the mapping, so unmapping while another thread
        # copies a slot would crash: read() and close() exclude each other
        self._lock = threading.Lock()

    @classmethod
    def create(cls, k: int, b: int, n_slots: int, with_prior: bool = False) -> BatchSlots:
        _, slot_bytes = _layout(k, b, with_prior)
        shm = shared_memory.SharedMemory(create=True, size=_HEADER + n_slots * slot_bytes)
        _CREATED.add(shm.name)
        head = np.ndarray((5,), np.int64, shm.buf, 0)
        head[:] = (_MAGIC, k, b, n_slots, int(with_prior))
        shm.buf[64:96] = secrets.token_bytes(32)
        return cls(shm, k, b, n_slots, owner=True, with_prior=with_prior)

    @property
    def token(self) -> str:
        return bytes(self._shm.buf[64:96]).hex()

    @classmethod
    def attach(cls, name: str, token: str, k: int, b: int, n_slots: int, with_prior: bool = False,
               untrack: bool = True) -> BatchSlots:
        """Open a learner's segment; ValueError/OSError if it is not the one described.
        untrack=False in a child the creator spawned: it shares the creator's resource tracker."""
        shm = shared_memory.SharedMemory(name=name)
        if untrack and name not in _CREATED:
            # Python 3.11 registers attached segments too; the creator owns the lifetime, so keep
            # this process's resource tracker from unlinking it at exit
            resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001
        try:
            head = tuple(np.ndarray((5,), np.int64, shm.buf, 0))
            if head != (_MAGIC, k, b, n_slots, int(with_prior)) or bytes(shm.buf[64:96]).hex() != token:
                raise ValueError(f"segment {name!r} header {head} does not match K={k} B={b} slots={n_slots} "
                                 f"prior={int(with_prior)}")
            if shm.size < _HEADER + n_slots * _layout(k, b, with_prior)[1]:
                raise ValueError(f"segment {name!r} is too small ({shm.size} bytes)")
            return cls(shm, k, b, n_slots, owner=False, with_prior=with_prior)
        except ValueError:
            shm.close()
            raise

    def _slot_views(self, i: int) -> dict[str, np.ndarray]:
        base = _HEADER + i * self._slot_bytes
        return {n: np.ndarray(shape, dt, self._shm.buf, base + off) for n, (off, dt, shape) in self._table.items()}

    def views(self, slot: int) -> dict[str, np.ndarray]:
        """Writable arrays of one slot (the service gathers into these)."""
        return self._views[slot]

    def read(self, slot: int) -> tuple[SampledBatch, tuple[int, int, int, int]]:
        """A private copy of one slot's batch and its counters (ValueError once closed)."""
        with self._lock:
            if not self._views:
                raise ValueError(f"slots {self.name!r} are closed")
            v = self._views[slot]
            batch = SampledBatch(**{n: v[n].copy() for n in _FIELDS},
                                 prior=v["prior"].copy() if self.with_prior else None)
            return batch, tuple(int(x) for x in v["counters"])  # type: ignore[return-value]

    def close(self) -> None:
        """Unmap (and unlink, for the creator).  Callers must hold no views from `views()`."""
        with self._lock:
            self._views = []
            self._shm.close()
        if self.owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
