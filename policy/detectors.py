"""Uncertainty detectors side by side (issue 36): each a score per decision, higher = more uncertain.

Computed from q [..., K, A] (every member's Q of every action), obs [..., 128] where needed, the
legal mask [..., A] (None: all legal) and, for some, constants fitted on held-out
in-distribution states (`Fitted`).  The greedy action is the argmax of the ensemble mean over
the legal actions (ties: lowest index), as in rules.choose_action.

    cv            c_v = std/|mean| of the greedy action (SPEC §3; uncertainty.ensemble_stats)
    std           the members' population std of Q of the greedy action
    std_offset    std of Q_k - o_k: each member's constant offset o_k removed (fit_offsets)
    std_adv       std of the advantages A_k(a) = Q_k(a) - mean over legal a' of Q_k(a')
    std_d         std of D_k = Q_k(greedy) - Q_k(a_safe) (0 when greedy is a_safe)
    disagreement  1 - the share of members whose own legal argmax is the greedy action
    input_range   no network: how far the furthest present feature lies outside its
                  in-distribution range, in units of that range's width (fit_input_range)
    combined      max(input_range / its p99, <ensemble detector> / its p99) (fit_combined)

`per_action` gives every action's value (a safe rule can run on any detector: legal actions
whose value is under a threshold); nan at illegal actions; input_range is the same for every
action.  `scores` gives every detector at the greedy action for a batch.

Choices.  Input ranges are per feature *type* (3 ego, 4 vehicle), a vehicle's pooled over all
present slots: slots are ranks by distance, not places, and far slots are rarely filled.  A
range narrower than MIN_WIDTH is widened to it, so a feature constant in the held-out data does
not divide by 0.  `combined` divides each part by its own in-distribution 99th percentile so
that 1 means "as unusual as the top 1% of in-distribution decisions" for both; input_range is 0
on most in-distribution states (its p99 is often 0), so its scale is at least MIN_INPUT_SCALE:
leaving a range by 5% of its width counts as much as the ensemble part's p99.  Fit the scales on
other states than the ranges (fit_detectors splits), or every fitting state scores 0.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from fractions import Fraction
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from rpf.common.atomic import atomic_write
from rpf.policy.rules import greedy_actions
from rpf.policy.spaces import EGO, MASK, N_SLOTS, N_VEHICLE_FEATURES, OBS_DIM, SAFE_ACTION, VEHICLES
from rpf.policy.threshold import file_sha256
from rpf.policy.uncertainty import ensemble_stats

DETECTORS = ("cv", "std", "std_offset", "std_adv", "std_d", "disagreement", "input_range", "combined")
ENSEMBLE_DETECTORS = DETECTORS[:6]                 # what `combined` may pair with input_range
RANGE_FEATURES = ("ego_lane", "ego_speed", "ego_lat", "dx", "dy", "dv", "lat")
MIN_WIDTH = 0.02                                   # 1% of a feature's [-1, 1] span
MIN_INPUT_SCALE = 0.05
DETECTORS_SUFFIX = ".detectors.json"


class DetectorsError(ValueError):
    """A detectors file or dict is unreadable or holds a bad value; the message names file and field."""


def _finite(values: Any, what: str, n: int | None = None) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.size != (n or max(arr.size, 1)) or not np.isfinite(arr).all():
        raise ValueError(f"{what}: expected {n or 'some'} finite numbers, got {values!r}")
    return tuple(float(v) for v in arr)


def _check(ok: bool, what: str, value: Any, want: str) -> None:
    if not ok:
        raise ValueError(f"{what}: must be {want}, got {value!r}")


def _count(v: Any, what: str) -> None:
    _check(type(v) is int and v >= 1, what, v, "a positive integer")


@dataclass(frozen=True)
class Offsets:
    """o_k per member: the mean over held-out states and actions of Q_k - mean_k' Q_k'."""
    o: tuple[float, ...]
    n_states: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "o", _finite(self.o, "offsets.o"))
        _count(self.n_states, "offsets.n_states")


@dataclass(frozen=True)
class InputRange:
    """Per feature type (RANGE_FEATURES) min and max over held-out in-distribution observations."""
    low: tuple[float, ...]
    high: tuple[float, ...]
    n_states: int
    n_vehicles: int                # present slots the vehicle ranges were taken over

    def __post_init__(self) -> None:
        for name in ("low", "high"):
            object.__setattr__(self, name, _finite(getattr(self, name), f"input_range.{name}", len(RANGE_FEATURES)))
        _check(all(lo <= hi for lo, hi in zip(self.low, self.high)), "input_range.low", self.low, "<= high")
        _count(self.n_states, "input_range.n_states")
        _count(self.n_vehicles, "input_range.n_vehicles")


@dataclass(frozen=True)
class CombinedScales:
    """`combined`'s divisors: each part's in-distribution `quantile` (input's at least MIN_INPUT_SCALE)."""
    ensemble: str
    ensemble_scale: float
    input_scale: float
    quantile: float
    n_states: int

    def __post_init__(self) -> None:
        _check(self.ensemble in ENSEMBLE_DETECTORS, "combined.ensemble", self.ensemble, f"in {ENSEMBLE_DETECTORS}")
        for name, top in (("ensemble_scale", math.inf), ("input_scale", math.inf), ("quantile", 1.0)):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < top
            _check(ok, f"combined.{name}", v, f"a number in (0, {top})")
        _count(self.n_states, "combined.n_states")


@dataclass(frozen=True)
class Fitted:
    """Every fitted constant the detectors use; stored beside a checkpoint (write_detectors)."""
    offsets: Offsets
    input_range: InputRange
    combined: CombinedScales

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, allow_nan=False)

    @classmethod
    def from_json(cls, text: str | dict[str, Any], where: str = "detectors") -> Fitted:
        """From JSON text or its parsed dict; DetectorsError naming `where` (the file) and the field."""
        try:
            data = json.loads(text) if isinstance(text, str) else text
            parts = data["offsets"], data["input_range"], data["combined"]
            return cls(*(part(**fields) for part, fields in zip((Offsets, InputRange, CombinedScales), parts)))
        except (KeyError, TypeError, ValueError) as e:                   # JSONDecodeError is a ValueError
            raise DetectorsError(f"{where}: not a detectors fit ({type(e).__name__}: {e})") from None


