"""The evaluator: one checkpoint's test episodes (SPEC §4), its summary, and its calibration.

`CheckpointEvaluator` keeps the SUMO driver's returns (cached) and one agent env across
checkpoints, so `rpf-eval`, the run's periodic evaluator (evaluation/watch.py) and the results
scripts evaluate every model the same way.  The greedy evaluation of an ensemble also gives
the model's c_v_safe (policy/threshold.py: calibrates_to, calibration_of).
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from rpf.actors.environment_loop import run_test_episodes
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import RunConfig
from rpf.common.run_dir import nominal_transitions
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.outputs import sumo_driver_returns, write_csv, write_json
from rpf.evaluation.summaries import episode_rows, step_rows, summarise
from rpf.evaluation.value_calibration import reference_values, step_values, value_env_config
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.detectors import read_detectors
from rpf.policy.registered_rule import read_rule
from rpf.policy.rules import SafeRule, rule_label
from rpf.policy.threshold import Calibration, calibrates_to, calibration_of, resolve, write_calibration

log = logging.getLogger(__name__)


def eval_seeds(n_episodes: int) -> list[int]:
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int) or not 1 <= n_episodes <= len(TEST_SEEDS):
        raise ValueError(f"the number of test episodes must be in 1..{len(TEST_SEEDS)}, got {n_episodes!r}")
    return list(TEST_SEEDS[:n_episodes])


class CheckpointEvaluator:
    """The SUMO driver's returns (cached) and one agent env, kept across checkpoints: libsumo
    allows one env per process, so do not open another HighwayEnv while this one lives."""

    def __init__(self, cfg: RunConfig, cache_dir: Path, n_episodes: int | None = None,
                 progress: bool = False, stop: ShutdownFlag | None = None):
        self.cfg, self.progress, self.stop = cfg, progress, stop
        self.seeds = eval_seeds(cfg.eval.n_episodes if n_episodes is None else n_episodes)
        self.sumo_returns = sumo_driver_returns(cfg.env, self.seeds, cache_dir, progress=progress)
        # one env for the test episodes (cfg.env.max_steps each) and the value calibration's longer
        # ones: the run's road made long enough, the same for the first max_steps steps
        self.value_seeds = self.seeds[:cfg.eval.value_episodes]
        self.env = HighwayEnv(value_env_config(cfg.env, cfg.eval.value_horizon if self.value_seeds else 0))

    def evaluate(self, path: Path, rule: str = "greedy", c_v_safe: float | None = None,
                 out_dir: Path | None = None, write_steps: bool = True) -> dict[str, Any] | None:
        """Evaluate one checkpoint; write summary.json, episodes.csv (and steps.csv) under
        out_dir/<checkpoint stem>/<rule>/.  None when interrupted by `stop`.  The threshold:
        `c_v_safe` if given, else as policy/threshold.resolve finds it for this model (the summary
        says which); a greedy evaluation of an ensemble also gives the model's calibration
        (summary key c_v_safe_calibrated; `calibration_of` makes it a Calibration)."""
        t0 = time.perf_counter()
        ck = read_acting_checkpoint(path)
        threshold = resolve(self.cfg.agent, c_v_safe, ck.calibration)
        if rule == "safe" and threshold.source == "paper":
            log.warning("%s has no c_v_safe calibration: the safe policy uses the paper's %g "
                        "(rpf-eval --calibrate --checkpoint %s calibrates it)", Path(path).name, threshold.value, path)
        safe_rule, fitted, rule_source = self.safe_rule_of(path, rule, c_v_safe)
        actor = PolicyActor(ck.net, rule, self.cfg.agent, c_v_safe=threshold, name=f"{ck.algo}_{rule}",
                            legal_lanes=ck.legal_lanes, safe_rule=safe_rule, detectors=fitted, env_cfg=self.cfg.env)
        results = run_test_episodes(self.env, actor, self.seeds, progress=self.progress, stop=self.stop,
                                    desc=f"{Path(path).name} {rule}", max_steps=self.cfg.env.max_steps)
        if len(results) < len(self.seeds):
            return None
        env_cfg = self.cfg.env
        values = step_values(results, self.cfg.agent.gamma, round(env_cfg.lc_duration / env_cfg.step_length))
        if rule == "greedy" and self.value_seeds:          # the value calibration (evaluation/value_calibration.py)
            ref = reference_values(self.env, actor, self.value_seeds, self.cfg.eval.value_horizon,
                                   self.cfg.agent.gamma, self.stop)
            if ref is None:
                return None
            values.update(ref)
        summary: dict[str, Any] = {"checkpoint": Path(path).name, "path": str(path),
                                   "transitions": ck.transitions, "updates": ck.updates, "algo": ck.algo,
                                   "nominal_transitions": None if ck.transitions is None else
                                   nominal_transitions(ck.transitions, self.cfg.learner.checkpoint_every),
                                   "seed": ck.seed, "k": ck.k, "policy": rule, **threshold.as_dict(),
                                   "c_v_min": self.cfg.agent.c_v_min, "seeds": self.seeds}
        if rule == "safe":
            summary.update(safe_rule=rule_label(safe_rule), safe_rule_theta=threshold.value if safe_rule is None
                           else safe_rule.theta, safe_rule_source=rule_source)
        summary.update(summarise(results, self.sumo_returns))
        summary.update(values)
        summary["c_v_safe_calibrated"] = calibrates_to(ck.k, rule, summary["cv_mean"])
        summary["wall_s"] = time.perf_counter() - t0
        summary["evaluated_at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        if out_dir is not None:
            d = Path(out_dir) / Path(path).stem / rule
            write_json(d / "summary.json", summary)
            write_csv(d / "episodes.csv", episode_rows(results, self.sumo_returns))
            if write_steps:
                write_csv(d / "steps.csv", step_rows(results))
        return summary

    def safe_rule_of(self, path: Path, rule: str, c_v_safe: float | None) -> tuple[SafeRule | None, Any, str]:
        """(rule, detectors' fit, source) of the safe policy for this model: SPEC §6's registered rule
        with the model's theta (CKPT_STEM.safe_rule.json) when eval.safe_rule is "registered", no
        threshold was given and the model has its files; otherwise None, the paper's rule at c_v_safe."""
        if rule != "safe":
            return None, None, ""
        if c_v_safe is not None:
            return None, None, "paper's rule: --c-v-safe given"
        if self.cfg.eval.safe_rule == "paper":
            return None, None, "paper's rule: eval.safe_rule = paper"
        found, fitted = read_rule(path), read_detectors(path)
        if found is None or fitted is None:
            log.warning("%s has no calibrated registered rule: the safe policy uses the paper's rule at c_v_safe "
                        "(rpf-eval --calibrate-rule --checkpoint %s sets it)", Path(path).name, path)
            return None, None, "paper's rule: no CKPT_STEM.safe_rule.json"
        return found, fitted, f"registered: {Path(path).stem}.safe_rule.json"

    def calibrate(self, path: Path) -> Calibration | None:
        """The model's c_v_safe the paper's way (a greedy evaluation on the test episodes),
        written beside its checkpoint; None when interrupted."""
        summary = self.evaluate(path, "greedy")
        if summary is None:
            return None
        cal = calibration_of(summary, Path(path))
        if cal is None:
            raise ValueError(f"{Path(path).name} is a K={summary['k']} network: c_v, and so c_v_safe, needs "
                             f"an ensemble")
        write_calibration(Path(path), cal)
        return cal

    def close(self) -> None:
        self.env.close()
