"""The batches bench/bench_learner.py and bench/bench_member_split.py update on: not a bench (no main).

Synthetic [K, B] batches shaped like the highway's states (SPEC §2's observation), and the same
batches with the prior outputs a run's actors compute.  Both benches import it as a sibling module
(bench/ is sys.path[0] when a bench runs as a script, and spawn passes sys.path on); neither bench
imports the other.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from rpf.learner import network as net
from rpf.learner.agent import EnsembleAgent
from rpf.policy import spaces
from rpf.wire.batches import SampledBatch


def realistic_obs(rng: np.random.Generator, n: int) -> np.ndarray:
    """States shaped like the highway's: lane centres, speeds 15-25 m/s, 3-25 vehicles filled
    nearest first, relative lanes in steps of 0.5, few lane changes."""
    o = np.zeros((n, spaces.OBS_DIM), np.float32)
    o[:, 0] = rng.choice([-1.0, 0.0, 1.0], n)
    o[:, 1] = rng.uniform(0.2, 1.0, n)
    n_veh = rng.integers(3, 26, n)
    x = rng.uniform(-1, 1, (n, 25))
    x = np.take_along_axis(x, np.argsort(np.abs(x), axis=1), axis=1)
    veh = np.stack([x, rng.choice([-1, -0.5, 0, 0.5, 1], (n, 25)), rng.uniform(-0.5, 1, (n, 25)),
                    rng.choice([0, 0, 0, 0, 1, -1], (n, 25))], axis=-1)
    present = np.arange(25)[None] < n_veh[:, None]
    o[:, spaces.VEHICLES] = (veh * present[..., None]).reshape(n, spaces.N_SLOTS * spaces.N_VEHICLE_FEATURES)
    o[:, spaces.MASK] = present
    return o


def make_batches(rng: np.random.Generator, k: int, b: int, n: int) -> list[SampledBatch]:
    out = []
    for _ in range(n):
        obs, nxt = realistic_obs(rng, k * b).reshape(k, b, -1), realistic_obs(rng, k * b).reshape(k, b, -1)
        out.append(SampledBatch(obs=obs, action=rng.integers(0, 10, (k, b)),
                                reward=rng.uniform(0, 1, (k, b)).astype(np.float32),
                                next_obs=nxt, terminated=rng.random((k, b)) < 0.02,
                                weight_version=np.zeros((k, b), np.int64), index=np.zeros((k, b), np.int64)))
    return out


def with_prior(agent: EnsembleAgent, batches: list[SampledBatch]) -> list[SampledBatch]:
    """The batches with the prior outputs a run's batches carry (the actors computed them)."""
    out = []
    for b in batches:
        with torch.no_grad():
            p = [net.forward_members(agent.prior_params(), torch.from_numpy(x)) for x in (b.obs, b.next_obs)]
        out.append(dataclasses.replace(b, prior=np.ascontiguousarray(torch.stack(p, dim=2).numpy())))
    return out
