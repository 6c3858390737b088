"""rpf-reproduce on a tiny grid (RPF and DQN, seed 0, a few thousand transitions each): interrupted
in its first run, run again, it resumes that run, trains the other, and regenerates the results
into a folder of the test's; --status says where each run is."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rpf.common.run_dir import RunDir
from rpf.policy.threshold import read_calibration
from rpf.wire.transport import free_tcp_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]
TINY = {"replay.learning_starts": 500, "replay.capacity": 20000, "replay.prefault": "false",
        "learner.total_transitions": 3000, "learner.checkpoint_every": 1000, "learner.broadcast_every": 20,
        "eval.n_episodes": 2, "eval.value_episodes": 1, "eval.value_horizon": 150,
        "agent.target_update_period": 500, "metrics.base_port": 0, "tensorboard.every": 500}


PORTS = {}


def _argv(tmp_path: Path, *extra: str) -> list[str]:
    if not PORTS:                       # free ports, the same for every call of the test (a resume reuses them)
        PORTS.update({"transport.replay_listen": f"tcp/127.0.0.1:{free_tcp_port()}",
                      "transport.learner_listen": f"tcp/127.0.0.1:{free_tcp_port()}"})
    sets = {**TINY, **PORTS, "transport.namespace": f"rep{os.getpid()}"}
    argv = [sys.executable, "-m", "rpf.deploy.reproduce", "--root", str(tmp_path / "grid"), "--seeds", "0",
            "--parallel", "1", "--results-out", str(tmp_path / "results"), "--results-episodes", "2",
            "--results-bench", "0", *extra]
    for k, v in sets.items():
        argv += ["--set", f"{k}={v}"]
    return argv


def test_the_grid_resumes_after_an_interruption_and_ends_in_results(tmp_path):
    rpf, dqn = RunDir(tmp_path / "grid" / "rpf_seed0"), RunDir(tmp_path / "grid" / "dqn_seed0")
    proc = subprocess.Popen(_argv(tmp_path), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 180
    while not rpf.list_checkpoints():
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()[-3000:]
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)                            # Ctrl-C in the first run
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 130, out[-3000:]
    stopped_at = rpf.list_checkpoints()[-1][0]
    assert 1000 <= stopped_at < 3000 and not dqn.config.exists(), out[-3000:]
    status = subprocess.run(_argv(tmp_path, "--status"), capture_output=True, text=True, timeout=60)
    assert status.returncode == 0 and "| rpf_seed0 | stopped |" in status.stdout and \
        "| dqn_seed0 | not started |" in status.stdout, status.stdout

    again = subprocess.run(_argv(tmp_path), capture_output=True, text=True, timeout=480)
    log = (tmp_path / "grid" / "reproduce.log").read_text()
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert "rpf_seed0: resuming" in log and "dqn_seed0: starting" in log and "all 2 runs done" in log
    assert f"resumed from {rpf.checkpoint(stopped_at)}" in (rpf.logs / "learner.log").read_text()
    for run in (rpf, dqn):
        assert run.list_checkpoints()[-1][0] >= 3000
    status = subprocess.run(_argv(tmp_path, "--status"), capture_output=True, text=True, timeout=60)
    assert status.stdout.count("| done |") == 2, status.stdout
    results = tmp_path / "results"
    for name in ("models/rpf_seed0.pt", "models/dqn_seed0.pt", "runs/rpf_seed0/history.csv", "threshold_sweep.csv",
                 "ood/summary.json", "figures/learning_curves.png", "tables.md"):
        assert (results / name).exists(), name
    assert read_calibration(results / "models" / "rpf_seed0.pt") is not None
    assert not (results / "ood_bench").exists()                # --results-bench 0: no benchmark
    expected = json.loads((results / "expected.json").read_text())
    assert expected["models"] == {"rpf": "results/models/rpf_seed0.pt", "dqn": "results/models/dqn_seed0.pt"}
    tables = (results / "tables.md").read_text()
    assert "rpf_seed0: evaluation on the test episodes" in tables
    assert "seed 0: RPF overestimation ratio" in tables and "seed 0: RPF normalised return" in tables, tables
    # a finished grid is left alone: nothing started, only the results again
    assert subprocess.run(_argv(tmp_path, "--no-results"), capture_output=True, text=True, timeout=120).returncode == 0
    assert "rpf_seed0: done" in (tmp_path / "grid" / "reproduce.log").read_text()