# ------------------------------------------------------------------ the detectors
class _Batch:
    """One batch of decisions; shares mean, greedy and each detector's per-action values."""

    def __init__(self, q, obs, legal, fitted: Fitted | None, safe_action, *, offsets=None, input_range=None):
        raw, q = q, np.asarray(q, dtype=np.float64)
        if q.ndim < 2 or 0 in q.shape[-2:]:
            raise ValueError(f"q must be [..., K, A] with K, A >= 1, got shape {q.shape}")
        self.q, self.batch, self.k, n = q, q.shape[:-2], q.shape[-2], q.shape[-1]
        shape = self.batch + (n,)
        legal = np.ones(shape, dtype=bool) if legal is None else np.asarray(legal)
        if legal.dtype != bool or legal.shape not in (shape, (n,)) or not legal.any(axis=-1).all():
            raise ValueError(f"legal must be a bool mask {shape} (or {(n,)}) with a legal action in every state, "
                             f"got {legal.dtype} {legal.shape}")
        self.legal = np.broadcast_to(legal, shape)
        obs = None if obs is None else np.asarray(obs, dtype=np.float64)
        if obs is not None and obs.shape != self.batch + (OBS_DIM,):
            raise ValueError(f"obs must have shape {self.batch + (OBS_DIM,)} for q {q.shape}, got {obs.shape}")
        self.obs, self.fitted, self.safe_action = obs, fitted, safe_action
        self.offsets = offsets or (fitted.offsets if fitted else None)
        self.input_range = input_range or (fitted.input_range if fitted else None)
        self.mean, self.std, self.c_v = ensemble_stats(q)
        self.greedy = greedy_actions(raw, self.legal)          # as choose_action takes it (q's own dtype)
        self._values: dict[str, np.ndarray] = {}

    def per_action(self, name: str) -> np.ndarray:
        if name not in self._values:
            if name not in DETECTORS:
                raise ValueError(f"detector must be one of {DETECTORS}, got {name!r}")
            values = {"cv": self.c_v, "std": self.std}.get(name)
            values = getattr(self, "_" + name)() if values is None else values
            self._values[name] = np.where(self.legal, values, np.nan)
        return self._values[name]

    def at_greedy(self, name: str) -> np.ndarray:
        return np.take_along_axis(self.per_action(name), self.greedy[..., None], axis=-1)[..., 0]

    def _std_offset(self):
        if self.offsets is None:
            raise ValueError("detector 'std_offset' needs fitted offsets (fit_offsets)")
        if len(self.offsets.o) != self.k:
            raise ValueError(f"offsets were fitted for K={len(self.offsets.o)}, q has K={self.k}")
        return (self.q - np.asarray(self.offsets.o)[:, None]).std(axis=-2)

    def _std_adv(self):
        legal = self.legal[..., None, :]
        centre = np.where(legal, self.q, 0.0).sum(-1, keepdims=True) / legal.sum(-1, keepdims=True)
        return (self.q - centre).std(axis=-2)

    def _std_d(self):
        safe = np.broadcast_to(np.asarray(self.safe_action), self.batch)
        if safe.dtype.kind not in "iu" or not ((safe >= 0) & (safe < self.q.shape[-1])).all():
            raise ValueError(f"safe_action must be an action index (or one per state), got {self.safe_action!r}")
        if not np.take_along_axis(self.legal, safe[..., None], axis=-1).all():
            raise ValueError(f"safe_action {self.safe_action!r} is illegal in a state: pass its legal equivalent "
                             "(canon[..., SAFE_ACTION], see legal_and_safe)")
        q_safe = np.take_along_axis(self.q, np.broadcast_to(safe[..., None, None], self.batch + (self.k, 1)), -1)
        return (self.q - q_safe).std(axis=-2)

    def _disagreement(self):
        own = np.argmax(np.where(self.legal[..., None, :], self.q, -np.inf), axis=-1)         # [..., K]
        return 1.0 - (own[..., None] == np.arange(self.q.shape[-1])).mean(axis=-2)

    def _input_range(self):
        if self.input_range is None or self.obs is None:
            raise ValueError("detector 'input_range' needs the observations and a fitted range (fit_input_range)")
        low, high = (np.asarray(v)[_FEATURE_TYPE] for v in (self.input_range.low, self.input_range.high))
        x = self.obs[..., _FEATURE]
        ex = np.maximum(np.maximum(low - x, x - high), 0.0) / np.maximum(high - low, MIN_WIDTH)
        present = np.repeat(self.obs[..., MASK] > 0.5, N_VEHICLE_FEATURES, axis=-1)     # [..., 100]
        ex = np.maximum(ex[..., :3].max(axis=-1), np.where(present, ex[..., 3:], 0.0).max(axis=-1))
        return np.broadcast_to(ex[..., None], self.legal.shape)

    def _combined(self):
        if self.fitted is None:
            raise ValueError("detector 'combined' needs fitted scales (fit_combined)")
        c = self.fitted.combined
        inp, ens = self.per_action("input_range"), self.per_action(c.ensemble)
        return np.maximum(inp / c.input_scale, ens / c.ensemble_scale)


