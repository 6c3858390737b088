"""Columnar transition containers shared by actors, replay and learner (numpy only).

`Transitions` is what an actor sends: N transitions, one array per field.
`SampledBatch` is what the learner trains on: for every member k its own B transitions,
arrays shaped [K, B, ...].  The wire format (common/wire.py) encodes exactly these.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rpf.common.spaces import N_ACTIONS, OBS_DIM


class BatchError(ValueError):
    """A batch has a field of the wrong dtype, shape or value range; the message names it."""


FIELD_DTYPES: dict[str, np.dtype] = {
    "obs": np.dtype(np.float32),
    "action": np.dtype(np.int64),
    "reward": np.dtype(np.float32),
    "next_obs": np.dtype(np.float32),
    "terminated": np.dtype(np.bool_),
    "weight_version": np.dtype(np.int64),
}


def _check(name: str, arr: np.ndarray, lead: tuple[int, ...]) -> None:
    want = FIELD_DTYPES[name]
    if not isinstance(arr, np.ndarray):
        raise BatchError(f"field {name!r}: expected a numpy array, got {type(arr).__name__}")
    if arr.dtype != want:
        raise BatchError(f"field {name!r}: dtype {arr.dtype}, expected {want}")
    tail = (OBS_DIM,) if name in ("obs", "next_obs") else ()
    if arr.shape != lead + tail:
        raise BatchError(f"field {name!r}: shape {arr.shape}, expected {lead + tail}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise BatchError(f"field {name!r}: contains NaN or inf")
    if name in ("obs", "next_obs") and arr.size and np.abs(arr).max() > 1.0:
        raise BatchError(f"field {name!r}: values outside [-1, 1]")
    if name == "action" and arr.size and (arr.min() < 0 or arr.max() >= N_ACTIONS):
        raise BatchError(f"field 'action': values must be in 0..{N_ACTIONS - 1}, "
                         f"got {int(arr.min())}..{int(arr.max())}")


@dataclass
class Transitions:
    """N transitions (s, a, r, s', terminated) plus the weight version that chose a."""
    obs: np.ndarray             # float32 [N, OBS_DIM]
    action: np.ndarray          # int64   [N]
    reward: np.ndarray          # float32 [N]
    next_obs: np.ndarray        # float32 [N, OBS_DIM]
    terminated: np.ndarray      # bool    [N]  (True: s' is terminal, no bootstrap)
    weight_version: np.ndarray  # int64   [N]

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def validate(self) -> Transitions:
        if not isinstance(self.action, np.ndarray) or self.action.ndim != 1:
            raise BatchError("field 'action': expected a 1-d numpy array")
        n = (len(self),)
        for name in FIELD_DTYPES:
            _check(name, getattr(self, name), n)
        return self

    @staticmethod
    def concat(parts: list[Transitions]) -> Transitions:
        return Transitions(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in FIELD_DTYPES})


@dataclass
class SampledBatch:
    """Per-member minibatches: every array is [K, B, ...]; `index` is the replay slot."""
    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    weight_version: np.ndarray
    index: np.ndarray           # int64 [K, B]

    @property
    def k(self) -> int:
        return int(self.action.shape[0])

    @property
    def batch_size(self) -> int:
        return int(self.action.shape[1])

    def validate(self) -> SampledBatch:
        if not isinstance(self.action, np.ndarray) or self.action.ndim != 2:
            raise BatchError("field 'action': expected a 2-d [K, B] numpy array")
        lead = tuple(self.action.shape)
        for name in FIELD_DTYPES:
            _check(name, getattr(self, name), lead)
        if not isinstance(self.index, np.ndarray) or self.index.dtype != np.int64 or self.index.shape != lead:
            raise BatchError(f"field 'index': expected int64 {lead}")
        return self
