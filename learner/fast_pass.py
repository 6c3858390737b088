"""The learner's fast path through the SPEC §3 network: K stacked members on their own states,
forward and (for the trained block) backward, without autograd.

Why: an update runs the network on three state blocks (target on s', online on s' and on s)
and back-propagates through one.  Done as torch ops over all 25 vehicle slots, most of its
time went to absent slots and to elementwise passes over MB-sized tensors.  Here the
vehicle branch runs on RAGGED rows, only the present vehicles (learner/kernels.py), so
layer 2, the one real matmul of the vehicle branch, is a [K, R, 32] x [K, 32, 32] bmm over
R ~ 13 x B rows instead of 25 x B; the head is three bmm over [K, B, ...].  Biases are added
by the kernels that follow (layer 2's after the max-pool): baddbmm's own bias pass cost a
third of layer 2's matmul.  The weights are read straight from the name-major flat tensors'
views (network.views): nothing is copied per update.  Tested against autograd on network.forward_members
(tests/test_fast_pass.py).

A `Weights` holds one stacked network's views as the pass uses them: torch, numpy and the
transposes the backward multiplies by, made once (each `.numpy()`, `.view` or `.transpose`
costs 2-5 us here, and an update made ~60 of them).  The views stay valid: the learner
updates its weights in place.

A `MemberPass` owns the buffers of one pass (reused every update: fresh MB-sized tensors
cost page faults), so the activations of its last `forward` stay valid for `backward` until
its next `forward`.  The learner runs two: target on s', and online on [s' | s] (one pass,
fewer and larger ops), back-propagating from the s half only (`backward(first=B)`).

A slot is present where its mask entry is non-zero (observations hold exactly 0 or 1 there;
the reference multiplies by the mask, which agrees on those values).
"""
from __future__ import annotations

import numpy as np
import torch

from rpf.learner import adam_step, kernels
from rpf.learner import network as net
from rpf.policy import spaces
from rpf.policy.spaces import N_SLOTS, N_VEHICLE_FEATURES, OBS_DIM

HV = spaces.HIDDEN_VEHICLE
_warmed_up = False


class Weights:
    """One stacked network's name -> [K, ...] views (network.views) as torch tensors (`t`),
    numpy arrays of the same memory (`np`) and the backward's transposed weights (`tr`)."""

    def __init__(self, views: dict[str, torch.Tensor]):
        self.t = views
        self.np = {name: v.numpy() for name, v in views.items()}
        self.tr = {name: views[name].transpose(1, 2) for name in ("w2", "w4", "w5")}
        self.tr["w3z"] = views["w3"][:, :HV].transpose(1, 2)      # w3's rows for the pooled part


def _weights(p: Weights | dict[str, torch.Tensor]) -> Weights:
    return p if isinstance(p, Weights) else Weights(p)


class _Rows:
    """A flat float32 buffer seen as [K, r, H] for the r of each call, in torch and numpy;
    the views are kept per r (at most rows + 1 of them, a few hundred bytes each)."""

    def __init__(self, k: int, rows: int, h: int):
        self.k, self.h = k, h
        self.t = torch.empty(k * rows * h)
        self.np = self.t.numpy()
        self._views: dict[int, tuple[torch.Tensor, np.ndarray]] = {}

    def __call__(self, r: int) -> tuple[torch.Tensor, np.ndarray]:
        v = self._views.get(r)
        if v is None:
            n = self.k * r * self.h
            v = self._views[r] = self.t[:n].view(self.k, r, self.h), self.np[:n].reshape(self.k, r, self.h)
        return v


