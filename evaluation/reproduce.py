"""The shipped models' fingerprint: what their evaluation gives on a fixed, small workload.

Why: results/ ships trained checkpoints and the numbers measured on them.  Evaluation is
deterministic (fixed test seeds, SUMO with sigma 0, greedy or safe action rules), so the
same checkpoint run through the same code must give exactly the same numbers.  A test
(tests/test_shipped_results.py) recomputes this fingerprint and compares it with the one
stored in results/expected.json: the shipped results cannot silently drift from the code.
results/make_results.py writes the stored one.

The workload: the first N_EPISODES test episodes with RPF greedy, RPF safe and DQN greedy,
and the OOD case OOD_CASE with the three agents.  Small enough for `make test` (seconds).

Across CPUs the same code is deterministic only up to the floating-point kernels: numpy's
matmul (OpenBLAS) and SIMD paths pick different instruction sets per CPU, and c_v then differs
in the 8th-9th digit (seen: an AMD EPYC without AVX-512 against the Xeon the numbers were made
on).  So `compare` takes what is discrete (actions' consequences: collisions, steps, lane
changes, counts, sources) exactly and every float to REL_TOL; where a discrete number differs,
`decision_margins` says how close the nearest decision was, so a near-tie that flipped an
action on another CPU reads as that and not as a mystery.
"""
from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from rpf.actors.environment_loop import run_episode
from rpf.actors.policy_actor import PolicyActor
from rpf.common.c_v_safe import resolve
from rpf.common.checkpoint_file import read_acting_checkpoint
from rpf.common.config import RunConfig
from rpf.common.episode_seeds import TEST_SEEDS
from rpf.evaluation.ood_suite import run_ood_suite
from rpf.evaluation.watch import CheckpointEvaluator
from rpf.highway.env import HighwayEnv

N_EPISODES = 5
OOD_CASE = "standstill"
SUMMARY_KEYS = ("n_episodes", "n_steps", "collision_free_share", "mean_return", "sumo_mean_return",
                "normalised_return", "cv_mean", "cv_p99", "cv_nonfinite", "fallback_share", "lane_changes",
                "near_time_gap", "near_emergency_brake", "lane_change_earliest_reversal_share", "q_above_bound_share",
                "member_offset_share")
VALUE_KEYS = ("overestimation_ratio", "value_predicted_mean", "value_reference_mean")   # greedy evaluations
OOD_KEYS = ("case", "agent", "collision", "off_road", "steps", "return", "min_gap", "fallbacks")


REL_TOL = 1e-6          # floats: ample for the 1e-8 drift of another CPU's kernels, far below any real change
AGENTS = (("rpf_greedy", "rpf", "greedy"), ("rpf_safe", "rpf", "safe"), ("dqn", "dqn", "greedy"))


def fingerprint(rpf_checkpoint: Path, dqn_checkpoint: Path, cfg: RunConfig,
                c_v_safe: float | None = None) -> dict[str, Any]:
    """{"test_episodes": {agent: summary subset}, "ood": [case x agent rows]} for the two checkpoints.
    The threshold: `c_v_safe`, else the RPF model's calibration (common/c_v_safe.resolve).
    Opens HighwayEnvs one after the other: call it while no other is open in this process."""
    threshold = resolve(cfg.agent, c_v_safe, read_acting_checkpoint(rpf_checkpoint).calibration)
    c_v_safe = threshold.value
    out: dict[str, Any] = {"n_episodes": N_EPISODES, "ood_case": OOD_CASE, "c_v_safe": c_v_safe,
                           "c_v_safe_source": threshold.source, "test_episodes": {}}
    with tempfile.TemporaryDirectory(prefix="rpf-fingerprint-") as tmp:
        evaluator = CheckpointEvaluator(cfg, Path(tmp) / "cache", N_EPISODES)
        try:
            for agent, algo, rule in AGENTS:
                path = rpf_checkpoint if algo == "rpf" else dqn_checkpoint
                s = evaluator.evaluate(Path(path), rule, c_v_safe)
                out["test_episodes"][agent] = {k: s[k] for k in SUMMARY_KEYS + (VALUE_KEYS if rule == "greedy" else ())}
        finally:
            evaluator.close()
        rows = run_ood_suite(cfg, Path(rpf_checkpoint), Path(dqn_checkpoint), Path(tmp) / "ood", [OOD_CASE], c_v_safe)
    out["ood"] = [{k: r[k] for k in OOD_KEYS} for r in rows]
    return out


