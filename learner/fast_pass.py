"""The learner's fast path through the SPEC §3 network: K stacked members on their own states,
forward and (for the trained block) backward, without autograd.

Why: an update runs the network on three state blocks (target on s', online on s', online
on s) and back-propagates through one.  Done as torch ops over all 25 vehicle slots, most of
its time went to absent slots and to elementwise passes over MB-sized tensors.  Here the
vehicle branch runs on RAGGED rows, only the present vehicles (learner/kernels.py), so
layer 2, the one real matmul of the vehicle branch, is a [K, R, 32] x [K, 32, 32] baddbmm
over R ~ 13 x B rows instead of 25 x B; the head is three baddbmm over [K, B, ...].  The
weights are read straight from the name-major flat tensors' views (network.views): nothing
is copied per update.  Tested against autograd on network.forward_members
(tests/test_fast_pass.py).

A `MemberPass` owns the buffers of one block (reused every update: fresh MB-sized tensors
cost page faults), so the activations of its last `forward` stay valid for `backward` until
its next `forward`.
"""
from __future__ import annotations

import numpy as np
import torch

from rpf.common.spaces import N_SLOTS, OBS_DIM
from rpf.learner import kernels
from rpf.learner import network as net

HV = net.HIDDEN_VEHICLE


class MemberPass:
    """One stacked network's pass over states [K, n, 128] (member k on its own n states)."""

    def __init__(self, k: int, n: int, min_rows: int = 1):
        """min_rows: pad the ragged rows to at least this many per member.  With
        min_rows = n * 25 every call has the same shapes, so a state's outputs never depend
        on the other states' vehicle counts (the prior cache needs that)."""
        self.k, self.n, self.min_rows = k, n, max(1, min(min_rows, n * N_SLOTS))
        rows = k * n * N_SLOTS * HV
        self._h1, self._h2, self._d2, self._dh1 = (torch.empty(rows) for _ in range(4))
        self.starts = np.empty((k, n + 1), np.int64)
        self._hit = np.empty(k * n * N_SLOTS, np.bool_)
        self.z = torch.empty(k, n, HV + net.N_EGO_FEATURES)
        self.h3, self.h4 = torch.empty(k, n, net.HIDDEN), torch.empty(k, n, net.HIDDEN)
        self.o = torch.empty(k, n, net.N_HEAD)
        self.g_z = torch.empty(k, n, HV)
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
        r = max(kernels.row_starts(x, self.starts), self.min_rows)
        h1 = self._rows(self._h1, r)
        kernels.layer1(x, p["w1"].numpy(), p["b1"].numpy(), h1.numpy())
        h2 = torch.baddbmm(p["b2"], h1, p["w2"], out=self._rows(self._h2, r))   # layer-2 pre-activations
        kernels.pool(h2.numpy(), self.starts, x, self.z.numpy())
        h3 = torch.baddbmm(p["b3"], self.z, p["w3"], out=self.h3).relu_()
        h4 = torch.baddbmm(p["b4"], h3, p["w4"], out=self.h4).relu_()
        self._saved = (x, h1, h2)
        return torch.baddbmm(p["b5"], h4, p["w5"], out=self.o)

    def backward(self, p: dict[str, torch.Tensor], g_o: torch.Tensor, grads: dict[str, torch.Tensor]) -> None:
        """Given g_o [K, n, 11] = dLoss/d(last forward's head outputs), WRITE the weight
        gradients of the members `p` into `grads` (network.views shapes, e.g. of Adam's flat
        .grad).  ReLU' = sign(h) as h >= 0."""
        if self._saved is None:
            raise RuntimeError("backward before forward")
        x, h1, h2 = self._saved
        g = g_o
        for i, inp in ((5, self.h4), (4, self.h3), (3, self.z)):
            torch.bmm(inp.transpose(1, 2), g, out=grads[f"w{i}"])
            torch.sum(g, dim=1, keepdim=True, out=grads[f"b{i}"])
            if i == 3:
                g = torch.bmm(g, p["w3"][:, :HV].transpose(1, 2), out=self.g_z)      # dLoss / d pooled
            else:
                g = torch.bmm(g, p[f"w{i}"].transpose(1, 2)).mul_(torch.sign(inp))
        r = h1.shape[1]
        d2, hit = self._rows(self._d2, r), self._hit[:self.k * r].reshape(self.k, r)
        kernels.pool_backward(h2.numpy(), self.starts, self.z.numpy(), g.numpy(), d2.numpy(), grads["b2"].numpy(), hit)
        torch.bmm(h1.transpose(1, 2), d2, out=grads["w2"])
        dh1 = torch.bmm(d2, p["w2"].transpose(1, 2), out=self._rows(self._dh1, h1.shape[1]))
        kernels.layer1_backward(x, h1.numpy(), dh1.numpy(), hit, grads["w1"].numpy(), grads["b1"].numpy())


def self_check() -> None:
    """One tiny forward and backward: loads (or compiles) every kernel they use."""
    k, n = 1, 2
    flat = net.init_flat(k, torch.Generator().manual_seed(0))
    obs = torch.zeros(k, n, OBS_DIM)
    obs[0, 0, net.MASK.start] = 1.0
    mp = MemberPass(k, n)
    o = mp.forward(net.views(flat, k), obs)
    mp.backward(net.views(flat, k), torch.ones_like(o), net.views(torch.empty_like(flat), k))
