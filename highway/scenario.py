"""Exactly placed traffic situations, and the training episode generator built on them.

A `Scenario` lists every vehicle with its lane, position, speed and desired speed; the env
inserts them as given (SUMO's insertion checks are off) and checks they are all on the road
before the first agent step.  Conventions, shared with the env:
  - `position` is the world x of the vehicle's FRONT bumper, in metres along the forward
    direction (SUMO's convention); the road runs from x = 0 to x = road_length.  For an
    oncoming vehicle the front bumper is its smaller-x end.
  - `lane` counts from 0 = rightmost lane of the vehicle's own carriageway: forward lanes
    0..n_lanes-1; oncoming lanes 0..ONCOMING_LANES-1 (only on the "twoway" network).
  - `speed` is the initial speed, `desired_speed` the Krauss max speed kept all episode.

`generate_training_scenario(seed, env_cfg)` draws SPEC §1's random episode from `seed` only,
so the same seed always gives the same episode.  Initial car speeds are the desired speed,
capped at the speed that is safe behind the vehicle ahead in the lane (what SUMO's
departSpeed="max" does), so no car must emergency-brake in the first step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rpf.common.config import EnvConfig
from rpf.highway.sumo_net import ONCOMING_LANES, ROAD_SPEED_LIMIT

FORWARD, ONCOMING = "forward", "oncoming"
DIRECTIONS = (FORWARD, ONCOMING)
INSERTION_SPEED_MARGIN = 0.95   # fraction of the safe follow speed a car starts with, at most
_MAX_PLACEMENT_TRIES = 10_000


class ScenarioError(ValueError):
    """A scenario that cannot be placed on the road as specified."""


@dataclass(frozen=True)
class VehicleSpec:
    """One surrounding vehicle, placed exactly.  `length`/`width` None: the car type's values."""
    lane: int
    position: float
    speed: float
    desired_speed: float
    direction: str = FORWARD
    length: float | None = None
    width: float | None = None


@dataclass(frozen=True)
class EgoSpec:
    """The ego truck (type from EnvConfig: ego_length, ego_width, ego_v_max)."""
    lane: int
    position: float
    speed: float


@dataclass(frozen=True)
class Scenario:
    """A whole initial situation.  `network`: "oneway" (training) or "twoway" (oncoming cases).

    `seed` is informational: it is reported in info["seed"] and in error messages.
    """
    ego: EgoSpec
    vehicles: tuple[VehicleSpec, ...] = field(default_factory=tuple)
    network: str = "oneway"
    seed: int | None = None

    def validate(self, cfg: EnvConfig) -> None:
        """Raise ScenarioError naming the first bad value; return None when placeable."""
        validate_scenario(self, cfg)


