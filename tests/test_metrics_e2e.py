"""A real short rpf-train run scraped for real: every role's /metrics endpoint (replay, learner,
actor, evaluator, rpf-train's supervisor) parsed and checked with `promtool check metrics`, and
Debian's Prometheus, started here on a free loopback port with deploy/rules.yml, scraping the
run every second and answering queries for actor collisions and c_v, learner updates and a
replay that grew.  One run serves both tests (module fixture); learning starts at 2,000
transitions and a checkpoint (so an evaluation) comes every 1,000."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest
from metrics_helpers import GET_PROMTOOL, PROMTOOL, promtool_check_metrics, samples

from rpf.common.metrics import free_base_port
from rpf.wire.transport import free_tcp_port

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]
REPO = Path(__file__).resolve().parents[1]
PROMETHEUS = shutil.which("prometheus")
GET_PROMETHEUS = GET_PROMTOOL.replace("promtool", "prometheus", 1)
JOBS = {"rpf-replay": 0, "rpf-learner": 1, "rpf-eval": 2, "rpf-train": 3, "rpf-actor": 10}


def _get(url: str) -> str | None:
    try:
        with urllib.request.urlopen(url, timeout=3) as r:
            return r.read().decode()
    except OSError:
        return None


def _value(text: str | None, name: str, **labels: str) -> float:
    """Sum of the samples of `name` with these labels (0 when there is none yet)."""
    if text is None:
        return 0.0
    want = set(labels.items())
    return sum(v for (n, lab), v in samples(text).items() if n == name and want <= set(lab))


def _prometheus_config(path: Path, base: int) -> None:
    jobs = "".join(f"  - job_name: {job}\n    static_configs:\n      - targets: ['127.0.0.1:{base + off}']\n"
                   for job, off in JOBS.items())
    path.write_text(f"global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\n  evaluation_interval: 1s\n"
                    f"rule_files:\n  - {REPO / 'deploy' / 'rules.yml'}\nscrape_configs:\n{jobs}")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("metrics_run")
    base = free_base_port(JOBS.values())
    urls = {job: f"http://127.0.0.1:{base + off}/metrics" for job, off in JOBS.items()}
    prom = prom_url = None
    if PROMETHEUS:
        _prometheus_config(tmp / "prometheus.yml", base)
        port = free_tcp_port()
        prom_url = f"http://127.0.0.1:{port}"
        prom = subprocess.Popen([PROMETHEUS, f"--config.file={tmp / 'prometheus.yml'}",
                                 f"--storage.tsdb.path={tmp / 'tsdb'}", f"--web.listen-address=127.0.0.1:{port}"],
                                stdout=subprocess.DEVNULL, stderr=open(tmp / "prometheus.log", "wb"))
    sets = {"run_dir": str(tmp / "run"), "transport.namespace": f"met{os.getpid()}",
            "transport.replay_listen": f"tcp/127.0.0.1:{free_tcp_port()}",
            "transport.learner_listen": f"tcp/127.0.0.1:{free_tcp_port()}", "metrics.base_port": str(base),
            "replay.learning_starts": "2000", "replay.capacity": "20000", "replay.prefault": "false",
            "learner.total_transitions": "1000000", "learner.checkpoint_every": "1000",
            "learner.broadcast_every": "20", "eval.n_episodes": "5", "eval.poll_s": "0.5",
            "eval.value_episodes": "2", "eval.value_horizon": "150",
            "agent.target_update_period": "500"}
    argv = [sys.executable, "-m", "rpf.deploy.launcher", "--actors", "1"]
    for k, v in sets.items():
        argv += ["--set", f"{k}={v}"]
    train = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 150
        while True:
            texts = {job: _get(url) for job, url in urls.items()}
            if (_value(texts["rpf-learner"], "rpf_learner_updates_total") > 0
                    and _value(texts["rpf-eval"], "rpf_eval_evaluations_total") > 0
                    and _value(texts["rpf-actor"], "rpf_actor_chosen_action_cv_count") > 0):
                break
            if train.poll() is not None:
                pytest.fail(f"rpf-train exited ({train.returncode}):\n{train.stdout.read()[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"the run did not learn and evaluate in time; endpoints answering: "
                            f"{[j for j, t in texts.items() if t]}")
            time.sleep(0.5)
        yield {"texts": texts, "prometheus": prom_url, "prom_log": tmp / "prometheus.log", "base": base}
    finally:
        train.send_signal(signal.SIGINT)
        try:
            out, _ = train.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            train.kill()
            out, _ = train.communicate()
        if prom is not None:
            prom.terminate()
            prom.wait(timeout=30)
    assert train.returncode == 0, out[-3000:]
    assert f"actor-0 http://127.0.0.1:{base + 10}/metrics" in out       # rpf-train says where they are


def test_every_role_serves_metrics_that_promtool_accepts(run):
    texts = run["texts"]
    assert _value(texts["rpf-replay"], "rpf_replay_size_transitions") >= 2000
    assert _value(texts["rpf-learner"], "rpf_learner_td_loss", member="9") > 0
    assert _value(texts["rpf-actor"], "rpf_actor_episodes_total", actor="0") > 0
    assert _value(texts["rpf-eval"], "rpf_eval_transitions", policy="greedy") > 0
    assert ("rpf_supervisor_restarts_total", (("child", "actor-0"),)) in samples(texts["rpf-train"])
    if PROMTOOL is None:
        pytest.skip(GET_PROMTOOL)
    for job, text in texts.items():
        try:
            promtool_check_metrics(text)
        except AssertionError as e:
            raise AssertionError(f"{job}: {e}") from None


def _query(prom: str, expr: str) -> list[dict]:
    body = _get(f"{prom}/api/v1/query?{urllib.parse.urlencode({'query': expr})}")
    return json.loads(body)["data"]["result"] if body else []


@pytest.mark.skipif(PROMETHEUS is None, reason=GET_PROMETHEUS)
def test_prometheus_scrapes_the_run_and_evaluates_the_rules(run):
    prom = run["prometheus"]
    checks = {
        "every target up": f"count(up{{job=~'rpf-.*'}} == 1) == {len(JOBS)}",
        "actor collision series": "rpf_actor_collisions_total{actor='0',member='0'}",
        "actor c_v observed": "rpf_actor_chosen_action_cv_count{actor='0'} > 0",
        "actor c_v buckets": "count(rpf_actor_chosen_action_cv_bucket{actor='0'}) == 17",
        "learner updates": "rpf_learner_updates_total > 0",
        "replay size grew": "max_over_time(rpf_replay_size_transitions[5m]) - min_over_time(rpf_replay_size_transitions"
                            "[5m]) > 0",
        "recording rule": "rpf:actor_env_steps:rate1m{actor='0'} > 0",
    }
    pending = dict(checks)
    deadline = time.monotonic() + 45
    while pending:
        pending = {what: q for what, q in pending.items() if not _query(prom, q)}
        if pending and time.monotonic() > deadline:
            log = run["prom_log"].read_text(errors="replace")[-2000:]
            pytest.fail(f"Prometheus did not answer {sorted(pending)}; its log:\n{log}")
        time.sleep(0.5)
