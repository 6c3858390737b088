"""The env's per-step geometry: pure functions on plain lists (ego first), no SUMO.

Why lists: with 26 vehicles the same logic in numpy on arrays this small measured about 4x
slower (highway/env.py calls these every step).  Why a module of their own: the
trajectory pictures and OOD gaps (highway/trajectory.py) use the same lane rule.
"""
from __future__ import annotations

import math

import numpy as np

from rpf.common.config import EnvConfig
from rpf.policy.spaces import MASK, N_SLOTS, OBS_DIM


def lane_span(y: float, width: float, lane_width: float) -> tuple[int, int]:
    """Lowest and highest lane index a body overlaps (two lanes while changing)."""
    return (math.floor((y - 0.5 * width) / lane_width + 0.5 + 1e-6),
            math.floor((y + 0.5 * width) / lane_width + 0.5 - 1e-6))


def ego_overlaps(x: list, y: list, dirs: list, length: list, width: list) -> bool:
    """Whether the ego's footprint overlaps another vehicle's (complements SUMO's collision
    list, which compares vehicles along lanes only)."""
    x0, y0, l0, w0 = x[0], y[0], length[0], width[0]
    r0 = x0 - l0
    for i in range(1, len(x)):
        xi, li = x[i], length[i]
        if abs(xi - x0) >= li + l0 or abs(y[i] - y0) >= 0.5 * (width[i] + w0) - 1e-6:
            continue
        rear, front = (xi - li, xi) if dirs[i] > 0 else (xi, xi + li)
        if min(front, x0) - max(rear, r0) > 1e-6:
            return True
    return False


def detect_near_collisions(px: list, py: list, pv: list, x: list, y: list, v: list, dirs: list,
                           length: list, width: list, cfg: EnvConfig) -> list[str]:
    """SPEC §2's near collisions over one step (p* = state before it, others = after it):
    'time_gap': a vehicle ahead in a lane the ego occupies after the step, bumper gap
    < t_gap * v0 (v0 > 0); 'emergency_brake': in a lane the ego occupied before the step, the
    nearest vehicle behind the ego (whose leader is the ego) slowed by more than a_emergency*dt.
    A body occupies lane l when it overlaps l's band [l - 1/2, l + 1/2] * lane_width
    (py_overlaps, inlined: this runs every step)."""
    reasons: list[str] = []
    lw, n, eps = cfg.lane_width, len(x), 1e-6
    x0, v0 = x[0], v[0]
    if v0 > 0.0:
        lo0, hi0 = lane_span(y[0], width[0], lw)
        band_lo, band_hi = (lo0 - 0.5) * lw + eps, (hi0 + 0.5) * lw - eps
        limit = cfg.t_gap * v0
        for i in range(1, n):
            xi = x[i]
            if dirs[i] > 0 and xi > x0 and xi - length[i] - x0 < limit:
                half, yi = 0.5 * width[i], y[i]
                if yi + half > band_lo and yi - half < band_hi:
                    reasons.append("time_gap")
                    break
    plo0, phi0 = lane_span(py[0], width[0], lw)
    px0, brake = px[0], (cfg.a_emergency + 1e-3) * cfg.step_length
    for lane in range(plo0, phi0 + 1):
        band_lo, band_hi = (lane - 0.5) * lw + eps, (lane + 0.5) * lw - eps
        j, xj = -1, -math.inf
        for i in range(1, n):       # the nearest forward vehicle behind the ego in this lane
            pxi = px[i]
            if dirs[i] > 0 and xj < pxi < px0:
                half, yi = 0.5 * width[i], py[i]
                if yi + half > band_lo and yi - half < band_hi:
                    j, xj = i, pxi
        if j > 0 and pv[j] - v[j] > brake:
            reasons.append("emergency_brake")
            break
    return reasons


def py_overlaps(y: float, half_width: float, band_lo: float, band_hi: float) -> bool:
    """Whether a body centred at lateral y overlaps the lateral band (band_lo, band_hi)."""
    return y + half_width > band_lo and y - half_width < band_hi


def build_observation(x: list, y: list, v: list, lat: list, cfg: EnvConfig) -> np.ndarray:
    """SPEC §2's normalised state in policy/spaces.py's layout: vehicles within sensor_range
    (|x_i - x0|), nearest first, at most N_SLOTS; empty slots all 0 with mask 0; clipped.
    (A float64 array assigned into the float32 buffer rounds exactly as the list would, at
    under half the cost.)"""
    x0, y0, v0 = x[0], y[0], v[0]
    rng, dv = cfg.sensor_range, cfg.v_max - cfg.v_min
    y_max = (cfg.n_lanes - 1) * cfg.lane_width or cfg.lane_width
    near = [(d, i) for i, xi in enumerate(x) if (d := abs(xi - x0)) <= rng]
    near.sort()
    if near:            # then x0 is finite and near[0] is the ego itself, (0.0, 0)
        del near[0]
    del near[N_SLOTS:]
    vals = [2.0 * y0 / y_max - 1.0, 2.0 * v0 / cfg.ego_v_max - 1.0, lat[0]]
    for _, i in near:
        vals += ((x[i] - x0) / rng, (y[i] - y0) / y_max, (v[i] - v0) / dv, lat[i])
    obs = np.zeros(OBS_DIM, np.float32)
    obs[:len(vals)] = np.array(vals, np.float64)
    obs[MASK.start:MASK.start + len(near)] = 1.0
    return _clip_unit(obs)


def _clip_unit(obs: np.ndarray) -> np.ndarray:
    """np.clip(obs, -1, 1, out=obs) by its two ufuncs (clip is max then min; same values,
    without np.clip's dispatch overhead, a third of this function's cost)."""
    return np.minimum(np.maximum(obs, -1.0, out=obs), 1.0, out=obs)
