"""results/in_progress.py on runs still going: the table and the curves over training, from the
runs' own files (no model evaluated, nothing trained here)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from rpf.common.config import load_config, save_config
from rpf.common.run_dir import RunDir
from rpf.evaluation.outputs import write_csv

TOOL = Path(__file__).resolve().parents[1] / "results" / "in_progress.py"


def _run(root: Path, algo: str) -> Path:
    layout = RunDir(root / f"{algo}_seed0")
    layout.eval_dir.mkdir(parents=True)
    save_config(load_config(None, [f"agent.algo={algo}", "learner.checkpoint_every=50000"]), layout.config)
    rows = []
    for i, t in enumerate((50_000, 100_000, 150_000)):
        rows.append({"checkpoint": f"ckpt_{t:010d}.pt", "transitions": t, "nominal_transitions": t,
                     "algo": algo, "policy": "greedy", "collision_free_share": 0.9 + 0.05 * i,
                     "normalised_return": 0.8 + 0.1 * i, "cv_mean": "nan" if algo == "dqn" else 0.3 / (i + 1),
                     "cv_std": 0.01, "cv_p1": 0.01, "cv_p99": 0.5, "value_predicted_mean": 20 * (i + 1),
                     "value_reference_mean": 60.0, "overestimation_ratio": (i + 1) / 3})
    write_csv(layout.eval_history, rows)
    write_csv(layout.episodes_csv, [{"ret": 50.0, "length": 100, "collision": 0, "off_road": 0, "cv_median": ""}] * 3)
    return layout.root


def test_the_table_and_the_three_curves_of_runs_still_going(tmp_path):
    runs = [_run(tmp_path, "rpf"), _run(tmp_path, "dqn")]
    figures = tmp_path / "figures"
    r = subprocess.run([sys.executable, str(TOOL), *map(str, runs), "--out", str(tmp_path / "kept"),
                        "--figures", str(figures)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "| 150,000 | 1.00 | 1.000 | 0.100 | 0.500 |" in r.stdout, r.stdout
    for name in ("learning_curves.png", "cv_evolution.png", "value_calibration.png"):
        assert (figures / name).stat().st_size > 10_000, name
    assert (tmp_path / "kept" / "rpf_seed0" / "history.csv").is_file()


def test_the_launcher_log_and_the_load_log_travel_with_a_resumable_run(tmp_path):
    """So that wall_time.py sums a run's starts on every machine it ran on, and its load with them
    (the checkpoint here is bytes: this checks what is copied; tests/test_training_e2e.py resumes
    a real one)."""
    run = _run(tmp_path, "rpf")
    layout = RunDir(run)
    layout.checkpoints.mkdir()
    layout.checkpoint(150_000).write_bytes(b"a checkpoint")
    layout.logs.mkdir()
    layout.log("train").write_text("2026-12-25 12:20:00,000 train INFO __main__: run x: rpf\n")
    (run / "load.log").write_text("2026-12-25T12:21:00Z load=5.00,5.00,5.00 transitions=150000\n")
    kept = tmp_path / "kept"
    r = subprocess.run([sys.executable, str(TOOL), str(run), "--resumable", "--out", str(kept)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (kept / run.name / "load.log").read_text() == (run / "load.log").read_text()
    assert (kept / run.name / "resume" / "train.log").read_text() == layout.log("train").read_text()
    moved = RunDir(tmp_path / "moved")
    r = subprocess.run([sys.executable, str(TOOL), "--restore", str(kept / run.name), str(moved.root)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert moved.latest_checkpoint().read_bytes() == b"a checkpoint"
    assert moved.log("train").read_text() == layout.log("train").read_text()
    assert (moved.root / "load.log").read_text() == (run / "load.log").read_text()
