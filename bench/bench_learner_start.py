"""A learner's start: a fresh interpreter to the first update, with and without torch._dynamo.

What a learner process does before it can train, timed in a fresh interpreter each round:
import torch and the learner, init_learner_process (threads, allocator, numba kernels from their
disk cache), a K=10 EnsembleAgent, a checkpoint loaded (as every restart after a kill does), one
update.  Two variants, the only difference being torch._dynamo:

  as built   init_learner_process's skip_dynamo_import: torch.optim's wrappers never import it
  dynamo     `import torch._dynamo` first: what constructing torch.optim.Adam cost before
             (learner/process.py, skip_dynamo_import)

Rounds alternate the variants (this host is shared and noisy); the ratio is the median of
per-round ratios.  Not counted: Zenoh, replay's answer, the target helper's own start (which
calls init_learner_process too, so it gains alike).

Result (2 cores beside two training runs, 2026-12-18): see docs/benchmarks.md.
Usage: python bench/bench_learner_start.py [--rounds 5]
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = """
import sys, time
t0 = time.monotonic()
if sys.argv[2] == "dynamo":
    import torch._dynamo
import torch
from rpf.common.config import AgentConfig
from rpf.learner.agent import EnsembleAgent
from rpf.learner.checkpoint import load_checkpoint, save_checkpoint
from rpf.learner.process import init_learner_process
sys.path.insert(0, sys.argv[3])
from learner_helpers import make_batch
t_import = time.monotonic()
init_learner_process(AgentConfig(torch_threads=1))
t_init = time.monotonic()
agent = EnsembleAgent(AgentConfig(), seed=0)
if sys.argv[1] == "-":
    save_checkpoint(sys.argv[4], agent, {"updates": 0})
else:
    load_checkpoint(sys.argv[1], agent)
agent.update(make_batch(agent.k, 32, seed=0))
t_end = time.monotonic()
print(t_import - t0, t_init - t_import, t_end - t_init, t_end - t0)
"""
TESTS = Path(__file__).resolve().parents[1] / "tests"


def start(variant: str, ckpt: str, make: str = "") -> list[float]:
    out = subprocess.run([sys.executable, "-c", CHILD, ckpt, variant, str(TESTS), make],
                         capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        raise SystemExit(f"the {variant} child failed:\n{out.stderr[-3000:]}")
    return [float(x) for x in out.stdout.split()]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=5)
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-start-") as tmp:
        ckpt = str(Path(tmp) / "ckpt.pt")
        start("built", "-", ckpt)                       # writes the checkpoint, warms numba's cache
        rows: dict[str, list[list[float]]] = {"built": [], "dynamo": []}
        for r in range(args.rounds):
            for v in (("built", "dynamo") if r % 2 == 0 else ("dynamo", "built")):
                rows[v].append(start(v, ckpt))
            print(f"round {r + 1}/{args.rounds}: as built {rows['built'][-1][3]:.2f} s, "
                  f"with torch._dynamo {rows['dynamo'][-1][3]:.2f} s", flush=True)
    print("\nfresh interpreter to the first update (medians, s)")
    print("| variant | imports | init_learner_process | agent + checkpoint + update | total |")
    print("| --- | --- | --- | --- | --- |")
    for v, label in (("built", "as built"), ("dynamo", "torch._dynamo imported")):
        med = [statistics.median(x[i] for x in rows[v]) for i in range(4)]
        print(f"| {label} | {med[0]:.2f} | {med[1]:.2f} | {med[2]:.2f} | {med[3]:.2f} |")
    ratio = statistics.median(b[3] / d[3] for b, d in zip(rows["built"], rows["dynamo"]))
    print(f"as built / with torch._dynamo: {ratio:.2f}x (median of {args.rounds} per-round ratios)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
