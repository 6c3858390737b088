"""The OOD suite along a run: when does the safe policy start to work?

    .venv/bin/python results/ood_over_training.py --rpf runs/rpf5m_s0 [--dqn runs/dqn5m_s0] \
        [--at 1000000,2000000,...] [--c-v-safe 0.1]

For each count in --at (default: every 1M up to the run's newest checkpoint, and that one),
the run's checkpoint nearest to it: the built-in OOD cases (standstill, speeding, oncoming)
with RPF greedy, RPF safe and, with --dqn, the DQN checkpoint nearest the same count.
Writes results/ood_over_training/<run>/<transitions>/ (as rpf-eval --ood) and
results/ood_over_training/<run>.csv (one row per checkpoint, case and agent, with the chosen
action's c_v over the case: max and mean), and prints the table RESULTS.md quotes.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from rpf.common.config import load_config
from rpf.common.run_dir import RunDir
from rpf.evaluation.ood.suite import run_ood_suite
from rpf.evaluation.outputs import write_csv

RESULTS = Path(__file__).resolve().parent


def nearest(run: RunDir, transitions: int) -> tuple[int, Path]:
    found = run.list_checkpoints()
    if not found:
        raise SystemExit(f"{run.root}: no checkpoints")
    return min(found, key=lambda tp: abs(tp[0] - transitions))


def cv_over_case(csv_path: Path) -> tuple[float, float]:
    with open(csv_path) as f:
        cvs = [float(r["cv_chosen"]) for r in csv.DictReader(f) if r["cv_chosen"] not in ("", "nan")]
    return (max(cvs), sum(cvs) / len(cvs)) if cvs else (float("nan"), float("nan"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rpf", required=True, help="the RPF run directory")
    p.add_argument("--dqn", help="a DQN run directory (its checkpoint nearest each count)")
    p.add_argument("--at", help="comma-separated transition counts (default: every 1M and the newest)")
    p.add_argument("--c-v-safe", type=float,
                   help="the safe policy's threshold (default: each checkpoint's calibration, else agent.c_v_safe "
                        "or the paper's 0.02: policy/threshold.py)")
    a = p.parse_args(argv)
    rpf = RunDir(a.rpf)
    cfg = load_config(rpf.config)
    newest = rpf.list_checkpoints()[-1][0] if rpf.list_checkpoints() else 0
    counts = [int(x) for x in a.at.split(",")] if a.at else [*range(1_000_000, newest, 1_000_000), newest]
    rows, done = [], set()
    for want in counts:
        t, ckpt = nearest(rpf, want)
        if t in done:                  # two counts with the same nearest checkpoint
            continue
        done.add(t)
        dqn = nearest(RunDir(a.dqn), want) if a.dqn else None
        out = RESULTS / "ood_over_training" / rpf.root.name / str(t)
        for r in run_ood_suite(cfg, ckpt, dqn[1] if dqn else None, out, None, a.c_v_safe):
            cv_max, cv_mean = cv_over_case(out / f"{r['case']}_{r['agent']}.csv")
            rows.append({"rpf_transitions": t, "dqn_transitions": dqn[0] if dqn else "", "case": r["case"],
                         "agent": r["agent"], "collision": int(r["collision"]), "off_road": int(r["off_road"]),
                         "steps": r["steps"], "min_gap": round(r["min_gap"], 2), "fallbacks": r["fallbacks"],
                         "c_v_safe": r["c_v_safe"], "c_v_safe_source": r["c_v_safe_source"],
                         "cv_chosen_max": cv_max, "cv_chosen_mean": cv_mean})
    write_csv(RESULTS / "ood_over_training" / f"{rpf.root.name}.csv", rows)
    print(f"OOD cases along {rpf.root} (DQN: {a.dqn or 'none'})")
    print("| RPF transitions | c_v_safe | case | agent | collision | min gap (m) | fallbacks | c_v chosen max / mean |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        cv = "-" if r["agent"] == "dqn" else f"{r['cv_chosen_max']:.3f} / {r['cv_chosen_mean']:.3f}"
        print(f"| {r['rpf_transitions']:,} | {r['c_v_safe']:g} ({r['c_v_safe_source']}) | {r['case']} | {r['agent']} | "
              f"{'yes' if r['collision'] else 'no'} | "
              f"{r['min_gap']:.1f} | {r['fallbacks']} | {cv} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
