"""Samples-per-insert rate limiting, with the semantics of DeepMind Reverb's SampleToInsertRatio.

Reverb (rate_limiter.cc / rate_limiters.py):
  stage 1, size < min_size_to_sample: inserts free, samples blocked;
  stage 2: error = inserts * samples_per_insert - samples must stay inside
  [min_diff, max_diff] = spi * min_size -/+ error_buffer; an insert that would push it
  above max_diff blocks (actors too fast), a sample that would push it below min_diff
  blocks (learner too fast).  error_buffer >= max(1, spi) guarantees that at every
  moment one of the two can proceed, so actor and learner never deadlock each other.
  One change from Reverb: min_diff is at least 0, so the learner never draws more than spi
  samples per inserted item, not even in the burst when sampling first opens with an
  error_buffer larger than spi * min_size (the upper slack, for inserts, is unchanged).
Here one sample is one K-member batch.  samples_per_insert <= 0 means "no limit": inserts
never block and samples only wait for min_size_to_sample.

Learner shards (wire/shards.py): each shard draws batches of its own members, and each
shard's count obeys the sample bound on its own; a transition counts as consumed (`samples`,
which bounds inserts) when every live shard has had its batch: the smallest count among the
shards whose learner is there.  So a slow shard, or one whose learner restarts, holds actors back
exactly as a slow learner does, and a fast one waits for inserts.  A shard with no learner for
longer than a restart (the replay's learner expiry: one that finished, or one gone for good) stops
holding them back (`set_live`): otherwise a shard that finished at its count of the run's
transitions would keep the others, still short of theirs, from ever getting the inserts they
need (the chaos run's deadlock, shards whose counts differed by 33 after a replay restart).  When
no shard is live, all count, so a run whose only learner is away waits for it as before; with one
shard this is the limiter as it was.
"""
from __future__ import annotations

import math
import threading


