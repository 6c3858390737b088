"""learner.update_every = n: one update per n transitions on an n-times larger batch.  The plan
every role reads (common/config.update_plan), replay serving [K, n*B] batches over real Zenoh at
1/n updates per insert, and a real rpf-train run whose learner made half the updates of its
transitions."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import pytest

from replay_helpers import numbered
from rpf.common.config import ConfigError, load_config, update_plan
from rpf.learner.learner_worker import agent_config_of
from rpf.replay.client import BatchIterator, ReplayWriter
from rpf.replay.service import ReplayService
from rpf.wire.transport import Transport, free_tcp_port


@pytest.mark.parametrize("n,batch,ratio,period,broadcast", [(1, 32, 1.0, 20_000, 100), (2, 64, 0.5, 10_000, 50),
                                                             (4, 128, 0.25, 5_000, 25), (8, 256, 0.125, 2_500, 13)])
def test_the_plan_keeps_samples_target_syncs_and_broadcasts_per_transition(n, batch, ratio, period, broadcast):
    cfg = load_config(None, [f"learner.update_every={n}"])
    plan = update_plan(cfg)
    assert (plan.batch_size, plan.updates_per_insert, plan.target_update_period, plan.broadcast_every) == (
        batch, ratio, period, broadcast)
    assert plan.batch_size * plan.updates_per_insert == 32.0          # samples per member per transition
    assert agent_config_of(cfg).target_update_period == period and agent_config_of(cfg).batch_size == 32
    assert update_plan(load_config(None, [f"learner.update_every={n}", "replay.samples_per_insert=0"])
                       ).updates_per_insert == 0                      # no limit stays no limit


def test_an_update_every_that_cannot_keep_the_schedule_is_refused():
    with pytest.raises(ConfigError, match="learner.update_every must be >= 1"):
        load_config(None, ["learner.update_every=0"])
    with pytest.raises(ConfigError, match="must divide agent.target_update_period"):
        load_config(None, ["learner.update_every=3"])
    with pytest.raises(ConfigError, match="batch size 64"):
        load_config(None, ["learner.update_every=2", "replay.capacity=40", "replay.learning_starts=10"])


def test_replay_serves_n_times_larger_batches_at_one_update_per_n_inserts(tmp_path):
    port = free_tcp_port()
    cfg = load_config(None, [f"transport.replay_listen=tcp/127.0.0.1:{port}",
                             f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
                             f"transport.namespace=ue{port}", f"run_dir={tmp_path}", "agent.n_members=5",
                             "replay.capacity=20000", "replay.learning_starts=500", "replay.error_buffer=10",
                             "learner.update_every=2"])
    svc = ReplayService(cfg, restore=False)
    assert svc.limiter.spi == 0.5 and svc.batch_size == 64
    server = Transport.for_role(cfg.transport, "replay")
    svc.start(server)
    client = Transport.for_role(cfg.transport, "actor")
    try:
        assert client.wait_for_peers(1, 10)
        w = ReplayWriter(client, cfg, actor_id=0)
        flushed = []

        def write() -> None:          # held back by the limiter until the learner has sampled enough
            for j in range(9):
                w.add(numbered(j * 100, 100, 5), timeout=60)
            flushed.append(w.flush(60))
        writer = threading.Thread(target=write)
        writer.start()
        it = BatchIterator(client, cfg, prefetch=4)
        got = []
        while (b := it.next(timeout=3)) is not None or writer.is_alive():
            if b is None:
                continue
            assert b.obs.shape == (5, 64, 128) and b.action.shape == (5, 64)
            bits = svc.buffer.bits(b.index.reshape(-1)).reshape(5, 64, 5)
            assert all(bits[k, :, k].all() for k in range(5))         # each member's own data
            got.append(b)
        writer.join()
        assert flushed == [True] and svc.status()["inserts"] == 900
        # 900 inserted, learning from 500: (900 - 500) x 0.5 updates, within the limiter's slack of 10
        assert 200 - 10 <= len(got) <= 200 + 10, len(got)
        assert it.via["shm"] == len(got)                               # the slots hold [5, 64] batches
        it.close()
    finally:
        svc.stop(snapshot=False)
        client.close()
        server.close()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_real_run_updates_once_per_two_transitions(tmp_path):
    run_dir = tmp_path / "ue2"
    sets = {"run_dir": str(run_dir), "transport.namespace": f"ue{os.getpid()}",
            "transport.replay_listen": f"tcp/127.0.0.1:{free_tcp_port()}",
            "transport.learner_listen": f"tcp/127.0.0.1:{free_tcp_port()}", "metrics.base_port": "0",
            "replay.learning_starts": "500", "replay.capacity": "20000", "replay.prefault": "false",
            "replay.error_buffer": "20", "learner.total_transitions": "2500", "learner.checkpoint_every": "1000",
            "learner.update_every": "2", "agent.target_update_period": "500"}
    args = [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]
    out = subprocess.run([sys.executable, "-m", "rpf.deploy.launcher", "--algo", "dqn", "--actors", "1", "--no-eval",
                          *args], capture_output=True, text=True, timeout=280)
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    st = json.loads((run_dir / "status" / "learner.json").read_text())
    assert st["update_every"] == 2 and st["batch_size"] == 64 and st["transitions"] >= 2500
    # one update per two transitions after learning starts, within the limiter's slack
    want = (st["transitions"] - 500) / 2
    assert want - 25 <= st["updates"] <= want + 25, (st["updates"], st["transitions"])
