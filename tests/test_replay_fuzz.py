"""Fuzz: 10,000+ bad insert messages interleaved with good ones.  Every good one is stored,
no bad one is, each rejection is counted under the right reason, and the service keeps
running.  First through the service's handler with real encoded bytes, then over Zenoh."""
from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from replay_helpers import numbered as _numbered
from rpf.common.config import load_config
from rpf.replay.client import ReplayWriter, replay_status
from rpf.replay.service import ReplayService
from rpf.wire.batches import Transitions
from rpf.wire.messages import SCHEMA_VERSION, TransitionsMsg, encode
from rpf.wire.transport import Transport, free_tcp_port

N = 20  # transitions per message
MAX_BYTES = 64 * 1024


def numbered(start: int, n: int = N) -> Transitions:
    return _numbered(start, n, weight_version=0)


def _arr(a: np.ndarray) -> list:
    return [a.dtype.str, list(a.shape), a.tobytes()]


def _col(d: dict, rng, name: str, a: np.ndarray) -> dict:
    d["transitions"][name] = _arr(a)
    return d


def _float_col(rng) -> str:
    return ["obs", "next_obs", "reward"][rng.integers(3)]


def _poison(rng) -> float:
    return [np.nan, np.inf, -np.inf][rng.integers(3)]


def _nonfinite(d, rng):
    name = _float_col(rng)
    a = np.frombuffer(d["transitions"][name][2], np.float32).copy()
    a[rng.integers(a.size)] = _poison(rng)
    return _col(d, rng, name, a.reshape(d["transitions"][name][1]))


def _action(d, rng):
    a = np.frombuffer(d["transitions"]["action"][2], np.int64).copy()
    a[rng.integers(a.size)] = rng.choice([-1, 10, 11, 255, -(2**40)])
    return _col(d, rng, "action", a)


def _range(d, rng):
    name = ["obs", "next_obs"][rng.integers(2)]
    a = np.frombuffer(d["transitions"][name][2], np.float32).copy()
    a[rng.integers(a.size)] = rng.choice([1.0001, -1.5, 7.0])
    return _col(d, rng, name, a.reshape(N, 128))


def _dtype(d, rng):
    name = ["obs", "action", "reward", "terminated", "weight_version", "next_obs"][rng.integers(6)]
    dt = {"obs": "<f8", "next_obs": ">f4", "action": "<i4", "reward": "<f8",
          "terminated": "|u1", "weight_version": "<u4"}[name]
    v = d["transitions"][name]
    shape = v[1]
    d["transitions"][name] = [dt, shape, b"\x00" * (int(np.prod(shape)) * np.dtype(dt).itemsize)]
    return d


