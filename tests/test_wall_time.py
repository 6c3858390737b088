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
2026-12-16 11:59:59,999 train INFO rpf.common.metrics: serving Prometheus metrics on http://127.0.0.1:9403/metrics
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
    assert f"| {run} | 2 | 5,000,000 | 0.67 h | 2,083/s | - |" in capsys.readouterr().out
    assert wall_time.main([str(tmp_path / "missing")]) == 1


def test_a_log_that_begins_at_a_restore_counts_from_there_in_either_logger_name(tmp_path, capsys):
    """rpf-reproduce starts the launcher with `python -m`, so it logs as __main__; a run restored on
    another machine has no log of its earlier part."""
    run = tmp_path / "y"
    (run / "logs").mkdir(parents=True)
    (run / "logs" / "train.log").write_text(
        "2026-12-21 13:07:44,491 train INFO __main__: run runs/y (id b2332): rpf, 2 actors, 5000000 transitions\n"
        "2026-12-21 13:08:36,420 train INFO __main__: 2061697/5000000 transitions, upd/s 0, tr/s 372\n"
        "2026-12-21 14:07:44,000 train INFO __main__: learner finished: 3000000 transitions\n")
    assert wall_time.main([str(run)]) == 0
    assert f"| {run} | 1 | 2,061,697–3,000,000 | 1.00 h | 261/s | - |" in capsys.readouterr().out


def test_the_load_counts_the_load_log_lines_inside_a_start(tmp_path, capsys):
    """results/load_log.py's lines between two starts (nothing ran) are left out of the load."""
    run = tmp_path / "x"
    (run / "logs").mkdir(parents=True)
    (run / "logs" / "train.log").write_text(LOG)
    (run / "load.log").write_text(
        "2026-12-16T11:05:00Z load=2.00,1.00,1.00 transitions=\n"
        "2026-12-16T11:30:00Z load=0.10,0.10,0.10 transitions=15000\n"          # between the starts
        "2026-12-16T12:10:00Z load=6.00,5.00,5.00 transitions=600000\n"
        "not a load line\n"
        "2026-12-16T12:20:00Z load=3.00,5.00,5.00 transitions=900000\n")
    assert wall_time.main([str(run)]) == 0
    assert f"| {run} | 2 | 5,000,000 | 0.67 h | 2,083/s | 3.0 (2.0–6.0) |" in capsys.readouterr().out
