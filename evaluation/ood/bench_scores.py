"""The scores of the OOD benchmark (evaluation/ood/benchmark.py): what OUT/summary.json holds.

Detectors (policy/detectors.py) are scored on RPF greedy's recorded steps, per episode, on equal
windows: the max over WINDOW decisions from the first one at which the novel element is observed
(a twin: from its instance's; a negative: from its first decision).  Positives are a family's
instances, negatives the fresh in-distribution episodes; each AUROC has an episode bootstrap 95%
interval, each ensemble detector a paired bootstrap difference against the input-range baseline,
and TPR at 1% and 5% in-distribution FPR is reported.  A conflict is warned of when the detector
reached its threshold >= WARN_S before the first conflict (near collision or collision) at or after
the novel element was observed.  Policies: collision (or off-road) rates with Wilson intervals,
exact McNemar on the same instances against RPF greedy and DQN, and `*_holm` Holm-adjusted over all
of this benchmark's families (more conservative than SPEC §6's Holm over the safety families,
which results/safe_rule_decision.py applies: only it knows both seeds' safety families).
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from rpf.common.config import EnvConfig
from rpf.evaluation.ood import detection_stats as ds
from rpf.evaluation.ood import stats as st
from rpf.evaluation.ood.families import ALL_FAMILIES
from rpf.evaluation.outputs import write_json
from rpf.policy.budget import RecordedDecision, theta_at_budget
from rpf.policy.detectors import DETECTORS, legal_and_safe, per_action, scores
from rpf.policy.fallbacks import fallback_action
from rpf.policy.legal_actions import canonical
from rpf.policy.rules import SafeRule, greedy_actions, rule_label
from rpf.policy.spaces import SAFE_ACTION

WINDOW = 10                      # decisions per episode window (1 s each)
WARN_S = 2.0
FPRS = (0.01, 0.05)
BASELINE = "input_range"


def _canon(obs: np.ndarray, lanes: int | None) -> np.ndarray | None:
    return None if lanes is None else canonical(obs, lanes)


def budget_rules(calibration: Path, fitted, lanes: int | None, candidates, budget: float,
                 env: EnvConfig) -> list[SafeRule]:
    """Each candidate (kind, detector, hysteresis, fallback) with theta set to `budget` on the
    calibration episodes' recorded decisions (policy/budget.theta_at_budget: the rule itself, run
    over them, its fallback's action computed in each state)."""
    from rpf.evaluation.ood.benchmark import candidate_rule, load_work

    *_, a = load_work(calibration)
    q, obs, episode = a["q"], a["obs"], a["episode"]
    canon = _canon(obs, lanes)
    legal, a_safe = (None, SAFE_ACTION) if canon is None else legal_and_safe(canon)
    greedy = greedy_actions(q, a["legal"])
    n = len(q)
    out = []
    for kind, detector, hyst, fallback in candidates:
        u = per_action(detector, q, obs, legal, fitted, safe_action=a_safe)
        fb = np.array([fallback_action(fallback, obs[i], env, None if canon is None else canon[i]) for i in range(n)])
        eps: dict[int, list[RecordedDecision]] = {}
        for i in range(n):
            c = None if canon is None else canon[i]
            eps.setdefault(int(episode[i]), []).append(RecordedDecision(q[i], u[i], c, int(fb[i])))
        if kind == "lcb":
            d = q[np.arange(n), :, greedy] - q[np.arange(n), :, fb]
            with np.errstate(divide="ignore", invalid="ignore"):
                z = d.mean(axis=1) / d.std(axis=1)
            values = z[np.isfinite(z) & (z > 0)]
        else:
            values = u[np.arange(n), greedy]
            values = values[np.isfinite(values) & (values > 0)]
        values = np.unique(np.concatenate([values, np.nextafter(values, np.inf), np.nextafter(values, 0)]))
        theta, _ = theta_at_budget(candidate_rule(kind, detector, hyst, fallback), list(eps.values()), budget, values)
        out.append(candidate_rule(kind, detector, hyst, fallback, theta))
    return out


def _starts(rows: list[dict[str, Any]]) -> list[int | None]:
    return [next((t for t, s in enumerate(r["seen"]) if s), None) for r in rows]


def _step_scores(arrays: dict[str, np.ndarray], fitted, lanes: int | None) -> dict[str, np.ndarray]:
    canon = _canon(arrays["obs"], lanes)
    legal, a_safe = (arrays["legal"], SAFE_ACTION) if canon is None else legal_and_safe(canon)
    return scores(arrays["q"], arrays["obs"], legal, fitted, safe_action=a_safe)


