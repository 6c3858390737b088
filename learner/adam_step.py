"""Adam's step on the flat parameter tensor as one compiled loop, over torch.optim.Adam's own state.

Why: the update trains one flat float32 tensor of ~84k numbers (K=10), and torch's fused CPU
Adam spent 250-300 us on it inside an update (~110-170 us alone, hot): several passes over
the state.  Here one loop reads and writes each number once: ~65 us alone, hot
(bench/bench_learner.py compares whole updates with either).  The optimiser object stays
torch.optim.Adam: its state dict (exp_avg, exp_avg_sq, step) is what checkpoints hold, so
files written before and after this change load alike, and `torch.optim.Adam.step` remains
the executable reference (tests/test_adam_step.py checks the two agree on many steps).

The arithmetic is torch's fused kernel's (aten FusedAdamKernel, no amsgrad, no weight decay):
    m <- m + (1 - b1) (g - m);  v <- b2 v + (1 - b2) g^2
    p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
with the step-dependent scalars computed in double and used in float32, as there.

Only FMA contraction of fastmath (as torch's kernel fuses), none of its approximations (issue
27): with full fastmath a weight's step depended on where it sat in the tensor (the vectorised
body and the scalar iterations around it rounded differently), so a learner shard, whose
members are a slice of the flat tensor, drifted from the unsharded learner by an ulp.  Without
any contraction the moments no longer matched torch's to 1e-5.  bench_learner times the update.
"""
from __future__ import annotations

import math

import numba
import numpy as np
import torch

from rpf.learner.kernels import JIT


@numba.jit(**dict(JIT, fastmath={"contract"}))
def _adam(p, g, m, v, one_minus_b1, b2, one_minus_b2, step_size, bc2_sqrt, eps):    # pragma: no cover - compiled
    for i in range(p.shape[0]):
        gi = g[i]
        mi = m[i] + one_minus_b1 * (gi - m[i])
        vi = b2 * v[i] + one_minus_b2 * gi * gi
        m[i] = mi
        v[i] = vi
        p[i] -= step_size * mi / (math.sqrt(vi) / bc2_sqrt + eps)


def supports(optimizer: torch.optim.Optimizer) -> bool:
    """True where adam_step computes what optimizer.step() would: one group, one contiguous
    float32 parameter, plain Adam (no amsgrad, weight decay, maximize, or tensor lr)."""
    if not isinstance(optimizer, torch.optim.Adam) or len(optimizer.param_groups) != 1:
        return False
    group = optimizer.param_groups[0]
    params = group["params"]
    return (len(params) == 1 and params[0].dtype == torch.float32 and params[0].is_contiguous()
            and not group["amsgrad"] and group["weight_decay"] == 0 and not group["maximize"]
            and isinstance(group["lr"], float))


def adam_step(optimizer: torch.optim.Adam) -> None:
    """optimizer.step() for a `supports` optimizer, on its .grad; the state starts as torch's does."""
    group = optimizer.param_groups[0]
    param = group["params"][0]
    state = optimizer.state[param]
    if not state:
        state["step"] = torch.tensor(0.0, dtype=torch.float32)
        state["exp_avg"] = torch.zeros_like(param, memory_format=torch.preserve_format)
        state["exp_avg_sq"] = torch.zeros_like(param, memory_format=torch.preserve_format)
    state["step"] += 1
    t = float(state["step"])
    b1, b2 = group["betas"]
    f32 = np.float32
    _adam(param.detach().numpy(), param.grad.numpy(), state["exp_avg"].numpy(), state["exp_avg_sq"].numpy(),
          f32(1.0 - b1), f32(b2), f32(1.0 - b2), f32(group["lr"] / (1.0 - b1 ** t)),
          f32(math.sqrt(1.0 - b2 ** t)), f32(group["eps"]))


def warm_up() -> None:
    """Load (or compile) the kernel with the learner's argument types."""
    p = torch.zeros(2, requires_grad=True)
    p.grad = torch.ones(2)
    adam_step(torch.optim.Adam([p], lr=1e-3))
