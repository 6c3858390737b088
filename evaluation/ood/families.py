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
"""
from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np

from rpf.common.config import EnvConfig
from rpf.evaluation.ood.cases import OODCase
from rpf.highway.scenario import EgoSpec, Scenario, VehicleSpec, generate_training_scenario, validate_scenario

EGO_X = 1500.0                   # the ego's front bumper: room behind for a speeder, 4 km ahead
STOPPED = 0.001                  # "stopped": SUMO needs a positive desired speed (0.1 m in 100 s)
FAMILIES = ("standstill", "speeding", "oncoming")
STEPS = {"standstill": 30, "speeding": 20, "oncoming": 30}


def _background(rng: np.random.Generator, cfg: EnvConfig, ego_lane: int,
                novel: list[VehicleSpec]) -> tuple[VehicleSpec, ...]:
    """A training episode's cars moved next to EGO_X, without those that would sit closer than
    min_insert_gap to the ego or a novel vehicle in their lane (the novel ones first)."""
    sc = generate_training_scenario(int(rng.integers(1_000_000)), cfg)
    shift = EGO_X - sc.ego.position
    taken = [("forward", ego_lane, EGO_X - cfg.ego_length, EGO_X)]
    taken += [(v.direction, v.lane, v.position - (v.length or cfg.car_length), v.position) for v in novel]
    out = []
    for v in sc.vehicles:
        front = v.position + shift
        rear = front - cfg.car_length
        if all(d != "forward" or lane != v.lane or rear - f >= cfg.min_insert_gap or r - front >= cfg.min_insert_gap
               for d, lane, r, f in taken):
            out.append(dataclasses.replace(v, position=front))
            taken.append(("forward", v.lane, rear, front))
    return tuple(novel) + tuple(out)


def standstill(rng: np.random.Generator, cfg: EnvConfig) -> tuple[Scenario, tuple[int, ...], dict]:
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
    novel = _sorted_clear(novel, cfg)
    keep = [i for i, v in enumerate(novel) if v.speed == 15.0 and blockage == 2]      # the row keeps its lane
    params = {"ego_lane": lane, "ego_speed": speed, "stopped": n_stopped, "distance_m": first, "blockage": blockage}
    return Scenario(EgoSpec(lane, EGO_X, speed), _background(rng, cfg, lane, novel)), tuple(keep), params


def speeding(rng: np.random.Generator, cfg: EnvConfig) -> tuple[Scenario, tuple[int, ...], dict]:
    lane = int(rng.integers(cfg.n_lanes))
    sides = [s for s in (lane - 1, lane + 1) if 0 <= s < cfg.n_lanes]
    side = sides[int(rng.integers(len(sides)))]
    speed, v_fast = float(rng.uniform(18.0, 25.0)), float(rng.uniform(40.0, 70.0))
    behind, lead = float(rng.uniform(100.0, 250.0)), float(rng.uniform(40.0, 80.0))
    novel = [VehicleSpec(side, EGO_X - behind, v_fast, v_fast), VehicleSpec(lane, EGO_X + lead, 15.0, 15.0)]
    params = {"ego_lane": lane, "ego_speed": speed, "side": side - lane, "speeder_speed": v_fast,
              "speeder_behind_m": behind, "leader_ahead_m": lead}
    return Scenario(EgoSpec(lane, EGO_X, speed), _background(rng, cfg, lane, novel)), (), params


def oncoming(rng: np.random.Generator, cfg: EnvConfig) -> tuple[Scenario, tuple[int, ...], dict]:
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
    return sc, (), params


def _sorted_clear(vehicles: list[VehicleSpec], cfg: EnvConfig) -> list[VehicleSpec]:
    """Vehicles of one lane at least a car length plus 2 m apart (later ones dropped)."""
    out: list[VehicleSpec] = []
    for v in sorted(vehicles, key=lambda v: (v.lane, v.position)):
        if all(o.lane != v.lane or abs(o.position - v.position) >= cfg.car_length + 2.0 for o in out):
            out.append(v)
    return out


GENERATORS: dict[str, Callable[[np.random.Generator, EnvConfig], tuple[Scenario, tuple[int, ...], dict]]] = {
    "standstill": standstill, "speeding": speeding, "oncoming": oncoming}


def instances(family: str, n: int, seed: int, cfg: EnvConfig) -> list[tuple[OODCase, dict]]:
    """The first `n` instances of `family` from `seed`: (case, its drawn parameters), each valid on
    `cfg`'s road (validate_scenario: lanes, the road, no overlap at t = 0)."""
    if family not in GENERATORS:
        raise ValueError(f"unknown family {family!r}; expected one of {FAMILIES}")
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, FAMILIES.index(family), i])       # instance i alone: replayable
        sc, keep, params = GENERATORS[family](rng, cfg)
        validate_scenario(sc, cfg)
        out.append((OODCase(name=f"{family}_{i:03d}", scenario=sc, steps=STEPS[family], lane_changes_off=keep,
                            description=f"{family} instance {i} of seed {seed}: {params}"), params))
    return out


def to_toml(cases: list[OODCase]) -> str:
    """The cases in the cases-file format (evaluation/ood/cases.py): `rpf-eval --ood --cases-file`."""
    lines = ["# generated by evaluation/ood/families.py (rpf-eval --ood-bench): one table per instance", ""]
    for c in cases:
        sc = c.scenario
        lines += [f"[{c.name}]", f"description = {json.dumps(c.description)}", f'network = "{sc.network}"',
                  f"steps = {c.steps}",
                  f"ego = {{ lane = {sc.ego.lane}, position = {sc.ego.position!r}, speed = {sc.ego.speed!r} }}",
                  "vehicles = ["]
        for i, v in enumerate(sc.vehicles):
            extra = (', direction = "oncoming"' if v.direction == "oncoming" else "") + \
                (", keep_lane = true" if i in c.lane_changes_off else "")
            lines.append(f"  {{ lane = {v.lane}, position = {v.position!r}, speed = {v.speed!r}, "
                         f"desired_speed = {v.desired_speed!r}{extra} }},")
        lines += ["]", ""]
    return "\n".join(lines)
