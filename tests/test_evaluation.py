"""Evaluation on real libsumo with real (freshly initialised) learner checkpoints."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from eval_helpers import new_agent, save_run_checkpoint, write_run_config
from rpf.actors.environment_loop import EpisodeResult, run_episode, run_test_episodes
from rpf.actors.policy_actor import PolicyActor, SumoDriverActor
from rpf.common.config import EnvConfig, load_config
from rpf.evaluation.evaluator import CheckpointEvaluator
from rpf.evaluation.main import main
from rpf.evaluation.outputs import one_per_point, read_csv, read_history, sumo_driver_returns
from rpf.evaluation.summaries import cv_stats, summarise
from rpf.evaluation.watch import append_history
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.spaces import N_ACTIONS, SAFE_ACTION
from rpf.policy.threshold import calibrated_value, calibration_path, read_calibration, read_run_threshold

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("run")
    write_run_config(d, ["eval.n_episodes=4"])
    save_run_checkpoint(d, new_agent("rpf", seed=1), 50_000)
    save_run_checkpoint(d, new_agent("dqn", seed=2), 100_000)
    return d


def _strip(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in ("wall_s", "evaluated_at")}


def test_evaluation_is_deterministic_and_dqn_has_no_cv(run_dir, tmp_path):
    cfg = load_config(run_dir / "config.toml")
    rpf, dqn = run_dir / "checkpoints" / "ckpt_0000050000.pt", run_dir / "checkpoints" / "ckpt_0000100000.pt"
    ev = CheckpointEvaluator(cfg, tmp_path / "cache")
    try:
        a = ev.evaluate(rpf, out_dir=tmp_path / "a")
        b = ev.evaluate(rpf, out_dir=tmp_path / "b")
        d = ev.evaluate(dqn, out_dir=tmp_path / "d")
    finally:
        ev.close()
    assert _strip(a) == _strip(b)
    steps = [(p / "ckpt_0000050000" / "greedy" / "steps.csv").read_text() for p in (tmp_path / "a", tmp_path / "b")]
    assert steps[0] == steps[1] and len(steps[0].splitlines()) > 4
    assert a["n_episodes"] == 4 and a["k"] == 10 and a["algo"] == "rpf" and a["transitions"] == 50_000
    assert math.isfinite(a["cv_mean"]) and a["cv_p1"] <= a["cv_mean"] <= a["cv_p99"]
    assert a["normalised_return"] == pytest.approx(a["mean_return"] / a["sumo_mean_return"])
    assert d["k"] == 1 and math.isnan(d["cv_mean"]) and math.isnan(d["cv_p99"])
    on_disk = json.loads((tmp_path / "d" / "ckpt_0000100000" / "greedy" / "summary.json").read_text())
    assert on_disk["cv_mean"] is None and on_disk["algo"] == "dqn"       # NaN -> null: valid JSON
    episodes = read_csv(tmp_path / "a" / "ckpt_0000050000" / "greedy" / "episodes.csv")
    assert [int(r["seed"]) for r in episodes] == list(TEST_SEEDS[:4])


def test_sumo_driver_through_the_evaluation_path_normalises_to_one(tmp_path):
    assert main(["--sumo-driver", "--episodes", "5", "--out", str(tmp_path), "--no-progress"]) == 0
    summary = json.loads((tmp_path / "sumo_driver" / "summary.json").read_text())
    assert summary["normalised_return"] == pytest.approx(1.0, abs=1e-12)
    cached = sumo_driver_returns(EnvConfig(), TEST_SEEDS[:5], tmp_path)
    rows = read_csv(tmp_path / "sumo_driver" / "episodes.csv")
    assert [float(r["return"]) for r in rows] == [cached[s] for s in TEST_SEEDS[:5]]


def test_sumo_driver_returns_are_cached_by_config_and_seeds(tmp_path, monkeypatch, caplog):
    seeds = TEST_SEEDS[:2]
    first = sumo_driver_returns(EnvConfig(), seeds, tmp_path)
    files = list(tmp_path.glob("sumo_driver_*.json"))
    assert len(files) == 1

    def must_not_run(*a, **k):
        raise AssertionError("the cache was not used")
    monkeypatch.setattr("rpf.evaluation.sumo_driver.run_sumo_driver_episodes", must_not_run)
    assert sumo_driver_returns(EnvConfig(), seeds, tmp_path) == first
    monkeypatch.undo()
    other = sumo_driver_returns(EnvConfig(t_gap=2.0), seeds, tmp_path)       # another config: another file
    assert len(list(tmp_path.glob("sumo_driver_*.json"))) == 2 and other.keys() == first.keys()
    files[0].write_text("{not json")
    assert sumo_driver_returns(EnvConfig(), seeds, tmp_path) == first
    assert "unreadable" in caplog.text


class FakeEnsemble:
    """Hand-made Q for every state: member k gives mean + spread * (k - 4.5) per action."""
    k = 10

    def __init__(self, mean, spread):
        self.q = np.asarray(mean)[None, :] + np.asarray(spread)[None, :] * (np.arange(10)[:, None] - 4.5)

    def q_values(self, obs):
        return self.q.copy()


def test_evaluator_applies_the_safe_rule_and_its_fallback():
    mean = np.full(N_ACTIONS, 10.0)
    mean[1] = 20.0                                   # best mean: accelerate
    mean[2] = 15.0                                   # second best: brake -1
    spread_all = np.full(N_ACTIONS, 5.0)             # c_v far above 0.02 for every action
    spread_one = spread_all.copy()
    spread_one[2] = 0.01                             # only action 2 is certain
    env = HighwayEnv()
    try:
        greedy = run_episode(env, PolicyActor(FakeEnsemble(mean, spread_all), "greedy"), seed=TEST_SEEDS[0],
                             max_steps=4)
        fallback = run_episode(env, PolicyActor(FakeEnsemble(mean, spread_all), "safe", c_v_safe=0.02),
                               seed=TEST_SEEDS[0], max_steps=4)
        certain = run_episode(env, PolicyActor(FakeEnsemble(mean, spread_one), "safe", c_v_safe=0.02),
                              seed=TEST_SEEDS[0], max_steps=4)
    finally:
        env.close()
    assert [s.action for s in greedy.steps] == [1] * 4 and greedy.fallbacks == 0
    assert [s.action for s in fallback.steps] == [SAFE_ACTION] * 4 and fallback.fallbacks == 4
    assert [s.ego_speed for s in fallback.steps] == [25.0, 21.0, 17.0, 13.0]     # -4 m/s^2 applied
    assert [s.action for s in certain.steps] == [2] * 4 and certain.fallbacks == 0
    assert [s.ego_speed for s in certain.steps] == [25.0, 24.0, 23.0, 22.0]
    cv2 = np.std(FakeEnsemble(mean, spread_one).q[:, 2]) / 15.0
    assert certain.steps[0].cv_chosen == pytest.approx(cv2)
    assert certain.steps[0].confidence == pytest.approx(1 - (cv2 - 0.01) / (0.02 - 0.01))


def test_agent_and_inputs_are_checked():
    with pytest.raises(ValueError, match="K=1"):
        PolicyActor(type("One", (), {"k": 1, "q_values": None})(), "safe")
    with pytest.raises(ValueError, match="'careful'"):
        PolicyActor(FakeEnsemble(np.ones(10), np.ones(10)), "careful")
    with pytest.raises(ValueError, match="c_v_safe"):
        PolicyActor(FakeEnsemble(np.ones(10), np.ones(10)), "safe", c_v_safe=-1.0)
    env = HighwayEnv()
    try:
        with pytest.raises(ValueError, match="ego_driver='sumo'"):
            run_test_episodes(env, SumoDriverActor(), TEST_SEEDS[:1])
    finally:
        env.close()
    with pytest.raises(ValueError, match="seeds"):
        summarise([_fake_result(7)], {})


def _fake_result(seed):
    return EpisodeResult(seed=seed, ret=1.0, length=1, collision=False, off_road=False, lane_changes=0,
                         near_time_gap=0, near_emergency_brake=0)


def test_cv_stats_ignore_nan_and_count_inf():
    s = cv_stats([0.01, 0.03, math.nan, math.inf])
    assert s["cv_mean"] == pytest.approx(0.02) and s["cv_std"] == pytest.approx(0.01) and s["cv_nonfinite"] == 1
    assert math.isnan(cv_stats([math.nan])["cv_mean"])


def test_history_survives_a_row_cut_short(tmp_path):
    h = tmp_path / "history.csv"
    append_history(h, {"checkpoint": "ckpt_0000000001.pt", "transitions": 1, "cv_mean": math.nan})
    with open(h, "a") as f:
        f.write("ckpt_0000000002.pt,2,0")                  # a crash mid-row
    append_history(h, {"checkpoint": "ckpt_0000000003.pt", "transitions": 3})
    assert [r["checkpoint"] for r in read_history(h)] == ["ckpt_0000000001.pt", "ckpt_0000000003.pt"]


def test_one_row_per_evaluation_point_the_one_nearest_it():
    # a stop's checkpoint (1,518,795) beside the interval's (1,500,015): one point, 1.5M, the earlier row
    rows = [{"checkpoint": f"ckpt_{t:010d}.pt", "transitions": str(t), "nominal_transitions": str(n), "policy": p}
            for t, n in ((1_518_795, 1_500_000), (1_450_003, 1_450_000), (1_500_015, 1_500_000))
            for p in ("greedy", "safe")]
    kept = list(one_per_point(rows).values())
    assert list(one_per_point(rows, interval=50_000)) == list(one_per_point(rows))      # same points either way
    assert [(r["transitions"], r["policy"]) for r in kept] == [
        ("1450003", "greedy"), ("1450003", "safe"), ("1500015", "greedy"), ("1500015", "safe")]


def test_bad_inputs_give_clear_errors_and_nonzero_exit(run_dir, tmp_path, capsys):
    # main() logs to the stderr of the moment (setup_logging): read it with capsys
    missing = tmp_path / "nope.pt"
    assert main(["--checkpoint", str(missing)]) == 1
    assert f"{missing}: no such file" in capsys.readouterr().err
    corrupt = tmp_path / "checkpoints" / "ckpt_0000000001.pt"
    corrupt.parent.mkdir()
    corrupt.write_bytes(b"\x00garbage" * 50)
    assert main(["--checkpoint", str(corrupt), "--episodes", "1", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "corrupt" in err and str(corrupt) in err
    assert main([]) == 2
    assert main(["--ood"]) == 2
    assert main(["--episodes", "0", "--checkpoint", str(corrupt)]) == 2
    assert main(["--watch", str(tmp_path / "no_such_run")]) == 1
    assert "no_such_run" in capsys.readouterr().err
    good = run_dir / "checkpoints" / "ckpt_0000050000.pt"
    assert main(["--checkpoint", str(good), "--set", "eval.bogus=1"]) == 2
    assert "eval.bogus" in capsys.readouterr().err
    dqn = run_dir / "checkpoints" / "ckpt_0000100000.pt"
    assert main(["--checkpoint", str(dqn), "--policy", "safe", "--out", str(tmp_path / "o")]) == 1
    assert "K=1" in capsys.readouterr().err
    # the real entry point's exit status
    proc = subprocess.run([sys.executable, "-m", "rpf.evaluation.main", "--checkpoint", str(corrupt)],
                          capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 1 and "corrupt" in proc.stderr


def test_calibrate_stores_the_models_c_v_safe_and_the_safe_policy_uses_it(run_dir, tmp_path, capsys):
    """rpf-eval --calibrate: 2 x the greedy mean c_v over the test episodes, beside the checkpoint;
    then --policy safe takes it by itself (and says so), --c-v-safe still overrides."""
    src = run_dir / "checkpoints" / "ckpt_0000050000.pt"
    run = tmp_path / "run"
    write_run_config(run, ["eval.n_episodes=3"])
    ckpt = run / "checkpoints" / src.name
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(src.read_bytes())
    assert main(["--checkpoint", str(ckpt), "--no-progress"]) == 0
    greedy = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (greedy["c_v_safe"], greedy["c_v_safe_source"]) == (0.02, "paper")        # nothing calibrated yet
    assert greedy["c_v_safe_calibrated"] == calibrated_value(greedy["cv_mean"])
    assert main(["--calibrate", "--checkpoint", str(ckpt), "--no-progress"]) == 0
    cal = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert cal["c_v_safe"] == greedy["c_v_safe_calibrated"] and cal["n_episodes"] == 3
    assert read_calibration(ckpt).c_v_safe == cal["c_v_safe"] and calibration_path(ckpt).is_file()
    assert main(["--checkpoint", str(ckpt), "--policy", "safe", "--no-progress"]) == 0
    safe = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (safe["c_v_safe"], safe["c_v_safe_source"]) == (cal["c_v_safe"], "calibrated")
    assert main(["--checkpoint", str(ckpt), "--policy", "safe", "--c-v-safe", "0.5", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["c_v_safe_source"] == "override"
    dqn = run_dir / "checkpoints" / "ckpt_0000100000.pt"
    assert main(["--calibrate", "--checkpoint", str(dqn), "--out", str(tmp_path / "o")]) == 1
    assert "needs an ensemble" in capsys.readouterr().err
    assert main(["--calibrate"]) == 2 and main(["--calibrate", "--checkpoint", str(ckpt), "--c-v-safe", "1"]) == 2


def _greedy(history: Path) -> list[dict]:
    return [r for r in read_history(history) if r["policy"] == "greedy"]


def _wait_rows(history: Path, n: int, proc: subprocess.Popen, timeout: float = 90.0) -> list[dict]:
    """The greedy rows, once there are `n`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rows = _greedy(history)
        if len(rows) >= n:
            return rows
        if proc.poll() is not None:
            raise AssertionError(f"watch exited early: {proc.returncode} {proc.stderr.read()}")
        time.sleep(0.2)
    raise AssertionError(f"history.csv has {len(read_history(history))} rows, waited for {n}")


