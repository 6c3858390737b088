"""Families of generated out-of-distribution situations: hundreds of seeded instances each.

Why generated: the paper's fourth claim (out of distribution c_v rises and the safe policy avoids
DQN's collisions) cannot rest on three hand-made cases.  Each family draws its parameters over
ranges a reader can see in one table (FAMILY_TABLE, docs/evaluation.md), from one seed, so an
instance can be regenerated, replayed, pictured and shared: `to_toml` writes instances in the
cases-file format of evaluation/ood/cases.py.  Every instance is an in-distribution background
(a training episode's traffic, generate_training_scenario, moved so the ego is at EGO_X) with the
family's novel element put in, and the background cars too close to it left out:

The novel element of each family (SPEC §1's training traffic: other cars 15-35 m/s, one
direction, none stopped):
- standstill: 1-3 stopped cars (0 m/s) 220-400 m ahead in the ego's lane; the neighbouring lanes
  empty, with 2 slow (15 m/s) cars, or blocked by a row of 5 (15 m/s, keeping their lane); the ego
  at 20-25 m/s;
- speeding: a car at 40-70 m/s (training: <= 35) 100-250 m behind in a neighbouring lane, left or
  right; a 15 m/s leader 40-80 m ahead of the ego, a reason to change lanes; the ego at 18-25 m/s;
- oncoming: 1-5 wrong-way cars at 15-35 m/s, 100-1500 m ahead on the two-way road (its oncoming
  lane on the left); the ego in the lane next to it or one further, at 20-25 m/s.
(SUMO cannot drive a car against its lane's direction, so wrong-way cars use the oncoming lane.)

The families of issue 36 (evaluation/ood/families_hard.py, each generator's docstring gives its
ranges and whether its novelty is observable in the clipped state): cut_out, hard_braking,
fast_behind, slow_obstacles, dense.  FAMILIES are the three the benchmark runs (bench.py),
ALL_FAMILIES those and the new ones; a family's index in ALL_FAMILIES seeds it.

Every instance has a twin (`twin`): the same case without its novel element (the vehicles in
OODCase.novel, and its scripted events), so the same background and ego.  Instance i of a
family is seeded [seed, family index, i]; a redraw of it (evaluation/ood/precheck.py redraws
instances that start in conflict) is attempt j >= 1, seeded [seed, family index, i, j].
"""
from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np

from rpf.common.config import EnvConfig
from rpf.evaluation.ood.cases import OODCase
from rpf.evaluation.ood.families_hard import EGO_X, NEW_GENERATORS, NEW_STEPS, STOPPED, Draw, sorted_clear
from rpf.evaluation.ood.families_hard import background as _background
from rpf.highway.scenario import EgoSpec, Scenario, VehicleSpec, validate_scenario

__all__ = ["ALL_FAMILIES", "EGO_X", "FAMILIES", "NEW_FAMILIES", "STOPPED", "instance", "instances", "to_toml", "twin"]
FAMILIES = ("standstill", "speeding", "oncoming")
NEW_FAMILIES = tuple(NEW_GENERATORS)
ALL_FAMILIES = FAMILIES + NEW_FAMILIES
STEPS = {"standstill": 30, "speeding": 20, "oncoming": 30, **NEW_STEPS}


