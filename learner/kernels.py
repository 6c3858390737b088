"""Compiled (numba) kernels for the learner's fast path: everything of an update that is not a
dense matmul.

Why: in the update the matmuls are cheap (MKL runs layer 2 of the vehicle branch at ~140
GFLOP/s), but everything between them was a chain of torch ops, each a pass over MB-sized
tensors or a fixed ~5 us dispatch: the slot mask, the max-pool and its backward, layer 1
(K = 4 inputs: no matmul to speak of) and the Double-DQN loss (~30 tiny ops; its readable
torch definition is learner/losses.py).  Here each is one loop that skips absent vehicle
slots (a highway state holds ~13 of 25) and never materialises what it does not need.

Layout: the vehicle branch works on RAGGED rows: member k's present vehicles, state after
state, slot order kept, `starts[k, b]` .. `starts[k, b + 1]` being state b's rows; every
member's row array is padded with zero rows to a common R, so the dense layer-2 matmul
runs over [K, R, 32] (see learner/fast_pass.py).  Arrays are torch tensors' memory, shared
with numpy, never copied.  Tested against autograd (tests/test_fast_pass.py).

Compiled on first use and cached on disk by numba (per machine, ~5 s once); `fast_pass.warm_up()`
(called by process.init_learner_process) loads them eagerly.  Single-threaded, releasing the GIL.
"""
from __future__ import annotations

import numba
import numpy as np

from rpf.policy.spaces import EGO, MASK, N_ACTIONS, N_SLOTS, N_VEHICLE_FEATURES, VEHICLES

F = N_VEHICLE_FEATURES
V0, M0, N_EGO = VEHICLES.start, MASK.start, EGO.stop

JIT = dict(nopython=True, nogil=True, cache=True, boundscheck=False, error_model="numpy")
# fastmath (FMA contraction, max without NaN rules) lets the row loops vectorise; results
# stay deterministic (fixed compiled code) and within 1e-6 of autograd's.
JIT_FAST = dict(JIT, fastmath=True)


@numba.jit(**JIT)
def row_starts(obs, starts):    # pragma: no cover - compiled
    """obs [K, B, 128] -> starts [K, B + 1] (each state's first row); returns the largest
    member row count R.  A slot is present where its mask entry is non-zero."""
    r_max = 0
    for k in range(obs.shape[0]):
        r = 0
        for b in range(obs.shape[1]):
            starts[k, b] = r
            for v in range(N_SLOTS):
                if obs[k, b, M0 + v] != 0.0:
                    r += 1
        starts[k, obs.shape[1]] = r
        r_max = max(r_max, r)
    return r_max


@numba.jit(**JIT_FAST)
def layer1(obs, w1, b1, h1):    # pragma: no cover - compiled
    """h1 [K, R, 32] <- relu(x @ w1[k] + b1[k]) for every present slot x, ragged; rows past a
    member's count are zeroed (the matmuls that follow read them)."""
    hidden = h1.shape[2]
    for k in range(obs.shape[0]):
        r = 0
        for b in range(obs.shape[1]):
            for v in range(N_SLOTS):
                if obs[k, b, M0 + v] == 0.0:
                    continue
                base = V0 + v * F
                x0, x1, x2, x3 = obs[k, b, base], obs[k, b, base + 1], obs[k, b, base + 2], obs[k, b, base + 3]
                for j in range(hidden):
                    t = b1[k, 0, j] + x0 * w1[k, 0, j] + x1 * w1[k, 1, j] + x2 * w1[k, 2, j] + x3 * w1[k, 3, j]
                    h1[k, r, j] = t if t > 0.0 else 0.0
                r += 1
        for rr in range(r, h1.shape[1]):
            for j in range(hidden):
                h1[k, rr, j] = 0.0


