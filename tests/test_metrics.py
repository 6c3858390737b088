"""Prometheus export: the metric tables' conventions, the bulk histogram, the role collectors
on real state (a ReplayService, EpisodeResults, evaluation summaries, a Supervisor with a real
child), the HTTP endpoint, rpf-train's port layout, and promtool on deploy/'s config, rules and
rule unit tests.  The whole running system is scraped in tests/test_metrics_e2e.py."""
from __future__ import annotations

import math
import re
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from metrics_helpers import GET_PROMTOOL, PROMTOOL, promtool_check_metrics, samples

from rpf.actors.actor_metrics import ActorMetrics
from rpf.actors.environment_loop import EpisodeResult, StepRecord
from rpf.common.config import ConfigError, load_config
from rpf.common.metric_names import COUNTER, CV_BUCKETS, HISTOGRAM, REPLAY, ROLES, SUPERVISOR
from rpf.common.metrics import BulkHistogram, MetricsError, ProcessMetrics
from rpf.deploy.launcher import child_specs
from rpf.deploy.metrics_ports import check_free, metrics_ports
from rpf.deploy.supervisor import ChildSpec, Supervisor
from rpf.evaluation.eval_metrics import EvalMetrics
from rpf.evaluation.outputs import read_history
from rpf.evaluation.summaries import summarise
from rpf.evaluation.watch import append_history
from rpf.policy.threshold import Threshold
from rpf.replay.service import ReplayService, with_every_reason
from rpf.wire.batches import Transitions
from rpf.wire.messages import TransitionsMsg, encode
from rpf.wire.transport import free_tcp_port

REPO = Path(__file__).resolve().parents[1]
needs_promtool = pytest.mark.skipif(PROMTOOL is None, reason=GET_PROMTOOL)
LABELS = {"actor", "member", "reason", "side", "child", "policy", "source",
          "rule"}   # each with a bounded set of values (rule: policy/rules.rule_label of a few candidates)


def test_metric_tables_follow_prometheus_conventions_and_docs_list_them():
    readme = (REPO / "docs" / "metrics.md").read_text()
    names = [m.name for table in ROLES.values() for m in table]
    assert len(names) == len(set(names))
    for table in ROLES.values():
        for m in table:
            assert re.fullmatch(r"rpf_[a-z0-9_]+", m.name) and m.help.strip(), m
            assert m.name.endswith("_total") == (m.kind == COUNTER), m.name
            assert not re.search(r"_(ms|milliseconds|percent|count|sum|bucket)$", m.name), m.name
            assert set(m.labels) <= LABELS, m
            assert (m.kind == HISTOGRAM) == bool(m.buckets), m.name
            assert re.search(rf"`{m.name}[`{{]", readme), f"docs/metrics.md's metric table lacks {m.name}"
    assert CV_BUCKETS[0] == 1e-3 and CV_BUCKETS[-1] == 1e2 and 0.01 in CV_BUCKETS and 0.02 in CV_BUCKETS


def test_bulk_histogram_matches_le_semantics_and_refuses_non_finite():
    h = BulkHistogram((0.01, 0.02, 1.0))
    h.observe_many(np.array([0.005, 0.01, 0.015, 0.02, 0.5, 3.0]))
    h.observe(1.0)
    ((labels, buckets, total),) = h.snapshot()
    assert labels == () and buckets == [("0.01", 2.0), ("0.02", 4.0), ("1.0", 6.0), ("+Inf", 7.0)]
    assert total == pytest.approx(4.55)
    for bad in (np.array([0.1, np.nan]), np.array([np.inf])):
        with pytest.raises(ValueError, match="finite"):
            h.observe_many(bad)
    with pytest.raises(ValueError, match="increasing"):
        BulkHistogram((1.0, 0.5))


