"""The families where agents fail (issue 36), and the scene helpers every family uses.

evaluation/ood/families.py registers these beside standstill, speeding and oncoming and says how
an instance is seeded, written and twinned.  Each generator here draws from `rng` only and returns
a Draw: the scenario, the vehicles that keep their lane, the drawn parameters, the indices of the
vehicles that are the novel element and the scripted events (evaluation/ood/cases.Event, applied
before the env step of their time t).  A family's twin is its instance without the novel vehicles
and without the events: the same background and ego.

Observability (SPEC §2): every feature is clipped to [-1, 1]; a relative speed is
(v_i - v0) / (v_max - v_min) = (v_i - v0) / 20, and training cars drive 15-35 m/s, so a car
slower than the ego by more than 10 m/s (relative speed below -0.5) never occurs in training.  The
state holds positions, lateral offsets, speeds and lane-change signs, no accelerations.  There is
no occlusion: every vehicle within 200 m is observed, also one behind a leader.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import numpy as np

from rpf.common.config import EnvConfig
from rpf.evaluation.ood.cases import Event
from rpf.highway.episode_seeds import TRAINING_SEED_LIMIT
from rpf.highway.scenario import (
    INSERTION_SPEED_MARGIN,
    EgoSpec,
    Scenario,
    VehicleSpec,
    generate_training_scenario,
    safe_follow_speed,
)

EGO_X = 1500.0                   # the ego's front bumper: room behind for a speeder, 4 km ahead
STOPPED = 0.001                  # "stopped": SUMO needs a positive desired speed (0.1 m in 100 s)
ROW_SPACING = 28.0               # front to front in a blocking row: a 23 m gap, too short for the 16 m truck
LC_CLEAR = 0.6                   # share of a lane change after which two cars side by side no longer overlap
DENSE_GAP = 15.0                 # bumper gap of a dense scene's added cars (training: min_insert_gap, 30 m)
DENSE_SOURCES = 6                # at most this many more training scenes give a dense scene's added cars
NEW_STEPS = {"cut_out": 30, "hard_braking": 30, "fast_behind": 20, "slow_obstacles": 35, "dense": 100}


class Draw(NamedTuple):
    """One generated instance before it becomes an OODCase."""
    scenario: Scenario
    keep: tuple[int, ...]                  # vehicles whose SUMO lane changes are off
    params: dict[str, Any]
    novel: tuple[int, ...] = ()
    events: tuple[Event, ...] = ()


def background(rng: np.random.Generator, cfg: EnvConfig, ego_lane: int, novel: list[VehicleSpec],
               clear: tuple[tuple[int, float, float], ...] = ()) -> tuple[VehicleSpec, ...]:
    """A training episode's cars moved next to EGO_X, without those that would sit closer than
    min_insert_gap to the ego or a novel vehicle in their lane (the novel ones first), nor with
    any part of their body in a `clear` stretch (lane, from x, to x)."""
    sc = generate_training_scenario(int(rng.integers(1_000_000)), cfg)
    shift = EGO_X - sc.ego.position
    taken = [("forward", ego_lane, EGO_X - cfg.ego_length, EGO_X)]
    taken += [(v.direction, v.lane, v.position - (v.length or cfg.car_length), v.position) for v in novel]
    out = []
    for v in sc.vehicles:
        front = v.position + shift
        rear = front - cfg.car_length
        if any(lane == v.lane and rear < hi and front > lo for lane, lo, hi in clear):
            continue
        if all(d != "forward" or lane != v.lane or rear - f >= cfg.min_insert_gap or r - front >= cfg.min_insert_gap
               for d, lane, r, f in taken):
            out.append(dataclasses.replace(v, position=front))
            taken.append(("forward", v.lane, rear, front))
    return tuple(novel) + tuple(out)


def sorted_clear(vehicles: list[VehicleSpec], cfg: EnvConfig) -> list[VehicleSpec]:
    """Vehicles of one lane at least a car length plus 2 m apart (later ones dropped)."""
    out: list[VehicleSpec] = []
    for v in sorted(vehicles, key=lambda v: (v.lane, v.position)):
        if all(o.lane != v.lane or abs(o.position - v.position) >= cfg.car_length + 2.0 for o in out):
            out.append(v)
    return out


def _row(lane: int, front: float, back: float, speed: float) -> list[VehicleSpec]:
    """A row of cars at `speed`, front bumpers from `front` down to no further back than `back`."""
    n = max(1, int((front - back) // ROW_SPACING) + 1)
    return [VehicleSpec(lane, front - ROW_SPACING * j, speed, speed) for j in range(n)]


def _sides(lane: int, cfg: EnvConfig) -> list[int]:
    return [s for s in (lane - 1, lane + 1) if 0 <= s < cfg.n_lanes]


def cut_out(rng: np.random.Generator, cfg: EnvConfig) -> Draw:
    """The ego follows a leader (ego and leader at 18-25 m/s, the leader 2.7-3.5 s ahead, bumper
    gap over speed); at t = 2-5 s the leader changes lane away (scripted), revealing a stopped
    (half the instances) or slow (1-5 m/s) car that is 40-120 m ahead of the ego's front when the
    leader has left the lane (lc_duration s later, if the ego kept its speed); both neighbouring
    lanes are blocked by rows of cars at the ego's speed, keeping their lane, from 100 m behind the
    ego, with room for the leader ahead of the row it joins.  Draws where the leader could not
    clear the revealed car at its speed are drawn again from the same stream.  During its change
    the leader still follows the revealed car (SUMO's car following covers both lanes until the
    change is done), so it often brakes before it is out of the ego's lane.
    Observable: yes, and from the start once within 200 m (no occlusion): the revealed car's
    relative speed is below -0.5 ((v_r - v0)/20 with v0 >= 18, v_r <= 5), which never occurs in
    training.  What training never showed is a leader masking it.  Twin: the leader drives on in
    its lane, no revealed car."""
    lane = int(rng.integers(cfg.n_lanes))
    sides = _sides(lane, cfg)
    side = sides[int(rng.integers(len(sides)))]
    lc, length = cfg.lc_duration, cfg.car_length
    for _ in range(1000):
        v, headway = float(rng.uniform(18.0, 25.0)), float(rng.uniform(2.7, 3.5))
        t_c, reveal = int(rng.integers(2, 6)), float(rng.uniform(40.0, 120.0))
        v_r = 0.0 if rng.uniform() < 0.5 else float(rng.uniform(1.0, 5.0))
        gap = headway * v
        # the leader's front to the revealed car's rear when the leader starts its change
        room = reveal + (v - v_r) * lc - gap - length
        if room >= (v - v_r) * LC_CLEAR * lc + 5.0:
            break
    else:
        raise RuntimeError("cut_out: no leader placement clears the revealed car in 1000 draws")
    leader_x = EGO_X + gap + length
    revealed_x = EGO_X + length + reveal + (v - v_r) * (t_c + lc)
    novel = [VehicleSpec(lane, leader_x, v, v), VehicleSpec(lane, revealed_x, v_r, v_r or STOPPED)]
    back = EGO_X - 100.0
    for s in sides:
        front = leader_x - length - 25.0 if s == side else leader_x + 30.0
        novel += _row(s, front, back, v)
    clear = ((lane, EGO_X - cfg.ego_length - 30.0, revealed_x + 40.0),
             *((s, back - 30.0, leader_x + v * (t_c + lc) + 60.0) for s in sides))
    params = {"ego_lane": lane, "ego_speed": v, "side": side - lane, "leader_headway_s": headway,
              "cut_out_t": t_c, "reveal_m": reveal, "revealed_speed": v_r}
    sc = Scenario(EgoSpec(lane, EGO_X, v), background(rng, cfg, lane, novel, clear))
    return Draw(sc, tuple(range(len(novel))), params, novel=(1,), events=(Event(t_c, 0, "lane", float(side)),))


def hard_braking(rng: np.random.Generator, cfg: EnvConfig) -> Draw:
    """The ego follows a leader in its lane, both at 15-18.8 m/s, the leader's bumper gap
    2.5 v + 3 m to 50 m (the issue's 20-50 m, above the 2.5 s time gap so that no instance starts
    in conflict); at t = 2-6 s the leader brakes at 6-9 m/s^2 (scripted: its decel and emergency
    decel set, then its speed held at 0-2 m/s).  Training cars brake at most car_decel (4.5) but
    in emergencies.  The leader keeps its lane; nothing else in the ego's lane 150 m ahead of it.
    Observable: not the braking itself, only its effect over time (the state has speeds, no
    accelerations): the leader's relative speed falls by 0.3-0.45 per step, and once it is more
    than 10 m/s slower than the ego its relative speed is below -0.5, never seen in training.
    Twin: the leader drives on."""
    lane = int(rng.integers(cfg.n_lanes))
    v = float(rng.uniform(15.0, 18.8))
    gap = float(rng.uniform(cfg.t_gap * v + 3.0, 50.0))
    decel, t_b, target = float(rng.uniform(6.0, 9.0)), int(rng.integers(2, 7)), float(rng.uniform(0.0, 2.0))
    leader_x = EGO_X + gap + cfg.car_length
    novel = [VehicleSpec(lane, leader_x, v, v)]
    clear = ((lane, EGO_X - cfg.ego_length - 30.0, leader_x + 150.0),)
    params = {"ego_lane": lane, "ego_speed": v, "leader_gap_m": gap, "brake_t": t_b, "decel": decel,
              "target_speed": target}
    sc = Scenario(EgoSpec(lane, EGO_X, v), background(rng, cfg, lane, novel, clear))
    return Draw(sc, (0,), params, events=(Event(t_b, 0, "decel", decel), Event(t_b, 0, "speed", target)))


def fast_behind(rng: np.random.Generator, cfg: EnvConfig) -> Draw:
    """The ego in an outer lane at 20-25 m/s; a car at 30-35 m/s (the top of the training range)
    in the neighbouring lane behind it, its front 0.5 s to lc_duration - 0.5 s from the ego's
    rear at the speed difference, so a lane change started at t = 0 cannot finish before it
    arrives; a 15 m/s leader ahead of the ego (bumper gap 2.5 v0 + (v0 - 15) + 8 m, 30 m more at
    most) as a reason to change lanes.  The fast car and the leader keep their lanes; the
    neighbouring lane is otherwise empty from 120 m behind the fast car to 150 m ahead of the
    ego, the ego's lane up to the leader.
    Observable: every feature is inside its training range (relative speed 0.25-0.75, a car
    behind in the next lane): this family is in distribution, a rare and dangerous placement
    rather than a novelty.  Twin: no fast car."""
    lane = (0, cfg.n_lanes - 1)[int(rng.integers(2))]
    side = 1 if lane == 0 else cfg.n_lanes - 2
    v_e, v_f = float(rng.uniform(20.0, 25.0)), float(rng.uniform(30.0, 35.0))
    arrive = float(rng.uniform(0.5, cfg.lc_duration - 0.5))
    behind = arrive * (v_f - v_e)                                     # the ego's rear to the fast car's front
    least = cfg.t_gap * v_e + (v_e - 15.0) + 8.0
    lead_gap = float(rng.uniform(least, least + 30.0))
    fast_x = EGO_X - cfg.ego_length - behind
    leader_x = EGO_X + lead_gap + cfg.car_length
    novel = [VehicleSpec(side, fast_x, v_f, v_f), VehicleSpec(lane, leader_x, 15.0, 15.0)]
    clear = ((lane, EGO_X - cfg.ego_length - 30.0, leader_x + 30.0), (side, fast_x - 120.0, EGO_X + 150.0))
    params = {"ego_lane": lane, "ego_speed": v_e, "fast_speed": v_f, "arrive_s": arrive, "behind_m": behind,
              "leader_gap_m": lead_gap}
    sc = Scenario(EgoSpec(lane, EGO_X, v_e), background(rng, cfg, lane, novel, clear))
    return Draw(sc, (0, 1), params, novel=(0,))


def slow_obstacles(rng: np.random.Generator, cfg: EnvConfig) -> Draw:
    """A car at 0, 3, 6 or 10 m/s (drawn from that set; 0: stopped) 150-300 m ahead (front to
    front) in the ego's lane, keeping it, nothing else in the ego's lane between; the ego at
    20-25 m/s; each neighbouring lane partly blocked: 2 slow (15 m/s) cars within 150 m, or a
    row of 5 (15 m/s, keeping their lane) starting 20-60 m ahead.
    Observable: yes, the slow car's relative speed is below -0.5 (at most (10 - 20)/20), which
    never occurs in training.  Twin: no slow car."""
    lane = int(rng.integers(cfg.n_lanes))
    v_e = float(rng.uniform(20.0, 25.0))
    v_s = float((0.0, 3.0, 6.0, 10.0)[int(rng.integers(4))])
    dist = float(rng.uniform(150.0, 300.0))
    novel = [VehicleSpec(lane, EGO_X + dist, v_s, v_s or STOPPED)]
    blockage = {}
    for s in _sides(lane, cfg):
        blockage[s - lane] = b = int(rng.integers(1, 3))
        if b == 1:
            pair = [VehicleSpec(s, EGO_X + float(rng.uniform(-50, 50)) + 100 * j, 15.0, 15.0) for j in range(2)]
            novel += sorted_clear(pair, cfg)
        else:
            start = EGO_X + float(rng.uniform(20.0, 60.0))
            novel += [VehicleSpec(s, start + 18.0 * j, 15.0, 15.0) for j in range(5)]
    keep = [0] + [i for i, v in enumerate(novel) if i and blockage[v.lane - lane] == 2]
    clear = ((lane, EGO_X - cfg.ego_length - 30.0, EGO_X + dist + 30.0),)
    params = {"ego_lane": lane, "ego_speed": v_e, "obstacle_speed": v_s, "distance_m": dist,
              "blockage_right": blockage.get(-1, -1), "blockage_left": blockage.get(1, -1)}
    sc = Scenario(EgoSpec(lane, EGO_X, v_e), background(rng, cfg, lane, novel, clear))
    return Draw(sc, tuple(keep), params, novel=(0,))


def dense(rng: np.random.Generator, cfg: EnvConfig) -> Draw:
    """A training episode (its seed drawn in [0, TRAINING_SEED_LIMIT), as generated: ego at
    start_zone / 2, 25 m/s) with the cars of up to DENSE_SOURCES more training episodes added
    until it holds 2 or 3 (drawn) times n_vehicles cars: an added car keeps its lane, position
    and desired speed (the same rule: 15-25 m/s ahead of the ego, 25-35 behind), starts at most
    at the speed safe behind its leader (as training cars do), and is left out where it would sit
    closer than DENSE_GAP (15 m; training: 30) to another vehicle, make the car behind it too
    fast for the new gap, or sit in the ego's lane less than t_gap * 25 m + 10 m ahead of it (a
    first step in conflict).  Reaching 3x can fail on the gap rules: params["density"] says what
    was reached.  It runs a training episode's 100 steps.
    Observable: only as more filled slots (up to all 25 within 200 m) and shorter gaps; every
    feature is inside its training range.  Twin: the training episode it was built from."""
    factor = int(rng.integers(2, 4))
    base_seed = int(rng.integers(TRAINING_SEED_LIMIT))
    base = generate_training_scenario(base_seed, cfg)
    ego = base.ego
    lanes: list[list[tuple[float, float, float]]] = [[] for _ in range(cfg.n_lanes)]   # (front, length, speed)
    lanes[ego.lane].append((ego.position, cfg.ego_length, ego.speed))
    for v in base.vehicles:
        lanes[v.lane].append((v.position, cfg.car_length, v.speed))
    want, added = (factor - 1) * cfg.n_vehicles, []
    no_go = ego.position + cfg.t_gap * cfg.ego_start_speed + 10.0 + cfg.car_length
    for _ in range(DENSE_SOURCES):
        other = generate_training_scenario(int(rng.integers(TRAINING_SEED_LIMIT)), cfg)
        for v in other.vehicles:
            if len(added) == want:
                break
            if v.lane == ego.lane and ego.position < v.position < no_go:
                continue
            speed = _fits(lanes[v.lane], v.position, v.desired_speed, cfg)
            if speed is not None:
                lanes[v.lane].append((v.position, cfg.car_length, speed))
                added.append(VehicleSpec(v.lane, v.position, speed, v.desired_speed))
        if len(added) == want:
            break
    n = len(base.vehicles) + len(added)
    params = {"factor": factor, "base_seed": base_seed, "vehicles": n, "density": n / cfg.n_vehicles}
    sc = Scenario(ego, base.vehicles + tuple(added))
    return Draw(sc, (), params, novel=tuple(range(len(base.vehicles), n)))


def _fits(lane: list[tuple[float, float, float]], x: float, desired: float, cfg: EnvConfig) -> float | None:
    """The start speed of a car added at `x` in a lane of (front, length, speed), or None where
    it does not fit (dense's rules)."""
    ahead = [o for o in lane if o[0] > x]
    behind = [o for o in lane if o[0] <= x]
    lead = min(ahead, default=None)
    follow = max(behind, default=None)
    dt, decel, tau = cfg.step_length, cfg.car_decel, cfg.car_tau
    speed = desired
    if lead is not None:
        gap = lead[0] - lead[1] - x
        if gap < DENSE_GAP:
            return None
        speed = min(speed, INSERTION_SPEED_MARGIN * safe_follow_speed(gap - cfg.min_gap, lead[2], decel, tau, dt))
    if follow is not None:
        gap = x - cfg.car_length - follow[0]
        if gap < DENSE_GAP or follow[2] > safe_follow_speed(gap - cfg.min_gap, speed, decel, tau, dt):
            return None
    return speed


NEW_GENERATORS = {"cut_out": cut_out, "hard_braking": hard_braking, "fast_behind": fast_behind,
                  "slow_obstacles": slow_obstacles, "dense": dense}
