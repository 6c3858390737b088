"""Ring buffer of transitions with per-member bootstrap masks (SPEC §3).

Each transition is stored once; with it a K-bit mask drawn at insertion, bit k set with
probability p_add independently per member (fresh bits when a slot is overwritten).
Member k trains only on transitions whose bit k is set.

Sampling is rejection sampling over the filled buffer: draw slots uniformly, keep those
whose bit k is set, take the first B kept per member.  Draws are i.i.d., and which draws
are kept depends only on the mask, so the kept ones are exactly i.i.d. uniform over
member k's set (with replacement, like standard DQN replay).  Expected cost is B/q_k draws
(q_k = member's share, ~p_add = 0.5: ~2B), vectorised over all K members at once, with
no per-member index bookkeeping to update on insert or overwrite.  Where a member's
share is tiny (q_k < 1/64) an exact O(size) scan of its bit column is used instead.

With `with_prior` (RPF) each slot also keeps the transition's prior outputs for all K
members ([K, 2, 10], sent by the actor: wire/batches.py), and a sampled batch gives each
member its own.
"""
from __future__ import annotations

import math
import mmap
import time
from typing import Any

import numpy as np

from rpf.policy.spaces import N_ACTIONS, OBS_DIM
from rpf.replay import sample_kernels
from rpf.wire.audit import ROW_BITS as SOURCE_ROW_BITS  # source[:, 1] = seq << 16 | row
from rpf.wire.batches import FIELD_DTYPES, PRIOR_DTYPE, SampledBatch, Transitions


class BufferNotReady(RuntimeError):
    """Sampling asked of a buffer in which some member has no transitions yet."""


def mask_dtype(k: int) -> np.dtype:
    for dt in (np.uint8, np.uint16, np.uint32, np.uint64):
        if k <= np.dtype(dt).itemsize * 8:
            return np.dtype(dt)
    raise ValueError(f"k={k}: at most 64 members fit a mask word")