def _episode(member_cv: list[float], *, collision=False, off_road=False, near=(0, 0), lane_changes=0,
             ret=10.0) -> EpisodeResult:
    steps = [StepRecord(t, 0, False, 20.0, cv, math.nan, 0.8, []) for t, cv in enumerate(member_cv)]
    return EpisodeResult(seed=5, ret=ret, length=len(steps), collision=collision, off_road=off_road,
                         lane_changes=lane_changes, near_time_gap=near[0], near_emergency_brake=near[1], steps=steps)


def test_actor_metrics_tally_episodes_by_member_and_pass_promtool():
    m = ProcessMetrics("actor-3", load_config().metrics)
    counters = {"env_steps": 0, "weight_version": 7, "weights_age_s": 0.5, "sent": 0}
    am = ActorMetrics(m, 3, 10, lambda: counters)
    assert ("rpf_actor_c_v_safe", (("actor", "3"), ("source", "calibrated"))) not in samples(m.text())
    calibrated = Threshold(0.03, "calibrated", "the run's, from the learner")
    am.on_episode(4, _episode([0.005, 0.03, math.inf, 2.0], collision=True, off_road=True, near=(2, 1),
                              lane_changes=1, ret=-7.0), env_steps=4, threshold=calibrated)
    counters["env_steps"] = 104
    am.on_episode(4, _episode([0.01] * 100, ret=80.0), env_steps=104, threshold=calibrated)
    am.on_episode(0, _episode([math.nan] * 3), env_steps=107,       # K=1: c_v undefined, not counted
                  threshold=Threshold(0.02, "paper", "none"))
    s = samples(m.text())
    a4, a0 = (("actor", "3"), ("member", "4")), (("actor", "3"), ("member", "0"))
    assert s[("rpf_actor_episodes_total", a4)] == 2 and s[("rpf_actor_episodes_total", a0)] == 1
    assert s[("rpf_actor_episodes_total", (("actor", "3"), ("member", "9")))] == 0      # every member exists
    assert s[("rpf_actor_collisions_total", a4)] == 1 and s[("rpf_actor_off_road_total", a4)] == 1
    assert s[("rpf_actor_failed_episodes_total", a4)] == 1                              # one episode, once
    assert s[("rpf_actor_near_collisions_total", (*a4, ("reason", "time_gap")))] == 2
    assert s[("rpf_actor_near_collisions_total", (*a4, ("reason", "emergency_brake")))] == 1
    assert s[("rpf_actor_lane_changes_total", a4)] == 1
    actor = (("actor", "3"),)
    assert s[("rpf_actor_chosen_action_cv_count", actor)] == 103
    assert s[("rpf_actor_chosen_action_cv_bucket", (("actor", "3"), ("le", "0.01")))] == 101
    assert s[("rpf_actor_chosen_action_cv_nonfinite_total", actor)] == 1
    assert s[("rpf_actor_chosen_action_cv_above_safe_total", actor)] == 3          # 0.03 (at), inf, 2.0
    assert s[("rpf_actor_c_v_safe", (("actor", "3"), ("source", "calibrated")))] == 0.03   # not the K=1 one
    assert s[("rpf_actor_safe_rule_info", (("actor", "3"), ("rule", "paper/cv/brake")))] == 1     # the rule in use
    assert s[("rpf_actor_episode_return_bucket", (("actor", "3"), ("le", "0.0")))] == 1
    assert ("rpf_actor_episode_return_sum", actor) not in s          # returns can be negative (OpenMetrics)
    assert s[("rpf_actor_episode_length_steps_sum", actor)] == 107
    assert s[("rpf_actor_episode_length_steps_bucket", (("actor", "3"), ("le", "+Inf")))] == 3
    assert s[("rpf_actor_env_steps_total", actor)] == 104 and s[("rpf_actor_weight_version", actor)] == 7
    assert s[("rpf_actor_env_steps_per_second", actor)] > 0
    if PROMTOOL:
        promtool_check_metrics(m.text())


