"""c_v_safe, the safe policy's threshold: which value applies, and the calibration a model carries.

Why one module: the threshold is a property of a trained model, not a constant (SPEC §6).  The
paper chose c_v_safe = 0.02 as twice the level its agent's c_v of the chosen action settled at
(0.01); this build's models settle at ~0.03 (the shipped seed 0 calibrated to 0.058), where a
literal 0.02 flags nearly every step.
So a model is calibrated the paper's way (`calibrated_value`: twice the mean c_v of the chosen
action, greedy on the ensemble mean, over the test episodes, to two significant digits) and the
result is stored beside its checkpoint (CKPT_STEM.c_v_safe.json, with the checkpoint's sha256 so a
file left beside a replaced checkpoint is not believed).  During training the evaluator
calibrates every checkpoint it evaluates and the newest is the run's threshold
(run_dir/status/c_v_safe.json), which the learner broadcasts with the weights.

Which value applies (`resolve`), first that exists:
    1. a value given on the command line (rpf-eval --c-v-safe)    source "override"
    2. agent.c_v_safe when positive (a config override)             source "override"
    3. the model's calibration, or the run's newest                 source "calibrated"
    4. the paper's 0.02 (PAPER_C_V_SAFE): nothing calibrated yet    source "paper"
Every output that uses a threshold records its value and source.
"""
from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rpf.common.atomic import atomic_write
from rpf.common.config import AgentConfig
from rpf.common.run_dir import RunDir

log = logging.getLogger(__name__)
PAPER_C_V_SAFE = 0.02                 # SPEC §3: the paper's threshold, 2 x its settled level 0.01
CALIBRATION_FACTOR = 2.0              # the paper's rule: twice the settled in-distribution level
CALIBRATION_RULE = ("2 x the mean c_v of the chosen action, greedy on the ensemble mean, over the test episodes, "
                    "to 2 significant digits")
CALIBRATION_SUFFIX = ".c_v_safe.json"
SOURCES = ("override", "calibrated", "paper")


class CalibrationError(ValueError):
    """A calibration file is unreadable or holds a value that is not a threshold; names the file."""


@dataclass(frozen=True)
class Threshold:
    """The threshold in use and where it came from (`source` in SOURCES; `detail` says exactly)."""
    value: float
    source: str
    detail: str

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"threshold source must be one of {SOURCES}, got {self.source!r}")
        check_threshold(self.value, self.detail)

    def __str__(self) -> str:
        return f"{self.value:g} ({self.source}: {self.detail})"

    def as_dict(self) -> dict[str, Any]:
        return {"c_v_safe": self.value, "c_v_safe_source": self.source, "c_v_safe_detail": self.detail}


@dataclass(frozen=True)
class Calibration:
    """A model's threshold the paper's way, and what it was measured on."""
    c_v_safe: float
    cv_mean: float                    # mean c_v of the chosen action over the episodes
    n_episodes: int
    checkpoint: str                   # the checkpoint's file name
    transitions: int | None
    sha256: str                       # of the checkpoint file
    rule: str = CALIBRATION_RULE

    def threshold(self) -> Threshold:
        return Threshold(self.c_v_safe, "calibrated",
                         f"{self.checkpoint}: 2 x c_v mean {self.cv_mean:.4f} over {self.n_episodes} test episodes")


def check_threshold(value: Any, what: str = "c_v_safe") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{what}: a threshold must be a positive finite number, got {value!r}")
    return float(value)


def calibrated_value(cv_mean: float) -> float:
    """CALIBRATION_FACTOR x cv_mean to two significant digits (shipped seed 0: 2 x 0.0291 -> 0.058; the paper: 0.02)."""
    if not (math.isfinite(cv_mean) and cv_mean > 0):
        raise ValueError(f"cannot calibrate on a mean c_v of {cv_mean!r} (an ensemble's c_v is positive and finite)")
    raw = CALIBRATION_FACTOR * cv_mean
    return float(f"{raw:.2g}")


def resolve(agent: AgentConfig, flag: float | None = None, calibrated: Threshold | Calibration | None = None,
            flag_name: str = "--c-v-safe") -> Threshold:
    """The threshold that applies (the order of the module docstring)."""
    if flag is not None:
        return Threshold(check_threshold(flag, flag_name), "override", flag_name)
    if agent.c_v_safe > 0:
        return Threshold(float(agent.c_v_safe), "override", "agent.c_v_safe")
    if isinstance(calibrated, Calibration):
        return calibrated.threshold()
    if calibrated is not None:
        return calibrated
    return Threshold(PAPER_C_V_SAFE, "paper", "the paper's 0.02: nothing calibrated")