class MemberPass:
    """One stacked network's pass over states [K, n, 128] (member k on its own n states)."""

    def __init__(self, k: int, n: int):
        self.k, self.n = k, n
        rows = n * N_SLOTS
        self._h1, self._h2, self._dh1 = _Rows(k, rows, HV), _Rows(k, rows, HV), _Rows(k, rows, HV)
        self._d2, self._h1c = torch.empty(k, rows, HV), torch.empty(k, rows, HV)
        self._xc = np.empty((k, rows, N_VEHICLE_FEATURES), np.float32)
        self.starts = np.empty((k, n + 1), np.int64)
        self.z = torch.empty(k, n, HV + spaces.N_EGO_FEATURES)
        self.m2 = torch.empty(k, n, HV)          # layer 2's bias-free channel maxima (kernels.pool)
        self.h3, self.h4 = torch.empty(k, n, spaces.HIDDEN), torch.empty(k, n, spaces.HIDDEN)
        self.o = torch.empty(k, n, spaces.N_HEAD)
        self._np = {name: getattr(self, name).numpy() for name in ("z", "m2", "h3", "h4", "o")}
        self._np.update(d2=self._d2.numpy(), h1c=self._h1c.numpy())
        self._g_z, self._g_h = _Rows(k, n, HV), {i: _Rows(k, n, spaces.HIDDEN) for i in (4, 5)}
        self._inputs_t: dict[int, dict[int, torch.Tensor]] = {}
        self._saved: tuple | None = None

    def forward(self, p: Weights | dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
        """Head outputs [K, n, 11] = (V, A_0..A_9) of the members `p` (a Weights, or
        network.views) on obs; a view of this pass's buffer, overwritten by its next forward."""
        if obs.shape != (self.k, self.n, OBS_DIM) or obs.dtype != torch.float32:
            raise ValueError(f"obs {obs.dtype} {tuple(obs.shape)} does not fit a pass of "
                             f"[{self.k}, {self.n}, {OBS_DIM}] float32")
        w, b = _weights(p), self._np
        x = obs.contiguous().numpy()
        r = max(kernels.row_starts(x, self.starts), 1)
        h1, h1_np = self._h1(r)
        kernels.layer1(x, w.np["w1"], w.np["b1"], h1_np)
        # Layer 2 without its bias (the pool adds it after the max): bmm, not baddbmm, whose
        # bias pass cost a third of the matmul.  Likewise the head: bmm, then bias (+ ReLU).
        h2, h2_np = self._h2(r)
        torch.bmm(h1, w.t["w2"], out=h2)
        kernels.pool(h2_np, w.np["b2"], self.starts, x, b["m2"], b["z"])
        for i, inp, out in ((3, self.z, "h3"), (4, self.h3, "h4"), (5, self.h4, "o")):
            torch.bmm(inp, w.t[f"w{i}"], out=getattr(self, out))
            kernels.bias_relu(b[out], w.np[f"b{i}"], i != 5)
        self._saved = (x, h1_np, h2_np)
        return self.o

    def backward(self, p: Weights | dict[str, torch.Tensor], g_o: torch.Tensor,
                 grads: Weights | dict[str, torch.Tensor], first: int = 0) -> None:
        """Given g_o [K, n - first, 11] = dLoss/d(last forward's head outputs on states first..),
        WRITE the weight gradients of the members `p` into `grads` (network.views shapes, e.g.
        of Adam's flat .grad); states before `first` get no gradient (the learner's online
        pass runs s' and s together and trains on s only).  ReLU' = 1 where h > 0."""
        if self._saved is None:
            raise RuntimeError("backward before forward")
        m = self.n - first
        if g_o.shape != (self.k, m, spaces.N_HEAD):
            raise ValueError(f"g_o shape {tuple(g_o.shape)}, expected {(self.k, m, spaces.N_HEAD)}")
        w, gr = _weights(p), _weights(grads)
        x, h1, h2 = self._saved
        g = g_o.contiguous()
        kernels.bias_grad(g.numpy(), gr.np["b5"])
        inputs_t = self._inputs_t.get(first)
        if inputs_t is None:     # layer i's input on states first.., transposed (views, kept per first)
            inputs_t = self._inputs_t[first] = {i: getattr(self, name)[:, first:].transpose(1, 2)
                                                for i, name in ((5, "h4"), (4, "h3"), (3, "z"))}
        for i, name in ((5, "h4"), (4, "h3"), (3, "z")):              # layer i's input
            torch.bmm(inputs_t[i], g, out=gr.t[f"w{i}"])
            if i == 3:                                                # dLoss / d pooled
                g_z, g_np = self._g_z(m)
                torch.bmm(g, w.tr["w3z"], out=g_z)
            else:       # dLoss / d(layer i-1's output), masked by its ReLU; its bias gradient
                g_in, g_in_np = self._g_h[i](m)
                torch.bmm(g, w.tr[f"w{i}"], out=g_in)
                kernels.relu_backward(g_in_np, self._np[name], first, gr.np[f"b{i - 1}"])
                g = g_in
        # The pool's backward compacts the rows that won a channel (they alone have a gradient).
        # Buffers sized for every row; member k's compact rows start at k * n * 25.
        r = kernels.pool_backward(x, h1, h2, self._np["m2"], self.starts, self._np["z"], first, g_np,
                                  gr.np["b2"], self._np["d2"], self._np["h1c"], self._xc)
        d2c, h1c = self._d2[:, :r], self._h1c[:, :r]
        torch.bmm(h1c.transpose(1, 2), d2c, out=gr.t["w2"])
        dh1c, dh1c_np = self._dh1(r)
        torch.bmm(d2c, w.tr["w2"], out=dh1c)
        kernels.layer1_backward(self._xc, self._np["h1c"], dh1c_np, r, gr.np["w1"], gr.np["b1"])


def self_check() -> None:
    """One tiny forward and backward: loads (or compiles) every kernel they use."""
    k, n = 1, 2
    flat = net.init_flat(k, torch.Generator().manual_seed(0))
    obs = torch.zeros(k, n, OBS_DIM)
    obs[0, 0, spaces.MASK.start] = 1.0
    mp = MemberPass(k, n)
    for first in (0, 1):        # all states, and the learner's s half
        o = mp.forward(net.views(flat, k), obs)
        mp.backward(net.views(flat, k), torch.ones_like(o[:, first:]), net.views(torch.empty_like(flat), k), first)


def warm_up() -> None:
    """Load (or compile) every learner kernel now, with the argument types the learner uses,
    so the first update is not the one that pays (~5 s once per machine, then from numba's
    disk cache).  Once per process: process.init_learner_process calls it at the entry."""
    global _warmed_up
    if not _warmed_up:
        self_check()
        kernels.warm_up()
        adam_step.warm_up()
        _warmed_up = True
