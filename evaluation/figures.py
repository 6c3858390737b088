"""The paper's figures from run directories (`rpf-eval --figures RUN_DIR [RUN_DIR ...]`).

Made from what the evaluator wrote (RUN_DIR/eval/history.csv, RUN_DIR/ood/*.json):
  learning_curves.png   share of collision-free test episodes (dashed) and normalised return
                        (solid) vs training transitions, RPF and DQN, mean and std band over runs
  cv_evolution.png      c_v of the chosen action vs transitions (RPF): mean, std band,
                        percentile 1-99 band (the mean over runs of each run's figures)
  ood_<case>_cv.png     c_v per action over time in an OOD case, ego speed, the c_v_safe line
  ood_<case>_topdown.png  initial state, then DQN and RPF (safe) at the paper's time
  ood_<case>_<agent>.gif  the whole OOD episode
  test_episode.png/.gif initial state of a test episode, and the episode driven by the newest
                        RPF checkpoint (run here: needs SUMO, about a second)
"""
from __future__ import annotations

import json
import logging
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from rpf.common.config import LearnerConfig, RunConfig, load_config
from rpf.common.run_dir import RunDir
from rpf.evaluation.outputs import one_per_point, read_csv, read_history, to_float
from rpf.highway import render
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.spaces import ACTION_NAMES
from rpf.policy.threshold import Threshold, read_run_threshold, resolve

plt = render.plt
log = logging.getLogger(__name__)
logging.getLogger("matplotlib").setLevel(logging.WARNING)     # its INFO lines are noise here
ALGO_COLOURS = {"rpf": "tab:blue", "dqn": "tab:orange"}


def collect_histories(run_dirs: list[Path], policy: str = "greedy") -> dict[str, list[dict[int, dict]]]:
    """algo -> one {nominal transitions: row} per run (rows of `policy` only).  Keyed by the
    evaluation point (common/run_dir.nominal_transitions of the run's own interval), not the
    exact count, so that runs of different seeds line up; of two rows of one run at one point
    (a final checkpoint at shutdown) the earlier is kept."""
    groups: dict[str, list[dict[int, dict]]] = defaultdict(list)
    for d in run_dirs:
        layout = RunDir(d)
        interval = load_config(layout.config).learner.checkpoint_every if layout.config.exists() else \
            LearnerConfig().checkpoint_every
        per_algo: dict[str, dict[int, dict]] = defaultdict(dict)
        for (point, row_policy), row in one_per_point(read_history(layout.history), interval).items():
            if row_policy == policy:
                per_algo[row["algo"]][point] = row
        for algo, rows in per_algo.items():
            groups[algo].append(rows)
    return dict(groups)