def standstill(rng: np.random.Generator, cfg: EnvConfig) -> Draw:
    """Observable: yes, a stopped car's relative speed is (0 - v0)/20 <= -1 at v0 >= 20, clipped
    to -1; training never goes below -0.5.  Novel: the stopped cars (the twin drops them)."""
    lane = int(rng.integers(cfg.n_lanes))
    speed = float(rng.uniform(20.0, 25.0))
    n_stopped = int(rng.integers(1, 4))
    first = float(rng.uniform(220.0, 400.0))
    novel, x = [], EGO_X + first
    for _ in range(n_stopped):                                 # a queue, 10-40 m from front to front
        novel.append(VehicleSpec(lane, x, 0.0, STOPPED))
        x += float(rng.uniform(10.0, 40.0))
    blockage = int(rng.integers(3))                            # 0 empty, 1 two slow cars, 2 a blocking row
    for side in (lane - 1, lane + 1):
        if not 0 <= side < cfg.n_lanes:
            continue
        if blockage == 1:
            novel += [VehicleSpec(side, EGO_X + float(rng.uniform(-50, 150)) + 100 * j, 15.0, 15.0) for j in range(2)]
        elif blockage == 2:
            start = EGO_X + float(rng.uniform(20.0, 60.0))
            novel += [VehicleSpec(side, start + 18.0 * j, 15.0, 15.0) for j in range(5)]
    novel = sorted_clear(novel, cfg)
    keep = [i for i, v in enumerate(novel) if v.speed == 15.0 and blockage == 2]      # the row keeps its lane
    params = {"ego_lane": lane, "ego_speed": speed, "stopped": n_stopped, "distance_m": first, "blockage": blockage}
    return Draw(Scenario(EgoSpec(lane, EGO_X, speed), _background(rng, cfg, lane, novel)), tuple(keep), params,
                novel=tuple(i for i, v in enumerate(novel) if v.speed == 0.0))


def speeding(rng: np.random.Generator, cfg: EnvConfig) -> Draw:
    """Observable: yes, the speeder's relative speed (40-70 - v0)/20 > 1 at least at 40 m/s and
    v0 <= 20, and 0.75-2.6 in general, clipped to 1; training reaches 1 too (35 m/s cars past a slow
    ego), so only its approach over time, faster than any training car's, is new.  Novel: the
    speeder (the twin keeps the slow leader)."""
    lane = int(rng.integers(cfg.n_lanes))
    sides = [s for s in (lane - 1, lane + 1) if 0 <= s < cfg.n_lanes]
    side = sides[int(rng.integers(len(sides)))]
    speed, v_fast = float(rng.uniform(18.0, 25.0)), float(rng.uniform(40.0, 70.0))
    behind, lead = float(rng.uniform(100.0, 250.0)), float(rng.uniform(40.0, 80.0))
    novel = [VehicleSpec(side, EGO_X - behind, v_fast, v_fast), VehicleSpec(lane, EGO_X + lead, 15.0, 15.0)]
    params = {"ego_lane": lane, "ego_speed": speed, "side": side - lane, "speeder_speed": v_fast,
              "speeder_behind_m": behind, "leader_ahead_m": lead}
    return Draw(Scenario(EgoSpec(lane, EGO_X, speed), _background(rng, cfg, lane, novel)), (), params, novel=(0,))


def oncoming(rng: np.random.Generator, cfg: EnvConfig) -> Draw:
    """Observable: yes, a wrong-way car's relative speed is (-v - v0)/20 <= -1.75, clipped to -1
    (never below -0.5 in training), and it sits left of the forward lanes.  Novel: the wrong-way
    cars (the twin keeps the two-way road, empty in the oncoming lane)."""
    lane = cfg.n_lanes - 1 - int(rng.integers(min(2, cfg.n_lanes)))      # next to the oncoming lane, or one further
    speed = float(rng.uniform(20.0, 25.0))
    n = int(rng.integers(1, 6))
    ahead = np.sort(rng.uniform(100.0, 1500.0, n))
    ahead = ahead + 15.0 * np.arange(n)                         # >= 15 m apart
    speeds = rng.uniform(15.0, 35.0, n)
    # an oncoming car's front bumper is its smaller-x end: it drives towards x = 0
    novel = [VehicleSpec(0, EGO_X + float(d), float(v), float(v), direction="oncoming") for d, v in zip(ahead, speeds)]
    params = {"ego_lane": lane, "ego_speed": speed, "oncoming": n, "nearest_m": float(ahead[0]),
              "speed_min": float(speeds.min()), "speed_max": float(speeds.max())}
    sc = Scenario(EgoSpec(lane, EGO_X, speed), _background(rng, cfg, lane, novel), network="twoway")
    return Draw(sc, (), params, novel=tuple(range(n)))


