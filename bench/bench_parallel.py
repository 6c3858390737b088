"""Two training runs at once against one at a time, on this machine: is `rpf-reproduce --parallel 2`
worth it?

Why: a grid of runs (deploy/reproduce.py) can run them one after the other or two at a time.  Two
at a time pays if a single run leaves CPU unused (its learner is one serial stream of updates at the
paper's ratio, one update per transition), and costs if the two only share the same cores.  The
figure that decides it is the throughput of two at once in runs' worth: each run's rate beside the
other divided by its rate alone, summed (1.0 = no gain; 2.0 = each as fast as alone).

Each system is a real rpf-train (replay, learner, actors; no evaluator) at the paper's replay ratio,
measured over a steady-state window after 2,000 updates: first each alone, then all of them at
once over one common window, in the same bench run.  `--rounds 2` measures the alone rates again
after the together window (load on a shared machine drifts).

Usage: python bench/bench_parallel.py [--systems rpf,dqn] [--seconds 120] [--rounds 1]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from system_bench_kit import endpoints, read_status

from rpf.common.run_dir import RunDir


def start(system: str, tmp: Path, n_actors: int, learning_starts: int) -> tuple[subprocess.Popen, RunDir]:
    algo, *over = system.split("+")
    n = len(list(tmp.iterdir()))             # one number per run: its directory and its own namespace
    run_dir = RunDir(tmp / f"{n}-{system.replace('=', '_')}")
    run_dir.root.mkdir(parents=True)         # now, so that a run started next gets the next number
    args = [sys.executable, "-m", "rpf.deploy.launcher", "--no-eval", "--actors", str(n_actors),
            "--run-dir", str(run_dir.root), *endpoints(f"benchp{n}"),
            "--set", f"replay.learning_starts={learning_starts}", "--set", f"agent.algo={algo}",
            "--set", "learner.total_transitions=100000000", "--set", "learner.checkpoint_every=100000000"]
    for item in over:
        args += ["--set", item]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL), run_dir


def measure(runs: list[tuple[subprocess.Popen, RunDir]], seconds: float) -> list[float]:
    """Transitions/s of each run over one common window, once every run has done 2,000 updates."""
    try:
        while any(read_status(d).get("updates", 0) < 2000 for _, d in runs):
            for p, d in runs:
                if p.poll() is not None:
                    raise SystemExit(f"rpf-train exited with {p.returncode}; see {d.logs}")
            time.sleep(1)
        t0, s0 = time.monotonic(), [read_status(d)["transitions"] for _, d in runs]
        time.sleep(seconds)
        t1, s1 = time.monotonic(), [read_status(d)["transitions"] for _, d in runs]
    finally:
        for p, _ in runs:
            p.terminate()
        for p, _ in runs:
            p.wait(120)
    return [(b - a) / (t1 - t0) for a, b in zip(s0, s1)]


def main() -> None:
    p = argparse.ArgumentParser(prog="bench_parallel", description=__doc__.splitlines()[0])
    p.add_argument("--systems", default="rpf,dqn", help="the runs to put side by side: algo[+key=value...]")
    p.add_argument("--seconds", type=float, default=120, help="each steady-state window")
    p.add_argument("--rounds", type=int, default=1, help="2: the alone rates again after the together window")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--learning-starts", type=int, default=5000)
    a = p.parse_args()
    systems = a.systems.split(",")
    if len(systems) < 2 or a.rounds not in (1, 2):
        p.error("--systems needs at least two runs and --rounds is 1 or 2")
    print(f"cpus: {os.cpu_count()}; systems {systems}; windows of {a.seconds:.0f} s; {a.actors} actors each, "
          f"no evaluator, the paper's replay ratio", flush=True)
    alone: dict[str, list[float]] = {s: [] for s in systems}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)

        def each_alone() -> None:
            for s in systems:
                rate = measure([start(s, tmp, a.actors, a.learning_starts)], a.seconds)[0]
                alone[s].append(rate)
                print(f"alone: {s} {rate:,.0f} transitions/s", flush=True)

        each_alone()
        together = measure([start(s, tmp, a.actors, a.learning_starts) for s in systems], a.seconds)
        if a.rounds == 2:
            each_alone()
    shares = []
    for s, rate in zip(systems, together):
        ref = sum(alone[s]) / len(alone[s])
        shares.append(rate / ref)
        spread = "" if len(alone[s]) == 1 else f" (alone {alone[s][0]:,.0f} then {alone[s][1]:,.0f})"
        print(f"together: {s} {rate:,.0f} transitions/s = {rate / ref:.2f}x its rate alone{spread}")
    print(f"{len(systems)} at a time against one after the other: {sum(shares):.2f}x the throughput "
          f"(sum of each run's share of its rate alone; 1.00 = no gain)")


if __name__ == "__main__":
    main()
