"""Ring buffer: bootstrap mask statistics, exact per-member sampling, wrap-around, snapshots."""
from __future__ import annotations

import numpy as np
import pytest

from replay_helpers import numbered
from rpf.replay.buffer import BufferNotReady, ReplayBuffer
from rpf.replay.snapshot import SnapshotError, read_snapshot, write_snapshot


def filled(capacity: int, n: int, k: int = 10, p_add: float = 0.5, chunk: int = 1000, seed: int = 0) -> ReplayBuffer:
    buf = ReplayBuffer(capacity, k, p_add, seed)
    for s in range(0, n, chunk):
        buf.add(numbered(s, min(chunk, n - s)))
    return buf


@pytest.mark.parametrize("p_add", [0.5, 0.3])
def test_mask_shares_and_independence(p_add):
    buf = filled(100_000, 100_000, p_add=p_add)
    bits = buf.bits(np.arange(buf.size)).astype(np.float64)
    share = bits.mean(0)
    assert np.all(np.abs(share - p_add) < 0.01), share
    assert np.array_equal(buf.member_count, bits.sum(0).astype(np.int64))
    joint = bits.T @ bits / len(bits)            # P(bit i and bit j)
    off = ~np.eye(buf.k, dtype=bool)
    assert np.all(np.abs(joint[off] - p_add ** 2) < 0.01), joint
    corr = np.corrcoef(bits.T)[off]
    assert np.all(np.abs(corr) < 0.02), corr
    # bits are independent of position too: first and second half agree
    assert np.all(np.abs(bits[:50_000].mean(0) - bits[50_000:].mean(0)) < 0.02)


def test_members_sample_only_inside_their_masks_and_uniformly():
    buf = filled(400, 400, k=4, chunk=37)
    counts = np.zeros((4, 400))
    for _ in range(1500):
        batch = buf.sample(32)
        assert batch.obs.shape == (4, 32, 128) and batch.action.dtype == np.int64
        bits = buf.bits(batch.index.reshape(-1)).reshape(4, 32, 4)
        assert all(bits[k, :, k].all() for k in range(4))
        np.add.at(counts, (np.repeat(np.arange(4), 32), batch.index.reshape(-1)), 1)
    for k in range(4):
        member = buf.bits(np.arange(400))[:, k]
        assert counts[k, ~member].sum() == 0
        expected = counts[k].sum() / member.sum()
        chi2 = ((counts[k, member] - expected) ** 2 / expected).sum()
        dof = member.sum() - 1
        assert chi2 < dof + 6 * np.sqrt(2 * dof), (k, chi2, dof)   # uniform within its set


def test_gathered_batch_matches_the_stored_rows():
    buf = filled(300, 300, k=3, chunk=50)
    b = buf.sample(32)
    flat = b.index.reshape(-1)
    assert np.array_equal(b.reward.reshape(-1), flat.astype(np.float32))   # reward = global index
    assert np.array_equal(b.obs.reshape(-1, 128), buf.obs[flat])
    b.validate()


def test_gather_refuses_indices_outside_the_filled_slots_before_writing_anything():
    """gather checks its indices once, then takes rows with mode="clip" (no temporary): an index
    at or past the filled size must raise, not be clipped to the last row."""
    buf = filled(300, 100, k=3, chunk=50)
    out = {name: np.full((3, 4, *getattr(buf, name).shape[1:]), 7, getattr(buf, name).dtype)
           for name in ("obs", "next_obs", "reward", "terminated", "weight_version")}
    before = {name: v.copy() for name, v in out.items()}
    for bad in (100, 299, -1):
        idx = np.zeros((3, 4), np.int64)
        idx[1, 2] = bad
        with pytest.raises(IndexError, match="outside"):
            buf.gather(idx, out)
        assert all(np.array_equal(v, before[name]) for name, v in out.items())
    good = np.arange(12, dtype=np.int64).reshape(3, 4) * 8
    assert np.array_equal(buf.gather(good).obs.reshape(-1, 128), buf.obs[good.reshape(-1)])


def test_small_p_add_uses_the_exact_scan():
    buf = filled(5000, 5000, k=3, p_add=0.01)
    b = buf.sample(32)
    bits = buf.bits(b.index.reshape(-1)).reshape(3, 32, 3)
    assert all(bits[k, :, k].all() for k in range(3))


def test_wrap_around_keeps_the_newest_with_fresh_bits():
    buf = ReplayBuffer(1000, 5, 0.5, seed=1)
    overwritten = 0
    for s in range(0, 2500, 333):
        overwritten += buf.add(numbered(s, min(333, 2500 - s)))
    assert (buf.size, buf.cursor, buf.inserts, overwritten) == (1000, 500, 2500, 1500)
    expect = np.concatenate([np.arange(2000, 2500), np.arange(1500, 2000)]).astype(np.float32)
    assert np.array_equal(buf.reward, expect)
    assert np.array_equal(buf.member_count, buf.bits(np.arange(1000)).sum(0))
    # a single add larger than the whole capacity
    buf.add(numbered(10_000, 2345))
    assert buf.size == 1000 and buf.inserts == 4845
    assert set(buf.reward.astype(int).tolist()) == set(range(12_345 - 1000, 12_345))
    assert np.array_equal(buf.member_count, buf.bits(np.arange(1000)).sum(0))