def across_runs(runs: list[dict[int, dict]], column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(transitions, mean, std) of `column` over the runs that have each transition count."""
    xs = sorted({t for r in runs for t in r})
    mean, std = [], []
    for t in xs:
        vals = np.array([to_float(r[t].get(column)) for r in runs if t in r])
        vals = vals[np.isfinite(vals)]
        mean.append(vals.mean() if vals.size else math.nan)
        std.append(vals.std() if vals.size else math.nan)
    return np.array(xs, dtype=np.float64), np.array(mean), np.array(std)


def plot_learning_curves(groups: dict[str, list[dict[int, dict]]], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    for algo, runs in sorted(groups.items()):
        c = ALGO_COLOURS.get(algo, None)
        for column, ls, label in (("normalised_return", "-", "normalised return"),
                                  ("collision_free_share", "--", "collision-free share")):
            x, m, s = across_runs(runs, column)
            ax.plot(x, m, ls=ls, color=c, label=f"{algo.upper()} {label} ({len(runs)} run{'s' * (len(runs) > 1)})",
                    marker="." if len(x) < 20 else None)
            ax.fill_between(x, m - s, m + s, color=c, alpha=0.2, lw=0)
    ax.axhline(1.0, color="grey", lw=0.6, ls=":")
    ax.set_xlabel("training transitions")
    ax.set_ylabel("normalised return / collision-free share")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_value_calibration(groups: dict[str, list[dict[int, dict]]], path: Path, gamma: float) -> Path:
    """Value calibration over training (evaluation/value_calibration.py): the predicted value of
    the start states against the Monte-Carlo reference return, the bound 1 / (1 - gamma), and the
    overestimation ratio on the right axis."""
    fig, ax = plt.subplots(figsize=(7, 4))
    right = ax.twinx()
    for algo, runs in sorted(groups.items()):
        c = ALGO_COLOURS.get(algo, None)
        for column, ls, label in (("value_predicted_mean", "-", "predicted V(s0)"),
                                  ("value_reference_mean", "--", "Monte-Carlo return from s0")):
            x, m, sd = across_runs(runs, column)
            if np.isfinite(m).any():
                ax.plot(x, m, ls=ls, color=c, label=f"{algo.upper()} {label}", marker="." if len(x) < 20 else None)
                ax.fill_between(x, m - sd, m + sd, color=c, alpha=0.15, lw=0)
        x, m, _ = across_runs(runs, "overestimation_ratio")
        if np.isfinite(m).any():
            right.plot(x, m, ls=":", color=c, label=f"{algo.upper()} predicted / reference")
    ax.axhline(1.0 / (1.0 - gamma), color="black", ls="--", lw=0.8, label=f"bound 1/(1-γ) = {1 / (1 - gamma):g}")
    right.axhline(1.0, color="grey", ls=":", lw=0.6)
    ax.set_xlabel("training transitions")
    ax.set_ylabel("value of the start state")
    right.set_ylabel("overestimation ratio")
    lines = ax.get_legend_handles_labels()
    more = right.get_legend_handles_labels()
    ax.legend(lines[0] + more[0], lines[1] + more[1], fontsize=7)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_cv_evolution(groups: dict[str, list[dict[int, dict]]], path: Path, c_v_safe: Threshold) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    drawn = False
    for algo, runs in sorted(groups.items()):
        x, m, _ = across_runs(runs, "cv_mean")
        if not np.isfinite(m).any():
            continue                                  # DQN: c_v undefined for K = 1
        _, sd, _ = across_runs(runs, "cv_std")
        _, p1, _ = across_runs(runs, "cv_p1")
        _, p99, _ = across_runs(runs, "cv_p99")
        c = ALGO_COLOURS.get(algo, None)
        ax.fill_between(x, p1, p99, color=c, alpha=0.15, lw=0, label=f"{algo.upper()} percentiles 1-99")
        low = np.maximum(m - sd, np.minimum(p1, m) * 0.5)     # log axis: keep the band above 0
        ax.fill_between(x, low, m + sd, color=c, alpha=0.4, lw=0, label=f"{algo.upper()} mean ± std")
        ax.plot(x, m, color=c, label=f"{algo.upper()} mean c_v of the chosen action")
        drawn = True
    ax.axhline(c_v_safe.value, color="black", ls="--", lw=0.8, label=f"$c_v^{{safe}}$ {c_v_safe.value:g} "
               f"({c_v_safe.source})")
    if not drawn:
        ax.text(0.5, 0.5, "no ensemble run: c_v undefined", transform=ax.transAxes, ha="center")
    ax.set_xlabel("training transitions")
    ax.set_ylabel("$c_v$ of the chosen action")
    ax.set_yscale("log", nonpositive="mask")     # c_v spans 1e-2 (trained) to 1e2 (untrained)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_ood_cv(report: dict[str, Any], steps: list[dict[str, Any]], path: Path) -> Path:
    """c_v of the case's actions over time, the ego's speed (right axis), and c_v_safe."""
    t = np.array([to_float(s["t"]) for s in steps], dtype=np.float64)
    fig, ax = plt.subplots(figsize=(7, 4))
    for a in report["plotted_actions"]:
        ax.plot(t, [to_float(s.get(f"cv_{a}")) for s in steps], label=ACTION_NAMES[a], marker=".", ms=3)
    ax.axhline(report["c_v_safe"], color="black", ls="--", lw=0.8, label="$c_v^{safe}$")
    fb = [to_float(s["t"]) for s in steps if int(s["fell_back"])]
    if fb:
        ax.plot(fb, [report["c_v_safe"]] * len(fb), "kx", ms=4, label="fallback to a_safe")
    ax.set_yscale("log", nonpositive="mask")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("$c_v$ per action")
    ax.set_title(f"{report['case']}: {report['agent']}" + (" (collision)" if report["collision"] else ""), fontsize=9)
    ax2 = ax.twinx()
    ax2.plot(t, [to_float(s["ego_speed"]) for s in steps], color="tab:gray", ls="-.", label="$v_{x,0}$")
    ax2.set_ylabel("ego speed (m/s)")
    ax.legend(fontsize=6, loc="upper left", ncol=2)
    ax2.legend(fontsize=6, loc="upper right")
    return save_figure(fig, path)


def save_figure(fig: Any, path: Path, dpi: int = 150) -> Path:
    """Lay out, write and close a figure (its directory made); returns the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _frame_title(report: dict[str, Any], i: int) -> str:
    end = " - collision" if report["collision"] else " - off the road" if report["off_road"] else ""
    return f"{report['agent']}, t = {i} s" + (end if i == report["steps"] else "")


def ood_figures(ood_dir: Path, out_dir: Path, cfg: RunConfig, gif: bool = True) -> list[Path]:
    """Per case found in ood_dir: the c_v plot of the RPF agent(s), the top-down panels, GIFs."""
    made: list[Path] = []
    by_case: dict[str, dict[str, dict]] = defaultdict(dict)
    for p in sorted(ood_dir.glob("*_*.json")):
        if p.name == "summary.json":
            continue
        report = json.loads(p.read_text())
        by_case[report["case"]][report["agent"]] = report
    for case, reports in sorted(by_case.items()):
        for agent in ("rpf_safe", "rpf_greedy"):
            if agent in reports:
                steps = read_csv(ood_dir / f"{case}_{agent}.csv")
                made.append(plot_ood_cv(reports[agent], steps, out_dir / f"ood_{case}_cv_{agent}.png"))
        first = next(iter(reports.values()))
        panels = [(first["frames"][0], "initial state")]
        for agent in ("dqn", "rpf_greedy", "rpf_safe"):
            if agent in reports:
                r = reports[agent]
                i = min(r["picture_time"], len(r["frames"]) - 1)
                panels.append((r["frames"][i], _frame_title(r, i)))
        made.append(render.save_panels(out_dir / f"ood_{case}_topdown.png", panels, first["road"], cfg.env,
                                       first["view"]))
        if gif:
            for agent, r in sorted(reports.items()):
                titles = [_frame_title(r, i) for i in range(len(r["frames"]))]
                made.append(render.save_gif(out_dir / f"ood_{case}_{agent}.gif", r["frames"], r["road"], cfg.env,
                                            r["view"], titles, fps=cfg.eval.gif_fps))
    return made


def episode_figures(run_dirs: list[Path], out_dir: Path, cfg: RunConfig, seed: int = TEST_SEEDS[0],
                         gif: bool = True) -> list[Path]:
    """Initial state of a test episode (no SUMO) and, with a checkpoint in the runs, a GIF of
    the episode driven greedily by the newest one (RPF preferred)."""
    from rpf.actors.environment_loop import run_episode
    from rpf.actors.policy_actor import PolicyActor
    from rpf.highway.env import HighwayEnv
    from rpf.highway.scenario import generate_training_scenario
    from rpf.highway.trajectory import road_layout, scenario_frame

    road = road_layout(cfg.env, "oneway")
    sc = generate_training_scenario(seed, cfg.env)
    frame = scenario_frame(sc, cfg.env)
    half = cfg.env.start_zone / 2                   # the start zone in two rows, to scale
    panels = [(frame, f"test episode {seed}, initial state", (0.0, half)), (frame, "", (half, 2 * half))]
    made = [render.save_panels(out_dir / "test_episode.png", panels, road, cfg.env, view=(0.0, half))]
    ckpts = [p for d in run_dirs for _, p in RunDir(d).list_checkpoints()[-1:]]
    if not gif or not ckpts:
        return made
    loaded = [read_acting_checkpoint(p) for p in ckpts]
    best = max(loaded, key=lambda c: (c.k > 1, c.transitions or 0))
    env = HighwayEnv(cfg.env)
    try:
        res = run_episode(env, PolicyActor(best.net, "greedy", cfg.agent, legal_lanes=best.legal_lanes), seed=seed,
                          record_frames=True)
    finally:
        env.close()
    titles = [f"{best.algo.upper()} {best.path.name}, test episode {seed}, t = {i} s" for i in range(len(res.frames))]
    made.append(render.save_gif(out_dir / "test_episode.gif", res.frames, road, cfg.env, (-100.0, 250.0), titles,
                                fps=cfg.eval.gif_fps))
    return made


def run_threshold(cfg: RunConfig, run_dirs: list[Path]) -> Threshold:
    """The c_v_safe line of the c_v figure: an override, else the first run's newest calibration
    (status/c_v_safe.json), else the paper's."""
    for d in run_dirs:
        cal = read_run_threshold(RunDir(d).c_v_safe)
        if cal is not None:
            return resolve(cfg.agent, None, cal)
    return resolve(cfg.agent)


def curves_over_training(run_dirs: list[Path], out_dir: Path, cfg: RunConfig) -> list[Path]:
    """The learning curves, c_v of the chosen action and value calibration over training, the runs
    side by side (what results/in_progress.py draws for runs still going); [] without history rows."""
    groups = collect_histories(run_dirs)
    if not groups:
        log.warning("no eval/history.csv rows in %s: no learning curves", [str(d) for d in run_dirs])
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    return [plot_learning_curves(groups, out_dir / "learning_curves.png"),
            plot_cv_evolution(groups, out_dir / "cv_evolution.png", run_threshold(cfg, run_dirs)),
            plot_value_calibration(groups, out_dir / "value_calibration.png", cfg.agent.gamma)]


def make_figures(run_dirs: list[Path], out_dir: Path, cfg: RunConfig, gif: bool = True) -> list[Path]:
    """All figures the runs' files allow; returns the paths written.  Opens a HighwayEnv (for
    the test-episode GIF): call it while no other is open in this process."""
    missing = [str(d) for d in run_dirs if not Path(d).is_dir()]
    if missing:
        raise FileNotFoundError(f"run directory not found: {', '.join(missing)}")
    made = curves_over_training(run_dirs, out_dir, cfg)
    for d in run_dirs:
        if RunDir(d).ood_dir.is_dir():
            made += ood_figures(RunDir(d).ood_dir, out_dir, cfg, gif)
            break
    made += episode_figures(run_dirs, out_dir, cfg, gif=gif)
    return made
