"""Compiled (numba) kernels of the prior cache (learner/prior_cache.py): hashing states, the
cached values' gather, and a per-state forward for the misses.

Why compiled: as numpy, a [K, B] lookup was a dozen fancy-indexing passes (~0.2 ms), and a
miss went through a small torch pass (~80 us of op dispatch for two states).  Same
conventions as learner/kernels.py (cached on disk, single-threaded, GIL released).
"""
from __future__ import annotations

import numba
import numpy as np

from rpf.common.spaces import N_ACTIONS, N_SLOTS, OBS_DIM
from rpf.learner.kernels import JIT, JIT_FAST, M0, N_EGO, V0, F


@numba.jit(**JIT)
def state_hashes(obs, next_obs, mult, out):    # pragma: no cover - compiled
    """out [K, B, 2] <- a 64-bit hash of s and of s': sum_d bits(x_d) * mult[d] (mod 2^64), over
    the raw float32 bits, mult random odd.  Any change of a state changes its hash except with
    probability ~2^-64; integer sums are exact, so no order question arises."""
    bits, next_bits = obs.view(np.uint32), next_obs.view(np.uint32)
    for k in range(obs.shape[0]):
        for b in range(obs.shape[1]):
            h_s, h_n = np.uint64(0), np.uint64(0)
            for d in range(OBS_DIM):
                h_s += np.uint64(bits[k, b, d]) * mult[d]
                h_n += np.uint64(next_bits[k, b, d]) * mult[d]
            out[k, b, 0], out[k, b, 1] = h_s, h_n


@numba.jit(**JIT)
def cache_gather(index, keys, filled, hashes, values, p_s, p_next, miss):    # pragma: no cover - compiled
    """p_s / p_next [K, B, 10] <- values[index[k, b], k] where that slot is filled and its keys
    equal the transition's hashes (a hit); else miss[k, b] = True.  Returns the number of misses."""
    n_miss = 0
    for k in range(index.shape[0]):
        for b in range(index.shape[1]):
            slot = index[k, b]
            hit = filled[slot] and keys[slot, 0] == hashes[k, b, 0] and keys[slot, 1] == hashes[k, b, 1]
            miss[k, b] = not hit
            if hit:
                for a in range(N_ACTIONS):
                    p_s[k, b, a] = values[slot, k, 0, a]
                    p_next[k, b, a] = values[slot, k, 1, a]
            else:
                n_miss += 1
    return n_miss


@numba.jit(**JIT_FAST)
def _dense_relu(x, w, bias, out, relu):    # pragma: no cover - compiled
    """out <- x @ w + bias (1-d x, [in, out] w), ReLU'd if relu."""
    for j in range(out.shape[0]):
        out[j] = bias[j]
    for i in range(x.shape[0]):
        xi = x[i]
        for j in range(out.shape[0]):
            out[j] += xi * w[i, j]
    if relu:
        for j in range(out.shape[0]):
            out[j] = max(out[j], np.float32(0.0))


@numba.jit(**JIT_FAST)
def member_forward(states, w1, b1, w2, b2, w3, b3, w4, b4, w5, b5, out):    # pragma: no cover - compiled
    """out [n, K, 11] <- head outputs of every member k on every state [n, 128], one state and
    member at a time: a state's result never depends on the other states (the prior cache
    relies on it).  Weights as network.views (biases [K, 1, out])."""
    hv, hidden = w2.shape[2], w4.shape[1]
    h1, h2 = np.empty(hv, np.float32), np.empty(hv, np.float32)
    z = np.empty(hv + N_EGO, np.float32)
    h3, h4 = np.empty(hidden, np.float32), np.empty(hidden, np.float32)
    x = np.empty(F, np.float32)
    for n in range(states.shape[0]):
        for k in range(w1.shape[0]):
            z[:] = 0.0
            for v in range(N_SLOTS):
                if states[n, M0 + v] == 0.0:
                    continue
                for f in range(F):
                    x[f] = states[n, V0 + v * F + f]
                _dense_relu(x, w1[k], b1[k, 0], h1, True)
                _dense_relu(h1, w2[k], b2[k, 0], h2, True)
                for j in range(hv):
                    z[j] = max(z[j], h2[j])
            for e in range(N_EGO):
                z[hv + e] = states[n, e]
            _dense_relu(z, w3[k], b3[k, 0], h3, True)
            _dense_relu(h3, w4[k], b4[k, 0], h4, True)
            _dense_relu(h4, w5[k], b5[k, 0], out[n, k], False)


def warm_up() -> None:
    """Load (or compile) these kernels with the prior cache's argument types."""
    k, b, f32 = 1, 1, np.float32
    obs = np.zeros((k, b, OBS_DIM), f32)
    hashes = np.zeros((k, b, 2), np.uint64)
    p = np.zeros((k, b, N_ACTIONS), f32)
    state_hashes(obs, obs, np.ones(OBS_DIM, np.uint64), hashes)
    cache_gather(np.zeros((k, b), np.int64), np.zeros((1, 2), np.uint64), np.zeros(1, np.bool_), hashes,
                 np.zeros((1, k, 2, N_ACTIONS), f32), p, p.copy(), np.zeros((k, b), np.bool_))
    hv, hidden = 32, 64
    shapes = ((F, hv), (1, hv), (hv, hv), (1, hv), (hv + N_EGO, hidden), (1, hidden), (hidden, hidden),
              (1, hidden), (hidden, 1 + N_ACTIONS), (1, 1 + N_ACTIONS))
    member_forward(np.zeros((1, OBS_DIM), f32), *(np.zeros((k, *s), f32) for s in shapes),
                   np.zeros((1, k, 1 + N_ACTIONS), f32))
