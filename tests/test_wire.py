"""Wire format: every message round-trips; every kind of bad input is refused by reason."""
from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from rpf.wire import messages as wire
from rpf.wire.batches import FIELD_DTYPES, SampledBatch, Transitions
from rpf.wire.messages import SCHEMA_VERSION, WireError, decode, encode


def transitions(n: int = 5, seed: int = 0) -> Transitions:
    rng = np.random.default_rng(seed)
    return Transitions(obs=rng.uniform(-1, 1, (n, 128)).astype(np.float32),
                       action=rng.integers(0, 10, n), reward=rng.normal(size=n).astype(np.float32),
                       next_obs=rng.uniform(-1, 1, (n, 128)).astype(np.float32),
                       terminated=rng.random(n) < 0.3, weight_version=rng.integers(0, 99, n))


def sampled(k: int = 3, b: int = 4) -> SampledBatch:
    t = transitions(k * b)
    cols = {f: getattr(t, f).reshape(k, b, *getattr(t, f).shape[1:]) for f in FIELD_DTYPES}
    return SampledBatch(**cols, index=np.arange(k * b, dtype=np.int64).reshape(k, b))


def same_columns(a, b, names) -> None:
    for n in names:
        x, y = getattr(a, n), getattr(b, n)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), n


def test_transitions_round_trip():
    t = transitions(7)
    m = decode(encode(wire.TransitionsMsg(3, 11, t, writer_id=99, base_seq=9)))
    assert isinstance(m, wire.TransitionsMsg)
    assert (m.actor_id, m.seq, m.writer_id, m.base_seq) == (3, 11, 99, 9)
    same_columns(m.transitions, t, FIELD_DTYPES)


def test_empty_transitions_round_trip():
    t = transitions(0)
    assert len(decode(encode(wire.TransitionsMsg(0, 1, t))).transitions) == 0


def test_sampled_batch_round_trip():
    sb = sampled()
    m = decode(encode(wire.SampledBatchMsg(sb, 5, 100, 7, 90)))
    assert (m.batch_seq, m.inserts, m.samples, m.size) == (5, 100, 7, 90)
    same_columns(m.batch, sb, (*FIELD_DTYPES, "index"))


def test_prior_outputs_round_trip_when_present_and_stay_absent_otherwise():
    t = transitions(6)
    assert decode(encode(wire.TransitionsMsg(0, 1, t))).transitions.prior is None
    t.prior = np.random.default_rng(1).normal(size=(6, 4, 2, 10)).astype(np.float32)
    back = decode(encode(wire.TransitionsMsg(0, 1, t))).transitions
    assert back.prior.dtype == np.float32 and np.array_equal(back.prior, t.prior)
    sb = sampled(k=4, b=3)
    sb.prior = np.random.default_rng(2).normal(size=(4, 3, 2, 10)).astype(np.float32)
    assert np.array_equal(decode(encode(wire.SampledBatchMsg(sb, 1, 2, 3, 4))).batch.prior, sb.prior)
    for bad, reason in ((t.prior[:5], "shape"), (t.prior[..., :9], "shape"), (t.prior.astype(np.float64), "dtype")):
        with pytest.raises(WireError) as e:
            decode(encode(wire.TransitionsMsg(0, 1, dataclasses.replace(t, prior=np.ascontiguousarray(bad)))))
        assert e.value.reason == reason


def test_weights_round_trip():
    w = {"member.fc1.weight": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.zeros(0, np.float32)}
    m = decode(encode(wire.WeightsMsg(17, "rpf", 10, w, transitions=123, origin=2**62 - 1)))
    assert (m.version, m.algo, m.k, m.transitions, m.origin) == (17, "rpf", 10, 123, 2**62 - 1)
    assert (m.c_v_safe, m.c_v_safe_source) == (0.0, "")                 # no threshold: receivers resolve their own
    m = decode(encode(wire.WeightsMsg(1, "rpf", 10, w, c_v_safe=0.098, c_v_safe_source="calibrated")))
    assert (m.c_v_safe, m.c_v_safe_source) == (0.098, "calibrated")
    for bad in ((0.098, ""), (0.0, "paper"), (-0.1, "override"), (0.1, "guess")):
        with pytest.raises(WireError) as e:
            decode(encode(wire.WeightsMsg(1, "rpf", 10, w, c_v_safe=bad[0], c_v_safe_source=bad[1])))
        assert e.value.reason == "value_range"
    assert set(m.weights) == set(w)
    assert all(np.array_equal(m.weights[n], w[n]) and m.weights[n].dtype == np.float32 for n in w)


