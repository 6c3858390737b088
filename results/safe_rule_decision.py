"""The safe rule decided as SPEC §6 registered it (2026-12-24), from the benchmark of both pairs.

    python results/safe_rule_decision.py results/ood_bench/<seed-0 pair> results/ood_bench/<seed-1 pair> \\
        [--non-inferiority 1000] [--out <decision.json>]

Reads each pair's summary.json (evaluation/ood/benchmark.py), applies the criteria in their order
(eligible: no collision caused by the rule and never more collisions than DQN or greedy RPF on a
family; in distribution on the negatives: 0 collisions, <= 0.1% departures, return >= 99.5% of
greedy's; then the fewest collisions pooled over the safety families and both seeds; then their
return), prints the table it decided on, and with --non-inferiority runs the winner against
greedy RPF on that many fresh in-distribution episodes per pair (a failure there: the next one).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from rpf.evaluation.ood import detection_stats as ds

BUDGET, RETURN_FLOOR, SAFETY_RATE = 0.001, 0.995, 0.03


def load(paths: list[Path]) -> list[dict[str, Any]]:
    return [json.loads((p / "summary.json").read_text()) for p in paths]


def safety_families(summaries: list[dict[str, Any]]) -> list[str]:
    """standstill and every family where DQN or greedy RPF collides in >= 3% at either seed."""
    out = {"standstill"}
    for s in summaries:
        for r in s["rows"]:
            baseline = r["policy"] in ("dqn", "rpf_greedy")
            if r["family"] != "negatives" and baseline and r["collision_rate"] >= SAFETY_RATE:
                out.add(r["family"])
    families = list(dict.fromkeys(r["family"] for r in summaries[0]["rows"]))
    return [f for f in families if f in out]


def _collisions(r: dict[str, Any]) -> int:
    return round(r["collision_rate"] * r["instances"])


def judge(summaries: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[str]]:
    """A row per candidate with each criterion's figures, ranked (eligible first, then the order)."""
    safety = safety_families(summaries)
    candidates = sorted({r["policy"] for r in summaries[0]["rows"] if r["policy"].startswith("rpf_safe")})
    table = []
    for p in candidates:
        caused, worse, in_dist_ok, pooled, ret = 0, [], True, 0, 0.0
        for s in summaries:
            by = {(r["family"], r["policy"]): r for r in s["rows"]}
            for f in dict.fromkeys(r["family"] for r in s["rows"]):
                me = by[(f, p)]
                caused += me.get("only_this_vs_rpf_greedy", 0)
                if any(_collisions(me) > _collisions(by[(f, ref)]) for ref in ("dqn", "rpf_greedy")):
                    worse.append(f)
            neg, greedy = by[("negatives", p)], by[("negatives", "rpf_greedy")]
            in_dist_ok &= (_collisions(neg) == 0 and neg["departure_share"] <= BUDGET
                           and neg["mean_return"] >= RETURN_FLOOR * greedy["mean_return"])
            pooled += sum(_collisions(by[(f, p)]) for f in safety)
            ret += sum(by[(f, p)]["mean_return"] * by[(f, p)]["instances"] for f in safety)
        table.append({"policy": p, "collisions_caused_by_rule": caused, "more_than_a_baseline_on": sorted(set(worse)),
                      "eligible": caused == 0 and not worse, "in_distribution_ok": bool(in_dist_ok),
                      "safety_collisions": pooled, "safety_return": ret})
    table.sort(key=lambda r: (not r["eligible"], not r["in_distribution_ok"], r["safety_collisions"],
                              -r["safety_return"]))
    return table, safety


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("pairs", nargs="+", type=Path, help="benchmark output folders, one per model pair")
    p.add_argument("--non-inferiority", type=int, default=0, help="episodes per pair for the winner's check")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    summaries = load(args.pairs)
    table, safety = judge(summaries)
    print(f"safety families: {', '.join(safety)}")
    print("| policy | caused by the rule | more than a baseline on | eligible | in distribution | "
          "collisions on the safety families | their return |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in table:
        print(f"| {r['policy']} | {r['collisions_caused_by_rule']} | {', '.join(r['more_than_a_baseline_on']) or '-'} "
              f"| {r['eligible']} | {r['in_distribution_ok']} | {r['safety_collisions']} | {r['safety_return']:.1f} |")
    print("\nexact McNemar on the same instances, Holm over the safety families (reported, not a criterion):")
    for seed, s in zip(args.pairs, summaries):
        for ref in ("rpf_greedy", "dqn"):
            for p in [r["policy"] for r in table]:
                rows = [r for r in s["rows"] if r["policy"] == p and r["family"] in safety]
                adjusted = ds.holm([r[f"mcnemar_p_vs_{ref}"] for r in rows])
                cells = [f"{r['family']} {r[f'only_this_vs_{ref}']}:{r[f'only_{ref}']} p={a:.3g}"
                         for r, a in zip(rows, adjusted)]
                print(f"  {seed.name} {p} vs {ref}: " + "; ".join(cells))
    ranked = [r for r in table if r["eligible"] and r["in_distribution_ok"] and r["policy"] != "rpf_safe"]
    decision: dict[str, Any] = {"safety_families": safety, "table": table, "winner": None, "non_inferiority": []}
    if args.non_inferiority:
        from rpf.common.config import load_config
        from rpf.common.shutdown import ShutdownFlag
        from rpf.evaluation.ood.benchmark import Benchmark, non_inferiority
        from rpf.policy.rules import SafeRule

        for cand in ranked:
            results = []
            for path, s in zip(args.pairs, summaries):
                meta = s["meta"]
                bench = Benchmark(load_config(), Path(meta["rpf"]), Path(meta["dqn"]), meta["instances"],
                                  meta["bench_seed"])
                rule = SafeRule(**meta["rules"][cand["policy"]])
                results.append(non_inferiority(bench, path, rule, args.non_inferiority, ShutdownFlag()))
            decision["non_inferiority"].append(results)
            print(json.dumps(results))
            if all(r["collisions"] == 0 and r["departure_share"] <= BUDGET and r["return_ratio"] >= RETURN_FLOOR
                   for r in results):
                decision["winner"] = cand["policy"]
                break
    elif ranked:
        decision["winner"] = ranked[0]["policy"]
    print(f"winner: {decision['winner'] or 'none: the safe rule stays as it is'}")
    if args.out:
        args.out.write_text(json.dumps(decision, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
