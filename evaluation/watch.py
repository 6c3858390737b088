"""Evaluating checkpoints: one at a time (`CheckpointEvaluator`), or every new one a training
run writes (`watch`), each appended as a row to RUN_DIR/eval/history.csv.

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
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rpf.actors.environment_loop import run_test_episodes
from rpf.actors.policy_actor import PolicyActor
from rpf.common.c_v_safe import (
    Calibration,
    CalibrationError,
    calibrated_value,
    file_sha256,
    read_run_threshold,
    resolve,
    write_calibration,
    write_run_threshold,
)
from rpf.common.checkpoint_file import ActingCheckpoint, CheckpointError, read_acting_checkpoint
from rpf.common.config import RunConfig
from rpf.common.episode_seeds import TEST_SEEDS
from rpf.common.run_dir import RunDir, nominal_transitions
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.board import EvalBoard
from rpf.evaluation.outputs import read_history, sumo_driver_returns, write_csv, write_json
from rpf.evaluation.summaries import episode_rows, step_rows, summarise
from rpf.evaluation.value_calibration import VALUE_KEYS, reference_values, step_values, value_env_config
from rpf.highway.env import HighwayEnv

log = logging.getLogger(__name__)
HISTORY_COLUMNS = ["checkpoint", "transitions", "nominal_transitions", "updates", "algo", "seed", "k", "policy",
                   "c_v_safe", "c_v_safe_source", "c_v_safe_calibrated",
                   "n_episodes", "collision_free_share", "normalised_return", "mean_return",
                   "sumo_mean_return", "cv_mean", "cv_std", "cv_p1", "cv_p99", "cv_max", "cv_nonfinite",
                   "fallback_share", "collisions", "off_road", "near_time_gap", "near_emergency_brake",
                   "lane_changes", *VALUE_KEYS, "wall_s", "evaluated_at"]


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
        `c_v_safe` if given, else as common/c_v_safe.resolve finds it for this model (the summary
        says which); a greedy evaluation of an ensemble also gives the model's calibration
        (summary key c_v_safe_calibrated; `calibration_of` makes it a Calibration)."""
        t0 = time.perf_counter()
        ck = read_acting_checkpoint(path)
        threshold = resolve(self.cfg.agent, c_v_safe, ck.calibration)
        if rule == "safe" and threshold.source == "paper":
            log.warning("%s has no c_v_safe calibration: the safe policy uses the paper's %g "
                        "(rpf-eval --calibrate --checkpoint %s calibrates it)", Path(path).name, threshold.value, path)
        actor = PolicyActor(ck.net, rule, self.cfg.agent, c_v_safe=threshold, name=f"{ck.algo}_{rule}",
                            legal_lanes=ck.legal_lanes)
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
        summary.update(summarise(results, self.sumo_returns))
        summary.update(values)
        summary["c_v_safe_calibrated"] = _calibrated(ck, rule, summary["cv_mean"])
        summary["wall_s"] = time.perf_counter() - t0
        summary["evaluated_at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        if out_dir is not None:
            d = Path(out_dir) / Path(path).stem / rule
            write_json(d / "summary.json", summary)
            write_csv(d / "episodes.csv", episode_rows(results, self.sumo_returns))
            if write_steps:
                write_csv(d / "steps.csv", step_rows(results))
        return summary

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


def _calibrated(ck: ActingCheckpoint, rule: str, cv_mean: float | None) -> float | None:
    """What this evaluation calibrates c_v_safe to: greedy evaluations of ensembles only."""
    if rule != "greedy" or ck.k < 2 or cv_mean is None or not (math.isfinite(cv_mean) and cv_mean > 0):
        return None
    return calibrated_value(cv_mean)


def calibration_of(summary: dict[str, Any], path: Path) -> Calibration | None:
    """The Calibration a greedy evaluation's summary gives the checkpoint at `path` (None: none)."""
    if summary.get("c_v_safe_calibrated") is None:
        return None
    return Calibration(c_v_safe=summary["c_v_safe_calibrated"], cv_mean=float(summary["cv_mean"]),
                       n_episodes=int(summary["n_episodes"]), checkpoint=Path(path).name,
                       transitions=summary.get("transitions"), sha256=file_sha256(Path(path)))


def record_calibration(run_dir: RunDir, cal: Calibration, path: Path) -> None:
    """During training: the checkpoint's calibration beside it, and the run's threshold
    (status/c_v_safe.json) when this checkpoint is the newest calibrated."""
    write_calibration(path, cal)
    try:
        current = read_run_threshold(run_dir.c_v_safe)
    except CalibrationError as e:
        log.warning("replacing a damaged run threshold: %s", e)
        current = None
    if current is None or (cal.transitions or 0) >= (current.transitions or 0):
        write_run_threshold(run_dir.c_v_safe, cal)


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