def _shape(d, rng):
    name = ["obs", "action", "reward", "next_obs"][rng.integers(4)]
    dstr, shape, buf = d["transitions"][name]
    choice = rng.integers(3)
    if choice == 0:                                   # byte count does not match
        d["transitions"][name] = [dstr, shape, buf[:-1]]
    elif choice == 1:                                 # another row count than "action"
        shape = [shape[0] + 1, *shape[1:]]
        d["transitions"][name] = [dstr, shape, buf + b"\x00" * (len(buf) // (shape[0] - 1))]
    else:                                             # another rank
        d["transitions"][name] = [dstr, [1, *shape], buf]
    return d


def _missing(d, rng):
    gone = ["seq", "actor_id", "writer_id", "transitions", "t"][rng.integers(5)]
    return {k: v for k, v in d.items() if k != gone}


def _missing_column(d, rng):
    gone = list(d["transitions"])[rng.integers(6)]
    return {**d, "transitions": {k: v for k, v in d["transitions"].items() if k != gone}}


MUTATORS = {   # name -> (mutate(dict, rng) -> message object, expected reason)
    "version": (lambda d, rng: {**d, "v": [0, SCHEMA_VERSION + 1, 99, str(SCHEMA_VERSION), None][rng.integers(5)]},
                "version"),
    "missing": (_missing, "missing_field"),
    "missing_column": (_missing_column, "missing_field"),
    "extra": (lambda d, rng: {**d, f"x{rng.integers(9)}": 1}, "unknown_field"),
    "unknown_type": (lambda d, rng: {**d, "t": ["", "transition", 7][rng.integers(3)]}, "unknown_type"),
    "other_type": (lambda d, rng: {**d, "t": "weights"}, "unexpected_type"),
    "int_type": (lambda d, rng: {**d, "seq": [1.5, "3", True, None, [1]][rng.integers(5)]}, "type"),
    "int_range": (lambda d, rng: {**d, "actor_id": -int(rng.integers(1, 99))}, "value_range"),
    "dtype": (_dtype, "dtype"),
    "shape": (_shape, "shape"),
    "non_finite": (_nonfinite, "non_finite"),
    "action_range": (_action, "action_range"),
    "value_range": (_range, "value_range"),
    "bool_bytes": (lambda d, rng: {**d, "transitions": {**d["transitions"], "terminated": ["|b1", [N], b"\x03" * N]}},
                   "value_range"),
    "not_a_map": (lambda d, rng: [d["seq"], "x"], "malformed"),
    "column_junk": (lambda d, rng: {**d, "transitions": {**d["transitions"], "obs": "junk"}}, "malformed"),
}


def bad_messages(count: int, seed: int):
    """(bytes, expected reason or None for 'any'), drawn over every mutator and raw junk."""
    rng = np.random.default_rng(seed)
    template = msgpack.unpackb(encode(TransitionsMsg(1, 5, numbered(10**6))), raw=False)
    good_raw = encode(TransitionsMsg(1, 5, numbered(10**6)))
    oversize = encode(TransitionsMsg(1, 5, numbered(10**6, 80)))
    kinds = [*MUTATORS, "truncated", "trailing", "random", "oversize"]
    for i in range(count):
        kind = kinds[i % len(kinds)]
        if kind == "truncated":
            yield good_raw[:int(rng.integers(0, len(good_raw)))], "malformed"
        elif kind == "trailing":
            yield good_raw + rng.bytes(int(rng.integers(1, 9))), "malformed"
        elif kind == "random":
            yield rng.bytes(int(rng.integers(1, 3000))), None
        elif kind == "oversize":
            yield oversize, "oversize"
        else:
            d = {**template, "transitions": dict(template["transitions"])}
            fn, reason = MUTATORS[kind]
            yield msgpack.packb(fn(d, rng), use_bin_type=True), reason


def cfg_for(tmp_path, port=None):
    port = port or free_tcp_port()
    return load_config(None, [f"transport.replay_listen=tcp/127.0.0.1:{port}", f"transport.namespace=f{port}",
                              f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
                              f"run_dir={tmp_path}", "replay.capacity=100000", "replay.learning_starts=100",
                              "replay.samples_per_insert=0", f"replay.max_message_bytes={MAX_BYTES}"])


def test_handler_fuzz_10000_bad_interleaved_with_good(tmp_path):
    svc = ReplayService(cfg_for(tmp_path), restore=False)
    rng = np.random.default_rng(7)
    expected: dict[str, int] = {}
    n_bad = n_good = n_any = 0
    for raw, reason in bad_messages(10_500, seed=1):
        before = (svc.buffer.inserts, len(svc._pending), dict((k, (w.received, w.stored))
                                                              for k, w in svc._writers.items()))
        svc.handle_insert(raw)
        after = (svc.buffer.inserts, len(svc._pending), dict((k, (w.received, w.stored))
                                                             for k, w in svc._writers.items()))
        assert after == before, reason            # nothing stored or queued changed
        n_bad += 1
        if reason is None:
            n_any += 1
        else:
            expected[reason] = expected.get(reason, 0) + 1
        if rng.random() < 0.2:                    # a good message every ~5 bad ones
            n_good += 1
            svc.handle_insert(encode(TransitionsMsg(3, n_good, numbered(n_good * N), writer_id=77)))
            assert svc.process_one(0)
    rejected = svc.counters.rejected
    assert sum(rejected.values()) == n_bad >= 10_000
    for reason, count in expected.items():           # random junk may add to any reason
        assert count <= rejected.get(reason, 0) <= count + n_any, (reason, rejected)
    assert svc.buffer.inserts == n_good * N and svc.counters.messages_stored == n_good
    want = np.arange(N, (n_good + 1) * N, dtype=np.float32)
    assert np.array_equal(np.sort(svc.buffer.reward[:svc.buffer.size]), want)
    svc.sample_batch().batch.validate()           # still serving


@pytest.mark.slow
def test_zenoh_fuzz_bad_and_good_over_the_wire(tmp_path):
    cfg = cfg_for(tmp_path)
    svc = ReplayService(cfg, restore=False)
    server = Transport.for_role(cfg.transport, "replay")
    client = Transport.for_role(cfg.transport, "actor")
    try:
        svc.start(server)
        assert client.wait_for_peers(1, 10)
        probe = ReplayWriter(client, cfg, actor_id=0)  # proves the path end to end first
        probe.add(numbered(0))
        assert probe.flush(10)
        pub = client.publisher(svc.keys.replay_insert)
        n_bad = n_good = 0
        for i, (raw, _reason) in enumerate(bad_messages(2000, seed=2)):
            pub.put(raw)
            n_bad += 1
            if i % 10 == 0:
                n_good += 1
                pub.put(encode(TransitionsMsg(4, n_good, numbered(n_good * N), writer_id=88)))
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            st = replay_status(client, cfg, timeout=2.0)
            if st and sum(st["rejected"].values()) == n_bad and st["messages_stored"] == n_good + 1:
                break
            time.sleep(0.1)
        assert sum(st["rejected"].values()) == n_bad, st["rejected"]
        assert st["messages_stored"] == n_good + 1 and st["inserts"] == (n_good + 1) * N
        assert st["gaps"] == 0 and st["duplicates"] == 0
        stored = set(svc.buffer.reward[:svc.buffer.size].astype(int).tolist())
        assert stored == set(range(0, (n_good + 1) * N))
    finally:
        svc.stop(snapshot=False)
        client.close()
        server.close()


@pytest.mark.parametrize("kind", sorted(MUTATORS))
def test_each_mutator_is_refused_with_its_reason(kind, tmp_path):
    svc = ReplayService(cfg_for(tmp_path), restore=False)
    template = msgpack.unpackb(encode(TransitionsMsg(1, 5, numbered(10**6))), raw=False)
    fn, reason = MUTATORS[kind]
    rng = np.random.default_rng(0)
    for _ in range(20):
        svc.handle_insert(msgpack.packb(fn({**template, "transitions": dict(template["transitions"])}, rng),
                                        use_bin_type=True))
    assert svc.counters.rejected == {reason: 20}


def _mutated_small(rng, good: dict) -> bytes:
    """One bad message built from a good credit or control map: every field broken in turn,
    plus truncations, noise and other types."""
    kind = int(rng.integers(9))
    raw = msgpack.packb(good, use_bin_type=True)
    if kind == 0:
        return raw[:int(rng.integers(0, len(raw)))]
    if kind == 1:
        return rng.bytes(int(rng.integers(1, 400)))
    d = dict(good)
    name = [k for k in d if k not in ("v", "t")][int(rng.integers(len(d) - 2))]
    if kind == 2:
        d[name] = [1.5, None, [1, 2], {"a": 1}, b"\xff", "x" * 300, -(2**70)][int(rng.integers(7))]
    elif kind == 3:
        del d[name]
    elif kind == 4:
        d["v"] = [0, SCHEMA_VERSION + 1, str(SCHEMA_VERSION)][int(rng.integers(3))]
    elif kind == 5:
        d["t"] = ["transitions", "weights", "", 5][int(rng.integers(4))]
    elif kind == 6:
        d["junk"] = 1
    elif kind == 7:
        d["run"] = "another"
    else:
        d[name] = rng.bytes(int(rng.integers(0, 50)))
    try:
        return msgpack.packb(d, use_bin_type=True)
    except (OverflowError, TypeError):
        return raw[:-1]


def _decodes(raw: bytes, cls):
    from rpf.wire.messages import WireError, decode
    try:
        return decode(raw, cls, 1 << 16)
    except WireError:
        return None


def test_credit_and_control_fuzz_10000_each_with_good_ones_interleaved(tmp_path):
    """Replay's other subscribed keys: sample credits and control messages.  Bad ones never
    create a learner, move a credit or request a snapshot; each is counted by reason; the
    good ones interleaved all take effect."""
    from rpf.wire.messages import ControlMsg, SampleCreditMsg
    svc = ReplayService(cfg_for(tmp_path), restore=False)
    rng = np.random.default_rng(11)
    good_credit = msgpack.unpackb(encode(SampleCreditMsg("learner-a", 0, 4, updates=0, epoch=5)), raw=False)
    good_control = msgpack.unpackb(encode(ControlMsg("snapshot", "learner", {"transitions": 1})), raw=False)
    received, snapshots_asked, want_credits, want_control = 0, 0, 0, 0
    svc.learners._transport = Transport()                          # a session of its own: links get publishers
    try:
        svc.handle_credit(encode(SampleCreditMsg("learner-a", 0, 4, updates=0, epoch=5)))
        for i in range(10_000):
            raw = _mutated_small(rng, good_credit)
            msg = _decodes(raw, SampleCreditMsg)            # a mutation may leave a valid message
            want_credits += msg is None or msg.epoch < 5      # (an older epoch: refused as superseded)
            before = (svc.learners.epoch, {k: (ln.received, ln.window) for k, ln in svc.learners._links.items()})
            svc.handle_credit(raw)
            assert (svc.learners.epoch, {k: (ln.received, ln.window)
                                         for k, ln in svc.learners._links.items()}) == before
            raw = _mutated_small(rng, good_control)
            msg = _decodes(raw, ControlMsg)
            want_control += msg is None
            svc.handle_control(raw)
            assert svc._snapshot_requested.is_set() == (msg is not None and msg.command == "snapshot")
            svc._snapshot_requested.clear()
            if i % 100 == 0:                                           # good ones, interleaved
                received += 1
                svc.handle_credit(encode(SampleCreditMsg("learner-a", received, 4, updates=received, epoch=5)))
                assert svc.learners._links["learner-a"].received == received
                svc.handle_control(encode(ControlMsg("snapshot", "learner", {"transitions": i})))
                assert svc._snapshot_requested.is_set()
                svc._snapshot_requested.clear()
                snapshots_asked += 1
        c = svc.counters
        assert sum(c.rejected_credits.values()) == want_credits >= 9_000, c.rejected_credits
        assert sum(c.rejected_control.values()) == want_control >= 9_000, c.rejected_control
        for counted in (c.rejected_credits, c.rejected_control):
            assert {"malformed", "missing_field", "type", "wrong_run", "unknown_field", "version"} <= set(counted)
        assert snapshots_asked == 100 and list(svc.learners._links) == ["learner-a"]
    finally:
        svc.learners.close()
        svc.learners._transport.close()


@pytest.mark.slow
def test_status_queries_with_junk_payloads_are_answered_and_change_nothing(tmp_path):
    cfg = cfg_for(tmp_path)
    svc = ReplayService(cfg, restore=False)
    server = Transport.for_role(cfg.transport, "replay")
    client = Transport.for_role(cfg.transport, "actor")
    rng = np.random.default_rng(3)
    try:
        svc.start(server)
        assert client.wait_for_peers(1, 10)
        before = replay_status(client, cfg, timeout=30.0)         # a busy host: a deadline with margin
        for _ in range(10_000):
            junk = rng.bytes(int(rng.integers(0, 2000))) if rng.random() < 0.9 else None
            # 30 s, not 5: one query of 10,000 went unanswered for 5 s beside two training runs
            replies = client.get(svc.keys.replay_status, payload=junk, timeout=30.0)
            assert len(replies) == 1
        after = replay_status(client, cfg, timeout=30.0)
        assert after is not None and before is not None
        for key in ("size", "inserts", "messages_stored", "rejected", "rejected_credits"):
            assert after[key] == before[key], key
    finally:
        svc.stop(snapshot=False)
        client.close()
        server.close()
