"""The acting ensemble of a learner checkpoint file: what evaluation acts with, no learner built.

The file is read by common/checkpoint_file.read_checkpoint (torch's format, read with torch
imported only then); the weights are handed on as numpy to an ActingNetwork, with algo, K and
beta from the checkpoint itself (never guessed) and the model's calibrated c_v_safe beside it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rpf.common.checkpoint_file import CheckpointError, read_checkpoint
from rpf.common.config import ALGOS
from rpf.common.run_dir import transitions_of_checkpoint
from rpf.policy.acting_network import ActingNetwork, WeightsError, acting_state
from rpf.policy.spaces import LAYER_SHAPES, flat_size
from rpf.policy.threshold import Calibration, CalibrationError, read_calibration


@dataclass
class ActingCheckpoint:
    """What acting needs from a checkpoint: the ensemble and the counters saved with it."""
    path: Path
    net: ActingNetwork
    algo: str
    k: int
    beta: float
    transitions: int | None
    updates: int
    seed: int | None
    extra: dict[str, Any] = field(default_factory=dict)
    calibration: Calibration | None = None     # its c_v_safe, from CKPT_STEM.c_v_safe.json beside it
    legal_lanes: int | None = None             # trained on legal actions only (agent.legal_actions): act so


def _flat(state: dict[str, Any], key: str, k: int, path: Path) -> np.ndarray:
    t = state.get(key)
    if not hasattr(t, "numpy") or tuple(t.shape) != (flat_size(k),):
        got = tuple(t.shape) if hasattr(t, "shape") else type(t).__name__
        raise CheckpointError(f"checkpoint {path}: {key} weights {got}, expected ({flat_size(k)},) for K={k}")
    return t.detach().numpy()


def read_acting_checkpoint(path: str | Path) -> ActingCheckpoint:
    """The acting ensemble of a learner checkpoint: algo, K and beta from the checkpoint itself
    (never guessed).  CheckpointError names the file when it is missing, corrupt or does not fit."""
    path = Path(path)
    data = read_checkpoint(path)
    state = data.get("agent")
    if not isinstance(state, dict) or state.get("algo") not in ALGOS:
        raise CheckpointError(f"checkpoint {path} has no agent state with algo in {ALGOS}")
    k, beta = state.get("k"), state.get("beta")
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise CheckpointError(f"checkpoint {path}: bad ensemble size k={k!r}")
    members = state.get("members", [0, k])
    if members != [0, k]:
        raise CheckpointError(f"checkpoint {path} is one learner shard's part (members {members[0]}..{members[1] - 1} "
                              f"of {state.get('k_total')}): act on the assembled checkpoint of the same transition "
                              f"count in the run's checkpoints/ (rpf-learner --assemble RUN_DIR makes it)")
    if not isinstance(beta, (int, float)) or isinstance(beta, bool) or not np.isfinite(beta):
        raise CheckpointError(f"checkpoint {path}: bad or missing prior scale beta={beta!r}")
    shapes = {n: list(s) for n, s in LAYER_SHAPES.items()}
    if state.get("layer_shapes") != shapes:
        raise CheckpointError(f"checkpoint {path}: layer shapes {state.get('layer_shapes')}, expected {shapes}")
    beta = float(beta)
    online = _flat(state, "online", k, path)
    prior = _flat(state, "prior", k, path) if beta != 0.0 else None
    try:
        net = ActingNetwork(acting_state(online, prior, k, beta))
    except WeightsError as e:
        raise CheckpointError(f"checkpoint {path}: {e}") from None
    extra = data.get("extra") if isinstance(data.get("extra"), dict) else {}
    transitions = extra.get("transitions", transitions_of_checkpoint(path))
    seed = extra.get("seed")
    try:
        calibration = read_calibration(path)
    except CalibrationError as e:
        raise CheckpointError(str(e)) from None
    legal_lanes = state.get("legal_lanes")
    if legal_lanes is not None and (isinstance(legal_lanes, bool) or not isinstance(legal_lanes, int)
                                    or legal_lanes < 1):
        raise CheckpointError(f"checkpoint {path}: bad legal_lanes={legal_lanes!r}")
    return ActingCheckpoint(path=path, net=net, algo=state["algo"], k=k, beta=beta,
                            transitions=None if transitions is None else int(transitions),
                            updates=int(extra.get("updates", state.get("updates", 0))),
                            seed=seed if isinstance(seed, int) else None, extra=dict(extra),
                            calibration=calibration, legal_lanes=legal_lanes)
