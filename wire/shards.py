"""Learner shards: which ensemble members each learner process owns, and the flat weights' slices.

Why shards: the K members are independent learners (each its own data, target, prior and
optimiser state), so they split over N learner processes with no communication between them;
one learner process on one core bounded the whole system (issue 27).  Shard i of N owns the
contiguous members [i*K//N, (i+1)*K//N): contiguous, so its part of every name-major flat
tensor (policy/spaces.flat_size) is one block per layer, and N = 1 is exactly the unsharded
learner.  Everything that names members by index (replay's masks and prior outputs, the
weights actors assemble, checkpoints) uses `member_range` from here.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from rpf.policy.spaces import LAYER_SHAPES

_SPEC = re.compile(r"^(\d+)/(\d+)$")


@dataclass(frozen=True)
class Shard:
    """Shard `index` of `count`, owning members [lo, hi) of `k_total`."""
    index: int
    count: int
    k_total: int

    def __post_init__(self) -> None:
        if not 1 <= self.count <= self.k_total:
            raise ValueError(f"{self.count} shards for K={self.k_total} members: each shard needs at least one")
        if not 0 <= self.index < self.count:
            raise ValueError(f"shard {self.index} of {self.count}: expected 0..{self.count - 1}")

    @property
    def lo(self) -> int:
        return self.index * self.k_total // self.count

    @property
    def hi(self) -> int:
        return (self.index + 1) * self.k_total // self.count

    @property
    def k(self) -> int:
        return self.hi - self.lo

    @property
    def sharded(self) -> bool:
        return self.count > 1

    @property
    def name(self) -> str:
        """The process's name (role lock, status file, readiness marker, log): 'learner' for shard 0,
        which also keeps the run's episodes.csv and progress (so every reader of status/learner.json
        works unchanged), 'learner-<i>' for the others."""
        return "learner" if self.index == 0 else f"learner-{self.index}"

    def __str__(self) -> str:
        return f"shard {self.index}/{self.count} (members {self.lo}..{self.hi - 1} of {self.k_total})"


def shard_of(cfg: Any) -> Shard:
    """The shard a RunConfig describes (learner.shard of learner.shards)."""
    return Shard(cfg.learner.shard, cfg.learner.shards, cfg.agent.k)


def all_shards(cfg: Any) -> list[Shard]:
    return [Shard(i, cfg.learner.shards, cfg.agent.k) for i in range(cfg.learner.shards)]


def parse_shard_spec(text: str) -> tuple[int, int]:
    """'i/N' (rpf-learner --shard) -> (i, N); ValueError naming the text otherwise."""
    m = _SPEC.match(text.strip())
    if not m:
        raise ValueError(f"--shard {text!r}: expected i/N, e.g. 0/2")
    i, n = int(m.group(1)), int(m.group(2))
    if not 0 <= i < n:
        raise ValueError(f"--shard {text!r}: i must be in 0..N-1")
    return i, n


def _blocks(k: int) -> list[tuple[int, int]]:
    """(offset, per-member size) of every layer's block in a name-major flat tensor of K members."""
    out, pos = [], 0
    for shape in LAYER_SHAPES.values():
        size = math.prod(shape)
        out.append((pos, size))
        pos += k * size
    return out


def select_members(flat: Any, k_total: int, lo: int, hi: int) -> Any:
    """Members [lo, hi) of a name-major flat tensor (numpy or torch) of k_total members, as a
    name-major flat tensor of hi - lo members (a copy)."""
    if not 0 <= lo < hi <= k_total:
        raise ValueError(f"members [{lo}, {hi}) outside 0..{k_total}")
    parts = [flat[pos + lo * size: pos + hi * size] for pos, size in _blocks(k_total)]
    if isinstance(flat, np.ndarray):
        return np.concatenate(parts)
    import torch  # torch tensors only come from the learner, which has it
    return torch.cat(parts)


def join_members(parts: list[Any], ks: list[int]) -> Any:
    """Inverse of select_members: name-major flat tensors of ks[i] members each (in member
    order) -> one flat tensor of sum(ks) members."""
    if len(parts) != len(ks):
        raise ValueError(f"{len(parts)} parts for {len(ks)} member counts")
    blocks = [_blocks(k) for k in ks]
    pieces = [part[blocks[j][n][0]: blocks[j][n][0] + ks[j] * blocks[j][n][1]]
              for n in range(len(LAYER_SHAPES)) for j, part in enumerate(parts)]
    if isinstance(parts[0], np.ndarray):
        return np.concatenate(pieces)
    import torch
    return torch.cat(pieces)