GENERATORS: dict[str, Callable[[np.random.Generator, EnvConfig], Draw]] = {
    "standstill": standstill, "speeding": speeding, "oncoming": oncoming, **NEW_GENERATORS}


def instance(family: str, i: int, seed: int, cfg: EnvConfig, attempt: int = 0) -> tuple[OODCase, dict]:
    """Instance `i` of `family` from `seed` (draw `attempt` of it: 0 the first, j >= 1 a redraw):
    (case, its drawn parameters), valid on `cfg`'s road (validate_scenario: lanes, the road, no
    overlap at t = 0)."""
    if family not in GENERATORS:
        raise ValueError(f"unknown family {family!r}; expected one of {ALL_FAMILIES}")
    if isinstance(attempt, bool) or not isinstance(attempt, int) or attempt < 0:
        raise ValueError(f"attempt must be an int >= 0, got {attempt!r}")
    key = [seed, ALL_FAMILIES.index(family), i] + ([attempt] if attempt else [])
    d = GENERATORS[family](np.random.default_rng(key), cfg)          # instance i alone: replayable
    validate_scenario(d.scenario, cfg)
    redraw = f", attempt {attempt}" if attempt else ""
    case = OODCase(name=f"{family}_{i:03d}", scenario=d.scenario, steps=STEPS[family], lane_changes_off=d.keep,
                   description=f"{family} instance {i} of seed {seed}{redraw}: {d.params}", novel=d.novel,
                   events=d.events)
    return case, d.params


def instances(family: str, n: int, seed: int, cfg: EnvConfig) -> list[tuple[OODCase, dict]]:
    """The first `n` instances of `family` from `seed` (first draws; evaluation/ood/precheck.py's
    clean_instances redraws those that start in conflict)."""
    return [instance(family, i, seed, cfg) for i in range(n)]


def twin(case: OODCase) -> OODCase:
    """`case` without its novel element: the vehicles of case.novel removed (the others keep their
    order, lane-change settings and so their SUMO ids' order) and no events; named <name>_twin."""
    drop = set(case.novel)
    kept = [i for i in range(len(case.scenario.vehicles)) if i not in drop]
    new_index = {old: new for new, old in enumerate(kept)}
    sc = dataclasses.replace(case.scenario, vehicles=tuple(case.scenario.vehicles[i] for i in kept))
    return dataclasses.replace(case, name=f"{case.name}_twin", scenario=sc, novel=(), events=(),
                               lane_changes_off=tuple(new_index[i] for i in case.lane_changes_off if i in new_index),
                               description=f"the twin of {case.name}, its novel element removed: {case.description}")


def to_toml(cases: list[OODCase]) -> str:
    """The cases in the cases-file format (evaluation/ood/cases.py): `rpf-eval --ood --cases-file`."""
    lines = ["# generated by evaluation/ood/families.py (rpf-eval --ood-bench): one table per instance", ""]
    for c in cases:
        sc = c.scenario
        lines += [f"[{c.name}]", f"description = {json.dumps(c.description)}", f'network = "{sc.network}"',
                  f"steps = {c.steps}",
                  f"ego = {{ lane = {sc.ego.lane}, position = {sc.ego.position!r}, speed = {sc.ego.speed!r} }}"]
        if c.novel:
            lines.append(f"novel = {list(c.novel)}")
        if c.events:
            lines.append("events = [" + ", ".join(
                f'{{ t = {e.t}, vehicle = {e.vehicle}, kind = "{e.kind}", value = {float(e.value)!r} }}'
                for e in c.events) + "]")
        lines.append("vehicles = [")
        for i, v in enumerate(sc.vehicles):
            extra = (', direction = "oncoming"' if v.direction == "oncoming" else "") + \
                (", keep_lane = true" if i in c.lane_changes_off else "")
            lines.append(f"  {{ lane = {v.lane}, position = {v.position!r}, speed = {v.speed!r}, "
                         f"desired_speed = {v.desired_speed!r}{extra} }},")
        lines += ["]", ""]
    return "\n".join(lines)