def test_eval_metrics_from_a_summary_and_after_a_restart_from_history(tmp_path):
    results = [_episode([0.01, 0.02]), _episode([0.04], collision=True, ret=-10.0)]
    summary = {"checkpoint": "ckpt_0000050000.pt", "transitions": 50_000, "policy": "safe", "wall_s": 1.5,
               **summarise(results, {5: 20.0})}
    m = ProcessMetrics("eval", load_config().metrics)
    ev = EvalMetrics(m, ("safe",))
    assert ("rpf_eval_evaluations_total", (("policy", "safe"),)) in samples(m.text())
    ev.on_summary(summary)
    s = samples(m.text())
    safe = (("policy", "safe"),)
    assert s[("rpf_eval_collision_free_ratio", safe)] == 0.5
    assert s[("rpf_eval_normalised_return", safe)] == pytest.approx(0.0)
    assert s[("rpf_eval_chosen_action_cv_p99", safe)] == pytest.approx(summary["cv_p99"])
    assert s[("rpf_eval_transitions", safe)] == 50_000 and s[("rpf_eval_evaluations_total", safe)] == 1
    assert s[("rpf_eval_safe_rule_info", (("rule", "paper/cv/brake"),))] == 1     # no rule named: the paper's
    ev.on_summary({**summary, "safe_rule": "gate/combined+hyst0.5x3/sumo"})        # the evaluator names its rule
    assert samples(m.text())[("rpf_eval_safe_rule_info", (("rule", "gate/combined+hyst0.5x3/sumo"),))] == 1
    history = tmp_path / "history.csv"
    append_history(history, summary)                  # what a restarted evaluator starts from
    m2 = ProcessMetrics("eval", load_config().metrics)
    EvalMetrics(m2, ("safe",)).on_history_row(read_history(history)[-1])
    s2 = samples(m2.text())
    assert s2[("rpf_eval_chosen_action_cv_mean", safe)] == pytest.approx(summary["cv_mean"])
    assert s2[("rpf_eval_evaluations_total", safe)] == 0
    if PROMTOOL:
        promtool_check_metrics(m.text())


def test_replay_service_state_exported(tmp_path):
    cfg = load_config(None, [f"run_dir={tmp_path}", "replay.capacity=2000", "replay.learning_starts=1000",
                             "replay.prefault=false"])
    svc = ReplayService(cfg)
    svc.handle_insert(b"\x00not msgpack")                         # rejected: malformed
    rng = np.random.default_rng(0)
    t = Transitions(obs=rng.uniform(-1, 1, (150, 128)).astype(np.float32), action=rng.integers(0, 10, 150),
                    reward=np.ones(150, np.float32), next_obs=rng.uniform(-1, 1, (150, 128)).astype(np.float32),
                    terminated=np.zeros(150, bool), weight_version=np.zeros(150, np.int64),
                    prior=np.zeros((150, 10, 2, 10), np.float32))
    svc.handle_insert(encode(TransitionsMsg(0, 1, t, 42)))
    assert svc.process_one(1.0)
    m = ProcessMetrics("replay", cfg.metrics)
    m.add(lambda: with_every_reason(svc.status()), REPLAY)     # as rpf-replay registers it
    s = samples(m.text())
    assert s[("rpf_replay_size_transitions", ())] == 150 and s[("rpf_replay_inserted_transitions_total", ())] == 150
    assert s[("rpf_replay_rejected_messages_total", (("reason", "malformed"),))] == 1
    assert s[("rpf_replay_rejected_messages_total", (("reason", "oversize"),))] == 0
    assert sum(v for (n, _), v in s.items() if n == "rpf_replay_member_size_transitions") > 0
    assert s[("rpf_replay_stored_bytes", ())] == 150 * svc.buffer.bytes_per_transition
    assert s[("rpf_replay_learning_started", ())] == 0 and s[("rpf_replay_capacity_transitions", ())] == 2000
    if PROMTOOL:
        promtool_check_metrics(m.text())