class RateLimiter:
    """Thread-safe counters plus blocking waits; callers record what they actually did."""

    def __init__(self, samples_per_insert: float, min_size_to_sample: int, error_buffer: float, shards: int = 1):
        if shards < 1:
            raise ValueError(f"shards must be >= 1, got {shards}")
        if min_size_to_sample < 1:
            raise ValueError(f"min_size_to_sample must be >= 1, got {min_size_to_sample}")
        self.spi = float(samples_per_insert)
        self.limited = self.spi > 0
        if self.limited and error_buffer < max(1.0, self.spi):
            raise ValueError(f"error_buffer {error_buffer} < max(1, samples_per_insert={self.spi}):"
                             " insert and sample could block each other")
        self.min_size = int(min_size_to_sample)
        self.error_buffer = float(error_buffer)
        offset = self.spi * self.min_size
        # Not below 0: never more samples than spi x inserts, even in the burst when sampling first
        # opens (Reverb's offset - error_buffer goes negative when error_buffer > spi x min_size).
        self.min_diff = max(0.0, offset - self.error_buffer)
        self.max_diff = offset + self.error_buffer
        self.inserts = 0
        self.deletes = 0
        self.shard_samples = [0] * int(shards)      # batches drawn by each shard
        self.live = [True] * int(shards)            # whose learner is there (set_live)
        self._cv = threading.Condition()
        self._cancelled = False
        self._insert_want = 0          # >0 while an inserter waits for this many (await_insertable)

    # ------------------------------------------------------------ pure checks (lock held or not)
    @property
    def size(self) -> int:
        return self.inserts - self.deletes

    @property
    def samples(self) -> int:
        """Samples every live shard has had (the one count with one shard; all shards' when none
        is live)."""
        live = [n for n, up in zip(self.shard_samples, self.live, strict=True) if up]
        return min(live or self.shard_samples)

    @property
    def shards(self) -> int:
        return len(self.shard_samples)

    def can_sample(self, n: int = 1, shard: int = 0) -> bool:
        if self.size < self.min_size:
            return False
        return not self.limited or self.inserts * self.spi - self.shard_samples[shard] - n >= self.min_diff

    def insertable(self, n: int) -> int:
        """The largest m <= n such that inserting m now is allowed (both Reverb conditions
        are of the form m <= bound, so this is exact)."""
        if not self.limited:
            return n
        free_stage1 = self.min_size - self.size
        by_ratio = math.floor((self.max_diff + self.samples) / self.spi + 1e-9) - self.inserts
        return max(0, min(n, max(free_stage1, by_ratio)))

    def can_insert(self, n: int = 1) -> bool:
        return self.insertable(n) == n

    @property
    def error(self) -> float:
        return self.inserts * self.spi - self.samples

    # ------------------------------------------------------------ recording
    def record_insert(self, n: int, deleted: int = 0) -> None:
        with self._cv:
            self.inserts += n
            self.deletes += deleted
            if any(self.can_sample(1, i) for i in range(self.shards)):     # only a sampler waits for inserts
                self._cv.notify_all()

    def record_sample(self, n: int = 1, shard: int = 0) -> None:
        """Wakes a waiting inserter only once its chunk is allowed: at the paper's ratio every
        sample frees one insert, and a wake-up per sample (the waiter re-checking and sleeping
        again) was the replay's largest cost after the chunking."""
        with self._cv:
            self.shard_samples[shard] += n
            if self._insert_want and self.insertable(self._insert_want) >= self._insert_want:
                self._cv.notify_all()

    def set_live(self, shard: int, live: bool) -> None:
        """Whether `shard`'s learner is there: only live shards bound inserts (module docstring)."""
        with self._cv:
            self.live[shard] = bool(live)
            self._cv.notify_all()

    def reconcile_samples(self, samples: int, shard: int = 0) -> int:
        """Set a shard's sample count to what its learner really applied (its update count when
        it connects); returns the change.  Lower: a learner resumed from a checkpoint lost the
        updates after it, and they are granted again, so the run keeps one update per insert;
        higher: a restored snapshot predates updates the learner kept."""
        with self._cv:
            change = samples - self.shard_samples[shard]
            self.shard_samples[shard] = int(samples)
            self._cv.notify_all()
            return change

    def rebase(self, samples: int, shard: int = 0) -> int:
        """A limiter that lost its inserts (a replay started with nothing restored, under a learner
        that has already made `samples` updates): count as many inserts as those updates used as
        done and gone (inserts and deletes alike, so the size stays), and the samples as the
        learner's.  Then the learner trains again once the buffer holds min_size, at the run's
        ratio, instead of waiting until the new inserts alone matched its whole update count
        (1M transitions of collecting without learning for a run resumed at 1M).  Returns the
        inserts counted.  (Shards: the first to connect rebases; the others' counts start at its,
        then each is reconciled with its own updates when it connects.)"""
        with self._cv:
            extra = max(0, math.ceil(samples / self.spi - 1e-9) - self.inserts) if self.limited else 0
            self.inserts += extra
            self.deletes += extra
            self.shard_samples = [int(samples)] * self.shards
            self._cv.notify_all()
            return extra

    # ------------------------------------------------------------ blocking waits
    def await_insertable(self, n: int, timeout: float | None = None, at_least: int = 1) -> int:
        """Wait until min(n, at_least) of n items may be inserted; return how many may (fewer on
        timeout, 0 on cancel).  The caller inserts that many, then calls record_insert.

        `at_least` > 1 is hysteresis: when the learner is the slower side, every sample frees
        one insert, and waking the inserter for each (a thread switch and a one-row write per
        transition) cost more replay CPU than the rest of the insert path.  Waiting for a chunk
        changes no bound, only when inserts happen; the caller keeps it below error_buffer (see
        `insert_chunk`), so the sampler can always free that many."""
        want = max(1, min(n, at_least))
        with self._cv:
            self._insert_want = want
            try:
                self._cv.wait_for(lambda: self._cancelled or self.insertable(n) >= want, timeout)
            finally:
                self._insert_want = 0
            return 0 if self._cancelled else self.insertable(n)

    def insert_chunk(self, preferred: int = 64) -> int:
        """The largest wait-for chunk that keeps the two sides from blocking each other: at most
        half the slack between the bounds (at least 1)."""
        if not self.limited:
            return 1
        return max(1, min(preferred, int((self.max_diff - self.min_diff) / self.spi / 2)))

    def await_can_sample(self, timeout: float | None = None, shard: int = 0) -> bool:
        with self._cv:
            ok = self._cv.wait_for(lambda: self._cancelled or self.can_sample(1, shard), timeout)
            return bool(ok) and not self._cancelled

    def cancel(self) -> None:
        """Wake every waiter for good (shutdown)."""
        with self._cv:
            self._cancelled = True
            self._cv.notify_all()

    # ------------------------------------------------------------ snapshot
    def state(self) -> dict:
        return {"inserts": self.inserts, "deletes": self.deletes, "samples": self.samples,
                "shard_samples": list(self.shard_samples)}

    def load_state(self, state: dict) -> None:
        """A snapshot's counts.  Its shard counts when it had as many shards as this limiter; else
        (a snapshot of before shards, or of another shard count) every shard at its `samples`,
        reconciled with each shard's own updates when that shard connects."""
        for key in ("inserts", "deletes", "samples"):
            value = state[key]
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"rate limiter state {key}={value!r}: expected int >= 0")
        shard_samples = state.get("shard_samples")
        if shard_samples is not None and (not isinstance(shard_samples, list)
                                          or not all(isinstance(v, int) and v >= 0 for v in shard_samples)):
            raise ValueError(f"rate limiter state shard_samples={shard_samples!r}: expected a list of int >= 0")
        with self._cv:
            self.inserts, self.deletes = state["inserts"], state["deletes"]
            if shard_samples is not None and len(shard_samples) == self.shards:
                self.shard_samples = list(shard_samples)
            else:
                self.shard_samples = [state["samples"]] * self.shards
            self._cv.notify_all()

    def __repr__(self) -> str:
        return (f"RateLimiter(spi={self.spi}, min_size={self.min_size}, range=[{self.min_diff}, "
                f"{self.max_diff}], inserts={self.inserts}, samples={self.shard_samples}, live={self.live})")