def test_weights_of_a_real_agent_round_trip_with_0d_beta():
    """The acting state holds beta as a 0-d array; it must come back 0-d and load in an actor."""
    from rpf.common.config import AgentConfig
    from rpf.learner.agent import EnsembleAgent
    from rpf.policy import ActingNetwork

    agent = EnsembleAgent(AgentConfig(n_members=3))
    state = agent.acting_state()
    m = decode(encode(wire.WeightsMsg(1, "rpf", 3, state)))
    assert m.weights["beta"].shape == () and float(m.weights["beta"]) == 50.0
    obs = np.zeros(128, np.float32)
    np.testing.assert_array_equal(ActingNetwork(m.weights).q_values(obs), ActingNetwork(state).q_values(obs))


def test_scalar_messages_round_trip():
    msgs = [
        wire.EpisodeStatsMsg(1, 2, 3, 4, np.float32(55.5), 100, False, True, 2, 3, 0.012, 0.25, 1, 8, 5000),
        wire.EpisodeStatsMsg(1, 2, 3, 4, 55.5, 100, False, True, 2, 3, 0.012, 0.25, 1, 8, 5000, 0.098),
        wire.EpisodeStatsMsg(1, 2, 3, 0, -10.0, 7, True, False, 0, 0, None, None, 0, -1, 7),
        wire.StatusMsg("replay", {"size": np.int64(5), "rejected": {"dtype": 2}, "members": [1, 2], "x": 0.5}),
        wire.InsertAckMsg(7, 8, 9, 6, True),
        wire.SampleCreditMsg("learner-ab12", 40, 4),
        wire.ControlMsg("stop", "supervisor", {"reason": "done", "n": 3}),
    ]
    for msg in msgs:
        back = decode(encode(msg))
        assert type(back) is type(msg)
        assert back == decode(encode(back))
    ep = decode(encode(msgs[0]))
    assert ep.ret == pytest.approx(55.5) and ep.off_road is True
    assert ep.cv_median == pytest.approx(0.012) and ep.cv_above_safe == 0.25 and ep.cv_nonfinite == 1
    assert ep.c_v_safe is None and decode(encode(msgs[1])).c_v_safe == 0.098
    assert decode(encode(msgs[3])).counters == {"size": 5, "rejected": {"dtype": 2}, "members": [1, 2], "x": 0.5}


def test_big_endian_and_strided_arrays_are_normalised():
    t = transitions(4)
    t.obs = t.obs.astype(">f4")
    t.next_obs = np.asfortranarray(t.next_obs)
    m = decode(encode(wire.TransitionsMsg(0, 1, t)))
    assert m.transitions.obs.dtype == np.dtype("<f4")
    assert np.array_equal(m.transitions.next_obs, t.next_obs)


def test_decoded_arrays_are_read_only_views():
    m = decode(encode(wire.TransitionsMsg(0, 1, transitions(2))))
    assert not m.transitions.obs.flags.writeable


