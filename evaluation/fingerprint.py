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
action on another CPU reads as that and not as a mystery, and `divergences` finds, between two
versions of the models run on one CPU, the first changed action of each episode and its margin.
"""
from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from rpf.actors.environment_loop import run_episode
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import RunConfig
from rpf.evaluation.evaluator import CheckpointEvaluator
from rpf.evaluation.ood.suite import run_ood_suite
from rpf.evaluation.value_calibration import value_env_config
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.threshold import resolve

N_EPISODES = 5
OOD_CASE = "standstill"
SUMMARY_KEYS = ("n_episodes", "n_steps", "collision_free_share", "mean_return", "sumo_mean_return",
                "normalised_return", "cv_mean", "cv_p99", "cv_nonfinite", "fallback_share", "lane_changes",
                "near_time_gap", "near_emergency_brake", "lane_change_earliest_reversal_share", "q_above_bound_share",
                "member_offset_share")
VALUE_KEYS = ("overestimation_ratio", "value_predicted_mean", "value_reference_mean")   # greedy evaluations
OOD_KEYS = ("case", "agent", "collision", "off_road", "steps", "return", "min_gap", "fallbacks")


REL_TOL = 1e-6          # floats: ample for the 1e-8 drift of another CPU's kernels, far below any real change
# a decision whose best and runner-up are this close (relative) is a tie at float32 precision: a one-ulp
# change of every weight moved the mean Q of an action by up to 4.5e-5 relative (DQN; RPF 1.2e-5)
TIE_TOL = 1e-4
AGENTS = (("rpf_greedy", "rpf", "greedy"), ("rpf_safe", "rpf", "safe"), ("dqn", "dqn", "greedy"))


def fingerprint(rpf_checkpoint: Path, dqn_checkpoint: Path, cfg: RunConfig,
                c_v_safe: float | None = None) -> dict[str, Any]:
    """{"test_episodes": {agent: summary subset}, "ood": [case x agent rows]} for the two checkpoints.
    The threshold: `c_v_safe`, else the RPF model's calibration (policy/threshold.resolve).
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


def _step_margin(step, rule: str, threshold: float) -> tuple[float, float]:
    """(q_gap, c_v_gap) of one recorded decision: the best against the runner-up action's mean Q
    relative to the best, among the actions its rule chose from (the Decision's candidates: the
    legal ones, and for safe those under the threshold), and for the safe
    rule the smallest |c_v - c_v_safe| / c_v_safe over all actions (inf where undefined)."""
    q, cv = np.asarray(step.q_mean), np.asarray(step.cv)
    allowed = np.asarray(step.candidates, dtype=bool)          # what the rule chose among (policy/rules.py)
    c_v_gap = math.inf
    if rule == "safe" and np.isfinite(cv).any():
        c_v_gap = float(np.nanmin(np.abs(cv - threshold))) / threshold
    top = np.sort(q[allowed])[::-1]
    q_gap = float((top[0] - top[1]) / max(abs(top[0]), 1e-12)) if top.size > 1 else math.inf
    return q_gap, c_v_gap


def _actors(rpf_checkpoint: Path, dqn_checkpoint: Path, cfg: RunConfig, threshold):
    """(agent, rule, PolicyActor) for each of AGENTS, in their order."""
    for agent, algo, rule in AGENTS:
        ck = read_acting_checkpoint(rpf_checkpoint if algo == "rpf" else dqn_checkpoint)
        yield agent, rule, PolicyActor(ck.net, rule, cfg.agent, c_v_safe=threshold, legal_lanes=ck.legal_lanes)


def decision_margins(rpf_checkpoint: Path, dqn_checkpoint: Path, cfg: RunConfig,
                     c_v_safe: float | None = None) -> dict[str, dict[str, float]]:
    """How close the fingerprint's test-episode decisions came to going the other way, per agent:
    the smallest `q_gap` and, for the safe rule, `c_v_gap` of _step_margin over their steps (an
    action whose c_v sits at the threshold can be allowed on one CPU and not on another)."""
    threshold = resolve(cfg.agent, c_v_safe, read_acting_checkpoint(rpf_checkpoint).calibration)
    out: dict[str, dict[str, float]] = {}
    env = HighwayEnv(cfg.env)
    try:
        for agent, rule, actor in _actors(rpf_checkpoint, dqn_checkpoint, cfg, threshold):
            q_gap, c_v_gap = math.inf, math.inf
            for seed in TEST_SEEDS[:N_EPISODES]:
                for step in run_episode(env, actor, seed=seed, record_q=True).steps:
                    q, c = _step_margin(step, rule, threshold.value)
                    q_gap, c_v_gap = min(q_gap, q), min(c_v_gap, c)
            out[agent] = {"q_gap": q_gap, **({"c_v_gap": c_v_gap} if rule == "safe" else {})}
    finally:
        env.close()
    return out


def divergences(reference: tuple[Path, Path], other: tuple[Path, Path], cfg: RunConfig,
                c_v_safe: float) -> list[dict[str, Any]]:
    """Where the agents of `other` (RPF, DQN checkpoints) first act differently from those of
    `reference` in the fingerprint's episodes (the test episodes; for greedy, run on to the value
    calibration's horizon, which they begin), on this CPU: one dict per differing episode with
    its agent, seed, step and the reference decision's margin there (min of _step_margin).
    A margin below TIE_TOL is a tie that rounding decides; a larger one is a change of behaviour."""
    threshold = resolve(cfg.agent, c_v_safe, None)
    horizon = max(cfg.env.max_steps, cfg.eval.value_horizon if cfg.eval.value_episodes else 0)
    env = HighwayEnv(value_env_config(cfg.env, horizon))
    out: list[dict[str, Any]] = []
    try:
        pairs = zip(_actors(*reference, cfg, threshold), _actors(*other, cfg, threshold))
        for (agent, rule, ref_actor), (_, _, other_actor) in pairs:
            for i, seed in enumerate(TEST_SEEDS[:N_EPISODES]):
                steps = horizon if rule == "greedy" and i < cfg.eval.value_episodes else cfg.env.max_steps
                a = run_episode(env, ref_actor, seed=seed, max_steps=steps, record_q=True).steps
                b = run_episode(env, other_actor, seed=seed, max_steps=steps, record_q=True).steps
                t = next((j for j, (x, y) in enumerate(zip(a, b)) if x.action != y.action), None)
                if t is None and len(a) != len(b):
                    t = min(len(a), len(b))
                if t is not None:
                    margin = min(_step_margin(a[t], rule, threshold.value)) if t < len(a) else math.inf
                    out.append({"agent": agent, "seed": seed, "step": t, "margin": margin})
    finally:
        env.close()
    return out


def unexplained(diffs: list[str], divs: list[dict[str, Any]]) -> list[str]:
    """The differences of `compare` that no tie explains: those outside the test episodes of an
    agent that changed an action only where its decision was within TIE_TOL (divergences); a
    discrete difference of the OOD case, or a float drift without any changed action, stays."""
    tied = {d["agent"] for d in divs if d["margin"] < TIE_TOL}
    changed = {d["agent"] for d in divs if d["margin"] >= TIE_TOL}
    ok = tied - changed
    return [d for d in diffs if not any(d.startswith(f".test_episodes.{agent}.") for agent in ok)]