# obs index of each feature the range checks (3 ego, then the 4 of every slot) and its RANGE_FEATURES index
_FEATURE = np.r_[np.arange(EGO.start, EGO.stop), np.arange(VEHICLES.start, VEHICLES.stop)]
_FEATURE_TYPE = np.r_[np.arange(3), 3 + np.tile(np.arange(N_VEHICLE_FEATURES), N_SLOTS)]


def legal_and_safe(canon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """canon [..., A] (legal_actions.canonical) -> (legal mask [..., A], a_safe's legal equivalent [...])."""
    canon = np.asarray(canon)
    return canon == np.arange(canon.shape[-1]), canon[..., SAFE_ACTION]


def per_action(name: str, q, obs=None, legal=None, fitted: Fitted | None = None,
               safe_action=SAFE_ACTION) -> np.ndarray:
    """Detector `name`'s value of every action [..., A] (nan at illegal actions)."""
    return _Batch(q, obs, legal, fitted, safe_action).per_action(name)


def score(name: str, q, obs=None, legal=None, fitted: Fitted | None = None, safe_action=SAFE_ACTION) -> np.ndarray:
    """Detector `name` at the greedy action: [...] for q [..., K, A] (0-d for one state)."""
    return _Batch(q, obs, legal, fitted, safe_action).at_greedy(name)


# a safe rule on any detector: REGISTRY[name](q, obs, legal, fitted) [..., A] < theta among the legal actions
REGISTRY: dict[str, Callable[..., np.ndarray]] = {name: partial(per_action, name) for name in DETECTORS}


def scores(q, obs, legal, fitted: Fitted | None, *, safe_action=SAFE_ACTION,
           names: tuple[str, ...] = DETECTORS) -> dict[str, np.ndarray]:
    """Every detector of `names` at the greedy action, for a batch: {name: [N]} for q [N, K, A].
    safe_action: an action or one per state (canon[..., SAFE_ACTION], see legal_and_safe)."""
    batch = _Batch(q, obs, legal, fitted, safe_action)
    return {name: batch.at_greedy(name) for name in names}


# ------------------------------------------------------------------ fitting on held-out in-distribution states
def fit_offsets(q_heldout: np.ndarray) -> Offsets:
    """q [N, K, A] -> o_k = mean over states and actions of Q_k - mean_k' Q_k' (they sum to 0)."""
    q = np.asarray(q_heldout, dtype=np.float64)
    if q.ndim != 3 or 0 in q.shape or not np.isfinite(q).all():
        raise ValueError(f"q_heldout must be finite [N, K, A] with N, K, A >= 1, got shape {q.shape}")
    return Offsets(tuple((q - q.mean(axis=1, keepdims=True)).mean(axis=(0, 2))), q.shape[0])


def fit_input_range(obs_heldout: np.ndarray) -> InputRange:
    """obs [N, 128] -> per feature type min and max; vehicle features over present slots only."""
    obs = np.asarray(obs_heldout, dtype=np.float64)
    if obs.ndim != 2 or obs.shape[0] == 0 or obs.shape[1] != OBS_DIM or not np.isfinite(obs).all():
        raise ValueError(f"obs_heldout must be finite [N, {OBS_DIM}] with N >= 1, got shape {obs.shape}")
    present = obs[:, MASK] > 0.5
    vehicles = obs[:, VEHICLES].reshape(-1, N_SLOTS, N_VEHICLE_FEATURES)[present]
    if vehicles.shape[0] == 0:
        raise ValueError("obs_heldout: no present vehicle slot, so no vehicle feature has a range")
    ego = obs[:, EGO]
    return InputRange(tuple(np.r_[ego.min(0), vehicles.min(0)]), tuple(np.r_[ego.max(0), vehicles.max(0)]),
                      obs.shape[0], vehicles.shape[0])


def fit_combined(q_heldout, obs_heldout, legal_heldout=None, *, offsets: Offsets, input_range: InputRange,
                 ensemble: str = "std_offset", quantile: float = 0.99, safe_action=SAFE_ACTION,
                 min_input_scale: float = MIN_INPUT_SCALE) -> CombinedScales:
    """`combined`'s scales: the `quantile` of input_range and of `ensemble` over held-out states
    (states other than those `input_range` was fitted on); input's at least min_input_scale."""
    _check(ensemble in ENSEMBLE_DETECTORS, "ensemble", ensemble, f"one of {ENSEMBLE_DETECTORS}")
    _check(isinstance(quantile, float) and 0 < quantile < 1, "quantile", quantile, "in (0, 1)")
    batch = _Batch(q_heldout, obs_heldout, legal_heldout, None, safe_action, offsets=offsets, input_range=input_range)
    ens = threshold_at_budget(batch.at_greedy(ensemble), 1.0 - quantile)
    if not (math.isfinite(ens) and ens > 0):
        raise ValueError(f"{ensemble}'s in-distribution {quantile} quantile is {ens}: it cannot scale the combination")
    inp = max(threshold_at_budget(batch.at_greedy("input_range"), 1.0 - quantile), min_input_scale)
    return CombinedScales(ensemble, ens, inp, quantile, int(batch.greedy.size))


def fit_detectors(q_heldout, obs_heldout, legal_heldout=None, *, ensemble: str = "std_offset",
                  split: float = 0.5, safe_action=SAFE_ACTION) -> Fitted:
    """Every fit from held-out in-distribution states in episode order [N, ...]: offsets and input
    ranges on the first `split` of them, the combined scales on the rest."""
    n = len(q_heldout)
    cut = int(round(split * n))
    if not (0 < cut < n and len(obs_heldout) == n):
        raise ValueError(f"need q and obs of the same N, split {split} leaving states on both sides (N={n})")
    offsets, ranges = fit_offsets(q_heldout[:cut]), fit_input_range(obs_heldout[:cut])
    tail = slice(cut, n)
    legal = None if legal_heldout is None else np.asarray(legal_heldout)[tail]
    safe = np.asarray(safe_action)[tail] if np.ndim(safe_action) else safe_action
    combined = fit_combined(q_heldout[tail], obs_heldout[tail], legal, offsets=offsets, input_range=ranges,
                            ensemble=ensemble, safe_action=safe)
    return Fitted(offsets, ranges, combined)


# ------------------------------------------------------------------ a threshold for a false-alarm budget
def threshold_at_budget(in_dist_scores: np.ndarray, budget: float) -> float:
    """The smallest theta with at most `budget` of the in-distribution decisions scoring > theta.

    With n scores and m = floor(budget * n) (exact, in fractions) allowed above, theta is the
    (n - m)-th smallest score: scores equal to theta are not above it, so a tie at the cut stays
    below it (fewer than m may then be above).  +inf scores sort last: theta is +inf when more
    than m are +inf (no finite threshold keeps the budget).  NaN is refused."""
    s = np.asarray(in_dist_scores, dtype=np.float64).reshape(-1)
    if s.size == 0 or np.isnan(s).any():
        raise ValueError(f"in_dist_scores must be a non-empty array without NaN, got {s.size} scores "
                         f"({int(np.isnan(s).sum())} NaN)")
    if isinstance(budget, bool) or not isinstance(budget, (int, float)) or not 0 < budget < 1:
        raise ValueError(f"budget must be a fraction in (0, 1), got {budget!r}")
    m = math.floor(Fraction(budget) * s.size)
    return float(np.partition(s, s.size - m - 1)[s.size - m - 1])


# ------------------------------------------------------------------ files beside a checkpoint
def detectors_path(checkpoint: Path) -> Path:
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.stem + DETECTORS_SUFFIX)


def write_detectors(checkpoint: Path, fitted: Fitted) -> Path:
    """CKPT_STEM.detectors.json: the fit, with the checkpoint's name and sha256."""
    data = {"checkpoint": Path(checkpoint).name, "sha256": file_sha256(checkpoint), **asdict(fitted)}
    with atomic_write(path := detectors_path(checkpoint), "w") as f:
        f.write(json.dumps(data, indent=1, allow_nan=False) + "\n")
    return path


def read_detectors(checkpoint: Path) -> Fitted | None:
    """The fit beside `checkpoint`; None when there is none or it belongs to another file (its
    sha256 differs).  DetectorsError, naming the file and field, on a damaged file."""
    path = detectors_path(checkpoint)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        sha = data["sha256"]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise DetectorsError(f"{path}: not a detectors file ({type(e).__name__}: {e})") from None
    return Fitted.from_json(data, str(path)) if sha == file_sha256(checkpoint) else None