def _episode_windows(arrays, step_scores: np.ndarray, starts: list[int | None], n_episodes: int) -> list[float]:
    out = []
    for e in range(n_episodes):
        s = step_scores[arrays["episode"] == e]
        out.append(ds.window_score(s, starts[e], WINDOW))
    return out


def _warned(rows, arrays, step_scores: np.ndarray, theta: float, starts: list[int | None], dt: float) -> float:
    """The share of conflicts (after the element was observed) warned of >= WARN_S ahead."""
    conflicts = warned = 0
    for e, r in enumerate(rows):
        if starts[e] is None:
            continue
        c = next((t for t in range(starts[e], len(r["conflict"])) if r["conflict"][t]), None)
        if c is None:
            continue
        conflicts += 1
        s = step_scores[arrays["episode"] == e]
        last = c - int(round(WARN_S / dt))
        warned += last >= 0 and bool(np.any(s[:last + 1] > theta))
    return warned / conflicts if conflicts else math.nan


def detector_rows(family: str, work: dict, step_scores: dict) -> list[dict[str, Any]]:
    """A row per detector: AUROC (vs negatives and vs twins) with intervals, TPR at FPR, the paired
    difference to the input-range baseline.  `step_scores`: group -> detector -> RPF greedy's
    recorded steps' scores (_step_scores, computed once per group)."""
    (nr, na), (tr, ta), (gr, ga) = work[family], work[f"{family}_twin"], work["negatives"]
    starts = _starts(nr)
    novel_s, twin_s, neg_s = (step_scores[g] for g in (family, f"{family}_twin", "negatives"))
    win = {d: (_episode_windows(na, novel_s[d], starts, len(nr)), _episode_windows(ta, twin_s[d], starts, len(tr)),
               _episode_windows(ga, neg_s[d], [0] * len(gr), len(gr))) for d in DETECTORS}
    rows = []
    for d in DETECTORS:
        pos, twin, neg = win[d]
        a, lo, hi = ds.bootstrap_auroc(pos, neg)
        at, tlo, thi = ds.bootstrap_auroc(pos, twin)
        row = {"family": family, "detector": d, "instances": len(pos), "observed": sum(s is not None for s in starts),
               "auroc_episode": a, "auroc_episode_ci_low": lo, "auroc_episode_ci_high": hi,
               "auroc_vs_twin": at, "auroc_vs_twin_ci_low": tlo, "auroc_vs_twin_ci_high": thi}
        for f in FPRS:
            row[f"tpr_at_{round(f * 100)}pct_fpr"] = ds.tpr_at_fpr(pos, neg, f)
        if d != BASELINE:
            bpos, _, bneg = win[BASELINE]
            diff = ds.paired_auroc_difference(pos, bpos, neg, bneg)
            row.update(auroc_minus_input_range=diff[0], auroc_minus_input_range_ci_low=diff[1],
                       auroc_minus_input_range_ci_high=diff[2])
        rows.append(row)
    return rows


def policy_rows(family: str, work_by_policy: dict[str, list[dict]]) -> list[dict[str, Any]]:
    rows = []
    for p, res in work_by_policy.items():
        n = len(res)
        row = {"family": family, "policy": p, "instances": n}
        row.update(st.rate_fields("collision_rate", sum(r["collision"] or r["off_road"] for r in res), n))
        row.update(st.rate_fields("near_collision_rate", sum(r["near_steps"] > 0 for r in res), n))
        row["mean_return"] = float(np.mean([r["return"] for r in res])) if n else math.nan
        steps = sum(r["steps"] for r in res)
        row["departure_share"] = sum(r["departures"] for r in res) / steps if steps else math.nan
        for ref in ("rpf_greedy", "dqn"):
            if ref in work_by_policy and p != ref:
                a = [r["collision"] or r["off_road"] for r in res]
                b = [r["collision"] or r["off_road"] for r in work_by_policy[ref]]
                row[f"only_this_vs_{ref}"] = int(sum(x and not y for x, y in zip(a, b)))
                row[f"only_{ref}"] = int(sum(y and not x for x, y in zip(a, b)))
                row[f"mcnemar_p_vs_{ref}"] = ds.mcnemar_exact(row[f"only_this_vs_{ref}"], row[f"only_{ref}"])
        rows.append(row)
    return rows


