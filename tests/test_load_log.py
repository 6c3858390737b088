"""results/load_log.py: a line a minute of the machine's load and each run's newest checkpoint,
appended to RUN/load.log, ended cleanly by SIGTERM (real processes, /proc/loadavg)."""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

TOOL = Path(__file__).resolve().parents[1] / "results" / "load_log.py"
LINE = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ load=[\d.]+,[\d.]+,[\d.]+ transitions=(\d*)$")


def test_one_line_each_with_the_newest_checkpoint(tmp_path):
    fresh, going = tmp_path / "fresh", tmp_path / "going"
    fresh.mkdir()
    (going / "checkpoints").mkdir(parents=True)
    for t in (50_000, 100_017):
        (going / "checkpoints" / f"ckpt_{t:010d}.pt").write_bytes(b"")
    (going / "checkpoints" / "ckpt_0000100017.c_v_safe.json").write_text("{}")
    for _ in range(2):
        r = subprocess.run([sys.executable, str(TOOL), str(fresh), str(going), "--once"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
    got = {run.name: [LINE.match(x) for x in (run / "load.log").read_text().splitlines()] for run in (fresh, going)}
    assert all(got["fresh"]) and [m.group(1) for m in got["fresh"]] == ["", ""]      # appended, not replaced
    assert all(got["going"]) and [m.group(1) for m in got["going"]] == ["100017", "100017"]


def test_a_missing_run_is_named_and_sigterm_ends_it_cleanly(tmp_path):
    r = subprocess.run([sys.executable, str(TOOL), str(tmp_path / "nowhere")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and "nowhere" in r.stderr
    proc = subprocess.Popen([sys.executable, str(TOOL), str(tmp_path), "--every", "0.2"])
    deadline = time.monotonic() + 60
    while not (tmp_path / "load.log").is_file() and time.monotonic() < deadline:
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0
    assert LINE.match((tmp_path / "load.log").read_text().splitlines()[0])
