"""The learner's fast path through the SPEC §3 network: K stacked members on their own states,
forward and (for the trained block) backward, without autograd.

Why: an update runs the network on three state blocks (target on s', online on s' and on s)
and back-propagates through one.  Done as torch ops over all 25 vehicle slots, most of its
time went to absent slots and to elementwise passes over MB-sized tensors.  Here the
vehicle branch runs on RAGGED rows, only the present vehicles (learner/kernels.py), so
layer 2, the one real matmul of the vehicle branch, is a [K, R, 32] x [K, 32, 32] baddbmm
over R ~ 13 x B rows instead of 25 x B; the head is three baddbmm over [K, B, ...].  The
weights are read straight from the name-major flat tensors' views (network.views): nothing
is copied per update.  Tested against autograd on network.forward_members
(tests/test_fast_pass.py).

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

from rpf.common.spaces import N_SLOTS, N_VEHICLE_FEATURES, OBS_DIM
from rpf.learner import adam_step, kernels
from rpf.learner import network as net

HV = net.HIDDEN_VEHICLE
_warmed_up = False


class MemberPass:
    """One stacked network's pass over states [K, n, 128] (member k on its own n states)."""

    def __init__(self, k: int, n: int):
        self.k, self.n = k, n
        rows = k * n * N_SLOTS * HV
        self._h1, self._h2, self._d2, self._h1c, self._dh1 = (torch.empty(rows) for _ in range(5))
        self._xc = np.empty(k * n * N_SLOTS * N_VEHICLE_FEATURES, np.float32)
        self.starts = np.empty((k, n + 1), np.int64)
        self.z = torch.empty(k, n, HV + net.N_EGO_FEATURES)
        self.h3, self.h4 = torch.empty(k, n, net.HIDDEN), torch.empty(k, n, net.HIDDEN)
        self.o = torch.empty(k, n, net.N_HEAD)
        self._g_z = torch.empty(k * n * HV)
        self._saved: tuple | None = None

    def _rows(self, flat: torch.Tensor, r: int) -> torch.Tensor:
        return flat[:self.k * r * HV].view(self.k, r, HV)

    def forward(self, p: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
        """Head outputs [K, n, 11] = (V, A_0..A_9) of the members `p` (network.views) on obs;
        a view of this pass's buffer, overwritten by its next forward."""
        if obs.shape != (self.k, self.n, OBS_DIM) or obs.dtype != torch.float32:
            raise ValueError(f"obs {obs.dtype} {tuple(obs.shape)} does not fit a pass of "
                             f"[{self.k}, {self.n}, {OBS_DIM}] float32")
        x = obs.contiguous().numpy()
        r = max(kernels.row_starts(x, self.starts), 1)
        h1 = self._rows(self._h1, r)
        kernels.layer1(x, p["w1"].numpy(), p["b1"].numpy(), h1.numpy())
        h2 = torch.baddbmm(p["b2"], h1, p["w2"], out=self._rows(self._h2, r))   # layer-2 pre-activations
        kernels.pool(h2.numpy(), self.starts, x, self.z.numpy())
        h3 = torch.baddbmm(p["b3"], self.z, p["w3"], out=self.h3).relu_()
        h4 = torch.baddbmm(p["b4"], h3, p["w4"], out=self.h4).relu_()
        self._saved = (x, h1, h2)
        return torch.baddbmm(p["b5"], h4, p["w5"], out=self.o)

    def backward(self, p: dict[str, torch.Tensor], g_o: torch.Tensor, grads: dict[str, torch.Tensor],
                 first: int = 0) -> None:
        """Given g_o [K, n - first, 11] = dLoss/d(last forward's head outputs on states first..),
        WRITE the weight gradients of the members `p` into `grads` (network.views shapes, e.g.
        of Adam's flat .grad); states before `first` get no gradient (the learner's online
        pass runs s' and s together and trains on s only).  ReLU' = sign(h) as h >= 0."""
        if self._saved is None:
            raise RuntimeError("backward before forward")
        if g_o.shape != (self.k, self.n - first, net.N_HEAD):
            raise ValueError(f"g_o shape {tuple(g_o.shape)}, expected {(self.k, self.n - first, net.N_HEAD)}")
        x, h1, h2 = self._saved
        g = g_o
        for i, inp in ((5, self.h4[:, first:]), (4, self.h3[:, first:]), (3, self.z[:, first:])):
            torch.bmm(inp.transpose(1, 2), g, out=grads[f"w{i}"])
            torch.sum(g, dim=1, keepdim=True, out=grads[f"b{i}"])
            if i == 3:
                g_z = self._g_z[:self.k * (self.n - first) * HV].view(self.k, self.n - first, HV)
                g = torch.bmm(g, p["w3"][:, :HV].transpose(1, 2), out=g_z)                 # dLoss / d pooled
            else:
                g = torch.bmm(g, p[f"w{i}"].transpose(1, 2)).mul_(torch.sign(inp))
        # The pool's backward compacts the rows that won a channel (they alone have a gradient).
        # Buffers sized for every row; member k's compact rows start at k * n * 25.
        rows = self.n * N_SLOTS
        d2c, h1c = self._d2.view(self.k, rows, HV), self._h1c.view(self.k, rows, HV)
        xc = self._xc.reshape(self.k, rows, N_VEHICLE_FEATURES)
        r = kernels.pool_backward(x, h1.numpy(), h2.numpy(), self.starts, self.z.numpy(), first, g.numpy(),
                                  grads["b2"].numpy(), d2c.numpy(), h1c.numpy(), xc)
        torch.bmm(h1c[:, :r].transpose(1, 2), d2c[:, :r], out=grads["w2"])
        dh1c = torch.bmm(d2c[:, :r], p["w2"].transpose(1, 2), out=self._rows(self._dh1, r))
        kernels.layer1_backward(xc, h1c.numpy(), dh1c.numpy(), r, grads["w1"].numpy(), grads["b1"].numpy())


def self_check() -> None:
    """One tiny forward and backward: loads (or compiles) every kernel they use."""
    k, n = 1, 2
    flat = net.init_flat(k, torch.Generator().manual_seed(0))
    obs = torch.zeros(k, n, OBS_DIM)
    obs[0, 0, net.MASK.start] = 1.0
    mp = MemberPass(k, n)
    o = mp.forward(net.views(flat, k), obs)
    mp.backward(net.views(flat, k), torch.ones_like(o), net.views(torch.empty_like(flat), k))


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
