"""The SPEC §3 Q-network for K ensemble members at once, weights stacked on a leading K axis.

Why stacked: K small networks run as one set of batched matmuls (bmm/baddbmm), so all
members cost a handful of kernel launches instead of K times as many.  The weights of all
K members live in ONE flat float32 tensor, laid out name-major (every name's [K, ...] block
is contiguous), so that Adam steps one tensor, a target sync is one copy and the checkpoint
is one array.

Per member: vehicle slot (4) -> 32 ReLU -> 32 ReLU, max-pool over the PRESENT slots only;
concat [pooled (32), ego (3)] -> 64 ReLU -> 64 ReLU -> 11 = [V, A_0..A_9];
Q = V + A - mean_a A (mean per state).  The pool multiplies the post-ReLU features (all >= 0)
by the presence mask before the max: an absent slot then contributes 0, which can never
exceed a present slot's value, so absent slots cannot change the output, and a state with
no vehicle pools to zeros.
"""
from __future__ import annotations

import math

import torch

from rpf.common.config import INITS
from rpf.policy.spaces import (
    EGO,
    HIDDEN_VEHICLE,
    LAYER_SHAPES,
    MASK,
    N_SLOTS,
    N_VEHICLE_FEATURES,
    OBS_DIM,
    VEHICLES,
    flat_size,
)

# SPEC §5: the authors' Keras initialisation, for the trained networks and the priors alike.
# Glorot-normal (Keras: a normal truncated at 2 std, rescaled so its std is sqrt(2/(fan_in+fan_out)))
# for the per-vehicle and hidden layers, Glorot-uniform U(+-sqrt(6/(fan_in+fan_out))) for the head's
# output layer, biases zero.  The per-vehicle layers are Keras Conv1D layers, whose fans count the
# receptive field (`KERAS_FANS`): layer 1 (kernel 4 over 1 channel, 32 filters) has fan_in 4 and
# fan_out 4 x 32 = 128, std sqrt(2/132) = 0.123; layer 2 (kernel 1) has fans 32, 32.  (The build
# before issue 25 took layer 1's fans as its [4, 32] weight's, std 0.236: a wider prior.)  It sets
# the prior's scale under beta = 50, and so the scale of c_v.  `agent.init = "torch"` draws
# PyTorch's nn.Linear default instead, U(+-1/sqrt(fan_in)) for weights and biases (a diagnostic:
# the earlier build's prior scale, about half as wide).
GLOROT_UNIFORM = ("w5",)
KERAS_FANS = {"w1": (4, 4 * 32)}          # Conv1D kernel 4: the receptive field counts in both fans
_TRUNCATED_STD = 0.87962566103423978      # std of a unit normal truncated to [-2, 2]


def glorot_std(name: str) -> float:
    """The standard deviation of weight `name`'s initial values (Keras's fans)."""
    fan_in, fan_out = KERAS_FANS.get(name, LAYER_SHAPES[name])
    return math.sqrt(2.0 / (fan_in + fan_out))


def views(flat: torch.Tensor, k: int) -> dict[str, torch.Tensor]:
    """Name -> [K, *shape] view into the name-major flat tensor (biases as [K, 1, out])."""
    if flat.shape != (flat_size(k),):
        raise ValueError(f"flat parameter tensor has shape {tuple(flat.shape)}, expected ({flat_size(k)},) for K={k}")
    out, pos = {}, 0
    for name, shape in LAYER_SHAPES.items():
        n = k * math.prod(shape)
        view_shape = (k, 1, shape[0]) if len(shape) == 1 else (k, *shape)
        out[name] = flat[pos:pos + n].view(view_shape)
        pos += n
    return out


def init_flat(k: int, generator: torch.Generator, init: str = "keras") -> torch.Tensor:
    """K independent initialisations (`INITS`, see above), name-major flat float32."""
    if init not in INITS:
        raise ValueError(f"agent.init must be one of {INITS}, got {init!r}")
    parts = []
    for name, shape in LAYER_SHAPES.items():
        if init == "torch":                 # nn.Linear's default: kaiming_uniform(a=sqrt 5) = U(+-1/sqrt(fan_in))
            bound = 1.0 / math.sqrt(LAYER_SHAPES["w" + name[1:]][0])
            parts.append(((torch.rand((k, *shape), generator=generator) * 2.0 - 1.0) * bound).reshape(-1))
            continue
        if name.startswith("b"):
            parts.append(torch.zeros(k * math.prod(shape)))
            continue
        std = glorot_std(name)
        if name in GLOROT_UNIFORM:
            limit = math.sqrt(3.0) * std                            # = sqrt(6 / (fan_in + fan_out))
            w = (torch.rand((k, *shape), generator=generator) * 2.0 - 1.0).mul_(limit)
        else:
            s = std / _TRUNCATED_STD
            w = torch.nn.init.trunc_normal_(torch.empty(k, *shape), 0.0, s, -2.0 * s, 2.0 * s, generator=generator)
        parts.append(w.reshape(-1))
    return torch.cat(parts)


def forward_members(p: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """Per-member form: obs [K, B, 128] (member k gets its own B states) -> Q [K, B, 10].

    Differentiable with autograd: the reference path.  The learner's fast path is
    learner/fast_pass.py, tested against this one."""
    return dueling(head_outputs(p, obs))


def head_outputs(p: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """obs [K, B, 128] -> the head's raw [K, B, 11] = (V, A_0..A_9)."""
    k, b, d = obs.shape
    if d != OBS_DIM or k != p["w1"].shape[0]:
        raise ValueError(f"obs shape {tuple(obs.shape)} does not fit a K={p['w1'].shape[0]} network "
                         f"(expected [K, B, {OBS_DIM}])")
    x = obs[..., VEHICLES].reshape(k, b * N_SLOTS, N_VEHICLE_FEATURES)
    h = torch.relu(torch.baddbmm(p["b1"], x, p["w1"]))
    h = torch.relu(torch.baddbmm(p["b2"], h, p["w2"]))
    h = h.view(k, b, N_SLOTS, HIDDEN_VEHICLE) * obs[..., MASK].unsqueeze(-1)
    z = torch.cat((h.amax(dim=2), obs[..., EGO]), dim=-1)
    h = torch.relu(torch.baddbmm(p["b3"], z, p["w3"]))
    h = torch.relu(torch.baddbmm(p["b4"], h, p["w4"]))
    return torch.baddbmm(p["b5"], h, p["w5"])


def dueling(o: torch.Tensor) -> torch.Tensor:
    """[..., 11] -> Q [..., 10] = V + A - mean_a A, the mean taken per state."""
    a = o[..., 1:]
    return o[..., :1] + a - a.mean(dim=-1, keepdim=True)


def forward_shared(p: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """All members on the same states: obs [B, 128] -> Q [B, K, 10]."""
    if obs.dim() != 2:
        raise ValueError(f"obs must be [B, {OBS_DIM}], got shape {tuple(obs.shape)}")
    k = p["w1"].shape[0]
    return forward_members(p, obs.unsqueeze(0).expand(k, -1, -1)).transpose(0, 1)
