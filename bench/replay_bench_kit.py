"""The pieces bench/bench_replay.py and bench/replay_cost.py share: not a bench (no main).

A replay service process started on loopback with bench overrides, writer processes that insert
random K=10 transitions (with prior outputs) as fast as they are let, the service's status, and
a process's CPU seconds.  Both benches import it as a sibling module (bench/ is sys.path[0] when
a bench runs as a script); neither bench imports the other.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np


def overrides(port: int, run_dir: str, prefetch: int, extra: tuple[str, ...] = ()) -> list[str]:
    """--set overrides of a bench's own service: its port and namespace, no rate limit, no snapshot."""
    from rpf.wire.transport import free_tcp_port
    return [f"transport.replay_listen=tcp/127.0.0.1:{port}", f"transport.namespace=bench{port}",
            f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
            f"run_dir={run_dir}", "replay.samples_per_insert=0", "replay.learning_starts=1000",
            "replay.snapshot_interval_s=0", "replay.writer_window=8", f"replay.prefetch={prefetch}", *extra]


def transitions(n: int, seed: int):
    """n random K=10 RPF transitions with their prior outputs."""
    from rpf.wire.batches import Transitions
    rng = np.random.default_rng(seed)
    return Transitions(obs=rng.uniform(-1, 1, (n, 128)).astype(np.float32), action=rng.integers(0, 10, n),
                       reward=rng.normal(size=n).astype(np.float32),
                       next_obs=rng.uniform(-1, 1, (n, 128)).astype(np.float32),
                       terminated=rng.random(n) < 0.01, weight_version=np.zeros(n, np.int64),
                       prior=rng.normal(size=(n, 10, 2, 10)).astype(np.float32))


def writer_main(ov: list[str], idx: int, n_msgs: int, msg: int, start, out) -> None:
    """A writer process: n_msgs messages of msg transitions once `start` is set; (t0, t1, blocked, resends) to `out`."""
    from rpf.common.config import load_config
    from rpf.replay.client import ReplayWriter
    from rpf.wire.transport import Transport
    cfg = load_config(None, ov)
    with Transport.for_role(cfg.transport, "actor") as t:
        t.wait_for_peers(1, 20)
        w = ReplayWriter(t, cfg, actor_id=idx)
        w.add(transitions(msg, idx))               # warm the path before the clock starts
        w.flush(20)
        batch = transitions(msg, idx + 100)
        start.wait()
        t0 = time.perf_counter()
        for _ in range(n_msgs):
            w.add(batch)
        w.flush(120)
        out.put((t0, time.perf_counter(), w.blocked_s, w.resends))


def cpu_seconds(pid: int) -> float:
    """user + system CPU seconds of a process so far (Linux /proc)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def status(ov: list[str]) -> dict:
    """The service's status, waiting up to ~10 s for its first answer."""
    from rpf.common.config import load_config
    from rpf.replay.client import replay_status
    from rpf.wire.transport import Transport
    cfg = load_config(None, ov)
    with Transport.for_role(cfg.transport, "client") as t:
        t.wait_for_peers(1, 20)
        for _ in range(100):
            st = replay_status(t, cfg, timeout=1.0)
            if st:
                return st
            time.sleep(0.1)
    raise RuntimeError("replay service does not answer")


def start_service(ov: list[str], run_dir: str):
    """`python -m rpf.replay.service` with the overrides `ov`, logging to run_dir/service.log: (process, log)."""
    log = open(os.path.join(run_dir, "service.log"), "a")
    return subprocess.Popen([sys.executable, "-m", "rpf.replay.service", "--no-restore",
                             *sum((["--set", o] for o in ov), [])], stdout=log, stderr=subprocess.STDOUT), log