@numba.jit(**JIT_FAST)
def pool(h2, b2, starts, obs, m2, z):    # pragma: no cover - compiled
    """m2[k, b] <- the channel maxima of state b's layer-2 rows of h2[k], which holds the layer-2
    products WITHOUT the bias (0 where a state has no vehicle); z[k, b] <- [relu(m2 + b2[k]),
    ego features of obs[k, b]].  Adding the bias after the max is exact (rounding is monotonic:
    fl(max h + b) = max fl(h + b)) and saves baddbmm's extra pass over h2; pool_backward finds
    the winning rows by comparing h2 with m2."""
    hidden = h2.shape[2]
    for k in range(obs.shape[0]):
        for b in range(obs.shape[1]):
            lo, hi = starts[k, b], starts[k, b + 1]
            if hi > lo:
                for j in range(hidden):
                    m2[k, b, j] = h2[k, lo, j]
                for r in range(lo + 1, hi):
                    for j in range(hidden):
                        if h2[k, r, j] > m2[k, b, j]:
                            m2[k, b, j] = h2[k, r, j]
                for j in range(hidden):
                    t = m2[k, b, j] + b2[k, 0, j]
                    z[k, b, j] = t if t > 0.0 else 0.0
            else:
                for j in range(hidden):
                    m2[k, b, j] = 0.0
                    z[k, b, j] = 0.0
            for e in range(N_EGO):
                z[k, b, hidden + e] = obs[k, b, e]


@numba.jit(**JIT_FAST)
def bias_relu(h, bias, relu):    # pragma: no cover - compiled
    """h [K, n, H] += bias [K, 1, H], then ReLU in place when `relu` (a head layer after its
    bmm: one call instead of baddbmm's bias pass plus relu_)."""
    for k in range(h.shape[0]):
        for b in range(h.shape[1]):
            for j in range(h.shape[2]):
                t = h[k, b, j] + bias[k, 0, j]
                h[k, b, j] = t if (t > 0.0 or not relu) else 0.0


@numba.jit(**JIT_FAST)
def bias_grad(g, g_b):    # pragma: no cover - compiled
    """g_b [K, 1, H] <- the sum over rows of g [K, n, H] (a layer's bias gradient)."""
    for k in range(g.shape[0]):
        for j in range(g.shape[2]):
            g_b[k, 0, j] = 0.0
        for b in range(g.shape[1]):
            for j in range(g.shape[2]):
                g_b[k, 0, j] += g[k, b, j]


@numba.jit(**JIT_FAST)
def relu_backward(g, h, first, g_b):    # pragma: no cover - compiled
    """g [K, m, H] <- g * ReLU'(h[:, first:]) in place (h [K, first + m, H] the layer's ReLU
    output, whole: a C-contiguous array keeps this loop vectorised; ReLU' = 1 where h > 0),
    and g_b [K, 1, H] <- its sum over rows: the bias gradient of the layer that made h."""
    for k in range(g.shape[0]):
        for j in range(g.shape[2]):
            g_b[k, 0, j] = 0.0
        for b in range(g.shape[1]):
            for j in range(g.shape[2]):
                t = g[k, b, j] if h[k, first + b, j] > 0.0 else np.float32(0.0)
                g[k, b, j] = t
                g_b[k, 0, j] += t


