"""Supervisor and readiness wait with real child processes: restart on failure, finished on
exit 0, clean stop; a service's marker counts only with its pid, a child that dies first fails."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from rpf.common.config import ConfigError, load_config
from rpf.common.run_dir import RunDir
from rpf.common.shutdown import ShutdownFlag
from rpf.deploy.launcher import prepare_run_dir, saved_run_id
from rpf.deploy.metrics_ports import check_listen_free
from rpf.deploy.progress import SteadyRate, fmt_duration, progress_fields
from rpf.deploy.supervisor import ChildSpec, Supervisor
from rpf.deploy.wait_ready import NotReadyError, wait_ready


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
                         "recent_return": 31.25, "recent_collision_share": 0.2, "recent_cv_median": 0.01234,
                         "recent_cv_above_safe": 0.25, "episodes": 7, "c_v_safe": 0.098,
                         "c_v_safe_source": "calibrated", "safe_rule": "paper/cv/brake"})
    assert f == {"upd/s": "241", "tr/s": "241", "env/s": "250", "ret": "31.2", "col": "0.20",
                 "cv": "0.0123", "cv>safe": "0.25", "safe": "paper/cv/brake 0.098 (calibrated)", "ep": "7",
                 "eta": "-"}
    assert progress_fields({}, 3 * 3600 + 125)["eta"] == "3h02m" and fmt_duration(75) == "1m15s"


def test_the_eta_comes_from_the_steady_learning_rate_not_the_warm_up():
    """Warm-up: 2,400/s until replay.learning_starts; then the paper's ratio holds it at 600/s."""
    rate = SteadyRate(total=1_000_000, learning_starts=50_000, window_s=300, min_span_s=30)
    t, n = 0.0, 0
    while n < 50_000:
        t, n = t + 1, n + 2400
        rate.add(n, t)
    assert rate.eta_s(n) is None                         # no learning-phase span yet
    for _ in range(600):
        t, n = t + 1, n + 600
        rate.add(n, t)
    assert rate.rate() == pytest.approx(600) and rate.eta_s(n) == pytest.approx((1_000_000 - n) / 600)
    rate.add(n - 5000, t + 1)                            # a restarted learner counts from its checkpoint
    assert rate.rate() is None


def _service_script(run_dir: RunDir, role: str, delay_s: float = 0.3) -> str:
    """A child that writes its readiness marker after `delay_s` the way replay and the learner
    do (deploy/wait_ready.py's contract), then keeps serving."""
    marker = run_dir.ready_marker(role)
    return textwrap.dedent(f"""
        import json, os, pathlib, time
        from rpf.common.atomic import atomic_write
        time.sleep({delay_s})
        marker = pathlib.Path({str(marker)!r})
        marker.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(marker, "w", durable=False) as f:
            f.write(json.dumps({{"role": {role!r}, "pid": os.getpid(), "endpoints": {{"listen": ["x"]}}}}))
        time.sleep(60)
        """)


def _service(run_dir: RunDir, role: str, delay_s: float = 0.3) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _service_script(run_dir, role, delay_s)])


def _stop(proc: subprocess.Popen) -> None:
    proc.kill()
    proc.wait(10)


def test_wait_ready_ignores_a_stale_marker_and_returns_on_the_childs(tmp_path):
    run_dir = RunDir(tmp_path)
    marker = run_dir.ready_marker("replay")
    marker.parent.mkdir(parents=True)
    # left by an earlier, crashed instance: another pid
    marker.write_text(json.dumps({"role": "replay", "pid": 1, "endpoints": {}}))
    proc = _service(run_dir, "replay")
    try:
        info = wait_ready(marker, proc, timeout_s=60)
        assert info["pid"] == proc.pid and info["endpoints"] == {"listen": ["x"]}
        assert proc.poll() is None
    finally:
        _stop(proc)


def test_wait_ready_raises_when_the_child_exits_first(tmp_path):
    run_dir = RunDir(tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(3)"])
    with pytest.raises(NotReadyError, match="code 3") as e:
        wait_ready(run_dir.ready_marker("learner"), proc, timeout_s=60)
    assert e.value.exit_code == 3


def test_wait_ready_raises_when_a_service_it_needs_exits(tmp_path):
    run_dir = RunDir(tmp_path)
    replay = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(1)"])
    learner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        with pytest.raises(NotReadyError, match="replay .* exited with code 1") as e:
            wait_ready(run_dir.ready_marker("learner"), learner, timeout_s=60, depends_on={"replay": replay})
        assert e.value.exit_code is None and learner.poll() is None
    finally:
        _stop(learner)


def test_wait_ready_times_out_and_stops_on_shutdown(tmp_path):
    run_dir = RunDir(tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        with pytest.raises(NotReadyError, match="not ready") as e:
            wait_ready(run_dir.ready_marker("learner"), proc, timeout_s=0.3)
        assert e.value.exit_code is None
        flag = ShutdownFlag(install=False)
        flag.set()
        assert wait_ready(run_dir.ready_marker("learner"), proc, timeout_s=60, shutdown=flag) is None
    finally:
        _stop(proc)


def test_supervisor_exposes_the_process_to_wait_on(tmp_path):
    run_dir = RunDir(tmp_path)
    script = _service_script(run_dir, "replay", delay_s=0.0)
    sup = Supervisor([ChildSpec("replay", [sys.executable, "-c", script])], run_dir.logs)
    assert sup.process("replay") is None
    sup.start("replay")
    try:
        assert wait_ready(run_dir.ready_marker("replay"), sup.process("replay"), timeout_s=60)["pid"] \
            == sup.pid("replay")
    finally:
        sup.stop_all(["replay"], timeout_s=10)


def test_a_new_run_gets_an_identity_and_a_resumed_run_keeps_its_own(tmp_path):
    cfg = load_config(None, [f"run_dir={tmp_path}"])
    prepare_run_dir(cfg, resume=False)
    first = saved_run_id(RunDir(tmp_path))
    assert len(first) == 12 and cfg.run_id == first
    other = tmp_path / "other"
    prepare_run_dir(load_config(None, [f"run_dir={other}"]), resume=False)
    assert saved_run_id(RunDir(other)) not in ("", first)          # two runs never share one
    again = load_config(None, [f"run_dir={tmp_path}"])
    prepare_run_dir(again, resume=True)
    assert again.run_id == first == saved_run_id(RunDir(tmp_path))
    with pytest.raises(ConfigError, match="differs"):
        prepare_run_dir(load_config(None, [f"run_dir={tmp_path}", "run_id=someoneelse"]), resume=True)


def test_a_second_run_on_taken_zenoh_ports_fails_before_starting(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        cfg = load_config(None, [f"transport.learner_listen=tcp/127.0.0.1:{taken}"])
        with pytest.raises(ConfigError, match=f"transport.learner_listen tcp/127.0.0.1:{taken}"):
            check_listen_free(cfg)
        r = subprocess.run([sys.executable, "-m", "rpf.deploy.launcher", "--set", f"run_dir={tmp_path / 'run'}",
                            "--set", "metrics.base_port=0",
                            "--set", f"transport.replay_listen=tcp/127.0.0.1:{taken}"],
                           capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Zenoh endpoints in use" in r.stderr, r.stderr
    assert not (tmp_path / "run" / "logs").exists()             # nothing started, nothing written