def test_supervisor_restarts_exported_from_a_real_child(tmp_path):
    sup = Supervisor([ChildSpec("actor-0", [sys.executable, "-c", "import sys; sys.exit(3)"])], tmp_path,
                     max_backoff_s=0.1)
    m = ProcessMetrics("train", load_config().metrics)
    m.add(sup.metrics_state, SUPERVISOR)
    sup.start("actor-0")
    deadline = time.monotonic() + 20
    while sup.restarts("actor-0") < 2:
        assert time.monotonic() < deadline, "the failing child was not restarted"
        sup.poll()
        time.sleep(0.05)
    sup.stop_all(["actor-0"], timeout_s=5)
    s = samples(m.text())
    assert s[("rpf_supervisor_restarts_total", (("child", "actor-0"),))] >= 2
    assert s[("rpf_supervisor_child_up", (("child", "actor-0"),))] == 0


def test_endpoint_serves_over_http_and_a_taken_port_is_a_clear_error():
    port = free_tcp_port()
    cfg = load_config(None, [f"metrics.port={port}"]).metrics
    m = ProcessMetrics("replay", cfg)
    assert m.serve() == f"http://127.0.0.1:{port}/metrics"
    try:
        body = urllib.request.urlopen(m.url, timeout=5).read().decode()
        assert "process_cpu_seconds_total" in body
        with pytest.raises(MetricsError, match=rf"127\.0\.0\.1:{port} \(metrics\.host, metrics\.port\)"):
            ProcessMetrics("learner", cfg).serve()
    finally:
        m.close()
    assert ProcessMetrics("x", load_config().metrics).serve() is None              # port 0: no endpoint
    with pytest.raises(ConfigError, match="metrics.port"):
        load_config(None, ["metrics.port=70000"])


def test_a_process_whose_metrics_port_is_taken_exits_non_zero_naming_it(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "rpf.replay.service", "--set", f"metrics.port={port}",
                            "--set", f"run_dir={tmp_path}"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and f"127.0.0.1:{port}" in r.stderr and "metrics.port" in r.stderr, r.stderr


def test_rpf_train_port_layout_and_refusals(tmp_path):
    cfg = load_config(None, ["metrics.base_port=20000", f"run_dir={tmp_path}"])
    names = ["replay", "learner", "actor-0", "actor-1", "eval"]
    ports = metrics_ports(cfg, names)
    assert ports == {"replay": 20000, "learner": 20001, "actor-0": 20010, "actor-1": 20011, "eval": 20002,
                     "train": 20003}
    specs = {s.name: s.argv for s in child_specs(cfg, tmp_path / "c.toml", 2, True, ports)}
    assert specs["actor-1"][-2:] == ["--set", "metrics.port=20011"] and "metrics.port=20002" in specs["eval"]
    assert metrics_ports(load_config(None, ["metrics.base_port=0"]), names) == {}
    with pytest.raises(ConfigError, match="metrics.port=5"):
        metrics_ports(load_config(None, ["metrics.port=5"]), names)
    with pytest.raises(ConfigError, match="metrics.base_port=65530"):
        metrics_ports(load_config(None, ["metrics.base_port=65530"]), names)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        with pytest.raises(ConfigError, match=f"learner {taken}"):
            check_free(cfg, {"learner": taken})
        r = subprocess.run([sys.executable, "-m", "rpf.deploy.launcher", "--set", f"run_dir={tmp_path / 'run'}",
                            "--set", f"metrics.base_port={taken}"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and f"replay {taken}" in r.stderr and "metrics.base_port" in r.stderr, r.stderr


@needs_promtool
@pytest.mark.parametrize("args", [["check", "config", "deploy/prometheus.yml"],
                                  ["check", "rules", "deploy/rules.yml"],
                                  ["test", "rules", "deploy/rules_test.yml"]], ids=" ".join)
def test_promtool_accepts_the_deploy_files(args):
    r = subprocess.run([PROMTOOL, *args], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
