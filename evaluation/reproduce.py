"""The shipped models' fingerprint: what their evaluation gives on a fixed, small workload.

Why: results/ ships trained checkpoints and the numbers measured on them.  Evaluation is
deterministic (fixed test seeds, SUMO with sigma 0, greedy or safe action rules), so the
same checkpoint run through the same code must give exactly the same numbers.  A test
(tests/test_shipped_results.py) recomputes this fingerprint and compares it with the one
stored in results/expected.json: the shipped results cannot silently drift from the code.
results/make_results.py writes the stored one.

The workload: the first N_EPISODES test episodes with RPF greedy, RPF safe and DQN greedy,
and the OOD case OOD_CASE with the three agents.  Small enough for `make test` (seconds).
"""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from rpf.common.config import RunConfig
from rpf.evaluation.ood_suite import run_ood_suite
from rpf.evaluation.watch import CheckpointEvaluator

N_EPISODES = 5
OOD_CASE = "standstill"
SUMMARY_KEYS = ("n_episodes", "n_steps", "collision_free_share", "mean_return", "sumo_mean_return",
                "normalised_return", "cv_mean", "cv_p99", "cv_nonfinite", "fallback_share", "lane_changes",
                "near_time_gap", "near_emergency_brake")
OOD_KEYS = ("case", "agent", "collision", "off_road", "steps", "return", "min_gap", "fallbacks")


def fingerprint(rpf_checkpoint: Path, dqn_checkpoint: Path, cfg: RunConfig, c_v_safe: float) -> dict[str, Any]:
    """{"test_episodes": {agent: summary subset}, "ood": [case x agent rows]} for the two checkpoints.
    Opens HighwayEnvs one after the other: call it while no other is open in this process."""
    out: dict[str, Any] = {"n_episodes": N_EPISODES, "ood_case": OOD_CASE, "c_v_safe": c_v_safe,
                           "test_episodes": {}}
    with tempfile.TemporaryDirectory(prefix="rpf-fingerprint-") as tmp:
        evaluator = CheckpointEvaluator(cfg, Path(tmp) / "cache", N_EPISODES)
        try:
            for agent, path, rule in (("rpf_greedy", rpf_checkpoint, "greedy"), ("rpf_safe", rpf_checkpoint, "safe"),
                                      ("dqn", dqn_checkpoint, "greedy")):
                s = evaluator.evaluate(Path(path), rule, c_v_safe)
                out["test_episodes"][agent] = {k: s[k] for k in SUMMARY_KEYS}
        finally:
            evaluator.close()
        rows = run_ood_suite(cfg, Path(rpf_checkpoint), Path(dqn_checkpoint), Path(tmp) / "ood", [OOD_CASE], c_v_safe)
    out["ood"] = [{k: r[k] for k in OOD_KEYS} for r in rows]
    return out