@numba.jit(**JIT_FAST)
def pool_backward(obs, h1, h2, m2, starts, z, first, g_z, g_b2, d2c, h1c, xc):    # pragma: no cover - compiled
    """The max-pool's backward for states first.. of each member, g_z [K, n - first, 32] =
    dLoss/d pooled, as autograd's amax: a channel's gradient goes to the rows equal to its
    max (`pool`'s m2, bias-free like h2), split evenly between ties, and nowhere where the
    pooled value z is 0 (ReLU' = 0).

    Only rows that won some channel have a gradient (~40% of them): those are COMPACTED,
    per member, into d2c [K, Rh, 32] (dLoss/d layer-2 pre-activation), h1c (their layer-1
    output) and xc [K, Rh, 4] (their slot features), zero rows padding every member to the
    returned Rh.  g_b2 [K, 1, 32] <- the bias gradient (the sum of d2's rows)."""
    hidden = h2.shape[2]
    cnt = np.empty(hidden, np.float32)
    share = np.empty(hidden, np.float32)
    d = np.empty(hidden, np.float32)
    n_hit = np.zeros(obs.shape[0], np.int64)
    g_b2[:] = 0.0
    for k in range(obs.shape[0]):
        c = 0
        for b in range(first, obs.shape[1]):
            gb = b - first
            lo, hi = starts[k, b], starts[k, b + 1]
            for j in range(hidden):
                cnt[j] = 0.0
            for r in range(lo, hi):
                for j in range(hidden):
                    cnt[j] += np.float32(1.0) if h2[k, r, j] == m2[k, b, j] else np.float32(0.0)
            for j in range(hidden):
                live = z[k, b, j] > 0.0 and cnt[j] > 0.0
                share[j] = g_z[k, gb, j] / cnt[j] if live else np.float32(0.0)
                g_b2[k, 0, j] += g_z[k, gb, j] if live else np.float32(0.0)
            r = lo
            for v in range(N_SLOTS):
                if obs[k, b, M0 + v] == 0.0:
                    continue
                won = False
                for j in range(hidden):
                    d[j] = share[j] if h2[k, r, j] == m2[k, b, j] else np.float32(0.0)
                    won |= d[j] != 0.0
                if won:
                    for j in range(hidden):
                        d2c[k, c, j] = d[j]
                        h1c[k, c, j] = h1[k, r, j]
                    for f in range(F):
                        xc[k, c, f] = obs[k, b, V0 + v * F + f]
                    c += 1
                r += 1
        n_hit[k] = c
    r_hit = max(1, n_hit.max())
    for k in range(obs.shape[0]):
        for c in range(n_hit[k], r_hit):
            for j in range(hidden):
                d2c[k, c, j] = 0.0
                h1c[k, c, j] = 0.0
            for f in range(F):
                xc[k, c, f] = 0.0
    return r_hit


@numba.jit(**JIT_FAST)
def layer1_backward(xc, h1c, dh1c, r_hit, g_w1, g_b1):    # pragma: no cover - compiled
    """g_w1 [K, 4, 32], g_b1 [K, 1, 32] <- layer 1's weight gradients from dh1c [K, r_hit, 32] =
    dLoss/dh1 on `pool_backward`'s first r_hit compacted rows (xc their inputs, h1c their
    outputs, both [K, >= r_hit, .]); ReLU' = 1 where h1 > 0; zero padding rows add nothing."""
    hidden = h1c.shape[2]
    g_w1[:] = 0.0
    g_b1[:] = 0.0
    for k in range(xc.shape[0]):
        for c in range(r_hit):
            x0, x1, x2, x3 = xc[k, c, 0], xc[k, c, 1], xc[k, c, 2], xc[k, c, 3]
            for i in range(hidden):
                d = dh1c[k, c, i] if h1c[k, c, i] > 0.0 else np.float32(0.0)
                g_b1[k, 0, i] += d
                g_w1[k, 0, i] += x0 * d
                g_w1[k, 1, i] += x1 * d
                g_w1[k, 2, i] += x2 * d
                g_w1[k, 3, i] += x3 * d


@numba.jit(**JIT)
def _dueling(o, k, b, a):    # pragma: no cover - compiled
    """Q(s, a) = V + A_a - mean A of head output row o[k, b] (11 = V, A_0..A_9)."""
    mean = np.float32(0.0)
    for j in range(N_ACTIONS):
        mean += o[k, b, 1 + j]
    return o[k, b, 0] + o[k, b, 1 + a] - mean / np.float32(N_ACTIONS)


