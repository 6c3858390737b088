"""The replay's compiled sampling (replay/sample_kernels.py) against its numpy reference:
the same indices from the same RNG state, and the same batch, bit for bit (they copy bytes)."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from replay_helpers import numbered
from rpf.replay.batch_slots import BatchSlots
from rpf.replay.buffer import ReplayBuffer


def _buffer(k: int, p_add: float, with_prior: bool, n: int = 700, capacity: int = 1000) -> ReplayBuffer:
    buf = ReplayBuffer(capacity, k, p_add, seed=5, with_prior=with_prior)
    buf.add(numbered(0, n, k if with_prior else None))
    return buf


def _same_batch(a, b) -> None:
    for name in ("obs", "next_obs", "action", "reward", "terminated", "weight_version", "index", "prior"):
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), name


@pytest.mark.parametrize("k,p_add", [(1, 1.0), (3, 0.5), (10, 0.5), (10, 0.05), (20, 0.3), (40, 0.5)])
def test_indices_equal_the_reference_from_the_same_rng_state(k, p_add):
    buf = _buffer(k, p_add, with_prior=False)
    ref = copy.deepcopy(buf)
    for b in (1, 8, 32, 200):          # 200 of a ~35-slot member set: the short path draws on
        assert np.array_equal(buf.sample_indices(b), ref.sample_indices_reference(b)), b
    assert buf.sample_rng.bit_generator.state == ref.sample_rng.bit_generator.state


def test_a_member_with_a_tiny_share_takes_the_scan_path_in_both():
    buf = ReplayBuffer(5000, 2, 0.5, seed=1)
    buf.add(numbered(0, 5000, None))
    buf.mask[:] = 1                                       # member 1 only in 10 slots: share 1/500
    buf.mask[::500] |= 2
    buf.finish_load()
    ref = copy.deepcopy(buf)
    idx = buf.sample_indices(16)
    assert np.array_equal(idx, ref.sample_indices_reference(16))
    assert set(idx[1].tolist()) <= set(range(0, 5000, 500))


@pytest.mark.parametrize("with_prior", [False, True])
def test_gather_equals_the_reference_into_new_arrays_and_into_a_slot(with_prior):
    k = 10
    buf = _buffer(k, 0.5, with_prior)
    idx = buf.sample_indices(32)
    _same_batch(buf.gather(idx), buf.gather_reference(idx))
    slots = BatchSlots.create(k, 32, 2, with_prior=with_prior)
    try:
        got = buf.gather(idx, slots.views(0))
        want = buf.gather_reference(idx, slots.views(1))
        _same_batch(got, want)
        _same_batch(got, buf.gather_reference(idx))
        assert got.obs.ctypes.data == slots.views(0)["obs"].ctypes.data      # written in place
    finally:
        del got, want
        slots.close()


def test_gather_refuses_bad_indices_and_writes_nothing():
    buf = _buffer(3, 0.5, with_prior=True)
    out = buf.gather(buf.sample_indices(4))
    before = out.obs.copy()
    for bad in (np.full((3, 4), 700), np.full((3, 4), -1), np.zeros((4, 4), np.int64), np.zeros(4, np.int64)):
        with pytest.raises(IndexError):
            buf.gather(bad, {"obs": out.obs})
    assert np.array_equal(out.obs, before)


def test_the_short_path_draws_on_identically(monkeypatch):
    """Too few candidates (forced here; a ~4-sigma event otherwise): the short members draw on, in
    member order, from the same RNG, in both versions."""
    monkeypatch.setattr(ReplayBuffer, "_n_candidates", staticmethod(lambda share, b: b))
    buf = _buffer(10, 0.5, with_prior=False)
    ref = copy.deepcopy(buf)
    for _ in range(5):
        idx = buf.sample_indices(32)
        assert np.array_equal(idx, ref.sample_indices_reference(32))
        assert all(((buf.mask[idx[k]] >> k) & 1).all() for k in range(10))
