"""What splitting the K=10 update's members across two learner processes could give on this
machine, measured before building it (issue 11's untried direction).

The members are independent (own batches, weights, optimiser state), so two processes of K=5
each could update in parallel, one per core.  Measured here, side by side in one run, with
real updates (prior outputs from the batch, target pass computed in the update):

  1. one process, K=10                      -> K=10 updates/s
  2. two processes at once, K=5 each        -> K=10 updates/s = the slower process's update rate
  3. and 4.: the same two with a background load on the machine that stands for the rest of a
     run (actors, replay, evaluator: --load of a core, a busy/sleep loop in its own process).

Each process is spawned, runs init_learner_process (1 torch thread), warms up, then all start
together at a barrier and count updates for --seconds.  Rounds alternate 1 and 2 so that
drift in the host's speed hits both.  The closing line sets the split against what bounds a
whole run: the CPU per transition that bench_system.py prints (--cpu-ms, and --rest-ms for the
roles other than the learner and its helper), over 2 cores.

    python bench/bench_member_split.py [--seconds 6] [--rounds 3] [--load 0.6] [--cpu-ms 2.55] [--rest-ms 0.89]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np


def _updater(k: int, seconds: float, ready, results, name: str) -> None:
    from learner_bench_kit import make_batches, with_prior

    from rpf.common.config import AgentConfig
    from rpf.learner.agent import EnsembleAgent
    from rpf.learner.process import init_learner_process
    cfg = AgentConfig(torch_threads=1, n_members=k)
    init_learner_process(cfg)
    agent = EnsembleAgent(cfg)
    rng = np.random.default_rng(int(name[1:]))
    batches = with_prior(agent, make_batches(rng, k, 32, 4))
    for i in range(30):
        agent.update(batches[i % len(batches)])
    ready.wait()                     # every updater warm: all start together
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:          # EnsembleAgent.update runs under no_grad itself
        agent.update(batches[n % len(batches)])
        n += 1
    results[name] = n / (time.perf_counter() - t0)


def _load(duty: float, stop) -> None:
    """A process busy for `duty` of each 10 ms, asleep for the rest."""
    while not stop.is_set():
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 0.01 * duty:
            pass
        time.sleep(0.01 * (1 - duty))


def measure(ks: list[int], seconds: float, load: float) -> float:
    """K=10 updates/s of processes with `ks` members each (summing to 10), running at once,
    with a background process busy `load` of a core (0: none)."""
    if sum(ks) != 10:
        raise ValueError(f"members {ks} do not make a K=10 ensemble")
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        results, ready, stop = manager.dict(), ctx.Barrier(len(ks) + 1), ctx.Event()
        procs = [ctx.Process(target=_updater, args=(k, seconds, ready, results, f"p{i}")) for i, k in enumerate(ks)]
        if load > 0:
            procs.append(ctx.Process(target=_load, args=(load, stop), daemon=True))
        for p in procs:
            p.start()
        ready.wait(timeout=120)               # spawn, imports, kernels loaded, warm-up updates
        for p in procs[:len(ks)]:
            p.join()
        stop.set()
        for p in procs[len(ks):]:
            p.join(5)
        if len(results) != len(ks):
            raise RuntimeError(f"an updater failed: results {dict(results)}")
        # Together the processes make one K=10 update when each has made one of its own:
        # the slowest process sets the K=10 rate.
        return min(results[f"p{i}"] for i in range(len(ks)))


def main(argv: list[str] | None = None) -> int:
    import os
    import sys
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))   # learner_bench_kit; spawn passes sys.path on
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=6.0)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--load", type=float, default=0.6, help="background load, share of a core")
    p.add_argument("--cpu-ms", type=float, default=2.55, help="CPU ms per transition of a whole run (bench_system)")
    p.add_argument("--rest-ms", type=float, default=0.89,
                   help="CPU ms per transition of a run's roles other than the learner and its helper (bench_system)")
    args = p.parse_args(argv)
    print(f"cpus: {os.cpu_count()}")
    systems = {"1 process, K=10": ([10], 0.0), "2 processes, K=5 each": ([5, 5], 0.0),
               f"1 process, K=10, load {args.load:.0%}": ([10], args.load),
               f"2 processes, K=5 each, load {args.load:.0%}": ([5, 5], args.load)}
    rates: dict[str, list[float]] = {name: [] for name in systems}
    for r in range(args.rounds):
        for name, (ks, load) in systems.items():
            rates[name].append(measure(ks, args.seconds, load))
            print(f"  round {r + 1}: {name}: {rates[name][-1]:,.0f} K=10 updates/s", flush=True)
    med = {name: float(np.median(v)) for name, v in rates.items()}
    print("\n| system | K=10 updates/s (median) |\n| --- | --- |")
    for name, v in med.items():
        print(f"| {name} | {v:,.0f} |")
    names = list(med)
    print(f"\nsplit / one process: {med[names[1]] / med[names[0]]:.2f}x alone, "
          f"{med[names[3]] / med[names[2]]:.2f}x with the {args.load:.0%} load")
    print(f"a whole run needs {args.cpu_ms:.2f} ms of CPU per transition (bench_system), so 2 cores carry at most "
          f"{2000 / args.cpu_ms:,.0f} transitions/s as it is (the goal: 1,000/s, i.e. <= 2.00 ms)")
    split_cpu = 2000 / med[names[1]]          # both cores busy for the split's K=10 updates, ms per update
    one_cpu = 1000 / med[names[0]]
    ceiling = 2000 / (args.rest_ms + split_cpu)
    verdict = "reachable" if ceiling >= 1000 else "NOT reachable"
    print(f"the update's CPU: {one_cpu:.2f} ms in one process, {split_cpu:.2f} ms split (each K=5 process pays the "
          f"fixed per-update cost); with the rest of a run at {args.rest_ms:.2f} ms per transition (actors, replay: "
          f"bench_system), a split run would need {args.rest_ms + split_cpu:.2f} ms per transition: at most "
          f"{ceiling:,.0f} transitions/s on 2 cores [the goal 1,000/s: {verdict}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
