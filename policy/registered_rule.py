"""The safe policy's rule as SPEC §6 decided it, and the threshold a model carries for it.

The fourth registered run (bench seed 14) chose `gate/combined+hyst0.5x3/sumo`: a gate on the
`combined` detector (the input-range check or the offset-free std, each over its in-distribution
p99; policy/detectors.py), with hysteresis (leave at half the threshold after 3 calm decisions),
handing the step to the SUMO driver while alarmed (policy/fallbacks.py).  Its shape is fixed here
(REGISTERED); its threshold is a property of each model, like c_v_safe: set in closed loop on the
model's calibration episodes to at most TARGET of their decisions departing from greedy
(evaluation/ood/closed_loop.py), and stored beside the checkpoint as CKPT_STEM.safe_rule.json with
the checkpoint's sha256 (a file left beside a replaced checkpoint is not believed).  The rule
also needs the detectors' constants fitted for the model (CKPT_STEM.detectors.json).

`rpf-eval --calibrate-rule --checkpoint CKPT` writes both; a model without them is evaluated with
the paper's rule at its c_v_safe, and every output says which rule it used.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from rpf.common.atomic import atomic_write
from rpf.policy.rules import SafeRule
from rpf.policy.threshold import file_sha256

# (kind, detector, hysteresis (leave, hold), fallback): the decided rule, theta per model
REGISTERED: tuple[str, str, tuple[float, int], str] = ("gate", "combined", (0.5, 3), "sumo")
TARGET = 0.0005                     # closed-loop departures on the calibration episodes (half the 0.1% budget)
N_FRESH = 200                       # fresh in-distribution calibration episodes beside the 100 test episodes
CALIBRATION_SEED_BASE = 4_000_000   # their seeds: from CALIBRATION_SEED_BASE + 100,000 x CALIBRATION_BENCH_SEED
CALIBRATION_BENCH_SEED = 14         # the registered run's, so that the shipped models' thetas regenerate
# where the fresh calibration episodes are drawn from, the first N_FRESH that start clean
FRESH_SEEDS = range(CALIBRATION_SEED_BASE + 100_000 * CALIBRATION_BENCH_SEED,
                    CALIBRATION_SEED_BASE + 100_000 * (CALIBRATION_BENCH_SEED + 1))
SUFFIX = ".safe_rule.json"


class RuleFileError(ValueError):
    """A rule file is unreadable or holds no valid rule; names the file."""


def registered_rule(theta: float) -> SafeRule:
    kind, detector, (leave, hold), fallback = REGISTERED
    return SafeRule(kind, theta, detector, leave, hold, fallback)


def rule_path(checkpoint: Path) -> Path:
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.stem + SUFFIX)


def write_rule(checkpoint: Path, rule: SafeRule, how: dict[str, Any]) -> Path:
    """CKPT_STEM.safe_rule.json: the rule, how its theta was set, the checkpoint's name and sha256."""
    data = {"checkpoint": Path(checkpoint).name, "sha256": file_sha256(checkpoint),
            "rule": dataclasses.asdict(rule), "calibration": how}
    with atomic_write(path := rule_path(checkpoint), "w") as f:
        f.write(json.dumps(data, indent=1, allow_nan=False) + "\n")
    return path


def read_rule(checkpoint: Path) -> SafeRule | None:
    """The rule beside `checkpoint`; None when there is none or it belongs to another file (its
    sha256 differs).  RuleFileError, naming the file, on a damaged file or an invalid rule."""
    path = rule_path(checkpoint)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
        sha, fields = data["sha256"], data["rule"]
        rule = SafeRule(**fields)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise RuleFileError(f"{path}: not a safe-rule file ({type(e).__name__}: {e})") from None
    return rule if sha == file_sha256(checkpoint) else None