@pytest.mark.slow
def test_watch_picks_up_new_checkpoints_and_restarts_without_duplicates(tmp_path):
    run = tmp_path / "run"
    write_run_config(run, ["eval.n_episodes=2", "eval.poll_s=0.2"])
    save_run_checkpoint(run, new_agent("rpf", seed=3), 50_000)
    history = run / "eval" / "history.csv"
    cmd = [sys.executable, "-m", "rpf.evaluation.main", "--watch", str(run)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        _wait_rows(history, 1, proc)
        # The corrupt one is the newest, so the watch (newest first) meets it before the good one.
        (run / "checkpoints" / "ckpt_0000125000.pt").write_bytes(b"not a checkpoint")
        save_run_checkpoint(run, new_agent("rpf", seed=4), 100_000)
        rows = _wait_rows(history, 2, proc)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err            # stopped, not finished
    assert [r["checkpoint"] for r in rows] == ["ckpt_0000050000.pt", "ckpt_0000100000.pt"]
    assert rows[1]["transitions"] == "100000" and rows[1]["algo"] == "rpf" and rows[1]["n_episodes"] == "2"
    assert float(rows[1]["cv_p1"]) <= float(rows[1]["cv_mean"]) <= float(rows[1]["cv_p99"])
    assert "skipping ckpt_0000125000.pt" in err
    # restart: nothing new to evaluate (the corrupt one is retried and skipped again)
    again = subprocess.run(cmd + ["--once"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert again.returncode == 0, again.stderr
    assert [r["checkpoint"] for r in _greedy(history)] == ["ckpt_0000050000.pt", "ckpt_0000100000.pt"]
    # each RPF checkpoint also with the safe policy at its own calibrated threshold (eval.safe_policy)
    safe = {r["checkpoint"]: r for r in read_history(history) if r["policy"] == "safe"}
    assert sorted(safe) == ["ckpt_0000050000.pt", "ckpt_0000100000.pt"]
    assert {r["c_v_safe_source"] for r in safe.values()} == {"calibrated"}
    assert "4 checkpoint evaluations already in" in again.stderr             # 2 checkpoints x greedy, safe
    assert os.path.exists(run / "eval" / "ckpt_0000100000" / "greedy" / "episodes.csv")
    # each evaluated checkpoint calibrated (its c_v_safe beside it), the newest is the run's threshold
    cals = {name: read_calibration(run / "checkpoints" / name) for name in ("ckpt_0000050000.pt", "ckpt_0000100000.pt")}
    assert all(c is not None and c.n_episodes == 2 for c in cals.values()) and len(cals) == 2
    assert read_run_threshold(run / "status" / "c_v_safe.json") == cals["ckpt_0000100000.pt"]
    assert float(rows[1]["c_v_safe_calibrated"]) == cals["ckpt_0000100000.pt"].c_v_safe
