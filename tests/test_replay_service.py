"""The replay service over real Zenoh on 127.0.0.1: writers, learner, rate limit, snapshots,
and the `python -m rpf.replay.service` process itself (readiness marker, SIGTERM, restart, restore)."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from replay_helpers import numbered as _numbered
from rpf.common.config import load_config
from rpf.common.readiness import clear_ready, mark_ready
from rpf.common.run_dir import RunDir
from rpf.deploy.wait_ready import wait_ready
from rpf.replay.client import BatchIterator, ReplayWriter, replay_status
from rpf.replay.service import ReplayService
from rpf.replay.snapshot import SnapshotError
from rpf.wire.batches import Transitions
from rpf.wire.messages import TransitionsMsg, encode
from rpf.wire.transport import Transport, free_tcp_port


def numbered(start: int, n: int, k: int = 10) -> Transitions:
    return _numbered(start, n, k, weight_version=0)


def make_cfg(tmp_path, *extra: str):
    port = free_tcp_port()
    return load_config(None, [f"transport.replay_listen=tcp/127.0.0.1:{port}",
                              f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
                              f"transport.namespace=t{port}", f"run_dir={tmp_path}",
                              "replay.capacity=20000", "replay.learning_starts=500",
                              "replay.writer_resend_s=1.0", *extra])


@pytest.fixture
def running(tmp_path):
    """Start an in-process service on its own session; yields (cfg, service, client_factory)."""
    made: list[Transport] = []

    def start(*extra: str):
        cfg = make_cfg(tmp_path, *extra)
        svc = ReplayService(cfg, restore=False)
        server = Transport.for_role(cfg.transport, "replay")
        made.append(server)
        svc.start(server)

        def client() -> Transport:
            t = Transport.for_role(cfg.transport, "actor")
            made.append(t)
            assert t.wait_for_peers(1, 10)
            return t
        started.append(svc)
        return cfg, svc, client

    started: list[ReplayService] = []
    yield start
    for svc in started:
        svc.stop(snapshot=False)
    for t in reversed(made):
        t.close()


def test_several_writer_sessions_store_everything_exactly_once(running):
    cfg, svc, client = running("replay.samples_per_insert=0")
    errors = []

    def actor(i: int) -> None:
        try:
            w = ReplayWriter(client(), cfg, actor_id=i)
            for j in range(20):
                w.add(numbered(i * 10_000 + j * 50, 50))
            assert w.flush(20)
        except Exception as e:  # surfaced below
            errors.append(e)
    threads = [threading.Thread(target=actor, args=(i,)) for i in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(60)
    assert not errors
    st = replay_status(client(), cfg)
    assert st["size"] == st["inserts"] == 3000 and st["writers"] == 3 and st["rejected"] == {}
    want = {i * 10_000 + j for i in range(3) for j in range(1000)}
    assert set(svc.buffer.reward[:3000].astype(int).tolist()) == want
    assert sum(st["member_sizes"]) == int(svc.buffer.member_count.sum())


def _fill(transport, cfg, n_messages: int) -> None:
    """Store n_messages x 100 numbered transitions through one writer."""
    w = ReplayWriter(transport, cfg, actor_id=0)
    for j in range(n_messages):
        w.add(numbered(j * 100, 100, cfg.agent.k))
    assert w.flush(20)


def test_learner_gets_k_by_32_batches_inside_each_members_mask(running):
    cfg, svc, client = running("agent.n_members=5")
    t = client()
    _fill(t, cfg, 12)
    it = BatchIterator(t, cfg, prefetch=3)
    for _ in range(20):
        b = it.next(timeout=10)
        assert b is not None
        assert b.obs.shape == (5, 32, 128) and b.next_obs.shape == (5, 32, 128)
        assert b.action.shape == (5, 32) and b.action.dtype == np.int64 and b.obs.flags.writeable
        bits = svc.buffer.bits(b.index.reshape(-1)).reshape(5, 32, 5)
        assert all(bits[k, :, k].all() for k in range(5))
        assert np.array_equal(b.reward.reshape(-1), b.index.reshape(-1).astype(np.float32))
    assert it.wait_stats()["batches"] == 20 and it.last.inserts == 1200
    it.close()


@pytest.mark.slow
def test_rate_limit_holds_the_writer_back_then_releases_it(running):
    cfg, svc, client = running("replay.learning_starts=200", "replay.error_buffer=100",
                               "replay.writer_window=2")
    t = client()
    w = ReplayWriter(t, cfg, actor_id=0)
    sent, rewards = 0, []
    with pytest.raises(TimeoutError):
        for j in range(20):
            w.add(numbered(j * 50, 50), timeout=1.5)
            sent += 50
            rewards += range(j * 50, j * 50 + 50)
    assert w.unstored == 2                                  # the window is full: held back
    st = replay_status(t, cfg)
    assert st["inserts"] <= 200 + 100                     # min_size * spi + error_buffer
    assert st["inserts"] < sent + 50 and st["samples"] == 0
    it = BatchIterator(t, cfg, prefetch=4)
    consumer = threading.Thread(target=lambda: [it.next(timeout=5) for _ in range(400)])
    consumer.start()
    for j in range(20, 26):
        w.add(numbered(j * 50, 50), timeout=20)
        sent += 50
        rewards += range(j * 50, j * 50 + 50)
    assert w.flush(20)
    consumer.join(30)
    st = replay_status(t, cfg)
    assert st["inserts"] == sent                            # held back, never dropped
    assert st["samples"] >= st["inserts"] - 200 - 100       # and the learner kept up the ratio
    assert w.unstored == 0 and st["rejected"] == {}
    stored = svc.buffer.reward[:svc.buffer.size].astype(int).tolist()
    assert sorted(stored) == rewards                        # each exactly once (resends deduped)
    it.close()


def test_snapshot_restore_in_process_and_corrupt_snapshot_refused(tmp_path):
    cfg = make_cfg(tmp_path)
    svc = ReplayService(cfg, restore=False)
    for j in range(7):
        svc.handle_insert(encode(TransitionsMsg(0, j + 1, numbered(j * 100, 100), 42)))
        assert svc.process_one(1.0)
    svc.sample_batch()
    svc.snapshot()
    back = ReplayService(cfg, restore=True)
    assert back.status()["size"] == 700 and back.status()["member_sizes"] == svc.status()["member_sizes"]
    assert back.limiter.state() == svc.limiter.state() and back._writers[42].stored == 7
    assert np.array_equal(back.buffer.mask, svc.buffer.mask)
    assert np.array_equal(back.buffer.prior[:700], svc.buffer.prior[:700])         # the prior outputs too
    assert np.array_equal(back.sample_batch().batch.index, svc.sample_batch().batch.index)
    data = bytearray(back.snapshot_path.read_bytes())
    data[-5000] ^= 0xFF
    back.snapshot_path.write_bytes(bytes(data))
    with pytest.raises(SnapshotError, match="checksum"):
        ReplayService(cfg, restore=True)
    assert ReplayService(cfg, restore=False).status()["size"] == 0
    wrong_k = load_config(None, [f"run_dir={tmp_path}", "replay.capacity=20000", "replay.learning_starts=500",
                                 "agent.algo=dqn"])
    svc.snapshot()
    with pytest.raises(SnapshotError, match="no-restore"):
        ReplayService(wrong_k, restore=True)


def _start(cfg_args: list[str], *flags: str) -> subprocess.Popen:
    argv = [sys.executable, "-m", "rpf.replay.service", *flags]
    for a in cfg_args:
        argv += ["--set", a]
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc: subprocess.Popen) -> tuple[int, str]:
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    return proc.returncode, out


def _wait_status(t: Transport, cfg, timeout: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = replay_status(t, cfg, timeout=1.0)
        if st is not None:
            return st
        time.sleep(0.1)
    raise AssertionError("service did not answer status queries")


@pytest.mark.slow
def test_service_process_sigterm_snapshot_restart_restore(tmp_path):
    port = free_tcp_port()
    args = [f"transport.replay_listen=tcp/127.0.0.1:{port}", f"transport.namespace=p{port}",
            f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
            f"run_dir={tmp_path}", "replay.capacity=5000", "replay.learning_starts=100",
            "replay.writer_resend_s=1.0", "replay.snapshot_interval_s=0"]
    cfg = load_config(None, args)
    marker = RunDir(tmp_path).ready_marker("replay")
    proc = _start(args)
    client = Transport.for_role(cfg.transport, "actor")
    try:
        info = wait_ready(marker, proc, timeout_s=60)          # written once it serves
        assert info["endpoints"]["listen"] == [f"tcp/127.0.0.1:{port}"]
        assert _wait_status(client, cfg)["size"] == 0
        w = ReplayWriter(client, cfg, actor_id=1)
        for j in range(5):
            w.add(numbered(j * 100, 100))
        assert w.flush(20)
        assert replay_status(client, cfg)["size"] == 500
        code, out = _stop(proc)
        assert code == 128 + signal.SIGTERM, out           # stopped, not finished
        assert (tmp_path / "replay" / "snapshot.bin").is_file() and "snapshot" in out
        assert not marker.exists()                             # removed on a clean stop
        w.add(numbered(500, 100))                  # sent while the service is down
        proc = _start(args)
        assert w.flush(30)                         # resent to the new instance
        st = replay_status(client, cfg)
        assert st["restored_inserts"] == 500 and st["size"] == 600   # each transition once: resends dropped
        assert st["messages_stored"] == 6                              # 5 restored, the one sent while down
        code, out = _stop(proc)
        assert code == 128 + signal.SIGTERM, out           # stopped, not finished
        proc = _start(args, "--no-restore")
        assert _wait_status(client, cfg)["size"] == 0
        code, out = _stop(proc)
        assert code == 128 + signal.SIGTERM, out           # stopped, not finished
    finally:
        if proc.poll() is None:
            proc.kill()
        client.close()


def test_service_process_refuses_bad_config_and_corrupt_snapshot(tmp_path):
    bad = subprocess.run([sys.executable, "-m", "rpf.replay.service", "--set", "replay.bogus=1"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "rpf-replay: bad config:" in bad.stderr and "replay.bogus" in bad.stderr
    snap = tmp_path / "replay" / "snapshot.bin"
    snap.parent.mkdir(parents=True)
    snap.write_bytes(b"RPFSNAP1" + os.urandom(100))
    res = subprocess.run([sys.executable, "-m", "rpf.replay.service", "--set", f"run_dir={tmp_path}",
                          "--set", f"transport.replay_listen=tcp/127.0.0.1:{free_tcp_port()}"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "snapshot" in res.stderr


@pytest.mark.parametrize("shm,zero_copy", [(True, False), (True, True), (False, False)])
def test_batches_arrive_by_shared_memory_or_zenoh_identically(running, shm, zero_copy):
    cfg, svc, client = running("agent.n_members=3")
    t = client()
    _fill(t, cfg, 8)
    it = BatchIterator(t, cfg, prefetch=4, shared_memory=shm, zero_copy=zero_copy)
    seqs = []
    for _ in range(30):
        b = it.next(timeout=10)
        assert b is not None and b.obs.shape == (3, 32, 128) and b.obs.flags.writeable
        assert np.array_equal(b.obs.reshape(-1, 128), svc.buffer.obs[b.index.reshape(-1)])
        assert np.array_equal(b.reward.reshape(-1), b.index.reshape(-1).astype(np.float32))
        # each member gets its own prior outputs of the sampled transition (replay_helpers.numbered_prior)
        assert b.prior.shape == (3, 32, 2, 10)
        assert np.array_equal(b.prior[:, :, 0, 0], b.reward)
        assert np.array_equal(b.prior[:, :, 1, 0], np.broadcast_to(np.arange(3, dtype=np.float32)[:, None], (3, 32)))
        seqs.append(it.last.batch_seq)
    assert seqs == sorted(seqs) and len(set(seqs)) == 30
    assert it.via == ({"shm": it.via["shm"], "zenoh": 0} if shm else {"shm": 0, "zenoh": it.via["zenoh"]})
    assert sum(it.via.values()) >= 30 and it.rejected == 0
    assert replay_status(t, cfg)["learners"] == {it.learner_id: "shm" if shm else "zenoh"}
    it.close()


def test_shared_memory_slots_refuse_a_wrong_token_and_round_trip():
    from rpf.replay.batch_slots import BatchSlots
    slots = BatchSlots.create(2, 4, 3)
    try:
        with pytest.raises(ValueError):
            BatchSlots.attach(slots.name, "00" * 32, 2, 4, 3)
        with pytest.raises(ValueError):
            BatchSlots.attach(slots.name, slots.token, 2, 5, 3)
        other = BatchSlots.attach(slots.name, slots.token, 2, 4, 3)
        v = other.views(2)
        v["obs"][...] = 0.25
        v["action"][...] = 7
        v["counters"][:] = (11, 1, 2, 3, 77)
        batch, counters = slots.read(2)
        assert counters == (11, 1, 2, 3, 77) and (batch.obs == 0.25).all() and (batch.action == 7).all()
        v["obs"][...] = 0.5                        # the read was a private copy
        assert (batch.obs == 0.25).all()
        del v
        other.close()
    finally:
        slots.close()


def test_transport_inbox_latest_only_queryable_and_errors():
    port = free_tcp_port()
    server = Transport([f"tcp/127.0.0.1:{port}"])
    client = Transport(connect=[f"tcp/127.0.0.1:{port}"])
    try:
        assert client.wait_for_peers(1, 10)
        fifo, latest = server.inbox("tx/fifo", capacity=100), server.inbox("tx/latest", latest_only=True)
        server.queryable("tx/echo", lambda req: b"echo:" + (req or b""))

        def fail(_req):
            raise RuntimeError("nope")
        server.queryable("tx/fail", fail)
        time.sleep(0.3)                             # declarations reach the client
        pub = client.publisher("tx/fifo")
        for i in range(20):
            pub.put(b"%d" % i)
            client.put("tx/latest", b"%d" % i)
        assert [fifo.recv(5) for _ in range(20)] == [b"%d" % i for i in range(20)]
        deadline = time.monotonic() + 5
        while latest.dropped < 19 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert latest.recv(1) == b"19" and latest.recv(0.05) is None and fifo.recv(0.05) is None
        assert client.get("tx/echo", b"hi", timeout=5) == [b"echo:hi"]
        assert client.get("tx/fail", timeout=5) == []          # an error reply, logged
        with pytest.raises(ValueError):
            server.inbox("tx/x", capacity=0)
    finally:
        client.close()
        server.close()
        server.close()                               # idempotent


def test_ready_marker_is_removed_only_by_its_writer(tmp_path):
    run_dir = RunDir(tmp_path)
    marker = run_dir.ready_marker("replay")
    marker.parent.mkdir(parents=True)
    marker.write_text('{"role": "replay", "pid": 1, "endpoints": {}}')     # another instance's
    clear_ready(run_dir, "replay")
    assert marker.exists()
    assert mark_ready(run_dir, "replay", {"listen": ["tcp/127.0.0.1:1"]}) == marker
    assert json.loads(marker.read_text()) == {"role": "replay", "pid": os.getpid(),
                                              "endpoints": {"listen": ["tcp/127.0.0.1:1"]}}
    clear_ready(run_dir, "replay")
    assert not marker.exists()
    clear_ready(run_dir, "replay")                                           # nothing there: fine


def test_prior_outputs_must_fit_the_run_and_a_bad_one_changes_nothing(tmp_path):
    """RPF inserts must carry [N, K, 2, 10] finite prior outputs, DQN inserts none; a refused
    message is counted by reason and stores nothing; a DQN snapshot never feeds an RPF run."""
    cfg = make_cfg(tmp_path)
    svc = ReplayService(cfg, restore=False)
    good = numbered(0, 50)
    nan = numbered(50, 50)
    nan.prior[3, 2, 1, 4] = np.nan
    cases = {"missing_field": dataclasses.replace(numbered(50, 50), prior=None),
             "shape": numbered(50, 50, k=4), "non_finite": nan}
    svc.handle_insert(encode(TransitionsMsg(0, 1, good, 42)))
    for seq, t in enumerate(cases.values(), start=2):
        svc.handle_insert(encode(TransitionsMsg(0, seq, t, 42)))
    assert svc.process_one(1.0) and not svc.process_one(0.05)
    assert svc.buffer.size == 50 and np.array_equal(svc.buffer.prior[:50], good.prior)
    assert {r: svc.counters.rejected.get(r) for r in cases} == dict.fromkeys(cases, 1)
    svc.handle_insert(encode(TransitionsMsg(0, 2, numbered(50, 50), 42)))     # still accepted after them
    assert svc.process_one(1.0) and svc.buffer.size == 100

    dqn_cfg = make_cfg(tmp_path / "dqn", "agent.algo=dqn")
    dqn = ReplayService(dqn_cfg, restore=False)
    dqn.handle_insert(encode(TransitionsMsg(0, 1, numbered(0, 50), 42)))
    dqn.handle_insert(encode(TransitionsMsg(0, 1, numbered(0, 50, k=None), 42)))
    assert dqn.counters.rejected.get("unknown_field") == 1 and dqn.process_one(1.0) and dqn.buffer.size == 50
    assert dqn.buffer.prior is None
    dqn.snapshot()
    rpf_on_dqn = make_cfg(tmp_path / "dqn", "agent.n_members=1", "replay.p_add=1.0")   # K=1 RPF: a prior
    with pytest.raises(SnapshotError, match="prior outputs"):
        ReplayService(rpf_on_dqn, restore=True)


def test_a_snapshot_holds_whole_messages_and_the_last_whole_one_per_writer(tmp_path):
    """A message the rate limiter admits in parts is in a snapshot wholly or not at all, and
    the writer's sequence number saved is that of the last message wholly stored."""
    cfg = make_cfg(tmp_path, "replay.learning_starts=10", "replay.error_buffer=5", "agent.n_members=2")
    svc = ReplayService(cfg, restore=False)
    svc.handle_insert(encode(TransitionsMsg(0, 1, numbered(0, 10, 2), 42)))
    assert svc.process_one(1.0) and svc.buffer.size == 10          # stage 1: free
    svc.handle_insert(encode(TransitionsMsg(0, 2, numbered(10, 50, 2), 42)))
    inserter = threading.Thread(target=svc.process_one, args=(1.0,))
    inserter.start()
    deadline = time.monotonic() + 10
    while svc.buffer.size < 15 and time.monotonic() < deadline:   # ratio bound: 5 of the 50 so far
        time.sleep(0.01)
    time.sleep(0.1)
    assert svc.buffer.size == 15 and inserter.is_alive()
    assert svc.snapshot(wait_s=0.2) == 0                           # mid-message: skipped, not partial
    snap = threading.Thread(target=svc.snapshot)
    snap.start()
    while inserter.is_alive() and time.monotonic() < deadline:    # the learner samples: the rest goes in
        svc.sample_batch()
        time.sleep(0.002)
    inserter.join(5)
    snap.join(30)
    back = ReplayService(cfg, restore=True)
    assert back.buffer.size == 60 and back._writers[42].stored == 2       # noqa: SLF001
    assert np.array_equal(back.buffer.reward[:60], np.arange(60, dtype=np.float32))


