"""An actor process whose replay service is gone for OUTAGE_S: it waits and retries without
crashing, spinning or growing; when replay comes back (a new process, restored from its log)
what the actor held is stored and it goes on.  Real processes: rpf-replay and rpf-actor; this
test publishes the weights a learner would.

Why 45 s and not longer: the outage has to outlast every retry period on the actor's side, and
the longest is Zenoh's reconnect backoff (4 s at most) and the writer's resend (1 s here), so 45 s
is ten of the longest; a longer outage only repeats the same waits (it was 120 s until the suite
had to fit 10 minutes)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from rpf.common.config import load_config, save_config
from rpf.common.run_dir import RunDir
from rpf.deploy.deploy_rates import cpu_seconds
from rpf.deploy.wait_ready import wait_ready
from rpf.learner.agent import EnsembleAgent
from rpf.replay.client import replay_status
from rpf.wire.keys import Keys
from rpf.wire.messages import StatusMsg, WeightsMsg, decode, encode
from rpf.wire.transport import Transport, free_tcp_port

OUTAGE_S = 45.0
pytestmark = pytest.mark.slow


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_actor_waits_out_a_replay_outage_without_spinning_or_growing(tmp_path):
    port = free_tcp_port()
    cfg = load_config(None, [f"run_dir={tmp_path}", f"transport.replay_listen=tcp/127.0.0.1:{port}",
                             f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
                             f"transport.namespace=o{port}", "agent.n_members=3", "replay.capacity=200000",
                             "replay.samples_per_insert=0", "replay.prefault=false", "replay.writer_resend_s=1.0"])
    conf = tmp_path / "c.toml"
    save_config(cfg, conf)
    py = sys.executable
    replay_argv = [py, "-m", "rpf.replay.service", "--config", str(conf)]
    replay = subprocess.Popen(replay_argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wait_ready(RunDir(tmp_path).ready_marker("replay"), replay, timeout_s=120)
    learner = Transport.for_role(cfg.transport, "learner")
    keys = Keys(cfg.transport.namespace)
    pub = learner.publisher(keys.learner_weights)
    weights = encode(WeightsMsg(1, "rpf", 3, EnsembleAgent(cfg.agent).acting_state()))
    actor = subprocess.Popen([py, "-m", "rpf.actors.actor_worker", "--config", str(conf), "--actor-id", "0"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def actor_status() -> dict | None:
        pub.put(weights)
        replies = learner.get(keys.actor_status(0), timeout=1.0)
        return decode(replies[0], StatusMsg).counters if replies else None

    try:
        deadline = time.monotonic() + 120
        while (replay_status(learner, cfg, timeout=1.0) or {}).get("size", 0) < 1000:
            assert time.monotonic() < deadline and actor.poll() is None, "actor did not start sending"
            pub.put(weights)
            time.sleep(0.5)
        replay.send_signal(signal.SIGKILL)                     # replay gone
        replay.wait(10)
        time.sleep(5)                                          # the window fills, the actor blocks
        before = actor_status()
        sent_before, rss_before = before["sent"], _rss_mb(actor.pid)
        cpu_before, t0 = cpu_seconds(actor.pid), time.monotonic()
        time.sleep(OUTAGE_S)
        st = actor_status()
        cpu_share = (cpu_seconds(actor.pid) - cpu_before) / (time.monotonic() - t0)
        assert actor.poll() is None, actor.stdout.read()       # never crashed
        assert st["sent"] == sent_before                       # held back, nothing "sent" into the void
        assert cpu_share < 0.15, cpu_share                     # waiting, not spinning
        assert _rss_mb(actor.pid) - rss_before < 30            # the unacknowledged window is bounded
        assert st["env_steps"] == before["env_steps"]        # held back inside its send, not acting on
        replay = subprocess.Popen(replay_argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_ready(RunDir(tmp_path).ready_marker("replay"), replay, timeout_s=120)
        deadline = time.monotonic() + 60
        while (s := actor_status()) is None or s["sent"] < sent_before + 500:
            assert time.monotonic() < deadline, "the actor did not resume sending"
            time.sleep(0.5)
        rs = replay_status(learner, cfg)
        assert rs["size"] >= s["sent"] - 4 * cfg.actor.send_every   # all but the window in flight
        while (after := actor_status()) is None:                # read after replay's size
            assert time.monotonic() < deadline + 30, "the actor stopped answering"
        assert rs["size"] <= after["sent"]                     # nothing stored twice (resends dropped)
        assert actor.poll() is None
    finally:
        for p in (actor, replay):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in (actor, replay):
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
        pub.close()
        learner.close()
