"""The whole system as real processes: rpf-train with replay, learner, actors and evaluator.

One short RPF run (tiny learning start, a few thousand transitions) in which one actor is
SIGKILLed mid-run, then a --resume that must continue from the checkpoint's counters; and a
DQN run stopped by SIGINT, which must stop every child cleanly with a final checkpoint; and
the start-up readiness check: actors start only once replay and the learner serve, and a
service that dies or hangs before serving ends rpf-train at once with a clear error.
"""
from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rpf.common.run_dir import RunDir
from rpf.policy.threshold import read_calibration, read_run_threshold
from rpf.wire.transport import free_tcp_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]


def _overrides(run_dir: Path, total: int) -> list[str]:
    sets = {"run_dir": str(run_dir), "transport.namespace": f"e2e{os.getpid()}{run_dir.name}",
            "transport.replay_listen": f"tcp/127.0.0.1:{free_tcp_port()}",
            "transport.learner_listen": f"tcp/127.0.0.1:{free_tcp_port()}",
            "replay.learning_starts": "500", "replay.capacity": "20000", "replay.prefault": "false",
            "learner.total_transitions": str(total), "learner.checkpoint_every": "1000",
            "learner.broadcast_every": "20", "eval.n_episodes": "5", "agent.target_update_period": "500",
            "eval.value_episodes": "2", "eval.value_horizon": "150",
            "tensorboard.every": "500"}
    sets["metrics.base_port"] = "0"      # no endpoints: parallel runs must not meet on 9400 (test_metrics_e2e scrapes)
    out = []
    for k, v in sets.items():
        out += ["--set", f"{k}={v}"]
    return out