@pytest.mark.slow
def test_a_restarted_learner_gets_its_lost_updates_granted_again(running):
    """The rate limiter's sample count follows the learner's updates when a learner connects:
    a learner resumed from a checkpoint at 5 updates (after 20 were applied and lost) may draw
    those 15 again, so the run keeps one update per inserted transition."""
    cfg, svc, client = running("agent.n_members=2", "replay.learning_starts=200", "replay.error_buffer=100")
    t = client()
    _fill(t, cfg, 3)                  # 300 inserted: the ratio allows 300 - (200 - 100) = 200 samples in all
    first = BatchIterator(t, cfg, prefetch=2, start_updates=0)
    for _ in range(20):
        assert first.next(timeout=10) is not None
    first.close()
    time.sleep(0.5)
    before = svc.limiter.samples
    assert 20 <= before <= 22                                         # + the window in flight to `first`
    resumed = BatchIterator(t, cfg, prefetch=2, start_updates=5)
    deadline = time.monotonic() + 10
    while resumed.learner_id not in svc.learners.describe() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert svc.limiter.samples <= 5 + 2                               # reconciled (+ what it was sent since)
    n = 0
    while resumed.next(timeout=2) is not None:
        n += 1
    assert 200 - 5 - 2 <= n <= 200 - 5                 # from 5 on; without reconciling 200 - 22 at most
    assert svc.limiter.samples == 200
    resumed.close()


