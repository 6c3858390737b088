"""The out-of-distribution cases of SPEC §4 and the runner that reports them.

The cases are data (evaluation/ood/cases.py): the built-in standstill, speeding and oncoming are
evaluation/data/ood_cases.toml (positions as in the authors' public code, run_trained_agent.py;
that file says why each vehicle is where it is), and `cases_file` runs a user's file the
same way.  Each case runs with each agent: DQN (greedy), RPF greedy on the mean, RPF with the
safe policy; reported: collision or not, minimum gaps, c_v (and mean Q) of every action per
step, and every world state for the pictures (rpf-eval --figures draws whatever cases the
OOD folder holds).
"""
from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rpf.actors.environment_loop import EpisodeResult, run_episode
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import RunConfig
from rpf.evaluation.ood.cases import OODCase, apply_events, builtin_cases, check_cases, load_cases
from rpf.evaluation.outputs import write_csv, write_json
from rpf.highway.env import HighwayEnv
from rpf.highway.trajectory import ego_gaps, road_layout
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.spaces import ACTION_NAMES, N_ACTIONS
from rpf.policy.threshold import Threshold, resolve

log = logging.getLogger(__name__)
CASES: dict[str, OODCase] = builtin_cases()


def keep_lanes(ls: Any, indices: Iterable[int]) -> None:
    """SUMO lane-change mode 0 for scenario vehicles `indices` (ids 'vNN') in the simulation
    `ls` (HighwayEnv.sumo), after placement: the case's keep_lane vehicles."""
    for i in indices:
        ls.vehicle.setLaneChangeMode(f"v{i:02d}", 0)


def run_case(env: HighwayEnv, case: OODCase, agent: PolicyActor, cfg: RunConfig,
             steps: int | None = None) -> EpisodeResult:
    """One OOD case with one agent, recording Q, c_v and the world state every step; its scripted
    events (a generated instance's braking or lane change) applied."""
    return run_episode(env, agent, scenario=case.scenario, max_steps=steps or case.steps, record_q=True,
                       record_frames=True, after_reset=lambda: keep_lanes(env.sumo, case.lane_changes_off),
                       before_step=lambda t: apply_events(env.sumo, case, t))


