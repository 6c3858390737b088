"""Compiled (numba) kernels for the replay's per-update work: choosing each member's B slots
from the drawn candidates, and gathering those rows into a batch.

Why: at the paper's ratio (one K-member update per inserted transition) the service samples a
[K, B] batch per transition, and the readable numpy version (replay/buffer.py, kept as the
executable reference: `ReplayBuffer.sample_indices_reference`, `gather_reference`) is ~40
array operations per batch, each a fixed dispatch cost plus a temporary: a cumsum over every
candidate, boolean masks, seven `take`s and a fancy index of the prior.  Here each is one loop
that stops at the B-th kept candidate and copies each row once, straight into its destination
(a shared-memory slot, or a fresh array).  The random draws stay numpy's (the same Generator,
the same calls), so the kernels give bit-for-bit the reference's indices and batches
(tests/test_sample_kernels.py).

Compiled on first use and cached on disk by numba; `warm_up()` (called at the service's entry)
loads them eagerly.  Single-threaded, releasing the GIL.
"""
from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

JIT = dict(nopython=True, nogil=True, cache=True, boundscheck=False)
AHEAD = 6                  # rows prefetched ahead of the copy (measured: 4-8 alike on this VM)


@numba.jit(**JIT)
def first_hits(cand, mask, shifts, batch_size, out):    # pragma: no cover - compiled
    """cand int64 [F, M] candidate slots, shifts [F] the members' bits: out[f, :n_f] = the
    first B candidates of row f whose bit is set in mask; returns n_f [F] (< B: short)."""
    n = np.zeros(cand.shape[0], np.int64)
    for f in range(cand.shape[0]):
        bit = shifts[f]
        got = 0
        for j in range(cand.shape[1]):
            c = cand[f, j]
            if (mask[c] >> bit) & 1:
                out[f, got] = c
                got += 1
                if got == batch_size:
                    break
        n[f] = got
    return n


@intrinsic
def _prefetch(typingctx, arr, i):    # pragma: no cover - compiled
    """Hint the CPU to load the cache line of arr.flat-address-of(arr[i, 0, ...]) (llvm.prefetch:
    read, keep, data).  A hint only: it changes no value."""
    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        zero = context.get_constant(types.intp, 0)
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]] + [zero] * (aryty.ndim - 1))
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            "llvm.prefetch.p0i8")
        builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()
    return types.void(arr, i), codegen


@numba.jit(**JIT)
def _prefetch_slot(s, k, obs, next_obs, prior, action, reward, terminated, weight_version):    # pragma: no cover
    """Every cache line of slot s that the gather of member k reads."""
    for c in range(0, obs.shape[1], 16):                     # 16 float32: one 64-byte line
        _prefetch(obs[s:, c:], 0)
        _prefetch(next_obs[s:, c:], 0)
    if prior.shape[0] > 0:
        _prefetch(prior[s, k:], 0)
        _prefetch(prior[s, k:, 1:], 0)
    _prefetch(action, s)
    _prefetch(reward, s)
    _prefetch(terminated, s)
    _prefetch(weight_version, s)


@numba.jit(**JIT)
def gather_rows(idx, obs, next_obs, action, reward, terminated, weight_version, prior,
                o_obs, o_next, o_action, o_reward, o_term, o_wv, o_index, o_prior, k0):    # pragma: no cover - compiled
    """Rows idx [K, B] of the buffer's columns into the [K, B, ...] outputs; member k0 + k's own
    prior outputs prior[idx[k, b], k0 + k] into o_prior (prior with 0 rows: none; k0: a learner
    shard's first member).  The rows are random slots of a buffer far larger than the caches, so
    the time is memory latency: each row's lines are prefetched AHEAD rows before they are
    copied, so the loads overlap."""
    kk, bb = idx.shape
    n = kk * bb
    d = obs.shape[1]
    with_prior = prior.shape[0] > 0
    for t in range(min(AHEAD, n)):
        _prefetch_slot(idx[t // bb, t % bb], k0 + t // bb, obs, next_obs, prior, action, reward, terminated,
                       weight_version)
    for k in range(kk):
        for b in range(bb):
            t = k * bb + b + AHEAD
            if t < n:
                _prefetch_slot(idx[t // bb, t % bb], k0 + t // bb, obs, next_obs, prior, action, reward,
                               terminated, weight_version)
            s = idx[k, b]
            for j in range(d):
                o_obs[k, b, j] = obs[s, j]
            for j in range(d):
                o_next[k, b, j] = next_obs[s, j]
            if with_prior:
                for i in range(prior.shape[2]):
                    for a in range(prior.shape[3]):
                        o_prior[k, b, i, a] = prior[s, k0 + k, i, a]
            o_action[k, b] = action[s]
            o_reward[k, b] = reward[s]
            o_term[k, b] = terminated[s]
            o_wv[k, b] = weight_version[s]
            o_index[k, b] = s


def warm_up() -> None:
    """Compile or load every signature the service uses (each mask word size; the gather with and
    without prior outputs), so the first batch a learner waits for is not the compile."""
    from rpf.policy.spaces import N_ACTIONS, OBS_DIM
    from rpf.wire.batches import FIELD_DTYPES, PRIOR_DTYPE
    for dt in (np.uint8, np.uint16, np.uint32, np.uint64):
        mask = np.ones(4, dt)
        first_hits(np.zeros((1, 2), np.int64), mask, np.zeros(1, dt), 1, np.zeros((1, 1), np.int64))
    idx = np.zeros((1, 1), np.int64)
    col = {n: np.zeros((2, OBS_DIM) if n in ("obs", "next_obs") else 2, dt) for n, dt in FIELD_DTYPES.items()}
    col["action"] = np.zeros(2, np.uint8)
    out = {n: np.zeros((1, 1, OBS_DIM) if n in ("obs", "next_obs") else (1, 1), dt) for n, dt in FIELD_DTYPES.items()}
    for rows in (2, 0):                                     # with and without prior outputs
        gather_rows(idx, col["obs"], col["next_obs"], col["action"], col["reward"], col["terminated"],
                    col["weight_version"], np.zeros((rows, 1, 2, N_ACTIONS), PRIOR_DTYPE), out["obs"],
                    out["next_obs"], out["action"], out["reward"], out["terminated"], out["weight_version"],
                    np.zeros((1, 1), np.int64), np.zeros((1, 1, 2, N_ACTIONS), PRIOR_DTYPE), 0)
