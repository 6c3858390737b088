"""results/seed_spread.py: seeds line up by evaluation point though their exact counts differ, the
band is the population std over seeds, and a run under the wrong flag is refused."""
from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("seed_spread", REPO / "results" / "seed_spread.py")
seed_spread = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(seed_spread)

COLUMNS = ["checkpoint", "transitions", "algo", "policy", "collision_free_share", "normalised_return"]


def write_run(root: Path, algo: str, rows: list[tuple[int, float, float]]) -> Path:
    (root / "eval").mkdir(parents=True)
    with open(root / "eval" / "history.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for t, cf, ret in rows:
            w.writerow([f"ckpt_{t:010d}.pt", t, algo, "greedy", cf, ret])
    return root


def test_the_band_is_the_std_over_seeds_at_shared_points(tmp_path, capsys):
    # exact counts a few transitions past each 50k point, different per seed, as real runs have
    a = write_run(tmp_path / "rpf_a", "rpf", [(1_000_004, 1.0, 0.8), (1_500_010, 1.0, 0.9), (2_000_020, 1.0, 1.0)])
    b = write_run(tmp_path / "rpf_b", "rpf", [(1_000_031, 1.0, 1.0), (1_500_002, 0.99, 0.7)])
    d = write_run(tmp_path / "dqn_a", "dqn", [(1_500_007, 1.0, 1.1)])
    assert seed_spread.main(["--rpf", str(a), "--rpf", str(b), "--dqn", str(d), "--from", "1000000"]) == 0
    out = capsys.readouterr().out
    assert "| 1,500,000 | 1.00 / 0.900 | 0.99 / 0.700 | 0.100 |" in out
    assert "| 2,000,000 | 1.00 / 1.000 | - | - |" in out
    s = seed_spread.spread(seed_spread.collect_histories([a, b])["rpf"], 1_000_000)
    assert s["points"] == 2                                       # 2M is not shared
    assert s["normalised_return"]["std_over_seeds_mean"] == pytest.approx(0.1)
    assert s["normalised_return"]["per_seed_mean"] == pytest.approx([0.85, 0.85])
    assert s["normalised_return"]["per_seed_std"] == pytest.approx([0.05, 0.15])
    assert s["points_with_a_collision"] == 1
    assert "DQN (1 runs, 1 shared points from 1,000,000)" in out


def test_a_run_under_the_wrong_flag_or_without_history_is_refused(tmp_path, capsys):
    d = write_run(tmp_path / "dqn_a", "dqn", [(1_000_000, 1.0, 1.0)])
    assert seed_spread.main(["--rpf", str(d)]) == 1
    assert "wrong flag" in capsys.readouterr().err
    assert seed_spread.main(["--rpf", str(tmp_path / "missing")]) == 1
    assert "missing" in capsys.readouterr().err


def test_a_kept_copy_reads_like_its_run_directory(tmp_path, capsys):
    # results/runs/grid5m/<run>/: history.csv at the top (in_progress.py, make_results.ship_run)
    live = write_run(tmp_path / "live" / "rpf_a", "rpf", [(1_500_010, 1.0, 0.9), (2_000_020, 0.98, 1.0)])
    kept = tmp_path / "kept" / "rpf_a"
    kept.mkdir(parents=True)
    (kept / "history.csv").write_bytes((live / "eval" / "history.csv").read_bytes())
    assert seed_spread.main(["--rpf", str(live)]) == 0
    from_live = capsys.readouterr().out
    assert seed_spread.main(["--rpf", str(kept)]) == 0
    assert capsys.readouterr().out == from_live
    assert "| 2,000,000 | 0.98 / 1.000 | - |" in from_live
