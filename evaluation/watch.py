"""The run's periodic evaluator: every new checkpoint a training run writes (`watch`), evaluated
by evaluation/evaluator.py and appended as a row to RUN_DIR/eval/history.csv.

Why a separate long-running process: evaluating 100 episodes costs a few seconds of CPU that
the learner should not pay.  `watch` polls RUN_DIR/checkpoints, evaluates the newest
checkpoint not yet in history.csv first (so a lagging evaluator reports the current state
of training), then goes back for the older ones it skipped; a restart re-reads history.csv
and evaluates only what is missing.  A checkpoint that cannot be read is logged once and
left out (retried after a restart).
"""
from __future__ import annotations

import csv
import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rpf.common.checkpoint_file import CheckpointError
from rpf.common.run_dir import RunDir
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.board import EvalBoard
from rpf.evaluation.evaluator import CheckpointEvaluator
from rpf.evaluation.outputs import read_history
from rpf.evaluation.rule_calibration import Stopped, calibrate_rule
from rpf.evaluation.value_calibration import VALUE_KEYS
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.registered_rule import read_rule
from rpf.policy.threshold import (
    calibration_of,
    record_calibration,
)

log = logging.getLogger(__name__)
HISTORY_COLUMNS = ["checkpoint", "transitions", "nominal_transitions", "updates", "algo", "seed", "k", "policy",
                   "c_v_safe", "c_v_safe_source", "c_v_safe_calibrated",
                   "n_episodes", "collision_free_share", "normalised_return", "mean_return",
                   "sumo_mean_return", "cv_mean", "cv_std", "cv_p1", "cv_p99", "cv_max", "cv_nonfinite",
                   "fallback_share", "collisions", "off_road", "near_time_gap", "near_emergency_brake",
                   "lane_changes", *VALUE_KEYS, "wall_s", "evaluated_at"]


def final_needs_rule(cfg, summary: dict[str, Any], path: Path) -> bool:
    """Whether this is the run's final ensemble checkpoint (transitions >= learner.total_transitions)
    without its registered rule's theta: the model a run delivers gets its own (policy/registered_rule.py).
    Earlier checkpoints' safe evaluations use the paper's rule: their 300 calibration episodes
    would double each evaluation's cost."""
    return (cfg.eval.safe_rule == "registered" and summary["k"] > 1 and summary.get("transitions") is not None
            and summary["transitions"] >= cfg.learner.total_transitions and read_rule(path) is None)


# ------------------------------------------------------------------------- history
def append_history(path: Path, summary: dict[str, Any]) -> None:
    """Append one row (header first for a new file); flushed and fsync'ed."""
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.exists() or path.stat().st_size == 0
    columns = HISTORY_COLUMNS
    if not new:
        with open(path, newline="") as f:
            header = next(csv.reader(f), None)
        if header and header != HISTORY_COLUMNS:
            log.warning("%s has other columns than this version writes; keeping its header", path)
            columns = header
    row = {c: _cell(summary.get(c)) for c in columns}
    with open(path, "a+", newline="") as f:
        if not new:
            f.seek(0, os.SEEK_END)
            f.seek(f.tell() - 1)
            if f.read(1) != "\n":       # a line cut short by a crash: end it before appending
                f.write("\n")
        w = csv.DictWriter(f, fieldnames=columns)
        if new:
            w.writeheader()
        w.writerow(row)
        f.flush()
        os.fsync(f.fileno())


def _cell(value: Any) -> Any:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "nan" if value is not None else ""
    if isinstance(value, float):
        return repr(value)
    return value


def watch(run_dir: str | Path, evaluator: CheckpointEvaluator, stop: ShutdownFlag, poll_s: float,
          once: bool = False, rule: str = "greedy",
          on_summary: Callable[[dict[str, Any]], None] | None = None, board: EvalBoard | None = None) -> int:
    """Evaluate every checkpoint of RUN_DIR not yet in history.csv, newest first, appending a
    row each (and handing its summary to `on_summary`: the Prometheus gauges); poll every
    `poll_s` s until `stop` (or, with `once`, until none is left).  With rule greedy and
    eval.safe_policy an ensemble's checkpoint is also evaluated with the safe policy at its
    calibrated threshold (a second row).  `board`: the TensorBoard curves, written in step
    order as evaluations complete.  Returns how many checkpoints were evaluated."""
    run_dir = RunDir(run_dir)
    history = run_dir.eval_history
    done = {(r["checkpoint"], r.get("policy", "greedy")) for r in read_history(history)}
    if done:
        log.info("%d checkpoint evaluations already in %s", len(done), history)
    failed: set[str] = set()
    n_done = 0
    while not stop.requested:
        pending = [p for _, p in run_dir.list_checkpoints() if (p.name, rule) not in done and p.name not in failed]
        if board is not None:
            board.sync(pending)
        if not pending:
            if once:
                break
            stop.wait(poll_s)
            continue
        if len(pending) > 1:
            log.info("%d checkpoints pending; evaluating the newest (%s) first, older ones after",
                     len(pending), pending[-1].name)
        path = pending[-1]
        cal = None
        try:
            if rule == "safe" and evaluator.cfg.agent.c_v_safe <= 0 and not read_acting_checkpoint(path).calibration:
                cal = evaluator.calibrate(path)     # a run's safe policy: each model's own threshold
            summary = evaluator.evaluate(path, rule=rule, out_dir=run_dir.eval_dir, write_steps=False)
        except CheckpointError as e:
            log.error("skipping %s: %s", path.name, e)
            failed.add(path.name)
            continue
        if summary is None:
            break                                   # interrupted: this one is not recorded
        cal = cal or calibration_of(summary, path)
        if cal is not None:
            record_calibration(run_dir, cal, path)
        summaries = [summary]
        if rule == "greedy" and evaluator.cfg.eval.safe_policy and summary["k"] > 1:
            if final_needs_rule(evaluator.cfg, summary, path):
                try:
                    calibrate_rule(evaluator.cfg, path, stop, env=evaluator.env)   # the run's model: its own rule
                except Stopped:
                    break                           # interrupted: this checkpoint is evaluated again
            safe = evaluator.evaluate(path, rule="safe", out_dir=run_dir.eval_dir, write_steps=False)
            if safe is None:
                break                               # interrupted: this checkpoint is evaluated again
            summaries.append(safe)
        for s in summaries:
            append_history(history, s)
            if on_summary is not None:
                on_summary(s)
        done.add((path.name, rule))
        n_done += 1
        log.info("%s: collision-free %.2f, normalised return %.3f, c_v mean %.4f (%.1f s)",
                 path.name, summary["collision_free_share"], summary["normalised_return"],
                 summary["cv_mean"], summary["wall_s"])
    if board is not None:
        board.sync([p for _, p in run_dir.list_checkpoints() if (p.name, rule) not in done and p.name not in failed])
    return n_done
