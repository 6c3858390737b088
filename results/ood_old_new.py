"""The earlier OOD benchmark's scores beside the benchmark measured right, for the same models.

    python results/ood_old_new.py --old results/ood_bench/seed0_5m --new results/ood_bench/seed0_b10

Prints, per family both hold, greedy RPF's per-episode AUROC of c_v as the earlier benchmark
(evaluation/ood/bench.py: the episode's max c_v up to its first conflict, t = 0 conflicts and
all, against the test and training-range episodes) reported it, and as the new one does
(evaluation/ood/benchmark.py: a 10-decision window from the first observation of the novel
element, against fresh negatives, with its bootstrap interval), and the collision rates of DQN,
greedy RPF and RPF safe in each.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--old", type=Path, required=True, help="an earlier benchmark's folder (summary.json)")
    p.add_argument("--new", type=Path, required=True, help="the new benchmark's folder on the same models")
    args = p.parse_args(argv)
    old = {(r["family"], r["policy"]): r for r in json.loads((args.old / "summary.json").read_text())["rows"]}
    new_s = json.loads((args.new / "summary.json").read_text())
    new = {(r["family"], r["policy"]): r for r in new_s["rows"]}
    det = {(d["family"], d["detector"]): d for d in new_s["detectors"]}
    print("| family | AUROC of c_v, earlier | AUROC of c_v, measured right [95%] | vs twins | collisions earlier "
          "(DQN / RPF greedy / RPF safe) | now |")
    print("| --- | --- | --- | --- | --- | --- |")
    for f in dict.fromkeys(k[0] for k in old):
        if (f, "rpf_greedy") not in new or f == "in_distribution":
            continue
        o, d = old[(f, "rpf_greedy")], det[(f, "cv")]

        def rates(tab, f=f):
            return " / ".join(f"{tab[(f, q)]['collision_rate']:.3f}" for q in ("dqn", "rpf_greedy", "rpf_safe"))
        print(f"| {f} | {o['auroc_episode']:.2f} | {d['auroc_episode']:.2f} [{d['auroc_episode_ci_low']:.2f}, "
              f"{d['auroc_episode_ci_high']:.2f}] | {d['auroc_vs_twin']:.2f} | {rates(old)} | {rates(new)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
