"""The out-of-distribution cases of SPEC §4 and the runner that reports them.

Positions follow the authors' public code (run_trained_agent.py, cases 'standstill' and
'fast_overtaking'); `position` is the front bumper's world x (actors/scenario.py):
  - standstill: ego (25 m/s) in the right lane; a stopped car 300 m ahead (front to front,
    so it enters the 200 m sensor range at t = 4 s, as in the paper's Fig. 5); five 15 m/s cars in the centre lane just
    ahead of the ego.  As in the authors' code, SUMO's lane changes are off for those cars
    (LC2013's keep-right rule would otherwise pull them into the ego's lane).  A "stopped"
    car has desired speed 0.001 m/s (it creeps 0.1 m in 100 s): SUMO needs a positive one.
  - speeding: ego at 15 m/s in the right lane behind a 15 m/s car (50 m front to front); a
    55 m/s car 150 m behind in the left neighbouring lane; two 15 m/s cars in the left lane.
    55 m/s is allowed: cars' desired speed = speedFactor x the road's 100 m/s limit, and the
    car type's maxSpeed is 100 m/s (actors/sumo_net.py), so no cap applies.
  - oncoming: a test episode moved 2 km down the road onto the "twoway" network, plus cars
    at 25 m/s in the oncoming lane ahead of the ego.
Each case runs with each agent: DQN (greedy), RPF greedy on the mean, RPF with the safe
policy; reported: collision or not, minimum gaps, c_v (and mean Q) of every action per step.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rpf.actors.environment_loop import EpisodeResult, run_episode
from rpf.actors.eval_outputs import write_csv, write_json
from rpf.actors.highway_env import HighwayEnv
from rpf.actors.policy_actor import PolicyActor
from rpf.actors.scenario import EgoSpec, Scenario, VehicleSpec, generate_training_scenario
from rpf.actors.sumo_net import import_libsumo
from rpf.actors.trajectory import ego_gaps, road_layout
from rpf.common.checkpoint_file import read_acting_checkpoint
from rpf.common.config import EnvConfig, RunConfig
from rpf.common.episode_seeds import TEST_SEEDS
from rpf.common.spaces import ACTION_NAMES, N_ACTIONS

log = logging.getLogger(__name__)
STOPPED_DESIRED_SPEED = 1e-3
# 300 m front to front, less 0.1 m: the stopped car creeps at 0.001 m/s, and at exactly 300 m
# it would sit 200.004 m ahead at t = 4 s, just outside the sensor range the paper has it enter.
STOPPED_AHEAD = 299.9
SLOW_SPEED, SPEEDING_SPEED, ONCOMING_SPEED = 15.0, 55.0, 25.0


def standstill_scenario(cfg: EnvConfig, ego_x: float = 1000.0) -> Scenario:
    cars = [VehicleSpec(lane=0, position=ego_x + STOPPED_AHEAD, speed=0.0, desired_speed=STOPPED_DESIRED_SPEED)]
    cars += [VehicleSpec(lane=1, position=ego_x + d, speed=SLOW_SPEED, desired_speed=SLOW_SPEED)
             for d in (36.0, 54.0, 72.0, 90.0, 108.0)]
    return Scenario(ego=EgoSpec(lane=0, position=ego_x, speed=cfg.ego_start_speed), vehicles=tuple(cars),
                    network="oneway", seed=None)


def speeding_scenario(cfg: EnvConfig, ego_x: float = 1000.0) -> Scenario:
    cars = (VehicleSpec(lane=0, position=ego_x + 50.0, speed=SLOW_SPEED, desired_speed=SLOW_SPEED),
            VehicleSpec(lane=1, position=ego_x - 150.0, speed=SPEEDING_SPEED, desired_speed=SPEEDING_SPEED),
            VehicleSpec(lane=2, position=ego_x - 50.0, speed=SLOW_SPEED, desired_speed=SLOW_SPEED),
            VehicleSpec(lane=2, position=ego_x, speed=SLOW_SPEED, desired_speed=SLOW_SPEED))
    return Scenario(ego=EgoSpec(lane=0, position=ego_x, speed=SLOW_SPEED), vehicles=cars, network="oneway")


def oncoming_scenario(cfg: EnvConfig, seed: int = TEST_SEEDS[0], shift: float = 2000.0,
                      ahead: tuple[float, ...] = (120.0, 300.0, 550.0, 850.0, 1200.0)) -> Scenario:
    """Test episode `seed`, shifted by `shift` m, on the twoway network, with oncoming cars
    whose front bumpers are `ahead` m in front of the ego's."""
    base = generate_training_scenario(seed, cfg)
    ego = dataclasses.replace(base.ego, position=base.ego.position + shift)
    cars = [dataclasses.replace(v, position=v.position + shift) for v in base.vehicles]
    cars += [VehicleSpec(lane=0, position=ego.position + d, speed=ONCOMING_SPEED, desired_speed=ONCOMING_SPEED,
                         direction="oncoming") for d in ahead]
    return Scenario(ego=ego, vehicles=tuple(cars), network="twoway", seed=seed)


