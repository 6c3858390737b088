"""`rpf-eval --calibrate-rule`: a model's threshold for the registered safe rule, set in closed loop.

The rule's shape is SPEC §6's decision (policy/registered_rule.REGISTERED); its one number is set
for each model the way the fourth registered run set it (evaluation/ood/closed_loop.py): greedy
records the 100 test episodes and N_FRESH fresh in-distribution episodes (clean starts, seeds from
CALIBRATION_SEED_BASE + 100,000 x CALIBRATION_BENCH_SEED), the detectors are fitted on the test
episodes' record where the model has no fit yet, and theta is the smallest of the episodes' greedy
maxima at which the rule itself, driving them, departs on at most TARGET of their decisions.  The
same seeds as the registered run: the shipped models' files regenerate to the bit
(tests/test_registered_rule.py).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from rpf.actors.environment_loop import EpisodeResult, run_episode
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import RunConfig
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.ood import precheck
from rpf.evaluation.ood.benchmark import episode_arrays
from rpf.evaluation.ood.closed_loop import Stopped, calibrate, departures
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.detectors import fit_detectors, read_detectors, write_detectors
from rpf.policy.registered_rule import (
    FRESH_SEEDS,
    N_FRESH,
    TARGET,
    registered_rule,
    write_rule,
)
from rpf.policy.rules import SafeRule
from rpf.policy.threshold import resolve

log = logging.getLogger(__name__)


__all__ = ["Stopped", "calibrate_rule", "calibration_seeds"]


def _arrays(results: list[EpisodeResult]) -> dict[str, np.ndarray]:
    """The recorded episodes' steps as arrays, with each step's episode index (as the benchmark keeps them)."""
    each = [episode_arrays(r) for r in results]
    out = {k: np.concatenate([a[k] for a in each]) for k in ("q", "obs", "legal")}
    out["episode"] = np.concatenate([np.full(len(r.steps), i, np.int32) for i, r in enumerate(results)])
    return out


def calibration_seeds(cfg: RunConfig) -> list[int]:
    """The fresh calibration episodes' seeds: the first N_FRESH clean ones from the registered base."""
    env = HighwayEnv(cfg.env, ego_driver="sumo")
    try:
        seeds, _ = precheck.clean_seeds(FRESH_SEEDS, N_FRESH, env)
    finally:
        env.close()
    return seeds


def calibrate_rule(cfg: RunConfig, path: Path, stop: ShutdownFlag | None = None,
                   env: HighwayEnv | None = None) -> tuple[SafeRule, dict[str, Any]]:
    """The registered rule with this model's theta, and how it was set; both files written beside
    the checkpoint (CKPT_STEM.safe_rule.json, and CKPT_STEM.detectors.json where there was none).
    `env`: an agent env to run on (the evaluator's; None: one is opened and closed here).
    ValueError for a single network; Stopped when `stop` is set."""
    path = Path(path)
    ck = read_acting_checkpoint(path)
    if ck.k < 2:
        raise ValueError(f"{path.name} is a K={ck.k} network: the safe rule's detectors need an ensemble")
    threshold = resolve(cfg.agent, None, ck.calibration)
    seeds = list(TEST_SEEDS) + calibration_seeds(cfg)
    own = env is None
    env = HighwayEnv(cfg.env) if own else env
    try:
        def episode(actor: PolicyActor, seed: int) -> EpisodeResult:
            if stop is not None and stop.requested:
                raise Stopped
            return run_episode(env, actor, seed=seed, max_steps=cfg.env.max_steps, record_q=True)

        greedy = PolicyActor(ck.net, "greedy", cfg.agent, c_v_safe=threshold, legal_lanes=ck.legal_lanes)
        records = [episode(greedy, s) for s in seeds]
        fitted = read_detectors(path)
        if fitted is None:
            test = _arrays(records[:len(TEST_SEEDS)])
            fitted = fit_detectors(test["q"], test["obs"], test["legal"])
            write_detectors(path, fitted)
        arrays = _arrays(records)
        lengths = np.array([r.length for r in records])

        def run(rule: SafeRule, idx) -> tuple[int, int]:
            actor = PolicyActor(ck.net, "safe", cfg.agent, c_v_safe=threshold, legal_lanes=ck.legal_lanes,
                                safe_rule=rule, detectors=fitted, env_cfg=cfg.env)
            got = [episode(actor, seeds[i]) for i in idx]
            return sum(departures(r.steps) for r in got), sum(r.length for r in got)

        rule, found = calibrate(registered_rule(1.0), arrays, lengths, fitted, ck.legal_lanes, run, TARGET)
    finally:
        if own:
            env.close()
    how = {"method": "closed loop (evaluation/ood/closed_loop.py)", "target": TARGET,
           "departure_share": found["closed_loop_share"], "episodes": len(seeds), "test_episodes": len(TEST_SEEDS),
           "fresh_seeds": seeds[len(TEST_SEEDS):], "episodes_alarmed": found["episodes_alarmed"],
           "trials": found["trials"]}
    write_rule(path, rule, how)
    log.info("%s: %s at theta %.6g (closed-loop departures %.4f%% of %d episodes' decisions)", path.name,
             rule.name, rule.theta, 100 * found["closed_loop_share"], len(seeds))
    return rule, how