def _number(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ScenarioError(f"{what} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ScenarioError(f"{what} must be finite, got {value!r}")
    return v


def _check_lane(lane: object, n: int, what: str) -> None:
    if isinstance(lane, bool) or not isinstance(lane, (int, np.integer)):
        raise ScenarioError(f"{what}.lane must be an int, got {lane!r}")
    if not 0 <= int(lane) < n:
        raise ScenarioError(f"{what}.lane {lane!r} does not exist: lanes are 0..{n - 1}")


def _check_extent(position: float, length: float, road_length: float, what: str) -> None:
    if position - length < 0.0 or position > road_length:
        raise ScenarioError(f"{what}.position {position!r} puts the vehicle (length {length}) "
                            f"off the road [0, {road_length}] (front bumper x; rear = x - length)")


def validate_scenario(sc: Scenario, cfg: EnvConfig) -> None:
    """Every check with a message that names the value: lanes, positions, speeds, overlaps."""
    if not isinstance(sc, Scenario):
        raise ScenarioError(f"expected a Scenario, got {type(sc).__name__}: {sc!r}")
    if sc.network not in ("oneway", "twoway"):
        raise ScenarioError(f"scenario.network must be 'oneway' or 'twoway', got {sc.network!r}")
    if not isinstance(sc.ego, EgoSpec):
        raise ScenarioError(f"scenario.ego must be an EgoSpec, got {sc.ego!r}")
    _check_lane(sc.ego.lane, cfg.n_lanes, "ego")
    ego_pos = _number(sc.ego.position, "ego.position")
    _check_extent(ego_pos, cfg.ego_length, cfg.road_length, "ego")
    ego_speed = _number(sc.ego.speed, "ego.speed")
    if not 0.0 <= ego_speed <= cfg.ego_v_max:
        raise ScenarioError(f"ego.speed {sc.ego.speed!r} out of range [0, {cfg.ego_v_max}]")
    # (direction, lane) -> list of (rear, front, name) for the overlap check
    occupied: dict[tuple[str, int], list[tuple[float, float, str]]] = {
        (FORWARD, int(sc.ego.lane)): [(ego_pos - cfg.ego_length, ego_pos, "ego")]}
    for i, v in enumerate(sc.vehicles):
        name = f"vehicles[{i}]"
        if not isinstance(v, VehicleSpec):
            raise ScenarioError(f"{name} must be a VehicleSpec, got {v!r}")
        if v.direction not in DIRECTIONS:
            raise ScenarioError(f"{name}.direction must be one of {DIRECTIONS}, got {v.direction!r}")
        if v.direction == ONCOMING and sc.network != "twoway":
            raise ScenarioError(f"{name}.direction 'oncoming' needs network='twoway', "
                                f"got network={sc.network!r}")
        _check_lane(v.lane, cfg.n_lanes if v.direction == FORWARD else ONCOMING_LANES, name)
        length = cfg.car_length if v.length is None else _number(v.length, f"{name}.length")
        width = cfg.car_width if v.width is None else _number(v.width, f"{name}.width")
        if not 0.0 < length <= 50.0:
            raise ScenarioError(f"{name}.length {v.length!r} out of range (0, 50]")
        if not 0.0 < width <= cfg.lane_width:
            raise ScenarioError(f"{name}.width {v.width!r} out of range (0, {cfg.lane_width}]")
        pos = _number(v.position, f"{name}.position")
        _check_extent(pos, length, cfg.road_length, name)
        speed = _number(v.speed, f"{name}.speed")
        if not 0.0 <= speed <= ROAD_SPEED_LIMIT:
            raise ScenarioError(f"{name}.speed {v.speed!r} out of range [0, {ROAD_SPEED_LIMIT}]")
        desired = _number(v.desired_speed, f"{name}.desired_speed")
        if not 0.0 < desired <= ROAD_SPEED_LIMIT:
            raise ScenarioError(f"{name}.desired_speed {v.desired_speed!r} out of range "
                                f"(0, {ROAD_SPEED_LIMIT}]")
        occupied.setdefault((v.direction, int(v.lane)), []).append((pos - length, pos, name))
    for (direction, lane), spans in occupied.items():
        spans.sort()
        for (r0, f0, n0), (r1, f1, n1) in zip(spans, spans[1:]):
            if r1 < f0:
                raise ScenarioError(f"{n0} (x {r0:g}..{f0:g}) and {n1} (x {r1:g}..{f1:g}) overlap "
                                    f"in {direction} lane {lane}")


def safe_follow_speed(gap: float, leader_speed: float, decel: float, tau: float, dt: float) -> float:
    """Safe speed behind a leader, modelled on SUMO's Euler-update Krauss safe speed
    (MSCFModel::maximumSafeFollowSpeed): the follower can stop within gap + the leader's
    braking distance, braking with `decel`, reacting after `tau`.  `gap` is the
    bumper-to-bumper gap minus the follower's minGap.  With INSERTION_SPEED_MARGIN it only
    has to be close: tests/test_env.py checks that no car brakes hard in the first step."""
    b = decel * dt
    steps = int(leader_speed / b)
    leader_brake_gap = dt * (steps * leader_speed - b * steps * (steps + 1) / 2)
    g = gap + leader_brake_gap
    if g <= 0.0:
        return 0.0
    n = math.floor(0.5 - (tau + math.sqrt(dt * dt + 4.0 * (dt * (2.0 * g / b - tau) + tau * tau)) * -0.5) / dt)
    h = 0.5 * n * (n - 1) * b * dt
    r = (g - h) / (n * dt + tau)
    return max(0.0, n * b + r)


def generate_training_scenario(seed: int, cfg: EnvConfig) -> Scenario:
    """SPEC §1: ego at ego_start_speed mid-zone on a random lane; n_vehicles cars spread over
    the start zone on random lanes, bumper gaps >= min_insert_gap in a lane; desired speeds
    U[v_min, ego_start_speed] ahead of the ego and U[ego_start_speed, v_max] behind it.
    Runs once per training episode: written for speed (tests/test_env.py pins the output)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ScenarioError(f"seed must be a non-negative int, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    ego_x = cfg.start_zone / 2.0
    ego_lane = int(rng.integers(cfg.n_lanes))
    n_lanes, n_vehicles = cfg.n_lanes, cfg.n_vehicles
    lanes: list[list[tuple[float, float]]] = [[] for _ in range(n_lanes)]
    lanes[ego_lane].append((ego_x - cfg.ego_length, ego_x))
    cars: list[tuple[int, float]] = []
    gap, length = cfg.min_insert_gap, cfg.car_length
    # Candidates are drawn in batches (same stream, far fewer numpy calls) and tried in order.
    batch = 4 * max(n_vehicles, 1)
    tries = 0
    while len(cars) < n_vehicles:
        if tries >= _MAX_PLACEMENT_TRIES:
            raise ScenarioError(f"cannot place {n_vehicles} cars with gaps >= {gap} m in a "
                                f"{cfg.start_zone} m start zone (seed {seed})")
        xs = rng.uniform(length, cfg.start_zone, batch).tolist()
        lane_draws = rng.integers(n_lanes, size=batch).tolist()
        tries += batch
        for x, lane in zip(xs, lane_draws):
            rear = x - length
            occupied = lanes[lane]
            for r, f in occupied:
                if rear - f < gap and r - x < gap:
                    break   # closer than `gap` to a vehicle already in this lane: next candidate
            else:
                occupied.append((rear, x))
                cars.append((lane, x))
                if len(cars) == n_vehicles:
                    break
    u = rng.uniform(size=len(cars)).tolist()
    v_min, v_start, v_max = cfg.v_min, cfg.ego_start_speed, cfg.v_max
    desired = [v_min + (v_start - v_min) * ui if x > ego_x else v_start + (v_max - v_start) * ui
               for (_, x), ui in zip(cars, u)]
    speeds = _capped_start_speeds(cars, desired, ego_lane, ego_x, cfg)
    vehicles = tuple(_forward_car(lane, x, s, d) for (lane, x), s, d in zip(cars, speeds, desired))
    return Scenario(ego=EgoSpec(lane=ego_lane, position=ego_x, speed=cfg.ego_start_speed),
                    vehicles=vehicles, network="oneway", seed=int(seed))


_VEHICLE_SPEC_NEW = object.__new__


def _forward_car(lane: int, position: float, speed: float, desired_speed: float) -> VehicleSpec:
    """VehicleSpec(lane, position, speed, desired_speed) with the other fields at their
    defaults, built without the frozen dataclass __init__ (7 object.__setattr__ calls; this
    is 4x cheaper, and the generator builds 25 per episode).  Same fields, eq, hash, repr."""
    spec = _VEHICLE_SPEC_NEW(VehicleSpec)
    spec.__dict__.update(lane=lane, position=position, speed=speed, desired_speed=desired_speed,
                         direction=FORWARD, length=None, width=None)
    return spec


def _capped_start_speeds(cars: list[tuple[int, float]], desired: list[float], ego_lane: int,
                         ego_x: float, cfg: EnvConfig) -> list[float]:
    """Front to back per lane: start at min(desired, margin * safe speed behind the leader)
    (safe_follow_speed, inlined here with the same arithmetic: it runs 25 times per episode)."""
    speeds = list(desired)
    by_lane: list[list[tuple[float, int]]] = [[] for _ in range(cfg.n_lanes)]
    for i, (lane, x) in enumerate(cars):
        by_lane[lane].append((x, i))
    by_lane[ego_lane].append((ego_x, -1))
    decel, tau, dt, min_gap = cfg.car_decel, cfg.car_tau, cfg.step_length, cfg.min_gap
    ego_len, car_len, ego_speed = cfg.ego_length, cfg.car_length, cfg.ego_start_speed
    b = decel * dt
    dt2, tau2 = dt * dt, tau * tau
    sqrt, floor = math.sqrt, math.floor
    for members in by_lane:
        members.sort(reverse=True)
        for (x_lead, i_lead), (x, i) in zip(members, members[1:]):
            if i < 0:
                continue  # the ego starts at its given speed
            if i_lead < 0:
                lead_len, lead_speed = ego_len, ego_speed
            else:
                lead_len, lead_speed = car_len, speeds[i_lead]
            gap = x_lead - lead_len - x - min_gap
            # == safe_follow_speed(gap, lead_speed, decel, tau, dt)
            steps = int(lead_speed / b)
            g = gap + dt * (steps * lead_speed - b * steps * (steps + 1) / 2)
            if g <= 0.0:
                v_safe = 0.0
            else:
                n = floor(0.5 - (tau + sqrt(dt2 + 4.0 * (dt * (2.0 * g / b - tau) + tau2)) * -0.5) / dt)
                h = 0.5 * n * (n - 1) * b * dt
                v_safe = max(0.0, n * b + (g - h) / (n * dt + tau))
            speeds[i] = min(speeds[i], INSERTION_SPEED_MARGIN * v_safe)
    return speeds


EGO_ID = "ego"


def insert_scenario(ls: Any, sc: Scenario, cfg: EnvConfig, ego_type: str, ego_ours: bool,
                    add: Any = None) -> tuple[list[str], list[float], list[float], list[float]]:
    """Remove every vehicle from the running libsumo simulation `ls` and insert `sc`, front to
    back, at its exact positions and speeds (one simulation step; SUMO's insertion checks
    are off).  A car's desired speed is its speedFactor times the road's speed limit (a
    per-vehicle value, far cheaper than setMaxSpeed, which copies the vehicle type).
    `ego_ours`: speed mode and lane-change mode 0, so SUMO never acts on the ego.
    Returns ids (ego first, then 'v00'.. in scenario order), direction signs (+1 forward,
    -1 oncoming), lengths, widths.  Raises ScenarioError if a vehicle is missing afterwards.
    `add`: a vehicle.add taking string arguments (sumo_net.FastVehicleCalls.add); default
    ls.vehicle.add."""
    veh = ls.vehicle
    remove = veh.remove
    for vid in veh.getIDList():
        remove(vid)
    car_length, car_width, road_length = cfg.car_length, cfg.car_width, cfg.road_length
    ego = sc.ego
    rows = [(EGO_ID, ego_type, FORWARD, ego.lane, ego.position, ego.speed, None,
             cfg.ego_length, cfg.ego_width)]
    for i, v in enumerate(sc.vehicles):
        rows.append((f"v{i:02d}", "car", v.direction, v.lane, v.position, v.speed, v.desired_speed,
                     car_length if v.length is None else v.length,
                     car_width if v.width is None else v.width))
    add = veh.add if add is None else add
    set_factor = veh.setSpeedFactor
    lower_after: list[tuple[str, float]] = []
    # front to back, forward before oncoming (sorted() is stable: ties keep scenario order)
    for vid, vtype, direction, lane, x, speed, desired, length, width in sorted(
            rows, key=lambda r: (r[2] != FORWARD, -r[4])):
        forward = direction == FORWARD
        lane_pos = x if forward else road_length - x
        # positional: id, route, type, depart, departLane, departPos, departSpeed, as the
        # strings the public vehicle.add makes of them (str(); for a float its exact repr)
        add(vid, "fwd" if forward else "onc", vtype, "now", str(int(lane)), str(float(lane_pos)),
            str(float(speed)))
        if desired is not None:   # SUMO refuses a departSpeed above the desired speed: lower it after
            set_factor(vid, max(float(desired), float(speed)) / ROAD_SPEED_LIMIT)
            if desired < speed:
                lower_after.append((vid, float(desired) / ROAD_SPEED_LIMIT))
            if length != car_length:
                veh.setLength(vid, float(length))
            if width != car_width:
                veh.setWidth(vid, float(width))
    if ego_ours:
        veh.setSpeedMode(EGO_ID, 0)
        veh.setLaneChangeMode(EGO_ID, 0)
    ls.simulationStep()
    for vid, factor in lower_after:
        set_factor(vid, factor)
    ids = [r[0] for r in rows]
    if veh.getIDCount() != len(rows):
        missing = sorted(set(ids) - set(veh.getIDList()))
        raise ScenarioError(f"only {veh.getIDCount()} of {len(rows)} vehicles are on the road after "
                            f"insertion (missing {missing}, seed {sc.seed})")
    return (ids, [1.0 if r[2] == FORWARD else -1.0 for r in rows],
            [float(r[7]) for r in rows], [float(r[8]) for r in rows])