@pytest.mark.slow
def test_a_second_replay_or_learner_on_one_run_directory_is_refused(tmp_path):
    """One replay and one learner per run: the second of either exits 1 naming the first's pid."""
    from rpf.common.role_lock import RoleLock

    cfg = make_cfg(tmp_path)
    ports = [f"transport.replay_listen=tcp/127.0.0.1:{free_tcp_port()}", f"run_dir={tmp_path}"]
    first = _start([f"transport.replay_listen={cfg.transport.replay_listen[0]}", f"run_dir={tmp_path}",
                    f"transport.namespace={cfg.transport.namespace}"])
    try:
        wait_ready(RunDir(tmp_path).ready_marker("replay"), first, timeout_s=60)
        second = subprocess.run([sys.executable, "-m", "rpf.replay.service",
                                 *[x for a in ports for x in ("--set", a)]], capture_output=True, text=True, timeout=60)
        assert second.returncode == 1 and f"another replay (pid {first.pid})" in second.stderr, second.stderr
    finally:
        _stop(first)
    held = RoleLock(RunDir(tmp_path), "learner")                 # as a running learner holds it
    try:
        learner = subprocess.run([sys.executable, "-m", "rpf.learner.learner_worker", "--set", f"run_dir={tmp_path}",
                                  "--set", f"transport.replay_listen=tcp/127.0.0.1:{free_tcp_port()}"],
                                 capture_output=True, text=True, timeout=60)
        assert learner.returncode == 1 and "another learner" in learner.stderr, learner.stderr
    finally:
        held.release()
    RoleLock(RunDir(tmp_path), "replay").release()               # free again once the first is gone


