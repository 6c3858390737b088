"""Columnar transition containers shared by actors, replay and learner (numpy only).

`Transitions` is what an actor sends: N transitions, one array per field.
`SampledBatch` is what the learner trains on: for every member k its own B transitions,
arrays shaped [K, B, ...].  The wire format (wire/messages.py) encodes exactly these.

`prior` (RPF only, None otherwise): the fixed prior's Q values p_k(s), p_k(s') of the
transition.  Why they travel with it: the actor computed p_k(s) for every member anyway to
act (c_v needs all K), the prior never changes, and recomputing it was ~15% of a K=10
update.  Transitions carry all K members' [N, K, 2, 10] (index 0: s, 1: s'; zeros for s'
of a terminal transition, whose target never reads them); a SampledBatch carries each
member's own [K, B, 2, 10].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rpf.policy.spaces import N_ACTIONS, OBS_DIM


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
PRIOR_DTYPE = np.dtype(np.float32)


def check_prior(prior: np.ndarray | None, lead_shape: tuple[int, ...], k: int | None) -> None:
    """`prior` None, or float32 finite of shape lead_shape (the leading [N, K] or [K, B]) + (2, 10);
    k (when given) must be the K of the [N, K] lead."""
    if prior is None:
        return
    if not isinstance(prior, np.ndarray) or prior.dtype != PRIOR_DTYPE:
        raise BatchError(f"field 'prior': expected a float32 numpy array, got "
                         f"{getattr(prior, 'dtype', type(prior).__name__)}")
    if prior.shape != lead_shape + (2, N_ACTIONS) or (k is not None and lead_shape[1] != k):
        raise BatchError(f"field 'prior': shape {prior.shape}, expected {lead_shape + (2, N_ACTIONS)}")
    if not np.isfinite(prior).all():
        raise BatchError("field 'prior': contains NaN or inf")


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
    prior: np.ndarray | None = None   # float32 [N, K, 2, 10] p_k(s), p_k(s') of every member (RPF)

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def validate(self) -> Transitions:
        if not isinstance(self.action, np.ndarray) or self.action.ndim != 1:
            raise BatchError("field 'action': expected a 1-d numpy array")
        n = (len(self),)
        for name in FIELD_DTYPES:
            _check(name, getattr(self, name), n)
        if self.prior is not None:
            if not isinstance(self.prior, np.ndarray) or self.prior.ndim != 4:
                raise BatchError("field 'prior': expected a 4-d [N, K, 2, 10] numpy array")
            check_prior(self.prior, (len(self), self.prior.shape[1]), None)
        return self

    def slice(self, a: int, b: int) -> Transitions:
        """Rows a:b (views)."""
        return Transitions(**{f: getattr(self, f)[a:b] for f in FIELD_DTYPES},
                           prior=None if self.prior is None else self.prior[a:b])

    @staticmethod
    def concat(parts: list[Transitions]) -> Transitions:
        priors = [p.prior for p in parts]
        if any(p is None for p in priors) and not all(p is None for p in priors):
            raise BatchError("field 'prior': present in some of the transitions to concatenate, not all")
        return Transitions(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in FIELD_DTYPES},
                           prior=None if priors[0] is None else np.concatenate(priors))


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
    prior: np.ndarray | None = None   # float32 [K, B, 2, 10] member k's own p_k(s), p_k(s') (RPF)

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
        check_prior(self.prior, lead, None)
        return self
