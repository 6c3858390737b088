"""The short chaos run (bench/bench_chaos.py): a real rpf-train with two learner shards whose
every role (an actor, replay, each learner shard, the evaluator) is SIGKILLed twice at random
moments; it must finish with every acknowledged transition in the buffer exactly once, weight
versions monotonic per learner origin and shard, at most a checkpoint interval of updates lost
per shard kill, and the whole ensemble's newest checkpoint at the run's end.  (An unsharded learner's kill:
test_training_e2e.py.)  CI once timed out here: the run stood still at 24,970 of 25,000 with
shard 1 finished first (replay/rate_limiter.py, live shards); the bench now stops a run at
--timeout-s and names what each role last did, well inside the test's timeout.

18,000 transitions: the ten kills are over by ~7,500 (measured on 2 cores beside two training
runs); the rest only shows the run finishing by itself, and bench_chaos stops with a failure
named if the kills come near the end (0.9 x --transitions = 16,200).  The long chaos run (5 kills
per role, 100,000 transitions) is a benchmark: docs/benchmarks.md."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]     # ~3 min on 2 quiet cores; more when shared


def test_short_chaos_run_loses_nothing_acknowledged(tmp_path):
    r = subprocess.run([sys.executable, str(REPO / "bench" / "bench_chaos.py"), "--kills-per-role", "2",
                        "--transitions", "18000", "--gap-s", "1.5", "--run-dir", str(tmp_path), "--seed", "1",
                        "--shards", "2", "--timeout-s", "900"],      # a stall is reported by the bench, not killed
                       capture_output=True, text=True, timeout=1150)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:] + (tmp_path / "run" / "chaos-launcher.out").read_text()[-3000:]
    assert "[FAILED]" not in out and out.count("[ok]") == 9, out
    assert re.search(r"^learner-1\s+2\s", out, re.M), out               # shard 1 was killed as a role too
    assert "acknowledged transitions lost: 0" in out and "duplicates in the buffer: 0" in out
