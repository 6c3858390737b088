"""The replay service's write-ahead log (replay/wal.py): records round-trip, a torn tail is
cut, older damage refuses; a service abandoned without a stop (as by a crash) is recovered
exactly, with and without a snapshot in between; and a real SIGKILLed rpf-replay loses
nothing it acknowledged."""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from replay_helpers import numbered
from rpf.common.config import load_config
from rpf.common.shutdown import ShutdownFlag
from rpf.replay.client import ReplayWriter, replay_status
from rpf.replay.service import HEARTBEAT_S, ReplayService
from rpf.replay.wal import WALError, WriteAheadLog, read_records, segments
from rpf.wire.messages import ControlMsg, TransitionsMsg, encode
from rpf.wire.transport import Transport, free_tcp_port


def test_records_round_trip_a_torn_tail_is_cut_and_older_damage_refused(tmp_path):
    wal = WriteAheadLog(tmp_path, fsync=True)
    payloads = [bytes([i]) * (100 + i) for i in range(5)]
    for p in payloads[:3]:
        wal.append(p)
    first = wal.rotate()
    for p in payloads[3:]:
        wal.append(p)
    wal.close()
    assert list(read_records(tmp_path)) == payloads and list(read_records(tmp_path, first)) == payloads[3:]
    newest = segments(tmp_path)[-1][1]
    size = newest.stat().st_size
    with open(newest, "r+b") as f:                       # a crash in the middle of the last write
        f.truncate(size - 7)
    assert list(read_records(tmp_path)) == payloads[:4]
    assert newest.stat().st_size < size - 7              # cut back to the last whole record
    older = segments(tmp_path)[0][1]
    data = bytearray(older.read_bytes())
    data[20] ^= 0xFF                                     # a bit flip in an older segment
    older.write_bytes(bytes(data))
    with pytest.raises(WALError, match="older segment"):
        list(read_records(tmp_path))
    WriteAheadLog(tmp_path).drop_before(first)
    assert [n for n, _ in segments(tmp_path)][0] == first


def _cfg(tmp_path, *extra):
    return load_config(None, [f"run_dir={tmp_path}", "replay.capacity=5000", "replay.learning_starts=100",
                              "replay.prefault=false", "agent.n_members=3", *extra])


def _store(svc: ReplayService, first_seq: int, n_messages: int) -> None:
    for j in range(first_seq, first_seq + n_messages):
        svc.handle_insert(encode(TransitionsMsg(0, j, numbered(j * 50, 50, 3), 42)))
        assert svc.process_one(1.0)


@pytest.mark.parametrize("snapshot_between", [False, True])
def test_an_abandoned_service_is_recovered_exactly_from_snapshot_and_log(tmp_path, snapshot_between):
    crashed = ReplayService(_cfg(tmp_path), restore=False)
    _store(crashed, 1, 3)
    if snapshot_between:
        crashed.snapshot()
    _store(crashed, 4, 4)                                # acknowledged (logged and synced), never snapshotted
    back = ReplayService(_cfg(tmp_path), restore=True)   # crashed.stop() never ran
    n = crashed.buffer.size
    assert back.buffer.size == n == 350 and back.buffer.inserts == crashed.buffer.inserts
    for col in ("obs", "reward", "mask", "prior", "action", "source"):
        assert np.array_equal(getattr(back.buffer, col)[:n], getattr(crashed.buffer, col)[:n]), col
    assert (back.buffer.source[:n, 0] == 42).all()                # every row knows its writer, message, row
    assert back.buffer.source[49, 1] == (1 << 16) | 49 and back.buffer.source[50, 1] == 2 << 16
    assert back._writers[42].stored == 7 and back.limiter.state() == crashed.limiter.state()   # noqa: SLF001
    back.handle_insert(encode(TransitionsMsg(0, 7, numbered(7 * 50, 50, 3), 42)))   # a resend: a duplicate
    back.handle_insert(encode(TransitionsMsg(0, 8, numbered(8 * 50, 50, 3), 42)))
    assert back.process_one(1.0) and not back.process_one(0.05)
    assert back.buffer.size == 400 and back.counters.duplicates == 1
    assert np.array_equal(np.sort(back.buffer.reward[:400]), np.arange(50, 450, dtype=np.float32))   # once each
    had_snapshot = back.snapshot_path.exists()
    fresh = ReplayService(_cfg(tmp_path), restore=False)     # --no-restore: the old log is dropped
    assert fresh.buffer.size == 0 and list(read_records(fresh.wal_dir)) == []
    assert not fresh.snapshot_path.exists()                  # set aside, not left to mix with the new log
    assert fresh.snapshot_path.with_name("snapshot.bin.discarded").exists() == had_snapshot
    _store(fresh, 1, 2)                                      # a new writer session, then a crash
    again = ReplayService(_cfg(tmp_path), restore=True)
    assert again.buffer.size == 100                          # only the new buffer's data