@pytest.mark.slow
def test_another_runs_writer_can_neither_insert_nor_read_status(tmp_path):
    """A real service process of run 'runA'; this process plays a stranger run, then runA."""
    from rpf.wire import messages as wire
    port = free_tcp_port()
    args = [f"transport.replay_listen=tcp/127.0.0.1:{port}", f"transport.namespace=r{port}",
            f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}", f"run_dir={tmp_path}",
            "replay.capacity=5000", "replay.learning_starts=100", "replay.writer_resend_s=1.0", "run_id=runA"]
    cfg = load_config(None, args)
    proc = _start(args)
    client = Transport.for_role(cfg.transport, "actor")
    try:
        wait_ready(RunDir(tmp_path).ready_marker("replay"), proc, timeout_s=60)
        wire.bind_run("runB")
        stranger = ReplayWriter(client, cfg, actor_id=7)
        stranger.add(numbered(0, 100))
        assert not stranger.flush(3)                            # never acknowledged
        assert replay_status(client, cfg, timeout=2.0) is None  # its reply is runA's: refused here
        # Until the service has counted a refusal: on a loaded machine the first puts can precede
        # the session's route to the service.  The stranger resends (as runB) inside each flush.
        deadline = time.monotonic() + 60
        while True:
            wire.bind_run("runA")
            st = _wait_status(client, cfg)
            wire.bind_run("runB")
            if st["rejected"].get("wrong_run", 0) >= 1 or time.monotonic() > deadline:
                break
            assert not stranger.flush(2)                        # still never acknowledged
        stranger.close(flush_timeout=0)
        wire.bind_run("runA")
        assert st["size"] == 0 and st["rejected"].get("wrong_run", 0) >= 1, st
        w = ReplayWriter(client, cfg, actor_id=1)
        w.add(numbered(100, 100))
        assert w.flush(20) and replay_status(client, cfg)["size"] == 100
        w.close()
    finally:
        wire.bind_run("")
        if proc.poll() is None:
            _stop(proc)
        client.close()