@numba.jit(**JIT)
def double_dqn_loss(o_target_next, o_online, p_next, p_s, beta, action, reward, terminated, legal_next,
                    gamma, delta, g_o, loss, q_mean, y):    # pragma: no cover - compiled
    """The per-member Double-DQN Huber loss and its gradient, per member k on its own B rows
(the executable definition, in plain torch: learner/losses.py's double_dqn_loss; called
through losses.double_dqn_loss_and_grad, which names these arguments):

        a* = argmax_a [f_k(s', a) + beta p_k(s', a)]      (first maximum, as torch.argmax; over the
                                                          actions legal in s', legal_next [K, B, 10])
        y  = r + gamma (1 - terminated) [f_k^-(s', a*) + beta p_k(s', a*)]
        loss_k = mean_b Huber_delta(f_k(s, a) + beta p_k(s, a) - y)

    o_target_next [K, B, 11], o_online [K, 2B, 11]: the head outputs of target on s' and of
    online on s' (rows :B) then s (rows B:); p_next / p_s [K, B, 10] the prior's Q (ignored
    when beta == 0).  Scalars as float32.  Writes g_o [K, B, 11] =
    dLoss/d(online head output on s) through the dueling head (dV = g, dA_j = g (1[j=a] - 1/10)),
    loss [K], q_mean [K] (mean Q(s, a)), y [K, B].  Returns -1, writing nothing, if an
    action is outside 0..9 (the arrays are indexed unchecked), else 0."""
    k_n, b_n = action.shape
    for k in range(k_n):
        for b in range(b_n):
            if action[k, b] < 0 or action[k, b] >= N_ACTIONS:
                return -1
    for k in range(k_n):
        loss[k] = 0.0
        q_mean[k] = 0.0
        for b in range(b_n):
            best, a_star, found = np.float32(-np.inf), 0, False
            for a in range(N_ACTIONS):
                if not legal_next[k, b, a]:
                    continue
                q = _dueling(o_online, k, b, a)
                if beta != 0.0:
                    q += beta * p_next[k, b, a]
                if q > best or not found:
                    best, a_star, found = q, a, True
            q_next = _dueling(o_target_next, k, b, a_star)
            if beta != 0.0:
                q_next += beta * p_next[k, b, a_star]
            yb = reward[k, b] + (np.float32(0.0) if terminated[k, b] else gamma * q_next)
            act = action[k, b]
            q_sa = _dueling(o_online, k, b_n + b, act)
            if beta != 0.0:
                q_sa += beta * p_s[k, b, act]
            err = q_sa - yb
            if abs(err) <= delta:
                loss[k] += 0.5 * err * err
            else:
                loss[k] += delta * (abs(err) - 0.5 * delta)
            g = min(max(err, -delta), delta) / b_n
            g_o[k, b, 0] = g
            for j in range(N_ACTIONS):
                g_o[k, b, 1 + j] = g * (np.float32(1.0) if j == act else np.float32(0.0)) - g / np.float32(N_ACTIONS)
            y[k, b] = yb
            q_mean[k] += q_sa
        loss[k] /= b_n
        q_mean[k] /= b_n
    return 0


def warm_up() -> None:
    """Load (or compile) the loss kernel with the argument types the learner uses (the pass
    kernels are warmed by fast_pass.warm_up, which calls this)."""
    k, b, f32 = 1, 1, np.float32
    o = np.zeros((k, b, 1 + N_ACTIONS), f32)
    p = np.zeros((k, b, N_ACTIONS), f32)
    double_dqn_loss(o, np.zeros((k, 2 * b, 1 + N_ACTIONS), f32), p, p, f32(1.0), np.zeros((k, b), np.int64),
                    np.zeros((k, b), f32), np.zeros((k, b), np.bool_), np.ones((k, b, N_ACTIONS), np.bool_),
                    f32(0.99), f32(10.0), o.copy(),
                    np.zeros(k, f32), np.zeros(k, f32), np.zeros((k, b), f32))
