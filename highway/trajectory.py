"""What the pictures and the OOD reports need from the running simulation: every vehicle's
position, size and speed, read straight from SUMO, and the ego's gap to the others.

Why read SUMO and not the env's observation: the observation is clipped to the 200 m sensor
range and normalised; a top-down picture and the minimum gap need the true world state.
A frame is a plain dict (JSON-ready) so trajectories can be stored with the OOD results and
drawn later without SUMO (HighwayEnv.frame() gives the same from the env's own state):

    {"vehicles": [{"id", "x" (front bumper, world m), "y" (m from the centre of forward lane 0),
                   "v" (signed speed, m/s), "desired" (m/s), "length", "width",
                   "direction" (+1 forward, -1 oncoming)}, ...]}   (ego first)
"""
from __future__ import annotations

import math
from typing import Any

from rpf.common.config import EnvConfig
from rpf.highway.observation import lane_span, py_overlaps
from rpf.highway.scenario import EGO_ID, ONCOMING, Scenario
from rpf.highway.sumo_net import FORWARD_EDGE, ONCOMING_EDGE, ONCOMING_LANES, ROAD_SPEED_LIMIT


def road_layout(cfg: EnvConfig, network: str) -> dict[str, Any]:
    """Lane centres (y, m from forward lane 0) by direction, for drawing the road."""
    lanes = [{"y": i * cfg.lane_width, "direction": 1} for i in range(cfg.n_lanes)]
    if network == "twoway":
        # the oncoming edge lies left of the forward lanes, its lane 0 nearest to them
        # (highway/sumo_net.py; checked against SUMO's lane shapes in tests/test_ood.py)
        lanes += [{"y": (cfg.n_lanes + i) * cfg.lane_width, "direction": -1} for i in range(ONCOMING_LANES)]
    return {"lane_width": cfg.lane_width, "lanes": lanes, "network": network}


def sumo_lane_centres(ls: Any) -> dict[str, float]:
    """World y of every lane centre of the network loaded in `ls` (HighwayEnv.sumo: the
    libsumo module or a traci Connection), relative to forward lane 0."""
    y0 = ls.lane.getShape(f"{FORWARD_EDGE}_0")[0][1]
    out = {}
    for lane_id in ls.lane.getIDList():
        if lane_id.startswith((FORWARD_EDGE, ONCOMING_EDGE)):
            out[lane_id] = ls.lane.getShape(lane_id)[0][1] - y0
    return out


def read_frame(cfg: EnvConfig, ls: Any) -> dict[str, Any]:
    """The current state of every vehicle in the simulation `ls` (HighwayEnv.sumo: the
    libsumo module or a traci Connection), ego first."""
    veh = ls.vehicle
    y0 = ls.lane.getShape(f"{FORWARD_EDGE}_0")[0][1]
    ids = sorted(veh.getIDList(), key=lambda v: (v != EGO_ID, v))
    rows = []
    for vid in ids:
        x, y = veh.getPosition(vid)
        direction = -1 if veh.getRoadID(vid) == ONCOMING_EDGE else 1
        desired = cfg.ego_v_max if vid == EGO_ID else veh.getSpeedFactor(vid) * ROAD_SPEED_LIMIT
        rows.append({"id": vid, "x": float(x), "y": float(y - y0), "v": float(veh.getSpeed(vid)) * direction,
                     "desired": float(desired), "length": float(veh.getLength(vid)),
                     "width": float(veh.getWidth(vid)), "direction": direction})
    return {"vehicles": rows}


def scenario_frame(sc: Scenario, cfg: EnvConfig) -> dict[str, Any]:
    """The frame a scenario describes (its initial state), without SUMO: for pictures."""
    rows = [{"id": EGO_ID, "x": float(sc.ego.position), "y": sc.ego.lane * cfg.lane_width,
             "v": float(sc.ego.speed), "desired": cfg.ego_v_max, "length": cfg.ego_length,
             "width": cfg.ego_width, "direction": 1}]
    for i, v in enumerate(sc.vehicles):
        onc = v.direction == ONCOMING
        rows.append({"id": f"v{i:02d}", "x": float(v.position),
                     "y": ((cfg.n_lanes + v.lane) if onc else v.lane) * cfg.lane_width,
                     "v": -float(v.speed) if onc else float(v.speed), "desired": float(v.desired_speed),
                     "length": cfg.car_length if v.length is None else float(v.length),
                     "width": cfg.car_width if v.width is None else float(v.width),
                     "direction": -1 if onc else 1})
    return {"vehicles": rows}


def ego_gaps(frame: dict[str, Any], cfg: EnvConfig) -> tuple[float, float]:
    """(gap ahead, gap behind): bumper-to-bumper distance from the ego to the nearest vehicle
    ahead / behind that overlaps a lane the ego occupies (both lanes while it changes lanes;
    the same lane rule as the env's near-collision check).  inf when there is none; <= 0 means
    the bodies overlap longitudinally (a collision when they also overlap laterally)."""
    rows = frame["vehicles"]
    ego = rows[0]
    lo, hi = lane_span(ego["y"], ego["width"], cfg.lane_width)
    band_lo, band_hi = (lo - 0.5) * cfg.lane_width + 1e-6, (hi + 0.5) * cfg.lane_width - 1e-6
    front0, rear0 = ego["x"], ego["x"] - ego["length"]
    ahead = behind = math.inf
    for r in rows[1:]:
        if not py_overlaps(r["y"], 0.5 * r["width"], band_lo, band_hi):
            continue
        lo_x, hi_x = (r["x"] - r["length"], r["x"]) if r["direction"] > 0 else (r["x"], r["x"] + r["length"])
        if lo_x + hi_x >= front0 + rear0:          # its centre is ahead of the ego's centre
            ahead = min(ahead, lo_x - front0)
        else:
            behind = min(behind, rear0 - hi_x)
    return ahead, behind
