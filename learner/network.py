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

import numpy as np
import torch

from rpf.common.spaces import EGO, MASK, N_ACTIONS, N_EGO_FEATURES, N_SLOTS, N_VEHICLE_FEATURES, OBS_DIM, VEHICLES

HIDDEN_VEHICLE = 32
HIDDEN = 64
N_HEAD = 1 + N_ACTIONS  # V and the 10 advantages

# name -> per-member shape; weights are [in, out] (x @ W), biases [out].
LAYER_SHAPES: dict[str, tuple[int, ...]] = {
    "w1": (N_VEHICLE_FEATURES, HIDDEN_VEHICLE), "b1": (HIDDEN_VEHICLE,),
    "w2": (HIDDEN_VEHICLE, HIDDEN_VEHICLE), "b2": (HIDDEN_VEHICLE,),
    "w3": (HIDDEN_VEHICLE + N_EGO_FEATURES, HIDDEN), "b3": (HIDDEN,),
    "w4": (HIDDEN, HIDDEN), "b4": (HIDDEN,),
    "w5": (HIDDEN, N_HEAD), "b5": (N_HEAD,),
}
# nn.Linear's default init draws weight and bias from U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
FAN_IN = {"w1": N_VEHICLE_FEATURES, "w2": HIDDEN_VEHICLE, "w3": HIDDEN_VEHICLE + N_EGO_FEATURES,
          "w4": HIDDEN, "w5": HIDDEN}
FAN_IN.update({"b" + n[1:]: f for n, f in FAN_IN.items()})
PARAMS_PER_MEMBER = sum(math.prod(s) for s in LAYER_SHAPES.values())


def flat_size(k: int) -> int:
    return k * PARAMS_PER_MEMBER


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


def init_flat(k: int, generator: torch.Generator) -> torch.Tensor:
    """K independent nn.Linear-default initialisations, name-major flat float32."""
    parts = []
    for name, shape in LAYER_SHAPES.items():
        bound = 1.0 / math.sqrt(FAN_IN[name])
        u = torch.rand((k, *shape), generator=generator, dtype=torch.float32)
        parts.append((u * 2.0 - 1.0).mul_(bound).reshape(-1))
    return torch.cat(parts)


