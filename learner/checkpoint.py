"""Learner checkpoints: everything needed to resume a run exactly, written atomically.

A checkpoint holds the agent's online, target and prior weights, Adam's state, the update
counter, the torch and numpy global RNG states and a caller-supplied dict of counters
(`extra`, e.g. transitions seen, replay position).  It is written to a temporary file in
the same folder, fsync'ed, then os.replace'd over the old one, so a crash leaves either the
old or the new checkpoint, never half of one.  It is read with torch.load(weights_only=True):
only tensors and plain values, no arbitrary code.
"""
from __future__ import annotations

import copy
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rpf.common.atomic import atomic_write
from rpf.common.checkpoint_file import FORMAT, CheckpointError, read_checkpoint
from rpf.common.run_dir import RunDir
from rpf.learner.agent import EnsembleAgent
from rpf.policy import spaces
from rpf.wire.shards import join_members, select_members

__all__ = ["CheckpointError", "assemble_complete", "assemble_shards", "load_checkpoint", "read_checkpoint",
           "save_checkpoint"]
log = logging.getLogger(__name__)
_MEMBER_TENSORS = ("online", "target", "prior")
_MOMENTS = ("exp_avg", "exp_avg_sq")          # Adam's per-weight state: the flat layout of the weights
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
    members = state.get("members", [0, state.get("k")])      # (absent before issue 27: all members)
    if members != [agent.shard.lo, agent.shard.hi]:
        diffs.append(f"members: checkpoint {members}, agent {[agent.shard.lo, agent.shard.hi]} ({agent.shard})")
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


def _members_of(state: dict[str, Any]) -> list[int]:
    return list(state.get("members", [0, state.get("k")]))      # (absent before issue 27: all members)


def _for_shard(state: dict[str, Any], agent: EnsembleAgent) -> dict[str, Any]:
    """A whole ensemble's state cut to a learner shard's members (resuming a run with more shards
    than its checkpoint had: each member goes on exactly where it was); any other state as it is."""
    sh = agent.shard
    if not sh.sharded or _members_of(state) != [0, sh.k_total] or state.get("k") != sh.k_total:
        return state
    out = dict(state, k=sh.k, members=[sh.lo, sh.hi])
    for key in _MEMBER_TENSORS:
        if isinstance(state.get(key), torch.Tensor):
            out[key] = select_members(state[key], sh.k_total, sh.lo, sh.hi).clone()
    opt = copy.deepcopy(state.get("optimizer"))
    if isinstance(opt, dict) and isinstance(opt.get("state"), dict):
        for st in opt["state"].values():
            for name in _MOMENTS:
                if isinstance(st.get(name), torch.Tensor):
                    st[name] = select_members(st[name], sh.k_total, sh.lo, sh.hi).clone()
    out["optimizer"] = opt
    return out


def assemble_shards(parts: list[Path], out: Path) -> None:
    """One whole-ensemble checkpoint at `out` from the learner shards' parts of one transition
    count (in shard order): weights, targets, priors and Adam's moments joined member by member,
    so that evaluation reads it as any checkpoint and an unsharded learner (or any shard count)
    can resume from it.  Counters: the smallest shard's updates (a resume then grants the rest
    again), the first shard's Adam step count and RNG states."""
    datas = [read_checkpoint(p) for p in parts]
    states = [d.get("agent") for d in datas]
    expect = 0
    for p, st in zip(parts, states):
        if not isinstance(st, dict) or _members_of(st)[0] != expect:
            got = _members_of(st) if isinstance(st, dict) else None
            raise CheckpointError(f"shard checkpoint {p}: members {got}, expected a part starting at member {expect}")
        expect = _members_of(st)[1]
    k_total = states[0].get("k_total", expect)
    if expect != k_total:
        raise CheckpointError(f"shard checkpoints {[p.name for p in parts]} hold members 0..{expect - 1} of {k_total}")
    ks = [int(st["k"]) for st in states]
    merged = dict(states[0], k=k_total, members=[0, k_total], updates=min(int(st["updates"]) for st in states))
    for key in _MEMBER_TENSORS:
        if isinstance(states[0].get(key), torch.Tensor):
            merged[key] = join_members([st[key] for st in states], ks)
    opt = copy.deepcopy(states[0]["optimizer"])
    for pid, st in opt["state"].items():
        for name in _MOMENTS:
            st[name] = join_members([s["optimizer"]["state"][pid][name] for s in states], ks)
    merged["optimizer"] = opt
    extra = dict(datas[0].get("extra") or {})
    for key in ("updates", "weight_version"):
        values = [int(d["extra"][key]) for d in datas if key in (d.get("extra") or {})]
        if values:
            extra[key] = min(values)
    extra.update(assembled_from=[p.name for p in parts], shards=len(parts))
    payload = {"format": FORMAT, "agent": merged, "extra": extra, "rng": datas[0]["rng"]}
    with atomic_write(out) as f:
        torch.save(payload, f)


def assemble_complete(run_dir: RunDir, shards: int) -> list[Path]:
    """Assemble every transition count of which all `shards` parts exist and the whole ensemble's
    checkpoint does not (each shard calls it after its own checkpoint; the last one to finish a
    set makes it; two at once write the same file atomically).  Returns what it wrote; a part
    that cannot be read is logged and its set left for a later try."""
    written = []
    for transitions, parts in run_dir.list_shard_checkpoints(shards).items():
        out = run_dir.checkpoint(transitions)
        if len(parts) < shards or out.exists():
            continue
        try:
            assemble_shards([parts[i] for i in range(shards)], out)
        except (CheckpointError, OSError) as e:
            log.warning("checkpoint %s not assembled from its %d shards: %s", out.name, shards, e)
            continue
        log.info("checkpoint %s assembled from %d shards", out, shards)
        written.append(out)
    return written


def load_checkpoint(path: str | Path, agent: EnsembleAgent, restore_rng: bool = True) -> dict[str, Any]:
    """Restore `agent` (built with the same config) and, by default, the global torch/numpy RNG
    states from `path`; return the `extra` dict saved with it.  A learner shard restores its
    members from its own part or from a whole ensemble's checkpoint."""
    path = Path(path)
    data = read_checkpoint(path)
    state = data.get("agent")
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {path} has no agent state")
    state = _for_shard(state, agent)
    _check_fits(path, state, agent)
    try:
        agent.load_state_dict(state)
    except (KeyError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint {path}: optimizer or counter state does not fit: {e}") from None
    if restore_rng:
        torch.set_rng_state(data["rng"]["torch"])
        _set_numpy_rng_state(data["rng"]["numpy"])
    return data["extra"]
