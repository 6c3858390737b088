"""results/wall_time.py: a run's wall time is summed over its starts (the gaps between a stop and
the next --resume are not counted), and the transitions reached are the newest count logged."""
from __future__ import annotations

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("wall_time", REPO / "results" / "wall_time.py")
wall_time = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(wall_time)

LOG = """\
2026-12-16 11:00:00,001 train INFO rpf.deploy.launcher: run runs/x: rpf, 2 actors, 5000000 transitions
2026-12-16 11:00:30,000 train INFO rpf.deploy.launcher: 15000/5000000 transitions, upd/s 0, tr/s 500
2026-12-16 11:10:00,000 train INFO rpf.deploy.supervisor: stopped replay (exit code 143)
a line without a time stamp (a traceback, say)
2026-12-16 12:00:00,000 train INFO rpf.deploy.launcher: run runs/x (id 0123abcd4567): rpf, 2 actors, 5000000 transitions
2026-12-16 12:20:00,000 train INFO rpf.deploy.launcher: 900000/5000000 transitions, upd/s 700, tr/s 700
2026-12-16 12:30:00,000 train INFO rpf.deploy.launcher: learner finished: 5000000 transitions
"""


def test_starts_are_summed_without_the_gaps_and_the_newest_count_is_kept(tmp_path, capsys):
    run = tmp_path / "x"
    (run / "logs").mkdir(parents=True)
    (run / "logs" / "train.log").write_text(LOG)
    segs = wall_time.starts(run / "logs" / "train.log")
    assert [((b - a).total_seconds(), n) for a, b, n in segs] == [(600.0, 15000), (1800.0, 5_000_000)]
    assert wall_time.main([str(run)]) == 0
    assert f"| {run} | 2 | 5,000,000 | 0.67 h | 2,083/s |" in capsys.readouterr().out
    assert wall_time.main([str(tmp_path / "missing")]) == 1
