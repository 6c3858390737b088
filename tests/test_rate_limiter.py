"""Rate limiter: Reverb SampleToInsertRatio semantics, partial inserts, blocking and release."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from rpf.replay.rate_limiter import RateLimiter


def test_stage_one_inserts_free_samples_blocked():
    rl = RateLimiter(1.0, min_size_to_sample=100, error_buffer=10)
    assert not rl.can_sample()
    assert rl.insertable(150) == 110          # 100 free in stage 1, then error <= 110
    rl.record_insert(99)
    assert not rl.can_sample()
    rl.record_insert(1)
    assert rl.can_sample()


def test_ratio_is_held_within_the_error_buffer():
    rl = RateLimiter(2.0, min_size_to_sample=50, error_buffer=20)
    rng = np.random.default_rng(0)
    for _ in range(20_000):
        if rng.random() < 0.5:
            n = rl.insertable(int(rng.integers(1, 10)))
            if n:
                rl.record_insert(n)
        elif rl.can_sample():
            rl.record_sample()
        if rl.inserts >= 50:
            assert rl.min_diff - 1e-9 <= rl.error <= rl.max_diff + 1e-9
    assert rl.samples > 0 and rl.inserts > 1000
    assert abs(rl.samples / max(1, rl.inserts - 50) - 2.0) < 0.1


def test_never_both_blocked():
    for spi, eb in [(1.0, 1.0), (4.0, 4.0), (0.25, 1.0), (1.0, 1000.0)]:
        rl = RateLimiter(spi, min_size_to_sample=10, error_buffer=eb)
        rng = np.random.default_rng(1)
        for _ in range(5000):
            assert rl.insertable(1) == 1 or rl.can_sample(), rl
            if rl.insertable(1) and (rng.random() < 0.5 or not rl.can_sample()):
                rl.record_insert(1)
            else:
                rl.record_sample()


def test_insertable_is_the_exact_maximum():
    rl = RateLimiter(1.0, min_size_to_sample=5, error_buffer=3)
    rl.record_insert(5)
    rl.record_sample(2)
    m = rl.insertable(100)
    assert rl.can_insert(m) and not rl.can_insert(m + 1)
    assert m == 5   # max_diff = 5 + 3; (5 + m) - 2 <= 8
    assert (rl.inserts + m) * rl.spi - rl.samples <= rl.max_diff


def test_no_limit_mode():
    rl = RateLimiter(0.0, min_size_to_sample=3, error_buffer=0)
    assert rl.insertable(10**9) == 10**9
    rl.record_insert(2)
    assert not rl.can_sample()
    rl.record_insert(1)
    for _ in range(1000):
        assert rl.can_sample()
        rl.record_sample()


def test_a_large_error_buffer_never_allows_more_samples_than_inserts():
    """error_buffer 1000 > spi x min_size = 500: Reverb's lower bound would let the learner draw
    1,000 batches from the first 500 transitions; here at most 500 (the insert slack stays)."""
    rl = RateLimiter(1.0, 500, error_buffer=1000)
    rl.record_insert(500)
    assert rl.can_sample(500) and not rl.can_sample(501)
    assert rl.insertable(2000) == 1000                          # inserts may still run 1,000 ahead
    for _ in range(500):
        rl.record_sample()
    rl.record_insert(1)
    assert rl.can_sample(1) and not rl.can_sample(2)


def test_too_small_error_buffer_is_refused():
    with pytest.raises(ValueError):
        RateLimiter(2.0, 10, error_buffer=1.5)
    with pytest.raises(ValueError):
        RateLimiter(1.0, 0, error_buffer=10)


def test_blocked_insert_is_released_by_samples():
    rl = RateLimiter(1.0, min_size_to_sample=10, error_buffer=2)
    rl.record_insert(rl.insertable(100))
    assert rl.insertable(1) == 0
    got = []
    th = threading.Thread(target=lambda: got.append(rl.await_insertable(5, timeout=10)))
    th.start()
    th.join(0.2)
    assert th.is_alive() and not got            # still blocked
    rl.record_sample(3)
    th.join(5)
    assert got == [3]


def test_blocked_sample_is_released_by_inserts_and_cancel_wakes():
    rl = RateLimiter(1.0, min_size_to_sample=10, error_buffer=2)
    got = []
    th = threading.Thread(target=lambda: got.append(rl.await_can_sample(timeout=10)))
    th.start()
    th.join(0.2)
    assert th.is_alive()
    rl.record_insert(10)
    th.join(5)
    assert got == [True]
    assert rl.await_can_sample(timeout=0.01) is True
    while rl.can_sample():
        rl.record_sample()
    th = threading.Thread(target=lambda: got.append(rl.await_can_sample(timeout=10)))
    th.start()
    rl.cancel()
    th.join(5)
    assert got[-1] is False and rl.await_insertable(1, timeout=0.01) == 0


def test_state_round_trip_and_bad_state_refused():
    rl = RateLimiter(1.0, 10, 5)
    rl.record_insert(12, deleted=2)
    rl.record_sample(4)
    rl2 = RateLimiter(1.0, 10, 5)
    rl2.load_state(rl.state())
    assert rl2.state() == rl.state() and rl2.size == 10
    with pytest.raises(ValueError):
        rl2.load_state({"inserts": -1, "deletes": 0, "samples": 0})


def test_inserter_waits_for_a_chunk_but_never_past_a_bound():
    """Hysteresis: with at_least=m an insert waits until m are allowed (m samples freed them),
    not one at a time; the bounds themselves are unchanged, and the chunk stays inside them."""
    rl = RateLimiter(1.0, 10, 100.0)
    rl.record_insert(110)                            # error = 110 = max_diff: inserts blocked
    assert rl.insertable(50) == 0 and rl.insert_chunk() == 55    # half of (max - min) = 110 / 2
    got: list[int] = []
    waiter = threading.Thread(target=lambda: got.append(rl.await_insertable(50, timeout=5.0, at_least=8)))
    waiter.start()
    for _ in range(7):
        rl.record_sample(1)
    time.sleep(0.2)
    assert waiter.is_alive() and not got           # 7 freed: still waiting for 8
    rl.record_sample(1)
    waiter.join(5.0)
    assert got == [8]                                # exactly what the bound allows, no more
    rl.record_insert(8)
    assert rl.await_insertable(50, timeout=0.05, at_least=8) == 0     # timed out, nothing allowed
    rl.record_sample(3)
    assert rl.await_insertable(50, timeout=0.05, at_least=8) == 3     # on time-out: what is allowed
    assert RateLimiter(1.0, 10, 1.0).insert_chunk() == 1 and RateLimiter(0.0, 10, 1.0).insert_chunk() == 1


@pytest.mark.parametrize("spi", [1.0, 4.0])
def test_rebase_counts_a_lost_buffers_inserts_as_gone(spi):
    """A replay that restored nothing, under a learner with 100,000 updates: after rebase the
    learner waits only for min_size new transitions, then samples at the ratio; reconciling
    instead would hold it until 100,000 / spi new inserts."""
    rl = RateLimiter(spi, min_size_to_sample=100, error_buffer=max(10.0, spi))
    frozen = RateLimiter(spi, min_size_to_sample=100, error_buffer=max(10.0, spi))
    frozen.reconcile_samples(100_000)
    rl.rebase(100_000)
    assert rl.size == 0 and rl.samples == 100_000 and not rl.can_sample()
    rl.record_insert(99)
    frozen.record_insert(99)
    assert not rl.can_sample()
    rl.record_insert(1)
    frozen.record_insert(1)
    assert rl.can_sample() and not frozen.can_sample()
    n = 0
    while rl.can_sample():
        rl.record_sample()
        n += 1
    assert n <= 100 * spi + 10                  # the ratio holds from here on: no burst of old credit
    assert rl.insertable(10**6) < 10**6
    assert RateLimiter(0.0, 1, 1).rebase(5) == 0       # no limit: nothing to count
