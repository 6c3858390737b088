"""results/make_results.py's bookkeeping: which seeds get the OOD benchmark, and a shipped model
never keeps the calibration files of the model it replaced.  (The rest of make_results runs in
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


def test_a_replaced_model_loses_its_old_calibrations_and_the_same_model_keeps_them(tmp_path):
    run, out = _run(tmp_path / "run"), tmp_path / "out"
    models = out / "models"
    models.mkdir(parents=True)
    sidecars = ("rpf_seed0.c_v_safe.json", "rpf_seed0.detectors.json", "rpf_seed0.safe_rule.json")
    shutil.copyfile(MODELS / "rpf_seed0.pt", models / "rpf_seed0.pt")          # the same model shipped again
    for name in sidecars:
        (models / name).write_text("{}")
    (models / "rpf_seed1.safe_rule.json").write_text("{}")
    assert make_results.ship_run(run, out)[0] == "rpf_seed0"
    assert all((models / name).exists() for name in sidecars)

    shutil.copyfile(MODELS / "rpf_seed1.pt", models / "rpf_seed0.pt")          # another model where it goes
    make_results.ship_run(run, out)
    assert not any((models / name).exists() for name in sidecars)
    assert (models / "rpf_seed1.safe_rule.json").exists()                       # another model's: untouched
    assert (models / "rpf_seed0.pt").read_bytes() == (MODELS / "rpf_seed0.pt").read_bytes()


def test_a_negative_benchmark_size_is_refused_by_name(capsys):
    with pytest.raises(SystemExit) as e:
        make_results.main(["--rpf", "x", "--dqn", "y", "--bench-instances", "-1"])
    assert e.value.code == 2
    assert "--bench-instances" in capsys.readouterr().err