@pytest.mark.slow
def test_a_newer_learner_epoch_supersedes_the_older_learner(running):
    """Two learners in one namespace: batches go to the newest epoch only; the older one's
    credits are refused and counted, so the two never split the samples."""
    cfg, svc, client = running("agent.n_members=2")
    t = client()
    _fill(t, cfg, 12)
    old = BatchIterator(t, cfg, prefetch=2, epoch=100)
    for _ in range(5):
        assert old.next(timeout=10) is not None
    new = BatchIterator(t, cfg, prefetch=2, epoch=200)
    for _ in range(5):
        assert new.next(timeout=10) is not None
    assert list(svc.learners.describe()) == [new.learner_id]
    drained = 0
    while old.next(timeout=1.0) is not None:            # what it had in flight, then nothing
        drained += 1
    assert drained <= 2
    assert svc.status()["rejected_credits"].get("superseded", 0) >= 1
    late = BatchIterator(t, cfg, prefetch=2, epoch=150)  # an old learner process that comes back
    assert late.next(timeout=2.0) is None and new.next(timeout=10) is not None
    for it in (old, new, late):
        it.close()


def test_a_sampler_that_dies_fails_the_service_instead_of_serving_nothing(running):
    """An unexpected error in a worker loop sets `failed` (the process then exits 1); before,
    the thread died and the service stayed up, heartbeating, with no batches ever again."""
    cfg, svc, client = running()
    t = client()
    _fill(t, cfg, 6)

    def broken(out=None, shard=None):
        raise RuntimeError("boom")
    svc.sample_batch = broken
    it = BatchIterator(t, cfg, prefetch=2)
    deadline = time.monotonic() + 10
    while svc.failed is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert svc.failed is not None and "sampler_loop failed: RuntimeError: boom" in svc.failed
    it.close()


