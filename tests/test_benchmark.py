"""The OOD benchmark measured right (evaluation/ood/benchmark.py, bench_scores.py) end to end on
the shipped seed-0 pair, tiny: every family with its twin, the negatives, the candidate rules set
to their budget, and summary.json's fields; resumed, it runs nothing again."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest

from rpf.common.config import load_config
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.ood import benchmark
from rpf.evaluation.ood.benchmark import CANDIDATES, Benchmark, run
from rpf.evaluation.ood.families import ALL_FAMILIES

REPO = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def test_a_tiny_benchmark_gives_every_row_and_resumes(tmp_path, monkeypatch):
    # the first two registrations' candidates (the sumo ones run in tests/test_closed_loop.py's)
    monkeypatch.setitem(benchmark.REGISTERED, 5, CANDIDATES[:9])
    models = tmp_path / "models"
    models.mkdir()
    for name in ("rpf_seed0.pt", "rpf_seed0.c_v_safe.json", "dqn_seed0.pt"):
        shutil.copy(REPO / "results" / "models" / name, models / name)     # the detectors' fit is written beside
    cfg = load_config(None, [f"run_dir={tmp_path / 'run'}"])
    bench = Benchmark(cfg, models / "rpf_seed0.pt", models / "dqn_seed0.pt", n=1, seed=5, n_calibration=3)
    out = tmp_path / "bench"
    summary = run(bench, out, ShutdownFlag(), progress=False)
    rows = {(r["family"], r["policy"]): r for r in summary["rows"]}
    policies = {"dqn", "rpf_greedy", "rpf_safe", "sumo_driver"} | {p for _, p in rows if p.startswith("rpf_safe:")}
    assert len(policies) == 4 + 9
    for f in (*ALL_FAMILIES, "negatives"):
        for p in policies:
            r = rows[(f, p)]
            assert r["instances"] == 1 and 0.0 <= r["collision_rate_ci_low"] <= r["collision_rate_ci_high"] <= 1.0
    assert math.isfinite(rows[("standstill", "rpf_greedy")]["auroc_episode"])
    assert "tpr_at_1pct_fpr" in rows[("standstill", "rpf_safe")]
    assert {d["family"] for d in summary["detectors"]} == set(ALL_FAMILIES)
    assert (models / "rpf_seed0.detectors.json").exists()
    assert all(0 < r["theta"] for r in summary["meta"]["rules"].values())
    before = {p: p.stat().st_mtime_ns for p in (out / "work").iterdir()}
    again = run(bench, out, ShutdownFlag(), progress=False)
    assert {p: p.stat().st_mtime_ns for p in (out / "work").iterdir()} == before
    assert json.loads(json.dumps(again["rows"])) == json.loads(json.dumps(summary["rows"]))