def _train(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rpf.deploy.launcher", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _status(run_dir: Path) -> dict:
    try:
        return json.loads((run_dir / "status" / "learner.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def _wait_for(pred, proc: subprocess.Popen, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if proc.poll() is not None:
            pytest.fail(f"rpf-train exited ({proc.returncode}) before {what}:\n{proc.stdout.read()[-3000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.5)


def _finish(proc: subprocess.Popen, timeout: float = 240) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"rpf-train did not finish:\n{out[-3000:]}")
    assert proc.returncode == 0, out[-3000:]
    return out


def _finish_failed(proc: subprocess.Popen, timeout: float = 120) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"rpf-train did not give up:\n{out[-3000:]}")
    assert proc.returncode == 1, out[-3000:]
    return out


def _pids(log: str, name: str) -> list[int]:
    return [int(p) for p in re.findall(rf"started {name} \(pid (\d+)\)", log)]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_rpf_run_survives_actor_sigkill_and_resumes(tmp_path):
    run_dir = tmp_path / "rpf"
    proc = _train(["--actors", "2", *_overrides(run_dir, 4000)])
    _wait_for(lambda: _status(run_dir).get("updates", 0) > 200, proc, 180, "learning to start")
    first = _status(run_dir)
    train_log = run_dir / "logs" / "train.log"
    victim = _pids(train_log.read_text(), "actor-0")[-1]
    os.kill(victim, signal.SIGKILL)
    # a SIGTERM from outside (not from rpf-train) is a clean stop, not the end of the actor's work
    os.kill(_pids(train_log.read_text(), "actor-1")[-1], signal.SIGTERM)
    _wait_for(lambda: len(_pids(train_log.read_text(), "actor-1")) >= 2, proc, 60, "actor-1's restart")
    _finish(proc)

    log = train_log.read_text()
    assert re.search(r"actor-0 died with exit code -9", log), log
    assert re.search(r"actor-1 died with exit code 143", log), log
    assert log.index("replay ready") < log.index("started learner") < log.index("learner ready") \
        < log.index("started actor-0")                                    # actors wait for both services
    assert len(_pids(log, "actor-0")) >= 2, "the killed actor was not restarted"
    st = _status(run_dir)
    assert st["transitions"] >= 4000 and st["updates"] > first["updates"]     # training went on
    assert st["weight_version"] > 0 and st["broadcasts"] > 1
    assert st["prior_given_updates"] > 0 and st["prior_computed_updates"] == 0   # the actors sent them
    assert st["target_given_updates"] > 0, st                   # the learner's target helper ran the pass

    with open(run_dir / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) > 10
    assert {r["actor_id"] for r in rows} == {"0", "1"}
    assert max(int(r["weight_version"]) for r in rows) > 0, "actors never acted on newer weights"
    ckpts = sorted((run_dir / "checkpoints").glob("ckpt_*.pt"))
    assert len(ckpts) >= 3 and ckpts[-1].name == f"ckpt_{st['transitions']:010d}.pt"
    assert (run_dir / "replay" / "snapshot.bin").stat().st_size > 0
    assert (run_dir / "config.toml").exists()
    # the evaluator finished before it was stopped: every checkpoint, the final one too, is in history
    with open(run_dir / "eval" / "history.csv") as f:
        evaluated = {r["checkpoint"] for r in csv.DictReader(f) if r["policy"] == "greedy"}
    assert {c.name for c in ckpts} <= evaluated, log[-3000:]
    # ... and calibrated each: its c_v_safe beside it, the newest is the run's (policy/threshold.py)
    assert all(read_calibration(c) is not None for c in ckpts)
    cal = read_run_threshold(RunDir(run_dir).c_v_safe)
    assert cal is not None and cal.checkpoint == ckpts[-1].name and cal == read_calibration(ckpts[-1])

    # --resume continues from the newest checkpoint's counters and the replay snapshot.
    proc = _train(["--resume", "--actors", "1", "--no-eval", *_overrides(run_dir, 5500)])
    _finish(proc)
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    m = re.search(r"resumed from \S+ckpt_(\d+)\.pt: (\d+) updates, (\d+) transitions", learner_log)
    assert m and int(m.group(2)) == st["updates"] and int(m.group(3)) == st["transitions"], learner_log[-2000:]
    assert "restored" in (run_dir / "logs" / "replay.log").read_text()
    st2 = _status(run_dir)
    assert st2["transitions"] >= 5500 and st2["updates"] > st["updates"]
    assert st2["weight_version"] > st["weight_version"]
    # the resumed learner broadcasts the run's threshold, and the actors count their c_v against it
    assert (st2["c_v_safe"], st2["c_v_safe_source"]) == (cal.c_v_safe, "calibrated")
    with open(run_dir / "episodes.csv") as f:
        resumed = list(csv.DictReader(f))[len(rows):]
    assert resumed and {r["c_v_safe"] for r in resumed} == {f"{cal.c_v_safe:g}"}, resumed[:3]
    _check_tensorboard(run_dir, st["transitions"], st2["transitions"])
    _check_carried_to_another_machine(run_dir, tmp_path, st2)


def _check_carried_to_another_machine(run_dir: Path, tmp_path: Path, st: dict) -> None:
    """results/in_progress.py --resumable keeps what the run needs (not the replay buffer);
    --restore puts it into a fresh directory, where `rpf-train --resume` goes on from the
    checkpoint: replay starts empty and the learner trains again after the refill."""
    tool = [sys.executable, str(Path(__file__).resolve().parents[1] / "results" / "in_progress.py")]
    kept = tmp_path / "kept"
    r = subprocess.run([*tool, str(run_dir), "--resumable", "--out", str(kept)], capture_output=True, text=True)
    assert r.returncode == 0 and "resumable from ckpt_" in r.stdout, r.stdout + r.stderr
    assert not (kept / run_dir.name / "resume" / "snapshot.bin").exists()
    moved = tmp_path / "moved"
    r = subprocess.run([*tool, "--restore", str(kept / run_dir.name), str(moved)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    proc = _train(["--resume", "--actors", "1", "--no-eval", *_overrides(moved, st["transitions"] + 1500)])
    _finish(proc)
    assert f"resumed from {moved}" in (moved / "logs" / "learner.log").read_text()
    assert "this replay started empty" in (moved / "logs" / "replay.log").read_text()
    after = _status(moved)
    # the run ends 1,500 transitions on, however far the learner got; that it trained at all is what
    # counts here: the old reconciliation held it until 4,000+ new inserts (RateLimiter.rebase)
    assert after["transitions"] >= st["transitions"] + 1500 and after["updates"] > st["updates"] + 50, after


TRAIN_TAGS = {"train/updates_per_s", "train/td_loss", "train/q_mean", "train/td_loss/member_0", "train/q_mean/member_9",
              "train/episode_return", "train/collision_share", "train/off_road_share", "train/lane_changes_per_episode",
              "train/cv_chosen_median", "train/cv_chosen_p99", "train/replay_size", "train/c_v_safe",
              "train/sampled_data_staleness_updates"}
EVAL_TAGS = {"eval/collision_free_share", "eval/normalised_return", "eval/cv_mean", "eval/cv_p1", "eval/cv_p99",
             "eval/c_v_safe_calibrated", "eval/safe/fallback_share", "eval/value/overestimation_ratio",
             "eval/value/q_above_bound_share", "eval/value/member_offset_std"}
# (eval/lane_change_earliest_reversal_share is NaN, so no point, in an evaluation without lane changes)


def _purge_step(path: Path) -> int | None:
    """The step of an event file's SessionLog START (TensorBoard drops earlier files' points from it on)."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    for event in EventFileLoader(str(path)).Load():
        if event.HasField("session_log") and event.session_log.status == event.session_log.START:
            return event.step
    return None


def _check_tensorboard(run_dir: Path, first_end: int, second_end: int) -> None:
    """RUN/tb read back with tensorboard's own reader: the curves of both processes, the training
    curve going on across the resume without a jump back or a repeated step, the test curve's
    steps the nominal evaluation points of history.csv with its values."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    ea.Reload()
    tags = ea.Tags()
    assert TRAIN_TAGS | EVAL_TAGS <= set(tags["scalars"]), sorted(TRAIN_TAGS | EVAL_TAGS - set(tags["scalars"]))
    assert "config" in tags["tensors"] and {"figures/learning_curves", "figures/cv_evolution",
                                         "figures/value_calibration"} <= set(tags["images"])
    steps = [e.step for e in ea.Scalars("train/updates_per_s")]
    assert steps == sorted(set(steps)), steps                    # no jump back, no repeat across the resume
    assert any(s < first_end for s in steps) and steps[-1] == second_end, (steps, first_end, second_end)
    with open(run_dir / "eval" / "history.csv") as f:
        greedy = {int(r["nominal_transitions"]): r for r in csv.DictReader(f) if r["policy"] == "greedy"}
    points = {e.step: e.value for e in ea.Scalars("eval/normalised_return")}
    assert sorted(points) == sorted(greedy), (sorted(points), sorted(greedy))
    for step, value in points.items():
        assert value == pytest.approx(float(greedy[step]["normalised_return"]), rel=1e-6)


def test_dqn_run_stops_cleanly_on_sigint(tmp_path):
    run_dir = tmp_path / "dqn"
    proc = _train(["--algo", "dqn", "--actors", "1", "--no-eval", *_overrides(run_dir, 1_000_000)])
    _wait_for(lambda: _status(run_dir).get("updates", 0) > 100, proc, 180, "DQN learning to start")
    proc.send_signal(signal.SIGINT)
    _finish(proc, timeout=120)
    log = (run_dir / "logs" / "train.log").read_text()
    pids = [p for name in ("replay", "learner", "actor-0") for p in _pids(log, name)]
    assert pids and not any(_alive(p) for p in pids), "a child outlived rpf-train"
    st = _status(run_dir)
    assert st["algo"] == "dqn" and st["updates"] > 100
    assert (run_dir / "checkpoints" / f"ckpt_{st['transitions']:010d}.pt").exists()   # final checkpoint
    assert "stopped (SIGTERM)" in (run_dir / "logs" / "learner.log").read_text()
    assert not list((run_dir / "status").glob("*.ready")), "a service left its readiness marker"


def test_bad_config_is_refused_with_exit_code_2(tmp_path):
    out = subprocess.run([sys.executable, "-m", "rpf.deploy.launcher", "--set", "agent.lr=fast",
                          "--set", f"run_dir={tmp_path}"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "agent.lr" in out.stderr
    out = subprocess.run([sys.executable, "-m", "rpf.deploy.launcher", "--ready-timeout", "0",
                          "--set", f"run_dir={tmp_path}"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "--ready-timeout" in out.stderr


def test_service_that_dies_before_serving_fails_the_run_at_once(tmp_path):
    run_dir = tmp_path / "dies"
    # the replay service refuses learning_starts > capacity at its start, after the launcher's checks
    proc = _train(["--actors", "1", "--no-eval", *_overrides(run_dir, 4000),
                   "--set", "replay.learning_starts=30000"])
    out = _finish_failed(proc)
    assert "replay did not become ready" in out and "exited with code 2" in out and "learning_starts" in out, out
    assert "started learner" not in out and "started actor-0" not in out


def test_service_not_ready_within_ready_timeout_fails_the_run(tmp_path):
    run_dir = tmp_path / "slow"
    stale = run_dir / "status" / "replay.ready"      # an earlier run's marker must not count
    stale.parent.mkdir(parents=True)
    stale.write_text(json.dumps({"role": "replay", "pid": 1, "endpoints": {}}))
    proc = _train(["--actors", "1", "--no-eval", "--ready-timeout", "0.001", *_overrides(run_dir, 4000)])
    out = _finish_failed(proc)
    assert "replay did not become ready" in out and "not ready after 0.001 s" in out, out
    assert "started actor-0" not in out


def test_learner_sigkill_resumes_from_checkpoint_and_actors_follow(tmp_path):
    run_dir = tmp_path / "kill_learner"
    proc = _train(["--actors", "1", "--no-eval", *_overrides(run_dir, 4500)])
    _wait_for(lambda: _status(run_dir).get("transitions", 0) > 2200, proc, 180, "two checkpoints")
    train_log = run_dir / "logs" / "train.log"
    os.kill(_pids(train_log.read_text(), "learner")[-1], signal.SIGKILL)
    _finish(proc)
    assert re.search(r"learner died with exit code -9", train_log.read_text())
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert re.search(r"resumed from \S+ckpt_\d+\.pt", learner_log), learner_log[-2000:]
    # the actor drops its newer-numbered weights for the resumed learner's
    assert "weights from a new learner process" in (run_dir / "logs" / "actor-0.log").read_text()
    assert _status(run_dir)["transitions"] >= 4500
    # TensorBoard: whatever the killed learner wrote after its checkpoint is dropped (its successor
    # starts its file at the checkpoint's transitions), so the curve has no jump back and no repeat
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    resumed_at = int(re.search(r"resumed from \S+ckpt_(\d+)\.pt", learner_log).group(1))
    files = sorted((run_dir / "tb").glob("*.learner"))
    assert len(files) == 2 and _purge_step(files[1]) == resumed_at
    ea = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    ea.Reload()
    steps = [e.step for e in ea.Scalars("train/updates_per_s")]
    assert steps == sorted(set(steps)) and steps[-1] >= 4500, steps


def test_replay_sigkill_without_snapshot_keeps_the_run_count_going(tmp_path):
    """Issue 14, item 1: a replay restarted empty (no snapshot, no write-ahead log: off here)
    counts from 0; the run's transition count goes on from where it was (it froze until the new
    count passed the old one)."""
    run_dir = tmp_path / "kill_replay"
    proc = _train(["--actors", "1", "--no-eval", *_overrides(run_dir, 5000), "--set", "replay.wal=false"])
    _wait_for(lambda: _status(run_dir).get("transitions", 0) > 2500, proc, 180, "2,500 transitions")
    train_log = run_dir / "logs" / "train.log"
    (run_dir / "replay" / "snapshot.bin").unlink(missing_ok=True)   # as if it died before its first snapshot
    os.kill(_pids(train_log.read_text(), "replay")[-1], signal.SIGKILL)
    _finish(proc)
    assert re.search(r"replay died with exit code -9", train_log.read_text())
    replay_log = (run_dir / "logs" / "replay.log").read_text()
    assert "restored" not in replay_log
    # ... and the learner, its updates not matched by this replay's inserts, waited only for the refill
    assert re.search(r"updates but this replay started empty .* trains again once replay holds 500", replay_log)
    assert _status(run_dir)["transitions"] >= 5000
    stored = [int(n) for n in re.findall(r"snapshot \S+: (\d+) transitions", replay_log)]
    # the restarted replay's own count at the end: what it took to go from the count at the kill
    # (>= 2,500) to 5,000, plus up to replay.error_buffer (1,000) inserted while the run stops and a
    # message in flight; not 5,000 again (a frozen count)
    assert stored and stored[-1] < 5000 - 500, stored


def _shard_status(run_dir: Path, name: str) -> dict:
    try:
        return json.loads((run_dir / "status" / f"{name}.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def test_sharded_run_survives_a_shard_sigkill_and_evaluates_the_assembled_ensemble(tmp_path):
    """Issue 27: learner.shards = 2.  Shard 1 is SIGKILLed mid-run and resumes its members from
    its own checkpoint while shard 0 goes on; actors act on both shards' parts; each checkpoint's
    parts assemble into the whole ensemble's, which the evaluator evaluates as any checkpoint."""
    run_dir = tmp_path / "sharded"
    proc = _train(["--actors", "2", *_overrides(run_dir, 5000), "--set", "learner.shards=2"])
    _wait_for(lambda: _shard_status(run_dir, "learner-1").get("transitions", 0) > 2200, proc, 240,
              "shard 1 past two checkpoints")
    train_log = run_dir / "logs" / "train.log"
    shard0_pid = _pids(train_log.read_text(), "learner")[-1]
    os.kill(_pids(train_log.read_text(), "learner-1")[-1], signal.SIGKILL)
    _finish(proc, timeout=300)
    log = train_log.read_text()
    assert re.search(r"learner-1 died with exit code -9", log), log[-3000:]
    assert _pids(log, "learner") == [shard0_pid]                    # shard 0 was not disturbed
    shard1_log = (run_dir / "logs" / "learner-1.log").read_text()
    assert re.search(r"resumed from \S+shards/ckpt_\d+\.shard1of2\.pt", shard1_log), shard1_log[-2000:]
    assert "weights from a new process of learner shard 1" in (run_dir / "logs" / "actor-0.log").read_text()
    s0, s1 = _shard_status(run_dir, "learner"), _shard_status(run_dir, "learner-1")
    assert (s0["members"], s1["members"]) == ([0, 5], [5, 10])
    assert s0["transitions"] >= 5000 and s1["transitions"] >= 5000 and s1["updates"] > 1000
    rd = RunDir(run_dir)
    whole = [t for t, _ in rd.list_checkpoints()]
    assert whole and whole[-1] == 5000 and set(whole) <= set(rd.list_shard_checkpoints(2)), whole
    from rpf.policy.acting_checkpoint import read_acting_checkpoint

    ck = read_acting_checkpoint(rd.checkpoint(5000))
    assert ck.k == 10 and ck.extra["shards"] == 2
    with open(rd.eval_history, newline="") as f:
        evaluated = {r["checkpoint"] for r in csv.DictReader(f)}
    assert rd.checkpoint(5000).name in evaluated, evaluated
    # TensorBoard: shard 1 writes its own members' curves (by their index in the ensemble) in a file of its own
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    shard1_files = sorted((run_dir / "tb").glob("*.learner-1"))
    assert shard1_files, sorted(p.name for p in (run_dir / "tb").iterdir())
    ea = EventAccumulator(str(shard1_files[-1]), size_guidance={"scalars": 0})
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    assert {"train/td_loss/member_5", "train/td_loss/member_9", "train/shard_1/updates_per_s"} <= tags, tags
    assert "train/td_loss/member_0" not in tags and "train/episode_return" not in tags