def test_not_ready_until_every_member_has_data():
    buf = ReplayBuffer(50, 3, 0.2)
    with pytest.raises(BufferNotReady):
        buf.sample(4)
    # one transition at a time: ready exactly from the add that gives the last member its first one
    seen = np.zeros(3, bool)
    readiness = []
    for i in range(50):
        buf.add(numbered(i, 1))
        seen |= buf.bits(np.array([i]))[0].astype(bool)     # this transition's own mask bits
        readiness.append((buf.ready(), bool(seen.all())))
    assert [r for r, _ in readiness] == [s for _, s in readiness]
    assert readiness[0] == (False, False) and readiness[-1] == (True, True)   # p_add 0.2: not at once
    with pytest.raises(BufferNotReady):
        ReplayBuffer(10, 3, 0.2).sample(1)
    assert buf.sample(4).k == 3


def test_bytes_per_transition_is_one_copy_plus_mask_bits():
    assert ReplayBuffer(10, 10).bytes_per_transition == 512 + 512 + 1 + 4 + 1 + 8 + 2 + 16   # + source
    assert ReplayBuffer(10, 1).mask.dtype == np.uint8


def test_invalid_construction_is_refused():
    for args in [(0, 10, 0.5), (10, 0, 0.5), (10, 65, 0.5), (10, 10, 0.0), (10, 10, 1.5)]:
        with pytest.raises(ValueError):
            ReplayBuffer(*args)


# ------------------------------------------------------------------ snapshots
def snapshot_and_restore(buf: ReplayBuffer, path) -> ReplayBuffer:
    write_snapshot(path, buf.state_arrays(), {"buffer": buf.state_meta()})
    meta, _ = read_snapshot(path)
    new = ReplayBuffer.empty_like_meta(meta["buffer"])
    read_snapshot(path, new.array_for)
    new.finish_load()
    return new


def test_snapshot_round_trip_restores_data_masks_counters_and_rng(tmp_path):
    buf = filled(700, 1000, k=4, chunk=90)
    new = snapshot_and_restore(buf, tmp_path / "s.bin")
    for name in ("obs", "next_obs", "action", "reward", "terminated", "weight_version", "mask"):
        assert np.array_equal(getattr(new, name), getattr(buf, name)), name
    assert (new.size, new.cursor, new.inserts) == (buf.size, buf.cursor, buf.inserts)
    assert np.array_equal(new.member_count, buf.member_count)
    assert np.array_equal(new.sample_indices(32), buf.sample_indices(32))   # same RNG state
    more = numbered(5000, 10)
    new.add(more)
    buf.add(more)
    assert np.array_equal(new.mask, buf.mask)


def test_snapshot_of_partly_filled_buffer(tmp_path):
    buf = filled(1000, 250, k=2, chunk=100)
    new = snapshot_and_restore(buf, tmp_path / "s.bin")
    assert new.size == 250 and new.cursor == 250 and np.array_equal(new.reward[:250], buf.reward[:250])


@pytest.mark.parametrize("damage", ["flip", "truncate", "append", "magic", "empty"])
def test_corrupt_snapshot_is_refused(tmp_path, damage):
    path = tmp_path / "s.bin"
    buf = filled(300, 300, k=3, chunk=100)
    write_snapshot(path, buf.state_arrays(), {"buffer": buf.state_meta()})
    data = bytearray(path.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0x01
    elif damage == "truncate":
        data = data[:-100]
    elif damage == "append":
        data += b"\x00"
    elif damage == "magic":
        data[0:4] = b"XXXX"
    else:
        data = bytearray()
    path.write_bytes(bytes(data))
    new = ReplayBuffer(300, 3)
    with pytest.raises(SnapshotError):
        read_snapshot(path, new.array_for if damage != "magic" else None)


def test_snapshot_write_is_atomic_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "deep" / "s.bin"
    write_snapshot(path, {"a": np.arange(10)}, {"x": 1})
    write_snapshot(path, {"a": np.arange(20)}, {"x": 2})
    meta, arrays = read_snapshot(path)
    assert meta == {"x": 2} and np.array_equal(arrays["a"], np.arange(20))
    assert [p.name for p in path.parent.iterdir()] == ["s.bin"]


def test_prefault_keeps_the_stored_values():
    buf = filled(9000, 9000, k=3, chunk=1000)
    before = {c: getattr(buf, c).copy() for c in ("obs", "next_obs", "reward", "mask", "action")}
    buf.prefault()
    assert all(np.array_equal(getattr(buf, c), v) for c, v in before.items())


def test_audit_records_expand_to_the_rows_the_buffer_names_as_their_source(tmp_path):
    """The chaos test's two sides agree: an actor's ack records (wire/audit.py) and the
    buffer's `source` column name the same (writer, seq << 16 | row) pairs, parts included."""
    from replay_helpers import numbered
    from rpf.wire.audit import AckAudit, read_acked
    buf = ReplayBuffer(100, 3, with_prior=True)
    t = numbered(0, 30, 3)
    buf.add(t.slice(0, 10), writer_id=9, seq=4, first_row=0)     # one message stored in two parts
    buf.add(t.slice(10, 30), writer_id=9, seq=4, first_row=10)
    buf.add(numbered(30, 5, 3), writer_id=11, seq=1)
    audit = AckAudit(tmp_path, actor_id=0)
    audit.stored(9, [(4, 30)])
    audit.stored(11, [(1, 5)])
    audit.close()
    assert np.array_equal(read_acked(tmp_path), buf.source[:35])