@pytest.mark.slow
@pytest.mark.parametrize("wal", [True, False])
def test_a_learner_snapshot_request_writes_one_only_without_the_log(tmp_path, wal):
    """With the write-ahead log every acknowledged insert is durable already, so the learner's
    per-checkpoint request is not honoured (the interval and the stop still snapshot); without
    the log it is what bounds a crash's loss, so it is."""
    svc = ReplayService(_cfg(tmp_path, f"replay.wal={str(wal).lower()}", "replay.snapshot_interval_s=0"),
                        restore=False)
    _store(svc, 1, 2)
    shutdown = ShutdownFlag(install=False)
    main = threading.Thread(target=svc.run, args=(shutdown,))
    main.start()
    try:
        svc.handle_control(encode(ControlMsg("snapshot", "learner", {"transitions": 100})))
        deadline = time.monotonic() + 3 * HEARTBEAT_S + 2
        while time.monotonic() < deadline and svc.counters.snapshots == 0:
            time.sleep(0.05)
    finally:
        shutdown.set()
        main.join(10)
    assert svc.counters.snapshots == (0 if wal else 1) and svc.snapshot_path.exists() == (not wal)
    svc.stop(snapshot=True)                               # the stop's snapshot is written either way
    assert svc.snapshot_path.exists() and svc.counters.snapshots == (1 if wal else 2)


@pytest.mark.slow
def test_sigkilled_replay_process_loses_no_acknowledged_transition(tmp_path):
    port = free_tcp_port()
    args = [f"transport.replay_listen=tcp/127.0.0.1:{port}",
            f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}", f"transport.namespace=w{port}",
            f"run_dir={tmp_path}", "replay.capacity=20000", "replay.learning_starts=500",
            "replay.writer_resend_s=1.0", "replay.snapshot_interval_s=0"]
    cfg = load_config(None, args)
    argv = [sys.executable, "-m", "rpf.replay.service"] + [x for a in args for x in ("--set", a)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    client = Transport.for_role(cfg.transport, "client")
    try:
        w = ReplayWriter(client, cfg, actor_id=1)
        for j in range(6):
            w.add(numbered(j * 100, 100))
        assert w.flush(30)                                # all 600 acknowledged
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        w.add(numbered(600, 100))                         # sent while it is down
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        assert w.flush(40)                                # resent to the new instance
        st = replay_status(client, cfg)
        assert st["size"] == 700 and st["restored_inserts"] == 0 and st["inserts"] == 700, st
    finally:
        proc.kill()
        proc.wait(10)
        client.close()


def test_a_snapshot_waiting_on_a_held_message_gives_up_at_once_on_stop(tmp_path):
    """The learner gone, a message held by the rate limiter: a periodic snapshot waits for it (up
    to 60 s) but gives up as soon as the service is told to stop, so the stop's own snapshot comes
    before the supervisor's SIGKILL (seen at the end of the 5M run: replay killed after 60 s)."""
    svc = ReplayService(_cfg(tmp_path), restore=False)
    _store(svc, 1, 2)
    held = threading.Event()
    release = threading.Event()

    def store_in_progress():
        with svc._message_lock:                          # as the inserter while the limiter holds it
            held.set()
            release.wait(30)
    th = threading.Thread(target=store_in_progress)
    th.start()
    held.wait(5)
    stop_at = time.monotonic() + 0.5
    t0 = time.monotonic()
    assert svc.snapshot(wait_s=60, abandon=lambda: time.monotonic() > stop_at) == 0
    assert time.monotonic() - t0 < 5 and not svc.snapshot_path.exists()
    release.set()
    th.join()
    assert svc.snapshot(wait_s=5) > 0                    # once the message is whole
