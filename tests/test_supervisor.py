"""Supervisor with real child processes: restart on failure, finished on exit 0, clean stop."""
from __future__ import annotations

import sys
import time

from rpf.common.supervisor import ChildSpec, Supervisor
from rpf.learner.train import progress_fields


def _poll_until(sup: Supervisor, pred, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        sup.poll()
        time.sleep(0.05)


def test_failed_child_is_restarted_and_finished_child_is_not(tmp_path):
    flag = tmp_path / "ran_once"
    # fails on its first run, succeeds on the second
    script = f"import pathlib,sys; p=pathlib.Path({str(flag)!r}); ok=p.exists(); p.touch(); sys.exit(0 if ok else 3)"
    sup = Supervisor([ChildSpec("flaky", [sys.executable, "-c", script])], tmp_path / "logs", max_backoff_s=0.2)
    sup.start("flaky")
    _poll_until(sup, lambda: sup.finished("flaky"))
    assert sup.restarts("flaky") == 1
    sup.poll()
    assert not sup.alive("flaky") and sup.restarts("flaky") == 1     # exit 0 is final


def test_stop_all_terminates_children(tmp_path):
    specs = [ChildSpec(n, [sys.executable, "-c", "import time; time.sleep(60)"]) for n in ("a", "b")]
    sup = Supervisor(specs, tmp_path / "logs")
    for s in specs:
        sup.start(s.name)
    assert sup.alive("a") and sup.alive("b")
    codes = sup.stop_all(["a", "b"], timeout_s=10)
    assert codes == {"a": -15, "b": -15}
    assert not sup.alive("a") and not sup.alive("b")
    sup.poll()
    assert sup.restarts("a") == 0                                    # no restart while stopping


def test_progress_fields_before_and_after_data():
    assert progress_fields({})["ret"] == "-"
    f = progress_fields({"updates_per_s": 241.4, "transitions_per_s": 240.6, "env_steps_per_s": 250.2,
                         "recent_return": 31.25, "recent_collision_share": 0.2, "recent_cv_mean": 0.01234,
                         "episodes": 7})
    assert f == {"upd/s": "241", "tr/s": "241", "env/s": "250", "ret": "31.2", "col": "0.20",
                 "cv": "0.0123", "ep": "7"}
