"""What the periodic evaluator (`rpf-eval --watch`) exports to Prometheus (names and meaning:
common/metric_names.py EVAL): the figures of the newest evaluation, read at scrape time."""
from __future__ import annotations

import logging
import threading
from typing import Any

from rpf.common.config import RunConfig
from rpf.common.metric_names import EVAL
from rpf.common.metrics import ProcessMetrics
from rpf.common.run_dir import RunDir
from rpf.evaluation.outputs import read_history
from rpf.policy.rules import rule_label

log = logging.getLogger(__name__)


EVAL_FIELDS = ("collision_free_share", "normalised_return", "cv_mean", "cv_p1", "cv_p99", "fallback_share",
               "transitions", "wall_s", "c_v_safe", "c_v_safe_calibrated", "overestimation_ratio",
               "q_above_bound_share")


class EvalMetrics:
    """The figures of the newest evaluation per policy rule ("greedy", "safe": bounded), from
    the summaries CheckpointEvaluator returns or, after a restart, history.csv's last row."""

    def __init__(self, metrics: ProcessMetrics, rules: tuple[str, ...] = ("greedy",)):
        self._lock = threading.Lock()
        self.last: dict[str, dict[str, float]] = {}
        self.sources: dict[str, str] = {}          # policy -> source of its c_v_safe (policy/threshold.SOURCES)
        self.calibrated: float | None = None       # the newest greedy evaluation's calibration
        self.safe_rule = rule_label(None)          # the newest safe evaluation's rule (evaluator.safe_rule_of)
        self.evaluations = {r: 0 for r in rules}
        metrics.add(self.read, EVAL)

    def on_summary(self, summary: dict[str, Any]) -> None:
        """A finished evaluation (CheckpointEvaluator.evaluate's summary)."""
        self._set(summary)
        with self._lock:
            self.evaluations[summary["policy"]] = self.evaluations.get(summary["policy"], 0) + 1
            if summary["policy"] == "safe" and summary.get("safe_rule"):
                self.safe_rule = str(summary["safe_rule"])

    def on_history_row(self, row: dict[str, str]) -> None:
        """A row of eval/history.csv (strings): what a restarted evaluator showed last."""
        self._set({"policy": row["policy"], "c_v_safe_source": row.get("c_v_safe_source", ""),
                   **{f: row.get(f, "") for f in EVAL_FIELDS}})

    def _set(self, summary: dict[str, Any]) -> None:
        values = {f: _number(summary.get(f)) for f in EVAL_FIELDS}
        policy = str(summary["policy"])
        with self._lock:
            self.last[policy] = values
            self.sources[policy] = str(summary.get("c_v_safe_source") or "")
            if values["c_v_safe_calibrated"] is not None:
                self.calibrated = values["c_v_safe_calibrated"]

    def read(self) -> dict[str, Any]:
        with self._lock:
            out: dict[str, Any] = {f: {p: v[f] for p, v in self.last.items()} for f in EVAL_FIELDS}
            out["c_v_safe"] = {(p, self.sources[p]): v["c_v_safe"] for p, v in self.last.items()
                               if v["c_v_safe"] is not None and self.sources.get(p)}
            out["c_v_safe_calibrated"] = self.calibrated
            out["safe_rule"] = self.safe_rule
            out["evaluations"] = dict(self.evaluations)
        return out


def serve_eval_metrics(cfg: RunConfig, run_dir: RunDir, rules: tuple[str, ...]) -> tuple[ProcessMetrics, EvalMetrics]:
    """rpf-eval --watch's endpoint (metrics.port; 0: none), showing history.csv's newest row
    of each rule until the first evaluation of this process.  Raises MetricsError."""
    metrics = ProcessMetrics("eval", cfg.metrics)
    ev = EvalMetrics(metrics, rules)
    history = read_history(run_dir.eval_history)
    for rule in rules:
        rows = [r for r in history if r.get("policy") == rule]
        if rows:
            try:
                ev.on_history_row(rows[-1])
            except ValueError as e:                 # shown from the next evaluation on instead
                log.warning("%s: newest %s row not shown as metrics: %s", run_dir.eval_history, rule, e)
    metrics.serve()
    return metrics, ev


def _number(v: Any) -> float | None:
    """A summary or CSV value as a float (NaN stays NaN: c_v of a K=1 checkpoint); None if absent."""
    if v is None or v == "":
        return None
    return float(v)