def _zeros(shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """Zeroed array; large ones on an anonymous mapping advised to use transparent huge
    pages: first-touch faults were the main cost of filling the buffer (measured ~5x), and
    fewer TLB misses help the random gathers of sampling."""
    nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if nbytes < (4 << 20) or not hasattr(mmap, "MADV_HUGEPAGE"):
        return np.zeros(shape, dtype)
    region = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    region.madvise(mmap.MADV_HUGEPAGE)
    return np.frombuffer(region, dtype).reshape(shape)


_NO_PRIOR = (np.zeros((0, 1, 2, N_ACTIONS), PRIOR_DTYPE), np.zeros((1, 1, 2, N_ACTIONS), PRIOR_DTYPE))  # DQN
_COLUMNS = ("obs", "action", "reward", "next_obs", "terminated", "weight_version", "mask", "source")


class ReplayBuffer:
    """Not thread-safe: the service serialises add/sample with its own lock."""

    def __init__(self, capacity: int, k: int, p_add: float = 0.5, seed: int | list[int] = 0,
                 with_prior: bool = False):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if not 1 <= k <= 64:
            raise ValueError(f"k must be in 1..64, got {k}")
        if not 0.0 < p_add <= 1.0:
            raise ValueError(f"p_add must be in (0, 1], got {p_add}")
        self.capacity, self.k, self.p_add = int(capacity), int(k), float(p_add)
        # lazily mapped (untouched capacity costs no memory), huge pages where possible
        self.obs = _zeros((capacity, OBS_DIM), np.float32)
        self.next_obs = _zeros((capacity, OBS_DIM), np.float32)
        self.action = np.zeros(capacity, np.uint8)        # 0..N_ACTIONS-1: exact in one byte
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.bool_)
        self.weight_version = np.zeros(capacity, np.int64)
        self.mask = np.zeros(capacity, mask_dtype(k))
        # where each row came from: (writer id, seq << 16 | row in its message); 0s if unknown.
        # Why: identical transitions are common (cruising with nobody in range), so only this
        # tells "stored twice" from "seen twice" (bench/bench_chaos.py's exactly-once count).
        self.source = np.zeros((capacity, 2), np.int64)
        self.prior = _zeros((capacity, k, 2, N_ACTIONS), PRIOR_DTYPE) if with_prior else None
        self._columns = _COLUMNS + (("prior",) if with_prior else ())
        self._member_rows = np.arange(k)[:, None]
        self._shifts = np.arange(k, dtype=self.mask.dtype)
        self.member_count = np.zeros(k, np.int64)
        self.cursor = 0
        self.size = 0
        self.inserts = 0
        self._refresh()
        mask_ss, sample_ss = np.random.SeedSequence(seed).spawn(2)
        self.mask_rng = np.random.Generator(np.random.PCG64(mask_ss))
        self.sample_rng = np.random.Generator(np.random.PCG64(sample_ss))

    def prefault(self) -> float:
        """Touch every page now (seconds taken): first touch of fresh memory is slow (on this
        VM ~0.4 GB/s), and it is better paid once at start than while actors wait."""
        t0 = time.perf_counter()
        for c in self._columns:
            flat = getattr(self, c).reshape(-1).view(np.uint8)
            flat[::4096] = flat[::4096].copy()  # a write fault per page; values kept
        return time.perf_counter() - t0

    @property
    def bytes_per_transition(self) -> int:
        """Stored bytes per slot: one copy of the data plus the packed mask word."""
        return sum(getattr(self, c)[0].nbytes for c in self._columns)

    @property
    def with_prior(self) -> bool:
        return self.prior is not None

    def bits(self, slots: np.ndarray) -> np.ndarray:
        """bool [n, K]: member membership of the given slots."""
        return ((self.mask[slots][:, None] >> self._shifts) & 1).astype(bool)

    # ------------------------------------------------------------------ insert
    def add(self, t: Transitions, writer_id: int = 0, seq: int = 0, first_row: int = 0) -> int:
        """Store validated transitions (rows first_row... of message `seq` of writer `writer_id`,
        when known); returns how many older ones were overwritten.  A buffer that keeps prior
        outputs refuses (ValueError, storing nothing) transitions without them."""
        if self.prior is not None and (t.prior is None or t.prior.shape[1] != self.k):
            raise ValueError(f"transitions without prior outputs for K={self.k} given to a buffer that keeps them")
        n, done, overwritten = len(t), 0, 0
        while done < n:
            m = min(n - done, self.capacity - self.cursor)
            c = self.cursor
            overwritten += self._write(t, done, m)
            self.source[c:c + m, 0] = writer_id
            self.source[c:c + m, 1] = (seq << SOURCE_ROW_BITS) | np.arange(first_row + done, first_row + done + m)
            done += m
        return overwritten

    def _write(self, t: Transitions, start: int, m: int) -> int:
        c, src = self.cursor, slice(start, start + m)
        dst = slice(c, c + m)
        old_filled = max(0, min(c + m, self.size) - c)          # rows being overwritten
        if old_filled:
            self.member_count -= self.bits(np.arange(c, c + old_filled)).sum(0)
        new_bits = self.mask_rng.random((m, self.k)) < self.p_add
        self.mask[dst] = (new_bits.astype(self.mask.dtype) << self._shifts).sum(1, dtype=self.mask.dtype)
        self.member_count += new_bits.sum(0)
        self.obs[dst] = t.obs[src]
        self.next_obs[dst] = t.next_obs[src]
        self.action[dst] = t.action[src]
        self.reward[dst] = t.reward[src]
        self.terminated[dst] = t.terminated[src]
        self.weight_version[dst] = t.weight_version[src]
        if self.prior is not None:
            self.prior[dst] = t.prior[src]
        self.cursor = (c + m) % self.capacity
        self.size = max(self.size, c + m)        # the ring fills from slot 0, so this is exact
        self.inserts += m
        self._refresh()
        return old_filled

    def _refresh(self) -> None:
        """What sampling derives from the member counts, computed when they change (once per
        insert) rather than per batch: readiness, the members sampled by rejection (share >=
        1/64) and the smallest of their shares."""
        self._ready = self.size > 0 and bool((self.member_count > 0).all())
        self._share = share = self.member_count / max(self.size, 1)
        self._fast = np.flatnonzero(share >= 1 / 64)
        self._slow = np.flatnonzero(share < 1 / 64)
        self._q_fast = float(share[self._fast].min()) if self._fast.size else 1.0

    # ------------------------------------------------------------------ sample
    def ready(self) -> bool:
        return self._ready

    def _members(self, members: tuple[int, int] | None) -> tuple[int, int]:
        lo, hi = (0, self.k) if members is None else (int(members[0]), int(members[1]))
        if not 0 <= lo < hi <= self.k:
            raise ValueError(f"members [{lo}, {hi}) outside this buffer's 0..{self.k}")
        return lo, hi

    def sample_indices(self, batch_size: int, members: tuple[int, int] | None = None) -> np.ndarray:
        """int64 [K, B]: for each member, B slots drawn uniformly from its set (the kernel of
        replay/sample_kernels.py; the same draws and result as `sample_indices_reference`).
        `members` = (lo, hi): only members lo..hi-1 ([hi - lo, B]), a learner shard's."""
        if not self._ready:
            raise BufferNotReady(f"members without transitions: "
                                 f"{np.flatnonzero(self.member_count == 0).tolist()} (size {self.size})")
        lo, hi = self._members(members)
        out = np.empty((hi - lo, batch_size), np.int64)
        if (lo, hi) == (0, self.k):
            fast, slow, q_fast = self._fast, self._slow, self._q_fast
        else:
            fast = self._fast[(self._fast >= lo) & (self._fast < hi)]
            slow = self._slow[(self._slow >= lo) & (self._slow < hi)]
            q_fast = float(self._share[fast].min()) if fast.size else 1.0
        if fast.size:
            cand = self.sample_rng.integers(0, self.size, (fast.size, self._n_candidates(q_fast, batch_size)))
            if fast.size == hi - lo:
                shifts = self._shifts if fast.size == self.k else self._shifts[fast]
                got = sample_kernels.first_hits(cand, self.mask, shifts, batch_size, out)
            else:
                part = np.empty((fast.size, batch_size), np.int64)
                got = sample_kernels.first_hits(cand, self.mask, self._shifts[fast], batch_size, part)
                out[fast - lo] = part
            for row in np.flatnonzero(got < batch_size):               # rare: draw on, rows in order
                k = int(fast[row])
                out[k - lo] = self._sample_member(k, batch_size, out[k - lo, :got[row]])
        for k in slow:
            out[k - lo] = self._rare_member(int(k), batch_size)
        return out

    @staticmethod
    def _n_candidates(q: float, batch_size: int) -> int:
        """Candidates drawn per member (q: the smallest share): enough that all B are kept but
        for a ~4-sigma shortfall."""
        return math.ceil((batch_size + 4 * math.sqrt(batch_size / q) + 4) / q)

    def _rare_member(self, k: int, batch_size: int) -> np.ndarray:
        """A member with a tiny share (< 1/64): an exact scan of its bit column."""
        members = np.flatnonzero((self.mask[:self.size] >> self._shifts[k]) & 1)
        return self.sample_rng.choice(members, batch_size)

    def sample_indices_reference(self, batch_size: int, members: tuple[int, int] | None = None) -> np.ndarray:
        """The readable numpy version of sample_indices (its executable reference)."""
        if not self.ready():
            raise BufferNotReady(f"members without transitions: {np.flatnonzero(self.member_count == 0).tolist()}")
        lo, hi = self._members(members)
        share = self.member_count / self.size
        out = np.empty((self.k, batch_size), np.int64)        # rows lo..hi-1 are drawn and returned
        ours = np.arange(self.k)[lo:hi]
        fast = ours[share[ours] >= 1 / 64]
        if fast.size:
            cand = self.sample_rng.integers(0, self.size, (fast.size, self._n_candidates(float(share[fast].min()),
                                                                                          batch_size)))
            hit = ((self.mask[cand] >> self._shifts[fast][:, None]) & 1).astype(bool)
            first = hit & (np.cumsum(hit, axis=1) <= batch_size)     # the first B kept per row
            short = first.sum(1) < batch_size
            if not short.any():
                out[fast] = cand[first].reshape(fast.size, batch_size)
            else:                                                    # rare: draw on
                for row in range(fast.size):
                    out[fast[row]] = self._sample_member(int(fast[row]), batch_size, cand[row][first[row]])
        for k in ours[share[ours] < 1 / 64]:
            out[k] = self._rare_member(int(k), batch_size)
        return out[lo:hi].copy()

    def _sample_member(self, k: int, batch_size: int, kept: np.ndarray) -> np.ndarray:
        kept = list(kept)
        while len(kept) < batch_size:
            c = self.sample_rng.integers(0, self.size, 4 * batch_size)
            kept.extend(c[((self.mask[c] >> self._shifts[k]) & 1).astype(bool)])
        return np.asarray(kept[:batch_size], np.int64)

    def gather(self, idx: np.ndarray, out: dict[str, np.ndarray] | None = None, member0: int = 0) -> SampledBatch:
        """The rows at idx [K, B] as a SampledBatch; with `out` (arrays shaped like the batch,
        e.g. a shared-memory slot) the rows are written there and those arrays returned.
        Row k is member member0 + k's (its prior outputs: a learner shard's members start there).
        The kernels of replay/sample_kernels.py; the same batch as `gather_reference`."""
        self._check_indices(idx, member0)
        idx = np.ascontiguousarray(idx, np.int64)
        k, b = idx.shape
        if out is None:
            out = {n: np.empty((k, b, OBS_DIM) if n in ("obs", "next_obs") else (k, b), dt)
                   for n, dt in FIELD_DTYPES.items()}
            out["index"] = np.empty((k, b), np.int64)
            if self.prior is not None:
                out["prior"] = np.empty((k, b, *self.prior.shape[2:]), self.prior.dtype)
        prior, o_prior = (self.prior, out["prior"]) if self.prior is not None else _NO_PRIOR
        sample_kernels.gather_rows(idx, self.obs, self.next_obs, self.action, self.reward, self.terminated,
                                   self.weight_version, prior, out["obs"], out["next_obs"], out["action"],
                                   out["reward"], out["terminated"], out["weight_version"], out["index"], o_prior,
                                   member0)
        cols = {n: out[n] for n in (*FIELD_DTYPES, "index")}
        if self.prior is not None:
            cols["prior"] = out["prior"]
        return SampledBatch(**cols)

    def _check_indices(self, idx: np.ndarray, member0: int = 0) -> None:
        flat = idx.reshape(-1)
        if idx.ndim != 2 or member0 < 0 or member0 + idx.shape[0] > self.k:
            raise IndexError(f"sample indices of shape {idx.shape} from member {member0}: expected "
                             f"[K<={self.k - member0}, B]")
        if flat.size and not (0 <= int(flat.min()) and int(flat.max()) < self.size):
            raise IndexError(f"sample indices outside the buffer's {self.size} filled slots")

    def gather_reference(self, idx: np.ndarray, out: dict[str, np.ndarray] | None = None,
                         member0: int = 0) -> SampledBatch:
        """The readable numpy version of gather (its executable reference)."""
        self._check_indices(idx, member0)
        flat = idx.reshape(-1)
        lead = idx.shape
        cols: dict[str, np.ndarray] = {}
        for name in ("obs", "next_obs", "reward", "terminated", "weight_version"):
            src = getattr(self, name)
            # mode="clip" (the indices are checked above) lets take write into `out` directly:
            # the default mode="raise" gathers into a temporary first (2x the time of a copy).
            if out is None:
                cols[name] = np.take(src, flat, axis=0, mode="clip").reshape(*lead, *src.shape[1:])
            else:
                cols[name] = out[name]
                np.take(src, flat, axis=0, out=out[name].reshape(flat.size, *src.shape[1:]), mode="clip")
        if self.prior is not None:
            own = self.prior[idx, self._member_rows[member0:member0 + idx.shape[0]]]   # member k's own [K, B, 2, 10]
            if out is None:
                cols["prior"] = own
            else:
                out["prior"][...] = own
                cols["prior"] = out["prior"]
        action = np.take(self.action, flat).reshape(lead)
        if out is None:
            cols["action"], cols["index"] = action.astype(np.int64), idx.astype(np.int64)
        else:
            out["action"][...] = action
            out["index"][...] = idx
            cols["action"], cols["index"] = out["action"], out["index"]
        return SampledBatch(**cols)

    def sample(self, batch_size: int, members: tuple[int, int] | None = None) -> SampledBatch:
        lo, _ = self._members(members)
        return self.gather(self.sample_indices(batch_size, members), member0=lo)

    # ------------------------------------------------------------------ snapshot state
    def state_meta(self) -> dict[str, Any]:
        return {"capacity": self.capacity, "k": self.k, "p_add": self.p_add, "with_prior": self.with_prior,
                "cursor": self.cursor,
                "size": self.size, "inserts": self.inserts,
                "mask_rng": self.mask_rng.bit_generator.state,
                "sample_rng": self.sample_rng.bit_generator.state}

    def state_arrays(self) -> dict[str, np.ndarray]:
        """Views of the filled rows (no copy)."""
        return {c: getattr(self, c)[:self.size] for c in self._columns}

    @classmethod
    def empty_like_meta(cls, meta: dict[str, Any]) -> ReplayBuffer:
        """A buffer shaped by snapshot metadata, to be filled by `load_arrays` (then `finish_load`)."""
        buf = cls(int(meta["capacity"]), int(meta["k"]), float(meta["p_add"]),
                  with_prior=bool(meta.get("with_prior", False)))
        size, cursor, inserts = int(meta["size"]), int(meta["cursor"]), int(meta["inserts"])
        if not (0 <= size <= buf.capacity and 0 <= cursor < buf.capacity and inserts >= size
                and (size == buf.capacity or cursor == size)):
            raise ValueError(f"inconsistent buffer metadata size={size} cursor={cursor} inserts={inserts}")
        buf.size, buf.cursor, buf.inserts = size, cursor, inserts
        buf.mask_rng.bit_generator.state = meta["mask_rng"]
        buf.sample_rng.bit_generator.state = meta["sample_rng"]
        return buf

    def array_for(self, name: str, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
        """Where snapshot array `name` must be read to (checks dtype and shape).  A snapshot
        from before `source` existed lacks it: those rows keep source 0 (unknown)."""
        if name not in self._columns:
            raise ValueError(f"unknown snapshot array {name!r}")
        target = getattr(self, name)[:self.size]
        if np.dtype(dtype) != target.dtype or tuple(shape) != target.shape:
            raise ValueError(f"snapshot array {name!r}: {dtype} {tuple(shape)}, "
                             f"expected {target.dtype} {target.shape}")
        return target

    def finish_load(self) -> None:
        """Recompute derived counts from the loaded masks (never trust them from disk)."""
        if self.mask[:self.size].max(initial=0) >> self.k:
            raise ValueError(f"mask words use bits above k={self.k}")
        if self.action[:self.size].max(initial=0) >= N_ACTIONS:
            raise ValueError(f"stored action outside 0..{N_ACTIONS - 1}")
        self.member_count = self.bits(np.arange(self.size)).sum(0).astype(np.int64)
        self._refresh()
