"""Reading a learner checkpoint file, and the acting weights in it, without building a learner.

Why here and not in learner/: evaluation (an actor without an adder) loads a checkpoint's
acting weights, and acting code must not depend on the learner's room (no EnsembleAgent,
no optimiser, no compiled kernels).  The file format is torch's zip of tensors and plain
values, so reading needs torch: it is imported inside `read_checkpoint` only, and the
weights are handed on as numpy.  learner/checkpoint.py writes the format defined here.
"""
from __future__ import annotations

import pickle
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rpf.common.acting import ActingNetwork, WeightsError, acting_state
from rpf.common.c_v_safe import Calibration, CalibrationError, read_calibration
from rpf.common.config import ALGOS
from rpf.common.run_dir import transitions_of_checkpoint
from rpf.common.spaces import LAYER_SHAPES, flat_size

FORMAT = "rpf-highway-learner-checkpoint/1"


class CheckpointError(RuntimeError):
    """A checkpoint is unreadable, or does not fit what it is loaded into; says what differs."""


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict, or CheckpointError if the file is missing, corrupt or foreign.
    Loaded with weights_only=True: tensors and plain values only, no code runs."""
    import torch  # the file format is torch's; only this function needs it

    path = Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist") from None
    except pickle.UnpicklingError as e:
        # torch's message suggests loading with weights_only=False, which would run the file's
        # code: never repeat it.  A refused GLOBAL names the code it would have called.
        found = re.search(r"GLOBAL ([\w.]+)", str(e))
        if found:
            raise CheckpointError(f"checkpoint {path} is refused: it asks to call {found.group(1)}, and a "
                                  f"checkpoint holds only tensors and plain values (nothing was run)") from None
        detail = [ln.strip() for ln in str(e).splitlines() if ln.strip()][-2:-1] or ["unreadable pickle"]
        raise CheckpointError(f"checkpoint {path} is corrupt or not a checkpoint ({detail[0][:120]})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError, KeyError, IndexError, TypeError,
            AttributeError, UnicodeDecodeError, MemoryError) as e:
        # The unpickler meets a file that is not a checkpoint in many ways (a text file makes it
        # look up a random memo key): every one is "not a checkpoint", named with the file.
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(f"checkpoint {path} is corrupt or not a checkpoint "
                              f"({type(e).__name__}: {first})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"checkpoint {path}: format {got!r}, expected {FORMAT!r}")
    return data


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