def summarise(bench, out: Path, groups: dict) -> dict[str, Any]:
    from rpf.evaluation.ood.benchmark import load_work
    from rpf.policy.detectors import read_detectors

    work_dir, lanes, dt = out / "work", bench.rpf.legal_lanes, bench.cfg.env.step_length
    fitted = read_detectors(bench.rpf.path)
    by = {}
    for path in sorted(work_dir.glob("*.json")):
        group, policy, rows, arrays = load_work(path)
        by.setdefault(group, {})[policy] = (rows, arrays)
    rules = {f"rpf_safe:{rule_label(SafeRule(**r))}": SafeRule(**r)
             for r in json.loads((out / "rules.json").read_text())}
    step = {g: _step_scores(w["rpf_greedy"][1], fitted, lanes) for g, w in by.items()
            if not g.startswith("calibration") and "rpf_greedy" in w}
    rows, det_rows = [], []
    for f in [*ALL_FAMILIES, "negatives"]:
        prow = policy_rows(f, {p: w[0] for p, w in by[f].items()})
        if f != "negatives":
            drows = detector_rows(f, {g: by[g]["rpf_greedy"] for g in (f, f"{f}_twin", "negatives")}, step)
            det_rows += drows
            det = {r["detector"]: r for r in drows}
            nr, na = by[f]["rpf_greedy"]
            starts = _starts(nr)
            for row in prow:
                rule = rules.get(row["policy"]) or (SafeRule("paper", bench.threshold.value) if row["policy"] in
                                                    ("rpf_greedy", "rpf_safe") else None)
                if rule is None:
                    continue
                d = det[rule.detector]
                row.update({k: d[k] for k in ("auroc_episode", "auroc_episode_ci_low", "auroc_episode_ci_high",
                                             "tpr_at_1pct_fpr", "tpr_at_5pct_fpr")}, detector=rule.detector,
                           theta=rule.theta)
                if rule.kind != "lcb":
                    row["warned_share"] = _warned(nr, na, step[f][rule.detector], rule.theta, starts, dt)
        rows += prow
    for ref in ("rpf_greedy", "dqn"):                                # Holm over the families, per policy
        for p in {r["policy"] for r in rows}:
            mine = [r for r in rows if r["policy"] == p and f"mcnemar_p_vs_{ref}" in r and r["family"] != "negatives"]
            for r, adj in zip(mine, ds.holm([r[f"mcnemar_p_vs_{ref}"] for r in mine]) if mine else []):
                r[f"mcnemar_p_vs_{ref}_holm"] = adj
    meta = {"rpf": str(bench.rpf.path), "dqn": str(bench.dqn.path), "instances": bench.n, "bench_seed": bench.seed,
            **bench.threshold.as_dict(), "window": WINDOW, "warn_s": WARN_S,
            "redrawn": json.loads((out / "items.json").read_text())["redrawn"],
            "rules": {n: dataclasses.asdict(r) for n, r in rules.items()}}
    if (out / "calibration.json").exists():                     # thetas set in closed loop (closed_loop.py)
        meta["closed_loop_calibration"] = json.loads((out / "calibration.json").read_text())
    summary = {"meta": meta, "rows": rows, "detectors": det_rows}
    write_json(out / "summary.json", summary)
    (out / "table.md").write_text("\n".join(table_lines(summary)) + "\n")
    return summary


def table_lines(summary: dict[str, Any]) -> list[str]:
    """summary.json as two tables: collision rates per family and policy (Wilson 95%), and each
    detector's per-episode AUROC against the negatives [interval] / against the twins, TPR at 1% FPR."""
    rows = summary["rows"]
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    families = list(dict.fromkeys(r["family"] for r in rows))
    by = {(r["family"], r["policy"]): r for r in rows}
    out = ["| family | " + " | ".join(policies) + " |", "|" + " --- |" * (len(policies) + 1)]
    for f in families:
        out.append(f"| {f} | " + " | ".join(st.rate_cell(by.get((f, p))) for p in policies) + " |")
    dets = summary["detectors"]
    names = list(dict.fromkeys(d["detector"] for d in dets))
    out += ["", "| family | " + " | ".join(names) + " |", "|" + " --- |" * (len(names) + 1)]
    dby = {(d["family"], d["detector"]): d for d in dets}

    def cell(d: dict[str, Any]) -> str:
        vals = [d.get(k) for k in ("auroc_episode", "auroc_episode_ci_low", "auroc_episode_ci_high", "auroc_vs_twin",
                                   "tpr_at_1pct_fpr")]
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            return "–"
        return f"{vals[0]:.2f} [{vals[1]:.2f}, {vals[2]:.2f}] / {vals[3]:.2f}, {vals[4]:.2f}"

    for f in dict.fromkeys(d["family"] for d in dets):
        out.append(f"| {f} | " + " | ".join(cell(dby[(f, n)]) for n in names) + " |")
    out.append("")
    out.append(f"detectors: AUROC per episode vs negatives [95% bootstrap] / vs twins, TPR at 1% FPR; windows of "
               f"{summary['meta']['window']} decisions from the first observation of the novel element")
    return out
