"""results/headline.py: the comparison is made at a point every run has reached, and each of the
three expectations holds or is refuted on the figures it prints."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from rpf.common.config import load_config, save_config
from rpf.common.run_dir import RunDir
from rpf.evaluation.outputs import write_csv

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "results"))            # headline.py imports its neighbour ablation_table.py
_spec = importlib.util.spec_from_file_location("headline", REPO / "results" / "headline.py")
headline = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(headline)


def _run(root: Path, algo: str, seed: int, rows: dict[int, dict]) -> Path:
    layout = RunDir(root / f"{algo}_seed{seed}")
    layout.eval_dir.mkdir(parents=True)
    save_config(load_config(None, [f"agent.algo={algo}", f"seed={seed}", "learner.checkpoint_every=50000"]),
                layout.config)
    k = 1 if algo == "dqn" else 10
    write_csv(layout.eval_history, [{"checkpoint": f"ckpt_{t:010d}.pt", "transitions": t + 17, "updates": t - 50_000,
                                     "policy": "greedy", "k": k, **r} for t, r in sorted(rows.items())])
    return layout.root


def _row(ratio: float, lc: float, ret: float) -> dict:
    return {"collision_free_share": 1.0, "normalised_return": ret, "lane_changes_per_episode": lc,
            "lane_change_earliest_reversal_share": 0.0, "cv_mean": 0.04, "cv_p99": 0.07,
            "overestimation_ratio": ratio, "member_offset_std": 2.5}


def test_compared_at_the_largest_common_point_each_expectation_holds_or_is_refuted(tmp_path):
    rpf = _run(tmp_path, "rpf", 0, {100_000: _row(0.9, 0.5, 1.02), 150_000: _row(1.5, 1.2, 0.95)})
    dqn = _run(tmp_path, "dqn", 0, {100_000: _row(0.7, 1.0, 0.97), 150_000: _row(0.8, 0.5, 0.99),
                                    200_000: _row(0.8, 0.5, 0.99)})
    lines = headline.headline([rpf, dqn])
    assert "| dqn_seed0 | 200,000 | 150,000 | 1.00 | 0.990 | 0.50 | 0.00 | 0.0400 | 0.0700 | 0.80 | – |" in lines
    assert lines[lines.index("") + 1] == "At 150,000 transitions, the largest point every run has reached"
    checks = lines.index("Mean (range) over the last evaluations up to that point:") - 1
    assert lines[checks - 3:checks] == ["seed 0: RPF overestimation ratio 1.500 <= 1.3: refuted",
                                        "seed 0: RPF lane changes / episode 1.20 within 2x DQN's 0.50: refuted",
                                        "seed 0: RPF normalised return 0.950 >= DQN's 0.990: refuted"]
    assert lines[-2:] == ["dqn_seed0, the 2 evaluations 100,000–150,000: normalised return 0.980 (0.970–0.990), "
                          "lane changes / episode 0.75 (0.50–1.00), overestimation ratio 0.75 (0.70–0.80)",
                          "rpf_seed0, the 2 evaluations 100,000–150,000: normalised return 0.985 (0.950–1.020), "
                          "lane changes / episode 0.85 (0.50–1.20), overestimation ratio 1.20 (0.90–1.50)"]
    assert headline.headline([rpf, dqn], at=100_000)[-7:-4] == [
        "seed 0: RPF overestimation ratio 0.900 <= 1.3: holds",
        "seed 0: RPF lane changes / episode 0.50 within 2x DQN's 1.00: holds",
        "seed 0: RPF normalised return 1.020 >= DQN's 0.970: holds"]
    assert headline.headline([rpf, dqn], at=200_000)[-1] == "no comparison: 200000 is not evaluated in rpf_seed0"


def test_a_seed_without_its_dqn_run_says_the_comparison_waits_and_duplicates_are_refused(tmp_path):
    one = _run(tmp_path / "a", "rpf", 1, {50_000: _row(1.1, 0.5, 1.0)})
    assert headline.headline([one])[-5:-3] == ["seed 1: RPF overestimation ratio 1.100 <= 1.3: holds",
                                               "seed 1: no DQN run at this point: the comparisons with DQN wait"]
    with pytest.raises(SystemExit, match="a second rpf run with seed 1"):
        headline.headline([one, _run(tmp_path / "b", "rpf", 1, {50_000: _row(1.0, 0.5, 1.0)})])


def test_over_training_puts_the_runs_side_by_side_and_marks_points_not_reached(tmp_path):
    rpf = _run(tmp_path, "rpf", 0, {100_000: _row(0.9, 0.5, 1.02)})
    dqn = _run(tmp_path, "dqn", 0, {100_000: _row(0.7, 1.0, 0.97), 250_000: _row(0.8, 0.5, 0.99)})
    lines = headline.over_training([dqn, rpf], (100_000, 250_000))
    assert lines == ["| transitions | rpf_seed0 | dqn_seed0 |", "| --- | --- | --- |",
                     "| 100,000 | 1.00 / 1.020, c_v 0.040 / 0.070, LC 0.50, ratio 0.90 | "
                     "1.00 / 0.970, LC 1.00, ratio 0.70 |",
                     "| 250,000 | – | 1.00 / 0.990, LC 0.50, ratio 0.80 |"]
