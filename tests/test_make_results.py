"""results/make_results.py's bookkeeping: which seeds get the OOD benchmark, and a shipped model
is never taken for the model it replaced.  (The rest of make_results runs in
tests/test_reproduce.py on a tiny grid, with --results-bench 0: the rule's calibration and the
benchmark it calls take minutes even there, and have their own tests, test_registered_rule.py and
test_benchmark.py.)"""
from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import pytest

from rpf.common.run_dir import RunDir
from rpf.policy.detectors import read_detectors
from rpf.policy.registered_rule import read_rule
from rpf.policy.threshold import read_calibration

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "results"))
_spec = importlib.util.spec_from_file_location("make_results", REPO / "results" / "make_results.py")
make_results = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_results)

MODELS = REPO / "results" / "models"
GRID = REPO / "results" / "runs" / "grid5m"


def test_every_seed_with_both_algorithms_is_a_pair_in_seed_order():
    shipped = {name: Path(f"{name}.pt") for name in ("rpf_seed3", "dqn_seed0", "rpf_seed0", "dqn_seed2",
                                                     "rpf_seed10", "dqn_seed10", "dqn_seed3")}
    assert make_results.seed_pairs(shipped) == [(0, Path("rpf_seed0.pt"), Path("dqn_seed0.pt")),
                                                (3, Path("rpf_seed3.pt"), Path("dqn_seed3.pt")),
                                                (10, Path("rpf_seed10.pt"), Path("dqn_seed10.pt"))]


def _run(root: Path) -> Path:
    """A run directory whose newest checkpoint is the shipped seed-0 RPF model."""
    layout = RunDir(root)
    layout.checkpoints.mkdir(parents=True)
    layout.eval_dir.mkdir(parents=True)
    shutil.copyfile(MODELS / "rpf_seed0.pt", layout.checkpoint(5_000_007))
    shutil.copyfile(GRID / "rpf_seed0" / "history.csv", layout.eval_history)
    shutil.copyfile(GRID / "rpf_seed0" / "config.toml", layout.config)
    layout.episodes_csv.write_text("actor_id,episode,seed,member,ret,length,collision,off_road,near_collisions,"
                                   "lane_changes,env_steps\n0,0,1,0,5.0,10,0,0,0,0,10\n")
    return root


def test_a_replaced_models_calibrations_are_not_believed_for_the_new_one(tmp_path):
    """Shipping over another model needs no clean-up: each calibration file carries its model's
    sha256, so the old model's files beside the new one read as none (and are rewritten)."""
    run, out = _run(tmp_path / "run"), tmp_path / "out"
    models = out / "models"
    models.mkdir(parents=True)
    shutil.copyfile(MODELS / "rpf_seed1.pt", models / "rpf_seed0.pt")          # another model where it goes
    for suffix in (".c_v_safe.json", ".detectors.json", ".safe_rule.json"):
        shutil.copyfile(MODELS / f"rpf_seed1{suffix}", models / f"rpf_seed0{suffix}")
    assert read_calibration(models / "rpf_seed0.pt") is not None                # believed for its own model
    assert make_results.ship_run(run, out)[0] == "rpf_seed0"
    shipped = models / "rpf_seed0.pt"
    assert shipped.read_bytes() == (MODELS / "rpf_seed0.pt").read_bytes()
    assert read_calibration(shipped) is None and read_detectors(shipped) is None and read_rule(shipped) is None


def test_a_negative_benchmark_size_is_refused_by_name(capsys):
    with pytest.raises(SystemExit) as e:
        make_results.main(["--rpf", "x", "--dqn", "y", "--bench-instances", "-1"])
    assert e.value.code == 2
    assert "--bench-instances" in capsys.readouterr().err