def compare(got: Any, want: Any, where: str = "") -> list[str]:
    """Where `got` differs from `want`: floats beyond REL_TOL, anything else (ints, bools,
    strings, None, structure) at all.  Each line names the place, both values and, for
    floats, the relative difference."""
    if isinstance(want, dict) and isinstance(got, dict):
        out = [f"{where}.{k}: missing" for k in want if k not in got]
        out += [f"{where}.{k}: unexpected" for k in got if k not in want]
        for k in want:
            if k in got:
                out += compare(got[k], want[k], f"{where}.{k}")
        return out
    if isinstance(want, list) and isinstance(got, list):
        if len(got) != len(want):
            return [f"{where}: {len(got)} items, expected {len(want)}"]
        return [d for i, (g, w) in enumerate(zip(got, want)) for d in compare(g, w, f"{where}[{i}]")]
    if isinstance(want, float) and isinstance(got, float) and not isinstance(want, bool):
        if math.isclose(got, want, rel_tol=REL_TOL, abs_tol=1e-12) or (math.isnan(got) and math.isnan(want)):
            return []
        rel = abs(got - want) / max(abs(want), 1e-300)
        return [f"{where}: {got!r}, expected {want!r} (relative difference {rel:.2g} > {REL_TOL:g})"]
    if type(got) is not type(want) or got != want:
        return [f"{where}: {got!r}, expected {want!r} (exact)"]
    return []


def decision_margins(rpf_checkpoint: Path, dqn_checkpoint: Path, cfg: RunConfig,
                     c_v_safe: float | None = None) -> dict[str, dict[str, float]]:
    """How close the fingerprint's test-episode decisions came to going the other way, per agent:
    the smallest gap between the best and the runner-up action's score relative to the best
    (`q_gap`: mean Q for greedy; among the actions the safe rule allows, for safe), and for the
    safe rule the smallest |c_v - c_v_safe| / c_v_safe over all actions (`c_v_gap`: an action
    whose c_v sits at the threshold can be allowed on one CPU and not on another)."""
    threshold = resolve(cfg.agent, c_v_safe, read_acting_checkpoint(rpf_checkpoint).calibration)
    out: dict[str, dict[str, float]] = {}
    env = HighwayEnv(cfg.env)
    try:
        for agent, algo, rule in AGENTS:
            ck = read_acting_checkpoint(rpf_checkpoint if algo == "rpf" else dqn_checkpoint)
            actor = PolicyActor(ck.net, rule, cfg.agent, c_v_safe=threshold, legal_lanes=ck.legal_lanes)
            q_gap, c_v_gap = math.inf, math.inf
            for seed in TEST_SEEDS[:N_EPISODES]:
                res = run_episode(env, actor, seed=seed, record_q=True)
                for step in res.steps:
                    q, cv = np.asarray(step.q_mean), np.asarray(step.cv)
                    allowed = cv < threshold.value if rule == "safe" else np.ones_like(q, dtype=bool)
                    if rule == "safe" and np.isfinite(cv).any():
                        c_v_gap = min(c_v_gap, float(np.nanmin(np.abs(cv - threshold.value))) / threshold.value)
                    top = np.sort(q[allowed])[::-1]
                    if top.size > 1:
                        q_gap = min(q_gap, float((top[0] - top[1]) / max(abs(top[0]), 1e-12)))
            out[agent] = {"q_gap": q_gap, **({"c_v_gap": c_v_gap} if rule == "safe" else {})}
    finally:
        env.close()
    return out