def test_shared_memory_batches_come_in_runs_of_slots_each_checked(running):
    """A learner with room for many batches gets them announced in runs (one SampledSlotMsg per
    up to SLOT_RUN slots: replay.service._fill_slots), every slot's batch the one announced, none
    lost or repeated, and the window never overrun (the service counts a run as sent before the
    put, so a fast learner's credit cannot count it twice)."""
    from rpf.replay.service import SLOT_RUN
    cfg, svc, client = running("agent.n_members=5")
    t = client()
    _fill(t, cfg, 12)
    seen = []
    it = BatchIterator(t, cfg, prefetch=16, shared_memory=True, on_slot=lambda slot, seq: seen.append(seq))
    got = [it.next(timeout=10) for _ in range(300)]
    assert all(b is not None for b in got)
    st = replay_status(client(), cfg)
    assert it.via["shm"] >= 300 and it.rejected == 0
    assert sorted(seen) == list(range(1, len(seen) + 1))          # every batch once, in order
    assert st["batch_messages"] < st["batches_sent"] / 2, st       # runs, not one put per batch
    assert st["batches_sent"] <= st["batch_messages"] * SLOT_RUN
    it.close()


def test_a_replay_that_restored_nothing_lets_a_resumed_learner_train_after_the_refill(running):
    """A run resumed where its replay state is gone (another machine, `results/in_progress.py
    --restore`): the learner has 5,000 updates, the service starts empty. It serves batches once it
    holds replay.learning_starts (500) transitions, not after 5,000 new ones."""
    cfg, svc, client = running("agent.n_members=5", "replay.samples_per_insert=1", "replay.error_buffer=100")
    t = client()
    it = BatchIterator(t, cfg, prefetch=3, start_updates=5000)
    _fill(t, cfg, 6)                                     # 600 transitions: past learning_starts only
    got = [it.next(timeout=10) for _ in range(50)]
    assert all(b is not None for b in got)
    assert svc.limiter.samples >= 5050 and svc.buffer.size == 600
    it.close()