def forward_members(p: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """Per-member form: obs [K, B, 128] (member k gets its own B states) -> Q [K, B, 10].

    Differentiable with autograd: the reference path.  The learner's fast path is
    `PackedMembers` below, tested against this one."""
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


HEAD_NAMES = ("w3", "b3", "w4", "b4", "w5", "b5")
ABSENT_SHIFT = 1e30   # subtracted from an absent slot's layer-2 pre-activation: ReLU gives exactly 0
N_X = N_VEHICLE_FEATURES + 2          # slot features, constant 1, 1 - mask
N_H1 = HIDDEN_VEHICLE + 2             # hidden, constant 1, 1 - mask


class PackedMembers:
    """M stacked members in matmul-ready form: the learner's fast path (no autograd).

    Why: at K=10, B=32 the per-vehicle layers are [M, B*25, 32] tensors of 1 MB per K
    members, so each extra elementwise pass (bias add, mask multiply) costs about as much
    as a matmul.  Here layers 1-2 carry their bias as an extra weight row fed by a constant-1
    input column, and absent slots get an extra (1 - mask) column whose layer-2 weight is
    -1e30, so ReLU makes them exactly 0 (as the mask multiply of `head_outputs` does, given
    |pre-activations| << 1e30).  A vehicle pass is then bmm, ReLU, bmm, max (ReLU after
    the max: it is monotonic).
    The weights here are copies: `load` them from the name-major flats (the truth).
    `forward` reuses an input buffer: use its `saved` before the next `forward`."""

    def __init__(self, m: int):
        self.m = m
        self.a1 = torch.zeros(m, N_X, N_H1)
        self.a1[:, N_VEHICLE_FEATURES, HIDDEN_VEHICLE] = 1.0       # constant 1 -> h1[:, 32]
        self.a1[:, N_VEHICLE_FEATURES + 1, HIDDEN_VEHICLE + 1] = 1.0  # 1 - mask -> h1[:, 33]
        self.a2 = torch.zeros(m, N_H1, HIDDEN_VEHICLE)
        self.a2[:, HIDDEN_VEHICLE + 1] = -ABSENT_SHIFT
        self.head = {n: torch.zeros(m, *((1,) + LAYER_SHAPES[n] if n[0] == "b" else LAYER_SHAPES[n]))
                     for n in HEAD_NAMES}
        self._ws: dict[int, dict[str, torch.Tensor]] = {}

    def load(self, start: int, p: dict[str, torch.Tensor], repeat: int = 1) -> None:
        """Copy the K members of `p` (views() dicts) into members start.., `repeat` times over."""
        k = p["w1"].shape[0]
        end = start + repeat * k
        if end > self.m:
            raise ValueError(f"members {start}..{end} do not fit a pack of {self.m}")

        def put(dst: torch.Tensor, src: torch.Tensor) -> None:
            dst.view(repeat, k, *dst.shape[1:]).copy_(src.unsqueeze(0).expand(repeat, *src.shape))

        put(self.a1[start:end, :N_VEHICLE_FEATURES, :HIDDEN_VEHICLE], p["w1"])
        put(self.a1[start:end, N_VEHICLE_FEATURES:N_VEHICLE_FEATURES + 1, :HIDDEN_VEHICLE], p["b1"])
        put(self.a2[start:end, :HIDDEN_VEHICLE], p["w2"])
        put(self.a2[start:end, HIDDEN_VEHICLE:HIDDEN_VEHICLE + 1], p["b2"])
        for n in HEAD_NAMES:
            put(self.head[n][start:end], p[n])

    def _workspace(self, b: int) -> dict[str, torch.Tensor]:
        """Preallocated activations for batch size b: allocating these MB-sized tensors anew
        every update costs page faults that, measured, doubled the time of the matmuls."""
        ws = self._ws.get(b)
        if ws is None:
            m, n = self.m, b * N_SLOTS
            ws = self._ws[b] = {
                "obs": torch.empty(m, b, OBS_DIM), "x": torch.zeros(m, n, N_X),
                "h1": torch.empty(m, n, N_H1), "h2": torch.empty(m, n, HIDDEN_VEHICLE),
                "z": torch.empty(m, b, HIDDEN_VEHICLE + N_EGO_FEATURES),
                "h3": torch.empty(m, b, HIDDEN), "h4": torch.empty(m, b, HIDDEN), "o": torch.empty(m, b, N_HEAD),
                # backward scratch, for up to all m members
                "g2": torch.empty(m, n, HIDDEN_VEHICLE), "g1": torch.empty(m, n, HIDDEN_VEHICLE),
                "s1": torch.empty(m, n, HIDDEN_VEHICLE),
            }
            ws["x"][..., N_VEHICLE_FEATURES] = 1.0
        return ws

    def input_buffer(self, b: int) -> torch.Tensor:
        """A reusable [M, B, 128] tensor to assemble `forward`'s input in."""
        return self._workspace(b)["obs"]

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """obs [M, B, 128] -> head outputs [M, B, 11] and the activations `backward` needs
        (views of buffers that the next `forward` with the same B overwrites)."""
        m, b, _ = obs.shape
        if m != self.m:
            raise ValueError(f"obs has {m} member batches, the pack holds {self.m} members")
        ws = self._workspace(b)
        x, h1, h2, z = ws["x"], ws["h1"], ws["h2"], ws["z"]
        xv = x.view(m, b, N_SLOTS, N_X)
        xv[..., :N_VEHICLE_FEATURES].copy_(obs[..., VEHICLES].view(m, b, N_SLOTS, N_VEHICLE_FEATURES))
        torch.sub(1.0, obs[..., MASK], out=xv[..., N_VEHICLE_FEATURES + 1])
        torch.bmm(x, self.a1, out=h1).relu_()
        torch.bmm(h1, self.a2, out=h2)                  # layer-2 pre-activations
        pre_max = h2.view(m, b, N_SLOTS, HIDDEN_VEHICLE).amax(dim=2, keepdim=True)
        pooled = pre_max.relu()                          # max_i relu(h_i) = relu(max_i h_i)
        z[..., :HIDDEN_VEHICLE].copy_(pooled.squeeze(2))
        z[..., HIDDEN_VEHICLE:].copy_(obs[..., EGO])
        hd = self.head
        h3 = torch.baddbmm(hd["b3"], z, hd["w3"], out=ws["h3"]).relu_()
        h4 = torch.baddbmm(hd["b4"], h3, hd["w4"], out=ws["h4"]).relu_()
        o = torch.baddbmm(hd["b5"], h4, hd["w5"], out=ws["o"])
        return o, {"x": x, "h1": h1, "h2": h2, "pre_max": pre_max, "pooled": pooled, "z": z, "h3": h3, "h4": h4,
                   "ws": ws}

    def backward(self, saved: dict[str, torch.Tensor], g_o: torch.Tensor, grads: dict[str, torch.Tensor],
                 start: int = 0) -> None:
        """Given dLoss/d(head output) g_o [K, B, 11] of members start..start+K-1, write their weight
        gradients into `grads` ([K, ...] views shaped as `views()`, e.g. of Adam's flat .grad).

        ReLU'(h) = sign(h) as h >= 0.  The pool is relu(max_i pre_i): its gradient goes to the
        slots equal to the max, split evenly between ties like autograd's amax, and nowhere
        where the max is <= 0 (ReLU' = 0 there; absent slots sit at -1e30)."""
        k, b = g_o.shape[:2]
        ws, mine = saved["ws"], slice(start, start + k)
        g = g_o
        for i, name in ((5, "h4"), (4, "h3"), (3, "z")):
            inp = saved[name][mine]
            torch.bmm(inp.transpose(1, 2), g, out=grads[f"w{i}"])
            torch.sum(g, dim=1, keepdim=True, out=grads[f"b{i}"])
            w = self.head[f"w{i}"][mine]
            g = torch.bmm(g, (w[:, :HIDDEN_VEHICLE] if i == 3 else w).transpose(1, 2))
            if i != 3:
                g.mul_(torch.sign(inp))
        h2 = saved["h2"][mine].view(k, b, N_SLOTS, HIDDEN_VEHICLE)
        n = b * N_SLOTS
        at_max = torch.eq(h2, saved["pre_max"][mine], out=ws["g2"][:k].view(k, b, N_SLOTS, HIDDEN_VEHICLE))
        g = g.unsqueeze(2).mul_(torch.sign(saved["pooled"][mine])).div_(at_max.sum(dim=2, keepdim=True))
        g = at_max.mul_(g).view(k, n, HIDDEN_VEHICLE)              # dLoss / d layer-2 pre-activation
        h1 = saved["h1"][mine]
        g_a2 = torch.bmm(h1.transpose(1, 2), g)                     # rows: w2 (32), b2, unused
        grads["w2"].copy_(g_a2[:, :HIDDEN_VEHICLE])
        grads["b2"].copy_(g_a2[:, HIDDEN_VEHICLE:HIDDEN_VEHICLE + 1])
        g = torch.bmm(g, self.a2[mine, :HIDDEN_VEHICLE].transpose(1, 2), out=ws["g1"][:k])
        g.mul_(torch.sign(h1[..., :HIDDEN_VEHICLE], out=ws["s1"][:k]))
        g_a1 = torch.bmm(saved["x"][mine].transpose(1, 2), g)         # rows: w1 (4), b1, unused
        grads["w1"].copy_(g_a1[:, :N_VEHICLE_FEATURES])
        grads["b1"].copy_(g_a1[:, N_VEHICLE_FEATURES:N_VEHICLE_FEATURES + 1])


def named_arrays(flat: torch.Tensor, k: int, prefix: str) -> dict[str, np.ndarray]:
    """Name-major flat -> {prefix + name: float32 C-contiguous [K, *shape] copy}."""
    out = {}
    for name, v in views(flat.detach(), k).items():
        out[prefix + name] = np.ascontiguousarray(v.reshape(k, *LAYER_SHAPES[name]).numpy(), dtype=np.float32).copy()
    return out
