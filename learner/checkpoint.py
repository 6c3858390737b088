"""Learner checkpoints: everything needed to resume a run exactly, written atomically.

A checkpoint holds the agent's online, target and prior weights, Adam's state, the update
counter, the torch and numpy global RNG states and a caller-supplied dict of counters
(`extra`, e.g. transitions seen, replay position).  It is written to a temporary file in
the same folder, fsync'ed, then os.replace'd over the old one, so a crash leaves either the
old or the new checkpoint, never half of one.  It is read with torch.load(weights_only=True):
only tensors and plain values, no arbitrary code.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from rpf.common import spaces
from rpf.common.atomic import atomic_write
from rpf.common.checkpoint_file import FORMAT, CheckpointError, read_checkpoint
from rpf.learner.agent import EnsembleAgent

__all__ = ["CheckpointError", "load_checkpoint", "read_checkpoint", "save_checkpoint"]
_PLAIN = (bool, int, float, str, type(None))


def _check_plain(value: Any, where: str) -> None:
    """`extra` must survive weights_only loading: plain values, lists, string-keyed dicts, tensors."""
    if isinstance(value, _PLAIN) or isinstance(value, torch.Tensor):
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for key, v in value.items():
            if not isinstance(key, str):
                raise CheckpointError(f"{where}: dict keys must be str, got {key!r}")
            _check_plain(v, f"{where}.{key}")
        return
    raise CheckpointError(f"{where}: {type(value).__name__} cannot be stored (plain values, lists, dicts, tensors)")


def _numpy_rng_state() -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def _set_numpy_rng_state(st: dict[str, Any]) -> None:
    np.random.set_state((st["name"], st["keys"].numpy().astype(np.uint32), st["pos"], st["has_gauss"],
                         st["cached_gaussian"]))


def save_checkpoint(path: str | Path, agent: EnsembleAgent, extra: dict[str, Any] | None = None) -> None:
    """Write `agent` + RNG states + `extra` to `path` atomically (tmp file, fsync, os.replace)."""
    extra = dict(extra or {})
    _check_plain(extra, "extra")
    path = Path(path)
    payload = {"format": FORMAT, "agent": agent.state_dict(), "extra": extra,
               "rng": {"torch": torch.get_rng_state(), "numpy": _numpy_rng_state()}}
    with atomic_write(path) as f:
        torch.save(payload, f)


def _check_fits(path: Path, state: dict[str, Any], agent: EnsembleAgent) -> None:
    diffs = []
    for key, mine in (("algo", agent.cfg.algo), ("k", agent.k), ("beta", agent.beta),
                      ("legal_lanes", agent.legal_lanes)):        # (absent before issue 25: all actions)
        if state.get(key) != mine:
            diffs.append(f"{key}: checkpoint {state.get(key)!r}, agent {mine!r}")
    shapes = {n: list(s) for n, s in spaces.LAYER_SHAPES.items()}
    if state.get("layer_shapes") != shapes:
        diffs.append(f"layer shapes: checkpoint {state.get('layer_shapes')}, agent {shapes}")
    want = (spaces.flat_size(agent.k),)
    for key in ("online", "target") + (("prior",) if agent.has_prior else ()):
        t = state.get(key)
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != want or t.dtype != torch.float32:
            got = (t.dtype, tuple(t.shape)) if isinstance(t, torch.Tensor) else type(t).__name__
            diffs.append(f"{key} weights: checkpoint {got}, agent float32 {want}")
    if diffs:
        raise CheckpointError(f"checkpoint {path} does not fit this agent: " + "; ".join(diffs))


def load_checkpoint(path: str | Path, agent: EnsembleAgent, restore_rng: bool = True) -> dict[str, Any]:
    """Restore `agent` (built with the same config) and, by default, the global torch/numpy RNG
    states from `path`; return the `extra` dict saved with it."""
    path = Path(path)
    data = read_checkpoint(path)
    state = data.get("agent")
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} has no agent state")
    _check_fits(path, state, agent)
    try:
        agent.load_state_dict(state)
    except (KeyError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint {path}: optimizer or counter state does not fit: {e}") from None
    if restore_rng:
        torch.set_rng_state(data["rng"]["torch"])
        _set_numpy_rng_state(data["rng"]["numpy"])
    return data["extra"]