def case_report(case: OODCase, agent_name: str, res: EpisodeResult, cfg: RunConfig,
                threshold: Threshold) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(summary incl. frames for pictures, per-step rows for the CSV)."""
    rows = []
    for s in res.steps:
        ahead, behind = ego_gaps(res.frames[s.t], cfg.env)
        row = {"t": s.t, "action": s.action, "action_name": ACTION_NAMES[s.action], "fell_back": int(s.fell_back),
               "ego_speed": s.ego_speed, "reward": s.reward, "gap_ahead": ahead, "gap_behind": behind,
               "cv_chosen": s.cv_chosen, "confidence": s.confidence, "near": "+".join(s.near)}
        row.update({f"cv_{a}": (s.cv or [math.nan] * N_ACTIONS)[a] for a in range(N_ACTIONS)})
        row.update({f"q_{a}": (s.q_mean or [math.nan] * N_ACTIONS)[a] for a in range(N_ACTIONS)})
        rows.append(row)
    summary = {"case": case.name, "agent": agent_name, "collision": res.collision, "off_road": res.off_road,
               "steps": res.length, "return": res.ret, "collision_step": res.length if res.collision else None,
               "min_gap_ahead": res.min_gap_ahead, "min_gap_behind": res.min_gap_behind,
               "min_gap": min(res.min_gap_ahead, res.min_gap_behind), "fallbacks": res.fallbacks,
               **threshold.as_dict(), "picture_time": case.picture_time, "view": list(case.view),
               "plotted_actions": list(case.plotted_actions), "road": road_layout(cfg.env, case.scenario.network),
               "description": case.description, "frames": res.frames}
    return summary, rows


def ood_agents(rpf_path: Path, dqn_path: Path | None, c_v_safe: float | None = None,
               cfg: RunConfig | None = None) -> tuple[Threshold, list[tuple[str, PolicyActor]]]:
    """The threshold (`c_v_safe` if given, else as policy/threshold.resolve finds it for the RPF
    model) and the agents: DQN greedy (if given), RPF greedy on the mean, RPF with the safe policy."""
    rpf = read_acting_checkpoint(rpf_path)
    if rpf.k < 2:
        raise ValueError(f"--checkpoint {rpf_path} holds a K={rpf.k} ({rpf.algo}) network; the OOD runs need "
                         f"the RPF ensemble there (pass a DQN checkpoint as --dqn-checkpoint)")
    agent_cfg = (cfg or RunConfig()).agent
    c_v_safe = resolve(agent_cfg, c_v_safe, rpf.calibration)
    agents = []
    if dqn_path is not None:
        dqn = read_acting_checkpoint(dqn_path)
        agents.append(("dqn", PolicyActor(dqn.net, "greedy", agent_cfg, c_v_safe=c_v_safe, name="dqn",
                                          legal_lanes=dqn.legal_lanes)))
    for name, rule in (("rpf_greedy", "greedy"), ("rpf_safe", "safe")):
        agents.append((name, PolicyActor(rpf.net, rule, agent_cfg, c_v_safe=c_v_safe, name=name,
                                         legal_lanes=rpf.legal_lanes)))
    return c_v_safe, agents


def select_cases(cfg: RunConfig, cases: list[str] | None = None,
                 cases_file: Path | None = None) -> dict[str, OODCase]:
    """The cases to run: those of `cases_file` (default the built-in ones), or the subset named
    in `cases`; all checked against cfg.env before anything runs (CaseFileError otherwise)."""
    pool = CASES if cases_file is None else load_cases(cases_file)
    source = Path(cases_file).name if cases_file is not None else "built-in cases"
    names = list(pool) if not cases else cases
    unknown = [c for c in names if c not in pool]
    if unknown:
        raise ValueError(f"unknown OOD case(s) {unknown}; {source} has: {sorted(pool)}")
    chosen = {name: pool[name] for name in names}
    check_cases(chosen, cfg.env, source)
    return chosen


def run_ood_suite(cfg: RunConfig, rpf_path: Path, dqn_path: Path | None, out_dir: Path,
                  cases: list[str] | None = None, c_v_safe: float | None = None,
                  steps: int | None = None, cases_file: Path | None = None) -> list[dict[str, Any]]:
    """Every case x agent; writes out_dir/<case>_<agent>.{json,csv} and out_dir/summary.json.
    `cases_file`: a TOML file of cases (evaluation/ood/cases.py) instead of the built-in ones;
    `cases` picks some of them by name.  `c_v_safe`: the threshold, else the RPF model's own
    (policy/threshold.resolve); each report says which."""
    chosen = select_cases(cfg, cases, cases_file)
    threshold, agents = ood_agents(rpf_path, dqn_path, c_v_safe, cfg)
    log.info("c_v_safe %s", threshold)
    env = HighwayEnv(cfg.env)
    out: list[dict[str, Any]] = []
    try:
        for name, case in chosen.items():
            for agent_name, agent in agents:
                res = run_case(env, case, agent, cfg, steps)
                summary, rows = case_report(case, agent_name, res, cfg, threshold)
                summary.update({"checkpoint": str(dqn_path if agent_name == "dqn" else rpf_path)})
                write_json(out_dir / f"{name}_{agent_name}.json", summary)
                write_csv(out_dir / f"{name}_{agent_name}.csv", rows)
                brief = {k: v for k, v in summary.items() if k not in ("frames", "road")}
                out.append(brief)
                log.info("%s / %s: collision %s, min gap %.1f m, %d steps, %d fallbacks", name, agent_name,
                         res.collision, brief["min_gap"], res.length, res.fallbacks)
    finally:
        env.close()
    write_json(out_dir / "summary.json", out)
    return out
