"""Fuzzing the actor's subscribed key (the learner's weights): 10,000 random and mutated
messages through the real WeightsClient, good ones interleaved.  No crash; each bad one is
rejected and counted by reason (another run's too); the acting weights stay the last good ones (never NaN, never
another run's K or prior); every good one is taken."""
from __future__ import annotations

import msgpack
import numpy as np

from rpf.actors.actor_worker import training_actor
from rpf.actors.weights_client import WeightsClient
from rpf.common.config import load_config
from rpf.learner.agent import EnsembleAgent
from rpf.wire.keys import Keys
from rpf.wire.messages import SCHEMA_VERSION, WeightsMsg, encode
from rpf.wire.transport import Transport

N_BAD = 10_000


def _arr(a: np.ndarray) -> list:
    return [a.dtype.str, list(a.shape), a.tobytes()]


def _mutations(rng: np.random.Generator, kind: int, template: dict, good_raw: bytes, other_k: dict):
    """One bad message of `kind`: raw bytes (of a message of the current version: a bit flip
    inside an array's numbers can leave a valid message, which must then not be taken as
    newer), or a newer message's msgpack map broken in one field."""
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in template.items()}
    w = d["weights"]
    name = list(w)[int(rng.integers(len(w)))]
    if kind == 0:
        return good_raw[:int(rng.integers(1, len(good_raw)))]                       # truncated
    if kind == 1:
        raw = bytearray(good_raw)
        for i in rng.integers(0, len(raw), int(rng.integers(1, 8))):
            raw[int(i)] ^= 1 << int(rng.integers(8))
        return bytes(raw)                                                           # bit flips (may still parse)
    if kind == 2:
        return rng.bytes(int(rng.integers(1, 300)))                                 # noise
    if kind == 3:
        a = np.frombuffer(w[name][2], np.float32).copy()
        a[int(rng.integers(a.size))] = [np.nan, np.inf, -np.inf][int(rng.integers(3))]
        w[name] = [w[name][0], w[name][1], a.tobytes()]                              # NaN / inf
    elif kind == 4:
        d["weights"] = other_k                                                      # another K
    elif kind == 5:
        a = np.frombuffer(w[name][2], np.float32)
        w[name] = _arr(a[: max(1, a.size // 2)].copy())                              # wrong shape
    elif kind == 6:
        w[name] = _arr(np.frombuffer(w[name][2], np.float32).astype(np.float64))     # wrong dtype
    elif kind == 7:
        del w[name]                                                                 # missing array
    elif kind == 8:
        d["v"] = [0, 1, SCHEMA_VERSION + 1, 99][int(rng.integers(4))]               # another schema version
    elif kind == 9:
        d[["version", "k", "transitions", "origin"][int(rng.integers(4))]] = ["x", -5, 1.5, None][int(rng.integers(4))]
    elif kind == 10:
        d["algo"] = ["ppo", "", 7][int(rng.integers(3))]
    elif kind == 11:
        d["run"] = ["otherrun", 3, None][int(rng.integers(3))]                        # another run's learner
    elif kind == 12:                                                                # not a threshold
        d["c_v_safe"], d["c_v_safe_source"] = [(-0.1, "calibrated"), (0.1, "guessed"), (0.0, "paper"),
                                               (0.1, ""), ("0.1", "override")][int(rng.integers(5))]
    else:
        w[name] = [w[name][0], [2**40, 32], w[name][2]]                              # huge claimed shape
    return msgpack.packb(d, use_bin_type=True)


def test_weights_fuzz_rejects_everything_bad_and_takes_every_good_message():
    cfg = load_config(None, ["agent.n_members=2"])
    actor = training_actor(cfg, 0)
    rng = np.random.default_rng(0)
    agents = [EnsembleAgent(cfg.agent, seed=s) for s in range(3)]
    other_k = msgpack.unpackb(encode(WeightsMsg(1, "rpf", 3, EnsembleAgent(load_config(
        None, ["agent.n_members=3"]).agent).acting_state())), raw=False)["weights"]
    with Transport() as t:                                    # a real session, no endpoints: only the client's inbox
        client = WeightsClient(t, Keys("fuzz"), actor)
        version, last_good, accepted, flips = 0, None, 0, 0
        template = None
        for i in range(N_BAD):
            if i % 50 == 0:                                   # a good, newer message now and then
                version += 1
                state = agents[version % 3].acting_state()
                good_raw = encode(WeightsMsg(version, "rpf", 2, state, transitions=version, origin=7,
                                             c_v_safe=0.05 + version / 1000, c_v_safe_source="calibrated"))
                assert client.apply(good_raw), version
                assert (actor.c_v_safe, actor.threshold.source) == (0.05 + version / 1000, "calibrated")
                accepted += 1
                last_good = {n: a.copy() for n, a in state.items()}
                template = msgpack.unpackb(good_raw, raw=False)
                template["version"] = version + 1000          # would be newer: only its damage stops it
            kind = int(rng.integers(14))
            flips += kind == 1
            bad = _mutations(rng, kind, template, good_raw, other_k)
            assert not client.apply(bad)
            assert actor.version == version                  # state unchanged
            assert actor.c_v_safe == 0.05 + version / 1000
        assert accepted == N_BAD // 50 and client.rejected + client.stale == N_BAD
        assert client.stale <= flips                          # only a bit flip can leave a valid message
        q = actor.net.q_values(np.zeros(128, np.float32))
        assert np.isfinite(q).all()
        ref = training_actor(cfg, 1)
        ref.set_weights(version, last_good)
        assert np.array_equal(ref.net.q_values(np.zeros(128, np.float32)), q)      # the last good weights
        assert set(client.rejected_by_reason) >= {"malformed", "non_finite", "shape", "dtype", "weights", "wrong_run",
                                                  "value_range", "version"}
        client.close()



def test_weights_follow_the_newest_learner_epoch_and_never_flip_back():
    """Two learner processes publishing at once (or an old one left running): once weights of
    the newer epoch arrived, the older one's are refused, whatever their version."""
    cfg = load_config(None, ["agent.n_members=2"])
    actor = training_actor(cfg, 0)
    state = EnsembleAgent(cfg.agent, seed=0).acting_state()
    with Transport() as t:
        client = WeightsClient(t, Keys("epochs"), actor)
        assert client.apply(encode(WeightsMsg(50, "rpf", 2, state, origin=100)))
        assert not client.apply(encode(WeightsMsg(50, "rpf", 2, state, origin=100)))       # not newer
        assert client.apply(encode(WeightsMsg(3, "rpf", 2, state, origin=200)))            # a resumed learner
        assert not client.apply(encode(WeightsMsg(999, "rpf", 2, state, origin=100)))      # the old one again
        assert client.rejected_by_reason == {"superseded": 1} and actor.version == 3 and client.origin == 200
        assert client.apply(encode(WeightsMsg(4, "rpf", 2, state, origin=200)))
        client.close()
