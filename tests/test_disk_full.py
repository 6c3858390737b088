"""A full run directory (a small tmpfs this test mounts, as root) and a read-only one: the
learner's checkpoints and the replay service's snapshots and log fail with an error naming
the path, the last good files stay readable, nothing torn is left that a restart would load;
the learner trains on, replay serves on without snapshots and stops (exit 1) when its log
cannot be written, never acknowledging what is not in it."""
from __future__ import annotations

import errno
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from replay_helpers import numbered
from rpf.common.config import load_config
from rpf.common.shutdown import ShutdownFlag
from rpf.learner.agent import EnsembleAgent
from rpf.learner.checkpoint import load_checkpoint
from rpf.learner.learner_worker import LearnerWorker
from rpf.replay.client import ReplayWriter
from rpf.replay.service import ReplayService
from rpf.wire.transport import Transport, free_tcp_port

pytestmark = pytest.mark.slow      # real processes (make test-fast leaves them out)


@pytest.fixture
def small_fs(tmp_path):
    """A 32 MB tmpfs of our own; `fill()` takes all its free space, `free()` gives it back."""
    mnt = tmp_path / "fs"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {r.stderr.strip()}")
    filler = mnt / "filler"

    class FS:
        root = mnt

        @staticmethod
        def fill() -> None:
            fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
            try:
                for size in (1 << 20, 1 << 12, 1):           # down to the last byte
                    try:
                        while True:
                            os.write(fd, b"\0" * size)
                    except OSError as e:
                        assert e.errno == errno.ENOSPC
            finally:
                os.close(fd)

        @staticmethod
        def free() -> None:
            filler.unlink(missing_ok=True)
    yield FS
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def _cfg(run_dir, *extra):
    port = free_tcp_port()
    return load_config(None, [f"run_dir={run_dir}", f"transport.replay_listen=tcp/127.0.0.1:{port}",
                              f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
                              f"transport.namespace=d{port}", "agent.n_members=3", "replay.capacity=4000",
                              "replay.learning_starts=100", "replay.prefault=false", "replay.writer_resend_s=1.0",
                              *extra])


def test_learner_checkpoint_on_a_full_disk_keeps_the_last_good_one_and_trains_on(small_fs):
    cfg = _cfg(small_fs.root / "run")
    w = LearnerWorker(cfg, ShutdownFlag(install=False), resume=False)
    try:
        w.c.transitions, w.c.updates = 1000, 900
        good = w.checkpoint()
        assert good is not None and good.is_file()
        small_fs.fill()
        w.c.transitions, w.c.updates = 2000, 1900
        assert w.checkpoint() is None and w.c.checkpoint_failures == 1
        assert w.c.last_checkpoint == 1000 and w.unsaved()          # the failed one does not count
        assert sorted(p.name for p in w.run_dir.checkpoints.iterdir()) == [good.name]   # no torn file
        assert load_checkpoint(good, EnsembleAgent(cfg.agent), restore_rng=False)["updates"] == 900
        w._write_status()                                            # status on a full disk: logged, no crash
        small_fs.free()
        assert w.checkpoint() is not None and w.c.checkpoints == 2  # the next interval succeeds
        small_fs.fill()
        w.c.updates += 10
    finally:
        w.close()
    assert w.final_checkpoint_failed                                # main() then exits 1


def test_replay_on_a_full_disk_serves_without_snapshots_then_stops_unacknowledged(small_fs):
    cfg = _cfg(small_fs.root / "run")
    svc = ReplayService(cfg, restore=False)
    server, client = Transport.for_role(cfg.transport, "replay"), Transport.for_role(cfg.transport, "actor")
    try:
        svc.start(server)
        assert client.wait_for_peers(1, 10)
        writer = ReplayWriter(client, cfg, actor_id=1)
        for j in range(4):
            writer.add(numbered(j * 100, 100, 3))
        assert writer.flush(20)
        assert svc.snapshot() > 0
        good = svc.snapshot_path.read_bytes()
        writer.add(numbered(400, 100, 3))
        assert writer.flush(20)                                      # in the log, not in a snapshot
        small_fs.fill()
        assert svc.snapshot() == 0 and svc.counters.snapshot_failures == 1
        assert svc.snapshot_path.read_bytes() == good                # untouched
        assert [p.name for p in svc.snapshot_path.parent.iterdir() if p.name.startswith(".")] == []
        writer.add(numbered(500, 100, 3))                            # its log record cannot be written
        assert not writer.flush(3)                                   # so it is never acknowledged
        deadline = time.monotonic() + 10
        while svc.failed is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert svc.failed is not None and str(svc.wal_dir) in svc.failed
    finally:
        svc.stop(snapshot=True)
        server.close()
    small_fs.free()
    back = ReplayService(cfg, restore=True)                          # what a restart sees
    assert back.buffer.size == 500                                   # every acknowledged one, once
    assert np.array_equal(np.sort(back.buffer.reward[:500]), np.arange(500, dtype=np.float32))
    server = Transport.for_role(cfg.transport, "replay")
    try:
        back.start(server)
        assert writer.flush(30)                                      # the unacknowledged one, resent
        assert back.buffer.size == 600
    finally:
        back.stop(snapshot=False)
        writer.close()
        server.close()
        client.close()


def test_a_read_only_run_directory_is_refused_by_name(tmp_path):
    """A run directory remounted read-only (a bind mount of our own): replay cannot start its log
    and says where; the learner's checkpoint fails by name and leaves nothing behind."""
    run = tmp_path / "run"
    (run / "replay").mkdir(parents=True)
    (run / "checkpoints").mkdir()
    (run / "status").mkdir()
    ro = tmp_path / "ro"
    ro.mkdir()
    r = subprocess.run(["mount", "--bind", str(run), str(ro)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot bind-mount here (needs root): {r.stderr.strip()}")
    try:
        subprocess.run(["mount", "-o", "remount,bind,ro", str(ro)], check=True)
        assert not os.access(ro / "replay", os.W_OK) or os.geteuid() == 0
        with pytest.raises(OSError):
            (ro / "probe").write_text("x")                           # really read-only, even for root
        port = free_tcp_port()
        argv = [sys.executable, "-m", "rpf.replay.service", "--set", f"run_dir={ro}",
                "--set", f"transport.replay_listen=tcp/127.0.0.1:{port}", "--set", f"transport.namespace=ro{port}",
                "--set", "replay.capacity=1000", "--set", "replay.learning_starts=10", "--set", "replay.prefault=false"]
        for module in ("rpf.replay.service", "rpf.learner.learner_worker"):
            argv[2] = module
            out = subprocess.run(argv, capture_output=True, text=True, timeout=120)
            assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
            assert "read-only" in out.stderr.lower() and str(ro) in out.stderr, out.stderr
        assert sorted(p.name for p in run.rglob("*")) == ["checkpoints", "replay", "status"]   # nothing written
    finally:
        subprocess.run(["umount", "-l", str(ro)], check=False)