# ------------------------------------------------------------------ rejections
def raw_dict(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def pack(d) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def good() -> dict:
    return raw_dict(wire.TransitionsMsg(1, 2, transitions(3)))


def with_col(name, value) -> dict:
    d = good()
    d["transitions"][name] = value
    return d


def arr(a: np.ndarray) -> list:
    return [a.dtype.str, list(a.shape), a.tobytes()]


def t3() -> Transitions:
    return transitions(3)


BAD_CASES = {
    "garbage": (b"\xc1\xff\x00garbage", "malformed"),
    "truncated": (encode(wire.TransitionsMsg(1, 2, transitions(3)))[:-7], "malformed"),
    "trailing": (encode(wire.TransitionsMsg(1, 2, transitions(3))) + b"\x00", "malformed"),
    "not_a_map": (pack([1, 2, 3]), "malformed"),
    "int_keys": (pack({1: 2}), "malformed"),
    "no_version": (pack({k: v for k, v in good().items() if k != "v"}), "missing_field"),
    "version_next": (pack({**good(), "v": SCHEMA_VERSION + 1}), "version"),
    "version_str": (pack({**good(), "v": str(SCHEMA_VERSION)}), "version"),
    "unknown_type": (pack({**good(), "t": "bogus"}), "unknown_type"),
    "other_type": (encode(wire.InsertAckMsg(1, 2, 3, 4)), "unexpected_type"),
    "missing_seq": (pack({k: v for k, v in good().items() if k != "seq"}), "missing_field"),
    "missing_column": (pack({**good(), "transitions": {k: v for k, v in good()["transitions"].items()
                                                       if k != "reward"}}), "missing_field"),
    "extra_field": (pack({**good(), "surprise": 1}), "unknown_field"),
    "extra_column": (pack(with_col("extra", arr(np.zeros(3, np.float32)))), "unknown_field"),
    "seq_float": (pack({**good(), "seq": 2.0}), "type"),
    "seq_bool": (pack({**good(), "seq": True}), "type"),
    "seq_zero": (pack({**good(), "seq": 0}), "value_range"),
    "actor_negative": (pack({**good(), "actor_id": -1}), "value_range"),
    "base_after_seq": (pack({**good(), "base_seq": 3}), "value_range"),
    "column_not_triple": (pack(with_col("obs", b"xx")), "malformed"),
    "obs_f64": (pack(with_col("obs", arr(t3().obs.astype(np.float64)))), "dtype"),
    "obs_big_endian": (pack(with_col("obs", arr(t3().obs.astype(">f4")))), "dtype"),
    "obs_object": (pack(with_col("obs", ["|O", [3, 128], b"\x00" * 3 * 128 * 8])), "dtype"),
    "action_i4": (pack(with_col("action", arr(t3().action.astype(np.int32)))), "dtype"),
    "terminated_u1": (pack(with_col("terminated", arr(t3().terminated.astype(np.uint8)))), "dtype"),
    "obs_127": (pack(with_col("obs", arr(t3().obs[:, :127].copy()))), "shape"),
    "obs_rows": (pack(with_col("obs", arr(transitions(4).obs))), "shape"),
    "bytes_short": (pack(with_col("reward", ["<f4", [3], b"\x00" * 11])), "shape"),
    "negative_dim": (pack(with_col("reward", ["<f4", [-3], b""])), "shape"),
    "reward_nan": (pack(with_col("reward", arr(np.array([0, np.nan, 1], np.float32)))), "non_finite"),
    "obs_inf": (pack(with_col("obs", arr(np.where(np.eye(3, 128) > 0, np.inf, 0).astype(np.float32)))), "non_finite"),
    "action_10": (pack(with_col("action", arr(np.array([0, 10, 1])))), "action_range"),
    "action_negative": (pack(with_col("action", arr(np.array([0, -1, 1])))), "action_range"),
    "obs_range": (pack(with_col("obs", arr(np.full((3, 128), 1.5, np.float32)))), "value_range"),
    "bool_byte_2": (pack(with_col("terminated", ["|b1", [3], b"\x00\x02\x01"])), "value_range"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_refused_with_reason(case):
    raw, reason = BAD_CASES[case]
    with pytest.raises(WireError) as err:
        decode(raw, wire.TransitionsMsg)
    assert err.value.reason == reason, str(err.value)
    assert reason in wire.REASONS


def test_oversize_refused_before_parsing():
    raw = encode(wire.TransitionsMsg(1, 2, transitions(50)))
    with pytest.raises(WireError) as err:
        decode(raw, max_bytes=len(raw) - 1)
    assert err.value.reason == "oversize"
    assert isinstance(decode(raw, max_bytes=len(raw)), wire.TransitionsMsg)


def test_other_messages_validate_their_fields():
    cases = [
        (raw_dict(wire.WeightsMsg(1, "rpf", 2, {"w": np.ones(2, np.float32)})), "algo", "ppo", "value_range"),
        (raw_dict(wire.WeightsMsg(1, "rpf", 2, {"w": np.ones(2, np.float32)})), "weights",
         {"w": arr(np.ones(2, np.float64))}, "dtype"),
        (raw_dict(wire.WeightsMsg(1, "rpf", 2, {"w": np.ones(2, np.float32)})), "weights",
         {"w": arr(np.array([1, np.nan], np.float32))}, "non_finite"),
        (raw_dict(wire.EpisodeStatsMsg(1, 2, 3, 4, 5.0, 6, False, False, 0, 0, 0.1, 0.5, 0, 1, 2)), "ret",
         float("nan"), "non_finite"),
        (raw_dict(wire.EpisodeStatsMsg(1, 2, 3, 4, 5.0, 6, False, False, 0, 0, 0.1, 0.5, 0, 1, 2)), "collision",
         1, "type"),
        (raw_dict(wire.StatusMsg("r", {})), "counters", {"x": float("inf")}, "non_finite"),
        (raw_dict(wire.StatusMsg("r", {})), "counters", {"x": b"bytes"}, "type"),
        (raw_dict(wire.SampleCreditMsg("l1", 0, 4)), "learner_id", "../x", "value_range"),
        (raw_dict(wire.SampleCreditMsg("l1", 0, 4)), "window", 0, "value_range"),
    ]
    for d, name, value, reason in cases:
        d[name] = value
        with pytest.raises(WireError) as err:
            decode(pack(d))
        assert err.value.reason == reason, (name, str(err.value))


def test_sampled_batch_refuses_bad_index():
    d = raw_dict(wire.SampledBatchMsg(sampled(), 1, 2, 3, 4))
    d["batch"]["index"] = arr(np.zeros((3, 4), np.int32))
    with pytest.raises(WireError) as err:
        decode(pack(d))
    assert err.value.reason == "dtype"


def test_encode_refuses_non_messages():
    with pytest.raises(TypeError):
        encode(object())  # type: ignore[arg-type]


@pytest.fixture
def bound():
    """bind_run for one test, then back to the unnamed run the other tests use."""
    yield wire.bind_run
    wire.bind_run("")


def test_messages_carry_their_run_and_another_runs_are_refused(bound):
    msg = wire.ControlMsg("snapshot", "learner", {"transitions": 5})
    assert "run" not in msgpack.unpackb(encode(msg))               # unnamed: no field, as before
    bound("runA")
    raw = encode(msg)
    assert msgpack.unpackb(raw)["run"] == "runA"
    assert decode(raw) == msg
    for other in ("runB", ""):
        bound(other)
        with pytest.raises(WireError) as e:
            decode(raw)
        assert e.value.reason == "wrong_run" and "'runA'" in str(e.value)
    assert decode(raw, check_run=False) == msg                     # the replay's own log only
    bound("runB")
    unnamed = msgpack.packb({"v": wire.SCHEMA_VERSION, "t": "control", "command": "x", "sender": "s", "args": {}})
    with pytest.raises(WireError, match="wrong_run"):
        decode(unnamed)                                            # a stranger without an id is a stranger
    with pytest.raises(TypeError):
        bound(5)


def test_shard_fields_are_on_the_wire_only_when_sharded():
    """Issue 27: an unsharded run's weights and credits are the messages of before (a live run
    restarted with this code, and its write-ahead log, read on); a shard's say which members."""
    import msgpack
    w = {"online.w1": np.zeros((5, 4, 32), np.float32)}
    plain = msgpack.unpackb(encode(wire.WeightsMsg(1, "rpf", 10, w)))
    assert "member0" not in plain and "k_total" not in plain
    m = decode(encode(wire.WeightsMsg(1, "rpf", 5, w, member0=5, k_total=10)))
    assert (m.member0, m.k, m.ensemble_k) == (5, 5, 10)
    with pytest.raises(WireError, match="not a part of an ensemble"):
        decode(encode(wire.WeightsMsg(1, "rpf", 5, w, member0=6, k_total=10)))
    assert "shard" not in msgpack.unpackb(encode(wire.SampleCreditMsg("l0", 0, 4)))
    c = decode(encode(wire.SampleCreditMsg("l1", 0, 4, shard=1, shards=2)))
    assert (c.shard, c.shards) == (1, 2)
    with pytest.raises(WireError):
        decode(encode(wire.SampleCreditMsg("l1", 0, 4, shard=2, shards=2)))
