"""results/ablation_table.py's decision: the criteria of docs/SPEC.md §6, fixed before the runs."""
from __future__ import annotations

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("ablation_table", REPO / "results" / "ablation_table.py")
ablation = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ablation)


def _arm(cf: float, ratio: float, lc: float, rev: float, ret: float) -> dict[int, dict]:
    row = {"collision_free_share": str(cf), "overestimation_ratio": str(ratio), "lane_changes_per_episode": str(lc),
           "lane_change_earliest_reversal_share": str(rev), "normalised_return": str(ret)}
    return {750_000: row, 1_000_000: row}


def test_eligibility_then_calibration_then_lane_changes_then_return():
    at = [750_000, 1_000_000]
    # L2 is best calibrated but crashes: not eligible; L0 and L1 tie on the ratio (within 0.1),
    # L1 changes lanes less and wins though L0 returns more
    arms = {"L0": _arm(1.0, 1.25, 7.0, 0.4, 0.95), "L1": _arm(0.99, 1.18, 1.5, 0.1, 0.90),
            "L2": _arm(0.90, 1.01, 1.0, 0.0, 0.99)}
    winner, why = ablation.decide(arms, at)
    assert winner == "L1" and any("NOT eligible" in w for w in why)
    # a clearly better ratio wins outright, whatever the lane changes
    arms["L2"] = _arm(1.0, 1.02, 3.0, 0.3, 0.80)
    assert ablation.decide(arms, at)[0] == "L2"
    # |log ratio|: 0.8 (underestimating by 1.25x) is as far from 1 as 1.25
    assert ablation.decide({"a": _arm(1.0, 0.8, 1.0, 0.0, 1.0), "b": _arm(1.0, 1.3, 1.0, 0.0, 1.0)}, at)[0] == "a"
    assert ablation.decide({"a": _arm(0.5, 1.0, 1.0, 0.0, 1.0)}, at)[0] is None
    partial = {"a": _arm(1.0, 1.0, 1.0, 0.0, 1.0), "b": {t: r for t, r in _arm(1.0, 1.0, 1.0, 0.0, 1.0).items()
                                                         if t < at[0]}}
    winner, why = ablation.decide(partial, at)
    assert winner is None and why[0].startswith("undecided: b")
