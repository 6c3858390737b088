"""The learner process's CPU per update against its members m = 1, 2, 5, 10, fitted as a + b*m:
`a` is the fixed part of an update (the loop, batch handling, credits, slots, the helper's
hand-over, per-call dispatch), `b` what each member adds.  With --before DIR, the same for the
code in DIR (a git worktree of an earlier commit, with its own .venv) in the same run: before
and after side by side, rounds interleaved so drifting load hits both alike.

    python bench/bench_learner_loop.py [--before DIR] [--rounds 2] [--seconds 10] [--members 1,2,5,10]
    python bench/bench_learner_loop.py --set learner.update_every=2     # overrides for every learner

Per tree, m and round, all real processes of that tree on loopback: an rpf-replay (agent.k = m,
no rate limit, no write-ahead log), a writer that inserts 20,000 random transitions with their
prior outputs, and an rpf-learner (agent.k = m, RPF, the run's defaults otherwise: target helper,
metrics, status) updating as fast as replay serves it.  After 1,500 updates of warm-up, over
--seconds: the learner's CPU per update (its process and its target helper, /proc), the wall
time inside the update (status update_s), updates/s.  Bounded: ~30 s per (tree, m, round).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from replay_bench_kit import cpu_seconds
from system_bench_kit import read_status

from rpf.common.run_dir import RunDir

HERE = Path(__file__).resolve().parent
FILL = 20_000

WRITER = """
import sys, numpy as np
from rpf.common.config import load_config
from rpf.replay.client import ReplayWriter
from rpf.wire.batches import Transitions
from rpf.wire.transport import Transport
cfg = load_config(sys.argv[1], [])
k, n = cfg.agent.k, int(sys.argv[2])
rng = np.random.default_rng(0)
with Transport.for_role(cfg.transport, "actor") as t:
    t.wait_for_peers(1, 30)
    w = ReplayWriter(t, cfg, actor_id=0)
    for _ in range(n // 500):
        w.add(Transitions(obs=rng.uniform(-1, 1, (500, 128)).astype(np.float32), action=rng.integers(0, 10, 500),
                          reward=rng.normal(size=500).astype(np.float32),
                          next_obs=rng.uniform(-1, 1, (500, 128)).astype(np.float32),
                          terminated=rng.random(500) < 0.01, weight_version=np.zeros(500, np.int64),
                          prior=rng.normal(size=(500, k, 2, 10)).astype(np.float32)))
    w.flush(120)
"""


def children(pid: int) -> list[int]:
    try:
        return [int(c) for c in open(f"/proc/{pid}/task/{pid}/children").read().split()]
    except OSError:
        return []


def status(run_dir: Path) -> dict:
    return read_status(RunDir(run_dir))


def config_file(py: str, run_dir: Path, m: int, extra: list[str]) -> Path:
    """The run's resolved config, written by the tree's own config code (its keys, its defaults)."""
    code = ("import sys; from rpf.common.config import load_config, save_config; "
            "from rpf.common.metrics import free_base_port; from rpf.wire.transport import free_tcp_port; "
            "ov = sys.argv[2:] + [f'transport.replay_listen=tcp/127.0.0.1:{free_tcp_port()}', "
            "f'transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}', "
            "f'metrics.base_port={free_base_port([0, 1, 2, 3, *range(10, 26), 201])}']; "
            "save_config(load_config(None, ov), sys.argv[1])")
    conf = run_dir / "config.toml"
    ov = [f"run_dir={run_dir}", f"transport.namespace=bll{os.getpid()}x{m}", f"agent.n_members={m}",
          "replay.samples_per_insert=0", "replay.learning_starts=1000", "replay.wal=false",
          "replay.snapshot_interval_s=0", "replay.prefault=false", "replay.capacity=50000",
          "learner.total_transitions=1000000000", "learner.checkpoint_every=1000000000", *extra]
    subprocess.run([py, "-c", code, str(conf), *ov], check=True)
    return conf


def measure(tree: Path, m: int, seconds: float, tmp: Path, extra: list[str]) -> dict:
    py = str(tree / ".venv" / "bin" / "python")
    run_dir = Path(tempfile.mkdtemp(dir=tmp, prefix=f"m{m}-"))
    conf = config_file(py, run_dir, m, extra)
    log = open(run_dir / "bench.log", "w")
    procs = []

    def start(*args: str) -> subprocess.Popen:
        p = subprocess.Popen([py, *args], cwd=tree, stdout=log, stderr=subprocess.STDOUT)
        procs.append(p)
        return p
    try:
        start("-m", "rpf.replay.service", "--no-restore", "--config", str(conf))
        start("-c", WRITER, str(conf), str(FILL)).wait(180)
        learner = start("-m", "rpf.learner.learner_worker", "--config", str(conf))
        deadline = time.monotonic() + 240
        while status(run_dir).get("updates", 0) < 1500:
            if learner.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"{tree}: the learner (m={m}) did not update; see {run_dir / 'bench.log'}")
            time.sleep(0.5)
        pids = [learner.pid, *children(learner.pid)]
        s0, c0, t0 = status(run_dir), sum(cpu_seconds(p) for p in pids), time.monotonic()
        time.sleep(seconds)
        s1, c1, t1 = status(run_dir), sum(cpu_seconds(p) for p in pids), time.monotonic()
        helper = sum(cpu_seconds(p) for p in pids[1:])
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()
    du = max(1, s1["updates"] - s0["updates"])
    return {"cpu_ms": 1e3 * (c1 - c0) / du, "update_ms": 1e3 * (s1["update_s"] - s0["update_s"]) / du,
            "ups": du / (t1 - t0), "helper_alive": s1.get("target_helper_alive"), "helper_cpu_s": helper}


def fit(ms: list[int], ys: list[float]) -> tuple[float, float]:
    b, a = np.polyfit(np.array(ms, float), np.array(ys, float), 1)
    return float(a), float(b)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--before", type=Path, help="a worktree of the earlier code, with its own .venv")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--members", default="1,2,5,10")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="for every learner of this tree")
    args = p.parse_args(argv)
    members = [int(x) for x in args.members.split(",")]
    trees = {"after (this checkout)": HERE.parent}
    if args.before is not None:
        if not (args.before / ".venv" / "bin" / "python").exists():
            p.error(f"--before {args.before}: no .venv/bin/python there (make setup in that worktree)")
        trees = {f"before ({args.before})": args.before.resolve(), **trees}
    res: dict[str, dict[int, list[dict]]] = {t: {m: [] for m in members} for t in trees}
    print(f"host: {os.uname().nodename}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.2f} at start", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_loop_") as tmp:
        for r in range(args.rounds):
            for name, tree in trees.items():
                extra = args.set if tree == HERE.parent else []
                for m in members:
                    out = measure(tree, m, args.seconds, Path(tmp), extra)
                    res[name][m].append(out)
                    print(f"round {r + 1} {name} m={m}: {out['cpu_ms']:.3f} ms CPU per update, "
                          f"{out['update_ms']:.3f} ms in the update, {out['ups']:.0f} updates/s, "
                          f"load {os.getloadavg()[0]:.2f}", flush=True)
    print("\n| code | " + " | ".join(f"m={m}" for m in members) + " | fit a + b*m (ms) |")
    print("| --- | " + " | ".join("---" for _ in members) + " | --- |")
    fits = {}
    for name in trees:
        cpu = [float(np.median([o["cpu_ms"] for o in res[name][m]])) for m in members]
        fits[name] = fit(members, cpu)
        print(f"| {name}, CPU per update (process + helper) | " + " | ".join(f"{c:.3f}" for c in cpu)
              + f" | {fits[name][0]:.3f} + {fits[name][1]:.3f} m |")
    if len(trees) == 2:
        (a0, b0), (a1, b1) = fits.values()
        k10 = [fits[n][0] + 10 * fits[n][1] for n in trees]
        print(f"\nfixed part: before {a0:.3f} ms, after {a1:.3f} ms [goal <= 0.3 ms: "
              f"{'met' if a1 <= 0.3 else 'NOT met'}]; per member {b0:.3f} -> {b1:.3f} ms; "
              f"K=10 {k10[0]:.3f} -> {k10[1]:.3f} ms ({k10[1] / k10[0]:.2f}x)")
    else:
        a, b = next(iter(fits.values()))
        print(f"\nfixed part {a:.3f} ms [goal <= 0.3 ms: {'met' if a <= 0.3 else 'NOT met'}], per member {b:.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
