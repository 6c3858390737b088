"""Replay's CPU per transition at the paper's ratio (bench_replay.py section 5; `--cost-only`).

1. The service process as the system runs it: `--writers` writer processes insert as fast as
   they are let, one learner process takes every batch the rate limiter allows
   (replay.samples_per_insert = 1: one [K, B] batch per inserted transition), batches through
   the shared-memory slots, the write-ahead log on (fsync per ack group).  Figure: the service's
   CPU seconds (user + system, /proc) over the transitions it stored in the window.  Goal
   (issue 27): <= 0.15 ms per transition.
2. The per-batch work in process, the compiled kernels against their numpy reference (the code
   before them), interleaved rounds, same buffer: sampling the indices and gathering the batch
   into a slot, microseconds of CPU per batch and the ratio.
bench_replay.py runs it as its section 5 (with `--cost-only`, alone).
Usage: python bench/replay_cost.py [--writers 2] [--seconds 15] [--msg 100] [--prefetch 8]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import shutil
import signal
import tempfile
import time

import numpy as np
from replay_bench_kit import cpu_seconds, overrides, start_service, status, transitions, writer_main


def drain_main(ov: list[str], seconds: float, out) -> None:
    """A learner that takes every batch it is given for `seconds` (no update)."""
    from rpf.common.config import load_config
    from rpf.replay.client import BatchIterator
    from rpf.wire.transport import Transport
    cfg = load_config(None, ov)
    with Transport.for_role(cfg.transport, "learner") as t:
        t.wait_for_peers(1, 20)
        it = BatchIterator(t, cfg, shared_memory=True)
        end, n = time.perf_counter() + seconds, 0
        while time.perf_counter() < end:
            it.next(timeout=10)
            n += 1
        out.put((n, dict(it.via)))
        it.close()


def service_cost(n_writers: int, seconds: float, msg: int, prefetch: int) -> None:
    from rpf.wire.transport import free_tcp_port
    ctx = mp.get_context("spawn")
    run_dir = tempfile.mkdtemp(prefix="bench_replay_cost_")
    ov = overrides(free_tcp_port(), run_dir, prefetch)
    ov = [o for o in ov if not o.startswith("replay.samples_per_insert")] + ["replay.samples_per_insert=1"]
    svc, log = start_service(ov, run_dir)
    writers, learner = [], None
    try:
        status(ov)
        start, out, lout = ctx.Event(), ctx.Queue(), ctx.Queue()
        writers = [ctx.Process(target=writer_main, args=(ov, i, 10**7, msg, start, out)) for i in range(n_writers)]
        for p in writers:
            p.start()
        learner = ctx.Process(target=drain_main, args=(ov, seconds + 8.0, lout))
        learner.start()
        time.sleep(3.0)
        start.set()
        time.sleep(4.0)                                   # past learning_starts, limiter in step
        s0, c0, t0 = status(ov), cpu_seconds(svc.pid), time.perf_counter()
        time.sleep(seconds)
        s1, c1, t1 = status(ov), cpu_seconds(svc.pid), time.perf_counter()
        n, via = lout.get(timeout=60)
        stored, batches = s1["inserts"] - s0["inserts"], s1["batches_sent"] - s0["batches_sent"]
        cpu = c1 - c0
        print(f"5. replay at the paper's ratio (samples_per_insert 1, {n_writers} writers x {msg}-transition "
              f"messages, a learner taking every batch, {via}): {stored / (t1 - t0):,.0f} transitions/s, "
              f"{batches / max(stored, 1):.2f} batches per transition; service CPU {cpu / (t1 - t0):.0%} of a core"
              f" = {1e3 * cpu / max(stored, 1):.3f} ms per transition  [goal <= 0.15]")
    finally:
        for p in writers:
            p.kill()
        if learner is not None:
            learner.join(30)
        svc.send_signal(signal.SIGTERM)
        svc.wait(60)
        log.close()
        shutil.rmtree(run_dir, ignore_errors=True)


def kernel_vs_reference(fill: int = 200_000, rounds: int = 5, reps: int = 2000) -> None:
    from rpf.replay.batch_slots import BatchSlots
    from rpf.replay.buffer import ReplayBuffer
    buf = ReplayBuffer(fill, 10, 0.5, seed=1, with_prior=True)
    chunk = transitions(10_000, 0)
    for _ in range(fill // 10_000):
        buf.add(chunk)
    slots = BatchSlots.create(10, 32, 4, with_prior=True)
    idxs = [buf.sample_indices(32) for _ in range(256)]        # rows all over the buffer
    steps = {"sample indices": (lambda i: buf.sample_indices(32), lambda i: buf.sample_indices_reference(32)),
             "gather into a slot": (lambda i: buf.gather(idxs[i % 256], slots.views(i % 4)),
                                    lambda i: buf.gather_reference(idxs[i % 256], slots.views(i % 4)))}
    times: dict[tuple[str, int], list[float]] = {(s, v): [] for s in steps for v in (0, 1)}
    try:
        for _ in range(rounds):
            for name, fns in steps.items():
                for v, f in enumerate(fns):
                    f(0)
                    c = time.process_time()
                    for i in range(reps):
                        f(i)
                    times[(name, v)].append((time.process_time() - c) / reps * 1e6)
        print(f"5b. per-batch work in process, [10, 32] from a {fill:,}-transition buffer, median of {rounds} "
              f"interleaved rounds (us of CPU per batch):")
        for name in steps:
            k, r = np.median(times[(name, 0)]), np.median(times[(name, 1)])
            print(f"  {name}: compiled {k:.1f}, numpy reference {r:.1f} ({k / r:.2f}x)")
    finally:
        slots.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--writers", type=int, default=2, help="writer processes inserting at full speed")
    ap.add_argument("--seconds", type=float, default=15.0, help="the measured window of 1.")
    ap.add_argument("--msg", type=int, default=100, help="transitions per message (ActorConfig.send_every)")
    ap.add_argument("--prefetch", type=int, default=8, help="batches in flight (ReplayConfig.prefetch)")
    args = ap.parse_args(argv)
    service_cost(args.writers, args.seconds, args.msg, args.prefetch)
    kernel_vs_reference()


if __name__ == "__main__":
    main()