# ------------------------------------------------------------------ files
def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def calibration_path(checkpoint: Path) -> Path:
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.stem + CALIBRATION_SUFFIX)


def _write(path: Path, cal: Calibration) -> Path:
    with atomic_write(path, "w") as f:
        f.write(json.dumps(asdict(cal), indent=1) + "\n")
    return path


def write_calibration(checkpoint: Path, cal: Calibration) -> Path:
    return _write(calibration_path(checkpoint), cal)


def _read(path: Path) -> Calibration | None:
    """The Calibration in the JSON file at `path`; None when there is no file."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        return Calibration(c_v_safe=check_threshold(data["c_v_safe"], f"{path}: c_v_safe"),
                           cv_mean=float(data["cv_mean"]), n_episodes=int(data["n_episodes"]),
                           checkpoint=str(data["checkpoint"]),
                           transitions=None if data.get("transitions") is None else int(data["transitions"]),
                           sha256=str(data["sha256"]), rule=str(data.get("rule", CALIBRATION_RULE)))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CalibrationError(f"{path}: not a calibration ({type(e).__name__}: {e})") from None


def read_calibration(checkpoint: Path) -> Calibration | None:
    """The calibration beside `checkpoint`; None when there is none, or when it belongs to
    another file (its sha256 differs: a checkpoint written anew since).  CalibrationError on a
    damaged file."""
    cal = _read(calibration_path(checkpoint))
    return cal if cal is not None and cal.sha256 == file_sha256(checkpoint) else None


def write_run_threshold(path: Path, cal: Calibration) -> None:
    """run_dir/status/c_v_safe.json: the run's newest calibration (the learner broadcasts it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write(path, cal)


def read_run_threshold(path: Path) -> Calibration | None:
    """The run's newest calibration, None before the first.  CalibrationError on a damaged file."""
    return _read(Path(path))


class RunThreshold:
    """The run's threshold as training goes on: `current()` re-reads status/c_v_safe.json when
    it changed (one stat per call), resolved against the config (an override wins)."""

    def __init__(self, agent: AgentConfig, path: Path):
        self.agent, self.path = agent, Path(path)
        self._stamp: tuple[int, int] | None = None
        self._threshold = resolve(agent)

    def current(self) -> Threshold:
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return self._threshold
        stamp = (st.st_mtime_ns, st.st_size)
        if stamp != self._stamp:
            self._stamp = stamp
            try:
                self._threshold = resolve(self.agent, None, read_run_threshold(self.path))
            except CalibrationError as e:
                log.warning("keeping c_v_safe %s: %s", self._threshold, e)
        return self._threshold


# ------------------------------------------------------------------ calibrating a model
def calibrates_to(k: int, rule: str, cv_mean: float | None) -> float | None:
    """What an evaluation of a K-member model with `rule` calibrates c_v_safe to (its mean c_v of
    the chosen action `cv_mean`): greedy evaluations of ensembles only, else None."""
    if rule != "greedy" or k < 2 or cv_mean is None or not (math.isfinite(cv_mean) and cv_mean > 0):
        return None
    return calibrated_value(cv_mean)


def calibration_of(summary: dict[str, Any], path: Path) -> Calibration | None:
    """The Calibration a greedy evaluation's summary gives the checkpoint at `path` (None: none)."""
    if summary.get("c_v_safe_calibrated") is None:
        return None
    return Calibration(c_v_safe=summary["c_v_safe_calibrated"], cv_mean=float(summary["cv_mean"]),
                       n_episodes=int(summary["n_episodes"]), checkpoint=Path(path).name,
                       transitions=summary.get("transitions"), sha256=file_sha256(Path(path)))


def record_calibration(run_dir: RunDir, cal: Calibration, path: Path) -> None:
    """During training: the checkpoint's calibration beside it, and the run's threshold
    (status/c_v_safe.json) when this checkpoint is the newest calibrated."""
    write_calibration(path, cal)
    try:
        current = read_run_threshold(run_dir.c_v_safe)
    except CalibrationError as e:
        log.warning("replacing a damaged run threshold: %s", e)
        current = None
    if current is None or (cal.transitions or 0) >= (current.transitions or 0):
        write_run_threshold(run_dir.c_v_safe, cal)