@pytest.mark.slow
def test_a_shard_that_finished_first_lets_the_other_train_to_its_end(running):
    """The chaos run's deadlock over real Zenoh: shard 1's learner stops (it reached its count of
    the run first) behind shard 0, which stands at its sample bound.  Inserts, bounded by the
    slowest shard, stopped for good.  Now, once shard 1 has had no learner for the expiry (10 s),
    shard 0's count alone bounds inserts: the writer's rest is stored and shard 0 trains on."""
    cfg, svc, client = running("learner.shards=2", "replay.error_buffer=100")   # bounds [400, 600]
    shard1 = dataclasses.replace(cfg, learner=dataclasses.replace(cfg.learner, shard=1))
    t = client()
    w = ReplayWriter(t, cfg, actor_id=0)
    for j in range(6):
        w.add(numbered(j * 100, 100, cfg.agent.k))
    assert w.flush(20) and svc.limiter.inserts == 600              # stage 1 and the ratio's slack
    it0, it1 = BatchIterator(t, cfg, prefetch=4), BatchIterator(t, shard1, prefetch=4)
    got0 = 0
    while it0.next(timeout=2.0) is not None:
        got0 += 1
    assert got0 == 200 and svc.limiter.shard_samples[0] == 200      # 600 inserts - min_diff 400: at the bound
    for _ in range(50):
        assert it1.next(timeout=10) is not None
    t_done = time.monotonic()
    it1.close()                                                     # shard 1 is done, 150 behind
    seen = []

    def train_on() -> None:                                         # shard 0 trains on meanwhile
        while len(seen) < 300 and (b := it0.next(timeout=30.0)) is not None:
            seen.append(b)
    consumer = threading.Thread(target=train_on)
    consumer.start()
    for j in range(6, 9):
        w.add(numbered(j * 100, 100, cfg.agent.k))
    assert w.flush(60), f"inserts still held by the finished shard: {svc.limiter!r}"
    # held until shard 1 had been silent for the expiry (10 s after its last credit, made before
    # t_done): a lower bound, which a slower machine only lengthens
    assert time.monotonic() - t_done > 5
    consumer.join(60)
    assert svc.limiter.inserts == 900 and svc.limiter.live == [True, False]
    assert len(seen) == 300 and it0.last.inserts == 900            # shard 0 to its bound again (500), at 900
    assert it0.next(timeout=2.0) is None and svc.limiter.shard_samples[0] == 500
    it0.close()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_learner_frozen_past_the_expiry_is_served_again_without_losing_its_slots(running):
    """A learner process stopped (SIGSTOP: a VM pause, a debugger, a swapped-out host) for longer
    than the registry's expiry is dropped while it still holds announced, unread slots; when it
    wakes and credits again, its new link must go on where the old one's slots ended.  Before the
    fix it restarted at the learner's consumed count, wrote over the slots the learner was about
    to read, and from then on every batch was dropped as "not the one announced" (seen in a real
    run: a starved learner for 700k transitions after a 9-minute pause)."""
    from rpf.replay.service import LEARNER_EXPIRY_S
    cfg, svc, client = running("agent.n_members=5", "replay.samples_per_insert=0")
    _fill(client(), cfg, 12)
    args = [f"transport.replay_listen={cfg.transport.replay_listen[0]}",
            f"transport.learner_listen={cfg.transport.learner_listen[0]}",
            f"transport.namespace={cfg.transport.namespace}", f"run_dir={cfg.run_dir}", "agent.n_members=5"]
    err = open(os.path.join(cfg.run_dir, "frozen_learner.err"), "w+")        # a file: a flood of warnings
    proc = subprocess.Popen([sys.executable, os.path.join(os.path.dirname(__file__), "frozen_learner.py"), *args],
                            stdout=subprocess.PIPE, stderr=err, text=True)  # must not block the learner

    def reading(min_got: int, deadline_s: float) -> dict:
        end = time.monotonic() + deadline_s
        while time.monotonic() < end:
            line = proc.stdout.readline()
            if not line:
                err.seek(0)
                raise AssertionError(f"learner exited: {err.read()[-2000:]}")
            r = json.loads(line)
            if r["got"] >= min_got:
                return r
        raise AssertionError(f"the learner read fewer than {min_got} batches in {deadline_s} s")

    try:
        before = reading(100, 60)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(LEARNER_EXPIRY_S + 3)            # dropped by the registry meanwhile
        proc.send_signal(signal.SIGCONT)
        woke = reading(0, 10)
        after = reading(woke["got"] + 500, 120)             # served again
    finally:
        proc.kill()
        proc.wait(10)
        err.close()
    # the slots announced before the freeze are read as announced: nothing beyond those is dropped
    assert after["rejected"] - before["rejected"] <= 0, (before, woke, after)
