"""Fuzzing the learner's subscribed keys: episode statistics (the real EpisodeLog behind
learner/episodes) and batches over Zenoh (the real BatchIterator's handler), 10,000 random
and mutated messages each with good ones interleaved: no crash, each bad one rejected and
counted, nothing of it written or queued, every good one taken."""
from __future__ import annotations

import csv

import msgpack
import numpy as np
import pytest

from rpf.common.config import load_config
from rpf.learner.episode_log import EpisodeLog
from rpf.replay.client import BatchIterator
from rpf.wire.batches import SampledBatch
from rpf.wire.messages import SCHEMA_VERSION, EpisodeStatsMsg, SampledBatchMsg, encode
from rpf.wire.transport import Transport, free_tcp_port

N_BAD = 10_000


def _broken(rng: np.random.Generator, good: bytes, fields: dict[str, list]) -> bytes:
    """Truncated, noise, or one field of a valid map set to a bad value."""
    kind = int(rng.integers(5))
    if kind == 0:
        return good[:int(rng.integers(1, len(good)))]
    if kind == 1:
        return rng.bytes(int(rng.integers(1, 200)))
    d = msgpack.unpackb(good, raw=False)
    if kind == 2:
        d["v"] = [0, 1, SCHEMA_VERSION + 1, 99][int(rng.integers(4))]
    elif kind == 3:
        d[f"extra{int(rng.integers(3))}"] = 1
    else:
        name = list(fields)[int(rng.integers(len(fields)))]
        bad = fields[name]
        d[name] = bad[int(rng.integers(len(bad)))]
    return msgpack.packb(d, use_bin_type=True)


def test_episode_statistics_fuzz(tmp_path):
    log = EpisodeLog(tmp_path / "episodes.csv")
    rng = np.random.default_rng(1)
    bad_values = {"ret": [float("nan"), float("inf"), "x", None], "length": [-1, 1.5, "3", -(2**63)],
                  "member": [-1, 5000, None], "cv_median": [-0.5, float("nan"), "a"],
                  "cv_above_safe": [1.5, -0.1, float("inf")], "collision": [2, "yes", None],
                  "actor_id": [-3, "a"], "weight_version": [-2, 0.5], "cv_nonfinite": [-1, []]}
    good_n = 0
    for i in range(N_BAD):
        good = encode(EpisodeStatsMsg(i % 4, i, 1000 + i, i % 10, 30.0 + i % 7, 100, False, False, 0, 2,
                                      0.05, 0.1, 0, i, 100 * i))
        if i % 50 == 0:
            log.on_message(good)
            good_n += 1
        log.on_message(_broken(rng, good, bad_values))
    log.close()
    with open(tmp_path / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert log.rejected == N_BAD and len(rows) == good_n == log.episodes
    assert all(r["seed"] == str(1000 + int(r["episode"])) for r in rows)


@pytest.mark.slow
def test_batches_over_zenoh_fuzz():
    cfg = load_config(None, [f"transport.replay_listen=tcp/127.0.0.1:{free_tcp_port()}", "agent.n_members=2",
                             "transport.namespace=bfuzz"])
    rng = np.random.default_rng(2)
    k, b = 2, 32
    batch = SampledBatch(obs=rng.uniform(-1, 1, (k, b, 128)).astype(np.float32), action=rng.integers(0, 10, (k, b)),
                         reward=rng.normal(size=(k, b)).astype(np.float32),
                         next_obs=rng.uniform(-1, 1, (k, b, 128)).astype(np.float32),
                         terminated=rng.random((k, b)) < 0.1, weight_version=np.zeros((k, b), np.int64),
                         index=np.arange(k * b).reshape(k, b), prior=np.zeros((k, b, 2, 10), np.float32))
    good = encode(SampledBatchMsg(batch, 1, 100, 1, 100, 9))
    template = msgpack.unpackb(good, raw=False)

    def arr(a):
        return [a.dtype.str, list(a.shape), a.tobytes()]
    nan_obs = batch.obs.copy()
    nan_obs[1, 3, 7] = np.nan
    bad_cols = {"obs": [arr(nan_obs), arr(batch.obs[:, :5]), arr(batch.obs.astype(np.float64)), arr(batch.obs * 3)],
                "action": [arr(np.full((k, b), 10)), arr(np.full((k, b), -1)), arr(batch.action[:1])],
                "prior": [arr(np.full((k, b, 2, 10), np.inf, np.float32)), arr(np.zeros((k, b, 2, 9), np.float32))],
                "index": [arr(batch.index.astype(np.int32))]}
    with Transport() as t:
        it = BatchIterator(t, cfg, shared_memory=False)
        taken = 0
        for i in range(N_BAD):
            if i % 50 == 0:
                it._on_batch(good)                                  # noqa: SLF001 - the subscriber's handler
                assert it.next(timeout=1.0) is not None
                taken += 1
            kind = int(rng.integers(3))
            if kind == 0:
                bad = _broken(rng, good, {"batch_seq": [-1, "a"], "inserts": [None, 1.5], "size": [-5]})
            else:
                d = dict(template, batch=dict(template["batch"]))
                name = list(bad_cols)[int(rng.integers(len(bad_cols)))]
                d["batch"][name] = bad_cols[name][int(rng.integers(len(bad_cols[name])))]
                bad = msgpack.packb(d, use_bin_type=True)
            it._on_batch(bad)                                       # noqa: SLF001
            assert it.next(timeout=0.0) is None                     # nothing of it queued
        assert it.rejected == N_BAD and taken == N_BAD // 50
        it.close()