@dataclass(frozen=True)
class OODCase:
    name: str
    build: Callable[[EnvConfig], Scenario]
    steps: int                                # decisions to run (fewer on collision)
    lane_changes_off: tuple[int, ...] = ()    # scenario vehicles whose SUMO lane changes are off
    picture_time: int = 10                    # t of the paper's lower panels (12 s and 7 s)
    view: tuple[float, float] = (-60.0, 340.0)  # picture window, m relative to the ego's front
    plotted_actions: tuple[int, ...] = tuple(range(N_ACTIONS))


CASES: dict[str, OODCase] = {
    "standstill": OODCase("standstill", standstill_scenario, steps=30, lane_changes_off=(0, 1, 2, 3, 4, 5),
                          picture_time=12, view=(-40.0, 330.0), plotted_actions=(0, 1, 2, 3)),
    "speeding": OODCase("speeding", speeding_scenario, steps=20, picture_time=7, view=(-180.0, 160.0)),
    "oncoming": OODCase("oncoming", oncoming_scenario, steps=30, picture_time=5, view=(-100.0, 300.0)),
}


def lane_changes_off(indices: tuple[int, ...]) -> Callable[[], None]:
    """After placement: SUMO lane-change mode 0 for scenario vehicles `indices` (ids 'vNN')."""
    def apply() -> None:
        ls = import_libsumo()
        for i in indices:
            ls.vehicle.setLaneChangeMode(f"v{i:02d}", 0)
    return apply


def run_case(env: HighwayEnv, case: OODCase, agent: PolicyActor, cfg: RunConfig,
             steps: int | None = None) -> EpisodeResult:
    """One OOD case with one agent, recording Q, c_v and the world state every step."""
    return run_episode(env, agent, scenario=case.build(cfg.env), c_v_min=cfg.agent.c_v_min,
                       c_v_safe=agent.c_v_safe, max_steps=steps or case.steps, record_q=True,
                       record_frames=True, after_reset=lane_changes_off(case.lane_changes_off))


def case_report(case: OODCase, agent_name: str, res: EpisodeResult, cfg: RunConfig,
                c_v_safe: float) -> tuple[dict[str, Any], list[dict[str, Any]]]:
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
               "c_v_safe": c_v_safe, "picture_time": case.picture_time, "view": list(case.view),
               "plotted_actions": list(case.plotted_actions), "road": road_layout(cfg.env, case.build(cfg.env).network),
               "frames": res.frames}
    return summary, rows


def ood_agents(rpf_path: Path, dqn_path: Path | None, c_v_safe: float,
               cfg: RunConfig | None = None) -> list[tuple[str, PolicyActor]]:
    """DQN greedy (if given), RPF greedy on the mean, RPF with the safe policy."""
    rpf = read_acting_checkpoint(rpf_path)
    if rpf.k < 2:
        raise ValueError(f"--checkpoint {rpf_path} holds a K={rpf.k} ({rpf.algo}) network; the OOD runs need "
                         f"the RPF ensemble there (pass a DQN checkpoint as --dqn-checkpoint)")
    agent_cfg = (cfg or RunConfig()).agent
    agents = []
    if dqn_path is not None:
        dqn = read_acting_checkpoint(dqn_path)
        agents.append(("dqn", PolicyActor(dqn.net, "greedy", agent_cfg, c_v_safe=c_v_safe, name="dqn")))
    agents.append(("rpf_greedy", PolicyActor(rpf.net, "greedy", agent_cfg, c_v_safe=c_v_safe, name="rpf_greedy")))
    agents.append(("rpf_safe", PolicyActor(rpf.net, "safe", agent_cfg, c_v_safe=c_v_safe, name="rpf_safe")))
    return agents


def run_ood_suite(cfg: RunConfig, rpf_path: Path, dqn_path: Path | None, out_dir: Path,
                  cases: list[str] | None = None, c_v_safe: float | None = None,
                  steps: int | None = None) -> list[dict[str, Any]]:
    """Every case x agent; writes out_dir/<case>_<agent>.{json,csv} and out_dir/summary.json.
    Opens one HighwayEnv: call it while no other is open in this process."""
    c_v_safe = cfg.agent.c_v_safe if c_v_safe is None else c_v_safe
    names = list(CASES) if not cases else cases
    unknown = [c for c in names if c not in CASES]
    if unknown:
        raise ValueError(f"unknown OOD case(s) {unknown}; known: {sorted(CASES)}")
    agents = ood_agents(rpf_path, dqn_path, c_v_safe, cfg)
    env = HighwayEnv(cfg.env)
    out: list[dict[str, Any]] = []
    try:
        for name in names:
            case = CASES[name]
            for agent_name, agent in agents:
                res = run_case(env, case, agent, cfg, steps)
                summary, rows = case_report(case, agent_name, res, cfg, c_v_safe)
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
