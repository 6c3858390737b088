"""The evaluator's TensorBoard curves: test results against the nominal evaluation point.

Why from history.csv: eval/history.csv is the durable record the evaluator appends to, so the
curves are written from it, in order of their step.  The evaluator takes the newest checkpoint
first when it lags, and TensorBoard drops a tag's later points when an earlier step follows them
(common/tensorboard_log.py).  So a point is written only once every older checkpoint is
evaluated, and a restarted evaluator goes on after the last step it wrote (`InOrder`).  With each
newest point come the run's figures (learning curves, c_v over training) as images.
"""
from __future__ import annotations

import logging
import math
import tempfile
from collections.abc import Iterable
from pathlib import Path

from rpf.common.config import LearnerConfig, RunConfig, load_config
from rpf.common.run_dir import RunDir, nominal_transitions, transitions_of_checkpoint
from rpf.common.tensorboard_log import InOrder, RunBoard
from rpf.evaluation.outputs import one_per_point, read_history, to_float
from rpf.policy.registered_rule import registered_rule
from rpf.policy.rules import rule_label

log = logging.getLogger(__name__)

GREEDY = {            # tag -> history.csv column of the greedy (ensemble-mean) evaluation
    "eval/collision_free_share": "collision_free_share",
    "eval/normalised_return": "normalised_return",
    "eval/mean_return": "mean_return",
    "eval/cv_mean": "cv_mean",
    "eval/cv_p1": "cv_p1",
    "eval/cv_p99": "cv_p99",
    "eval/c_v_safe_calibrated": "c_v_safe_calibrated",
    "eval/value/overestimation_ratio": "overestimation_ratio",
    "eval/value/predicted_start_value": "value_predicted_mean",
    "eval/value/reference_start_value": "value_reference_mean",
    "eval/value/q_chosen_mean": "q_chosen_mean",
    "eval/value/q_realised_value": "q_realised_value",
    "eval/value/q_above_bound_share": "q_above_bound_share",
    "eval/value/member_offset_std": "member_offset_std",
    "eval/value/member_offset_share": "member_offset_share",
    "eval/lane_change_earliest_reversal_share": "lane_change_earliest_reversal_share",
}
SAFE = {              # ... of the safe policy's, at the model's threshold
    "eval/safe/collision_free_share": "collision_free_share",
    "eval/safe/normalised_return": "normalised_return",
    "eval/safe/fallback_share": "fallback_share",
    "eval/safe/c_v_safe": "c_v_safe",
}


def _number(v: str | None) -> float | None:
    x = to_float(v)
    return x if math.isfinite(x) else None


class EvalBoard:
    """rpf-eval --watch's event file in RUN_DIR/tb, written from history.csv in step order."""

    def __init__(self, cfg: RunConfig, run_dir: RunDir, figures: bool = True):
        self.cfg, self.run_dir, self.figures = cfg, run_dir, figures
        self.order = InOrder(run_dir.tb_dir / ".eval_written.json")
        self.board = RunBoard(run_dir.tb_dir, "eval")
        self.board.text("eval/safe/rule", "the safe policy's rule: SPEC §6's registered one "
                        f"({registered_rule(1.0).name}/{registered_rule(1.0).fallback}) where the checkpoint has its "
                        f"calibrated theta (CKPT_STEM.safe_rule.json), else {rule_label(None)} at the model's "
                        "c_v_safe; each evaluation's summary.json names it (safe_rule)")
        self.interval = load_config(run_dir.config).learner.checkpoint_every if run_dir.config.exists() else \
            LearnerConfig().checkpoint_every

    def points(self) -> list[tuple[int, dict[str, float | None]]]:
        """(nominal step, scalars) of every evaluated checkpoint in history.csv, in step order."""
        by_step: dict[int, dict[str, dict]] = {}
        for (step, policy), row in one_per_point(read_history(self.run_dir.eval_history), self.interval).items():
            by_step.setdefault(step, {})[policy] = row                                  # the first of a point
        out = []
        for step in sorted(by_step):
            rows = by_step[step]
            if "greedy" not in rows:
                continue
            values = {tag: _number(rows["greedy"].get(col)) for tag, col in GREEDY.items()}
            n = _number(rows["greedy"].get("n_episodes"))
            lane_changes = _number(rows["greedy"].get("lane_changes"))
            values["eval/lane_changes_per_episode"] = None if not n or lane_changes is None else lane_changes / n
            if "safe" in rows:
                values.update({tag: _number(rows["safe"].get(col)) for tag, col in SAFE.items()})
            out.append((step, values))
        return out

    def sync(self, pending: Iterable[Path] = ()) -> int:
        """Write the points not yet written that no pending (older, unevaluated) checkpoint
        precedes; returns how many."""
        limit = min((nominal_transitions(t, self.interval) for t in
                     (transitions_of_checkpoint(p) for p in pending) if t is not None), default=math.inf)
        written = 0
        for step, values in self.points():
            if step <= self.order.last:
                continue
            if step >= limit:
                break
            self.board.scalars(step, values)
            self.order.done(step)
            written += 1
        if written:
            if self.figures:
                self._figures(self.order.last)
            self.board.flush()
        return written

    def _figures(self, step: int) -> None:
        """The run's learning curves and c_v over training so far, as images at `step`."""
        from rpf.evaluation.figures import (
            collect_histories,
            plot_cv_evolution,
            plot_learning_curves,
            plot_value_calibration,
            run_threshold,
        )

        groups = collect_histories([self.run_dir.root])
        if not groups:
            return
        with tempfile.TemporaryDirectory(prefix="rpf-tb-") as tmp:
            for tag, path in (("figures/learning_curves", plot_learning_curves(groups, Path(tmp) / "l.png")),
                              ("figures/cv_evolution", plot_cv_evolution(groups, Path(tmp) / "c.png",
                                                                        run_threshold(self.cfg, [self.run_dir.root]))),
                              ("figures/value_calibration", plot_value_calibration(groups, Path(tmp) / "v.png",
                                                                                  self.cfg.agent.gamma))):
                self.board.image(tag, path.read_bytes(), step)

    def close(self) -> None:
        self.board.close()
