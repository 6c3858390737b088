"""Replay service throughput over loopback Zenoh, every party in its own process.

1. ingest: writer processes (spawn) -> `python -m rpf.replay.service`, no rate limit,
   messages of --msg transitions (K=10 RPF, with their prior outputs); transitions/s from the
   first add to the last ack, without the write-ahead log, with it (no fsync) and with it and
   fsync per ack group (the default), each against its own service process, in rounds.
2. delivery: a learner process (spawn) pulls [K, 32] batches through BatchIterator as fast
   as it can: batches/s and MB/s, over Zenoh and over the shared-memory slots, same run.
   (On one host "Zenoh" is itself shared memory: Zenoh 1.10's default transport_optimization
   copies every put over 3 KB into its own SHM pool; bench_shm.py shows it.)
3. the same learner with a simulated update (a busy wait of --update-ms per batch): the
   share of its time spent waiting for batches.
4. bench_shm.py, run as its own process: the bespoke slots against Zenoh's SHM
   (zenoh.shm.ShmProvider) and plain TCP, interleaved rounds, one table (--shm-only: just this;
   --shm-rounds 0: skip it).
5. replay_cost.py, run as its own process: the service's CPU per transition at the paper's ratio
   (goal <= 0.15 ms), and the per-batch kernels against their numpy reference (--cost-only: just
   this).
The pieces this bench shares with replay_cost.py are in replay_bench_kit.py (not a bench).
Targets (brief): >= 200,000 transitions/s; >= 2,000 batches/s; wait <= 5% of a 2.5 ms update.
Usage: python bench/bench_replay.py [--writers 2] [--transitions 300000] [--seconds 5] [--shm-only]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from replay_bench_kit import cpu_seconds, overrides, start_service, status, writer_main

HERE = Path(__file__).resolve().parent


WAL_VARIANTS = {"no write-ahead log": ("replay.wal=false",), "log, no fsync": ("replay.wal_fsync=false",),
                "log + fsync per ack group (default)": ()}


def learner_main(ov: list[str], seconds: float, update_ms: float, shm: bool, out) -> None:
    from rpf.common.config import load_config
    from rpf.replay.client import BatchIterator
    from rpf.wire.transport import Transport
    cfg = load_config(None, ov)
    with Transport.for_role(cfg.transport, "learner") as t:
        t.wait_for_peers(1, 20)
        it = BatchIterator(t, cfg, shared_memory=shm)
        for _ in range(50):                       # warm-up
            it.next(timeout=20)
        import torch
        torch.set_num_threads(cfg.agent.torch_threads)
        x = torch.randn(256, 256)

        def torch_update(seconds: float) -> None:    # releases the GIL in each op, like a real update
            end = time.perf_counter() + seconds
            while time.perf_counter() < end:
                torch.mm(x, x)

        def python_update(seconds: float) -> None:   # holds the GIL throughout: the worst case
            end = time.perf_counter() + seconds
            while time.perf_counter() < end:
                pass
        phases = (("free", None), ("torch", torch_update), ("python", python_update))
        for phase, update in phases:
            w0, n0, t0, c0 = it.wait_s_total, it.consumed, time.perf_counter(), sum(os.times()[:2])
            it._waits.clear()
            nbytes = 0
            while time.perf_counter() - t0 < seconds:
                b = it.next(timeout=10)
                nbytes += b.obs.nbytes + b.next_obs.nbytes + b.action.nbytes * 4 + b.index.nbytes
                if update:
                    update(update_ms / 1e3)
            wall = time.perf_counter() - t0
            out.put((phase, it.consumed - n0, wall, it.wait_s_total - w0, nbytes,
                     it.wait_stats()["wait_p99_s"], sum(os.times()[:2]) - c0, dict(it.via)))
        it.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--writers", type=int, default=2)
    ap.add_argument("--transitions", type=int, default=300_000, help="per ingest run, all writers")
    ap.add_argument("--msg", type=int, default=100, help="transitions per message (ActorConfig.send_every)")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--update-ms", type=float, default=2.5)
    ap.add_argument("--prefetch", type=int, default=8, help="batches in flight (ReplayConfig.prefetch)")
    ap.add_argument("--shm-only", action="store_true", help="run only the shared-memory comparison (4.)")
    ap.add_argument("--cost-only", action="store_true", help="run only the CPU per transition (5.)")
    ap.add_argument("--shm-rounds", type=int, default=5, help="interleaved rounds of 4. (0: skip it)")
    ap.add_argument("--shm-seconds", type=float, default=3.0, help="per variant and round in 4.")
    ap.add_argument("--shm-fill", type=int, default=500_000, help="transitions in the buffer in 4.")
    args = ap.parse_args()
    cost = ["--writers", str(args.writers), "--seconds", str(args.seconds * 3), "--msg", str(args.msg),
            "--prefetch", str(args.prefetch)]
    if args.cost_only:
        return run_bench("replay_cost.py", cost)
    if not args.shm_only:
        replay_bench(args)
    if args.shm_rounds > 0:
        run_bench("bench_shm.py", ["--rounds", str(args.shm_rounds), "--seconds", str(args.shm_seconds),
                                   "--prefetch", str(args.prefetch), "--fill", str(args.shm_fill)])
    if not args.shm_only:
        run_bench("replay_cost.py", cost)


def run_bench(script: str, argv: list[str]) -> None:
    """Another bench of bench/ as its own process (benches do not import each other), its output here."""
    sys.stdout.flush()
    code = subprocess.run([sys.executable, str(HERE / script), *argv]).returncode
    if code != 0:
        raise SystemExit(f"{script} exited with {code}")


def ingest(ov: list[str], n_writers: int, total: int, msg: int, ctx) -> tuple[float, str]:
    """transitions/s of n_writers writer processes into the service of `ov`, and a summary."""
    n_msgs = total // (n_writers * msg)
    start, out = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=writer_main, args=(ov, i, n_msgs, msg, start, out)) for i in range(n_writers)]
    for p in procs:
        p.start()
    time.sleep(3.0)                    # writers connected and warmed up
    before = status(ov)["inserts"]
    start.set()
    res = [out.get(timeout=180) for _ in procs]
    for p in procs:
        p.join(30)
    n = status(ov)["inserts"] - before
    wall = max(r[1] for r in res) - min(r[0] for r in res)
    return n / wall, (f"{n_writers} writer process(es) x {n_msgs} msgs x {msg} transitions: {n / wall:,.0f} "
                      f"transitions/s ({n} stored in {wall:.2f} s; writer blocked {sum(r[2] for r in res):.2f} s, "
                      f"resends {sum(r[3] for r in res)})")


def wal_cost(args: argparse.Namespace, ctx, rounds: int = 2) -> None:
    """Ingest without and with the write-ahead log, a service process per variant, in rounds."""
    from rpf.wire.transport import free_tcp_port
    rates: dict[str, list[float]] = {v: [] for v in WAL_VARIANTS}
    for _ in range(rounds):
        for name, extra in WAL_VARIANTS.items():
            run_dir = tempfile.mkdtemp(prefix="bench_wal_")
            ov = overrides(free_tcp_port(), run_dir, args.prefetch, extra)
            svc, log = start_service(ov, run_dir)
            try:
                status(ov)
                rate, _ = ingest(ov, args.writers, args.transitions // 2, args.msg, ctx)
                rates[name].append(rate)
            finally:
                svc.send_signal(signal.SIGTERM)
                svc.wait(60)
                log.close()
                shutil.rmtree(run_dir, ignore_errors=True)
    base = float(np.median(rates["no write-ahead log"]))
    print(f"write-ahead log cost, ingest with {args.writers} writers (median of {rounds} rounds):")
    for name, r in rates.items():
        print(f"  {name}: {np.median(r):,.0f} transitions/s ({np.median(r) / base:.2f}x)")


def replay_bench(args: argparse.Namespace) -> None:
    """Sections 1-3 against `python -m rpf.replay.service` processes."""
    from rpf.replay.buffer import ReplayBuffer
    from rpf.wire.transport import free_tcp_port
    ctx = mp.get_context("spawn")
    print(f"cpus: {os.cpu_count()}  bytes/transition in replay (K=10, with prior outputs): "
          f"{ReplayBuffer(1, 10, with_prior=True).bytes_per_transition}")
    wal_cost(args, ctx)
    port = free_tcp_port()
    run_dir = tempfile.mkdtemp(prefix="bench_replay_")
    ov = overrides(port, run_dir, args.prefetch)
    svc, log = start_service(ov, run_dir)
    try:
        status(ov)
        for n_writers in sorted({1, args.writers}):
            _, summary = ingest(ov, n_writers, args.transitions, args.msg, ctx)
            print(f"ingest (default service): {summary}  [target 200,000]")
        rates = {}
        for shm in (False, True):
            path = "shared memory" if shm else "Zenoh"
            out = ctx.Queue()
            lp = ctx.Process(target=learner_main, args=(ov, args.seconds, args.update_ms, shm, out))
            lp.start()
            for _ in range(3):
                c0 = cpu_seconds(svc.pid)
                phase, n, wall, waited, nbytes, p99, lcpu, via = out.get(timeout=120)
                cpu = (f"CPU: service {(cpu_seconds(svc.pid) - c0) / wall:.0%}, learner "
                       f"{lcpu / wall:.0%} of a core")
                if phase == "free":
                    rates[shm] = n / wall
                    print(f"delivery via {path}: {n / wall:,.0f} [10,32] batches/s to a learner process "
                          f"({nbytes / wall / 1e6:,.0f} MB/s of arrays; learner waited {waited / wall:.0%}; "
                          f"{cpu}; batches by path {via})  [target 2,000]")
                else:
                    what = {"torch": "torch ops, GIL released", "python": "pure-Python busy wait, GIL held"}[phase]
                    print(f"  learner via {path}, {args.update_ms} ms simulated update ({what}): "
                          f"{n / wall:,.0f} updates/s, wait share {waited / wall:.2%}, mean wait "
                          f"{waited / n * 1e6:.0f} us, p99 wait {p99 * 1e3:.2f} ms; {cpu}  [target <= 5%]")
            lp.join(30)
        print(f"delivery ratio shared memory / Zenoh: {rates[True] / rates[False]:.2f}x")
        st = status(ov)
        print(f"service: size {st['size']}, inserts {st['inserts']}, batches sent {st['batches_sent']}, "
              f"rejected {st['rejected']}")
    finally:
        svc.send_signal(signal.SIGTERM)
        code = svc.wait(60)
        log.close()
        print(f"service exit code {code}")
        shutil.rmtree(run_dir, ignore_errors=True)


if __name__ == "__main__":
    main()
