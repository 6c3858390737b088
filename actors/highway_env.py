"""The SUMO highway as a Gymnasium env (SPEC §1-2), id "rpf/Highway-v0".

One step = one second of SUMO.  The ego truck is ours: each step its speed is set to
clip(v0 + a*dt, 0, ego_v_max) (speed mode 0, so SUMO never alters it) and a lateral command
starts a SUMO lane change (lane-change mode 0, so SUMO never changes lanes by itself) that
lasts lc_duration steps and cannot be aborted; lateral commands during it are ignored and
cost nothing.  With ego_driver="sumo" the ego is SUMO's own Krauss/LC2013 truck (tau = t_gap)
and the action is ignored: the SUMO driver baseline, scored by the same reward code.

Observation: common/spaces.py layout, built by `build_observation` (x = front bumper x,
y = lateral offset from the centre of forward lane 0, v = signed longitudinal velocity,
lane-change state = sgn(lateral motion), 0 once a vehicle sits on a lane centre).
The per-step geometry works on plain lists: with 26 vehicles that measured about 4x faster
than the same logic in numpy on arrays this small.
Reward per step (info["reward_terms"]): v0/ego_v_max; r_col on collision or leaving the road
(terminal); r_near at most once, not terminal (on a terminal step only r_col applies; the
raw reasons still appear in info["near_collision"]); r_lc when a lane change starts
(a lateral command out of the outer lanes starts one too, and ends off the road).
"""
from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np

from rpf.actors.scenario import EGO_ID as EGO
from rpf.actors.scenario import Scenario, ScenarioError, generate_training_scenario, insert_scenario, validate_scenario
from rpf.actors.sumo_net import SumoSimulation
from rpf.common.config import EnvConfig
from rpf.common.episode_seeds import TRAINING_SEED_LIMIT
from rpf.common.spaces import ACTIONS, MASK, N_ACTIONS, N_SLOTS, OBS_DIM

ENV_ID = "rpf/Highway-v0"
EGO_DRIVERS = ("agent", "sumo")


class SimulationError(RuntimeError):
    """SUMO failed during an episode; the message names the episode's seed and step."""


class HighwayEnv(gymnasium.Env):
    """Gymnasium env on the process's single libsumo simulation (close() it to free libsumo)."""

    metadata = {"render_modes": []}

    def __init__(self, env_cfg: EnvConfig | None = None, ego_driver: str = "agent",
                 network: str = "oneway"):
        if ego_driver not in EGO_DRIVERS:
            raise ValueError(f"ego_driver must be one of {EGO_DRIVERS}, got {ego_driver!r}")
        self.cfg = env_cfg if env_cfg is not None else EnvConfig()
        self.ego_driver = ego_driver
        self._ego_ours = ego_driver == "agent"
        self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32)
        self.action_space = gymnasium.spaces.Discrete(N_ACTIONS)
        self._lc_steps = int(round(self.cfg.lc_duration / self.cfg.step_length))
        self._sim = SumoSimulation(self.cfg, network)
        self._ls = self._sim.ls
        self._sumo_errors = (self._ls.TraCIException, self._ls.FatalTraCIError)
        self._done = True
        self._ended_at: int | None = None
        self._seed: int | None = None
        self._t = 0

    # ----------------------------------------------------------------------------- reset
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        scenario = options.pop("scenario", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; only 'scenario' is accepted")
        if scenario is None:
            ep_seed = seed if seed is not None else int(self.np_random.integers(TRAINING_SEED_LIMIT))
            scenario = generate_training_scenario(ep_seed, self.cfg)
        else:
            validate_scenario(scenario, self.cfg)
        self._seed = scenario.seed
        try:
            self._place(scenario)
        except self._sumo_errors as e:
            raise SimulationError(f"SUMO failed placing the episode with seed={self._seed}: {e}") from e
        self._t, self._done, self._ended_at = 0, False, None
        self._lc_left = 0
        self._ego_lane = int(scenario.ego.lane)
        info = {"seed": self._seed, "step": 0, "ego_speed": float(self._v[0]), "scenario": scenario}
        return self._observe(), info

    def _place(self, sc: Scenario) -> None:
        """Insert the scenario exactly and check every vehicle is where it was asked to be."""
        self._sim.use_network(sc.network)
        ego_type = "ego" if self.ego_driver == "agent" else "ego_sumo"
        self._ids, self._dir, self._len, self._wid = insert_scenario(
            self._ls, sc, self.cfg, ego_type, ego_ours=self._ego_ours, add=self._sim.fast.add)
        self._all_forward = all(d > 0 for d in self._dir)
        self._read_state()
        want = [sc.ego.position] + [v.position for v in sc.vehicles]
        for vid, x, w in zip(self._ids, self._x, want):
            if abs(x - w) > 1e-6:
                raise ScenarioError(f"{vid} was inserted at x={x} instead of {w} (seed {sc.seed})")

    # ------------------------------------------------------------------------------ step
    def step(self, action: Any):
        a = action if type(action) is int and 0 <= action < N_ACTIONS else self._check_action(action)
        if self._done:
            when = "before the first reset()" if self._ended_at is None else \
                f"after the episode ended at step {self._ended_at}"
            raise RuntimeError(f"step() called {when}; call reset() first")
        cfg, ls = self.cfg, self._ls
        acc, lat = ACTIONS[a]
        lc_started = off_road = False
        try:
            if self._ego_ours:
                v_new = min(max(self._v[0] + acc * cfg.step_length, 0.0), cfg.ego_v_max)
                ls.vehicle.setSpeed(EGO, v_new)
                if lat != 0 and self._lc_left == 0:
                    lc_started = True
                    target = self._ego_lane + lat
                    if 0 <= target < cfg.n_lanes:
                        ls.vehicle.changeLane(EGO, target, cfg.step_length)
                        self._ego_lane, self._lc_left = target, self._lc_steps
                    else:
                        off_road = True
            ls.simulationStep()
            sim = ls.simulation
            if sim.getArrivedNumber():
                self._drop_arrived(set(sim.getArrivedIDList()))
            px, py, pv, plat = self._x, self._y, self._v, self._lat
            self._read_state(py)
            sumo_collision = EGO in sim.getCollidingVehiclesIDList()
        except self._sumo_errors as e:
            self._done, self._ended_at = True, self._t
            raise SimulationError(f"SUMO failed in the episode with seed={self._seed} at step "
                                  f"{self._t + 1}: {e}") from e
        self._t = t = self._t + 1
        if self._lc_left > 0:
            self._lc_left -= 1
        x, y, v, lat_now = self._x, self._y, self._v, self._lat
        if not self._ego_ours:
            lc_started = lat_now[0] != 0.0 and lat_now[0] != plat[0]
        dirs, lengths, widths = self._dir, self._len, self._wid
        collision = sumo_collision or ego_overlaps(x, y, dirs, lengths, widths)
        near = detect_near_collisions(px, py, pv, x, y, v, dirs, lengths, widths, cfg)
        terminated = collision or off_road
        truncated = not terminated and t >= cfg.max_steps
        v0 = v[0]
        speed_term = v0 / cfg.ego_v_max
        col_term = cfg.r_col if terminated else 0.0
        near_term = cfg.r_near if near and not terminated else 0.0
        lc_term = cfg.r_lc if lc_started else 0.0
        if terminated or truncated:
            self._done, self._ended_at = True, t
        info = {"seed": self._seed, "step": t, "ego_speed": v0,
                "collision": collision, "off_road": off_road, "near_collision": near,
                "lane_change_started": lc_started, "lane_changing": lat_now[0] != 0.0,
                "reward_terms": {"speed": speed_term, "collision": col_term,
                                 "near_collision": near_term, "lane_change": lc_term}}
        reward = speed_term + col_term + near_term + lc_term
        return build_observation(x, y, v, lat_now, cfg), reward, terminated, truncated, info

    def _check_action(self, action: Any) -> int:
        if type(action) is int and 0 <= action < N_ACTIONS:
            return action
        if isinstance(action, np.ndarray) and action.shape == ():
            action = action.item()
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)) \
                or not 0 <= int(action) < N_ACTIONS:
            raise ValueError(f"action must be an int in 0..{N_ACTIONS - 1}, got {action!r}")
        return int(action)

    # ------------------------------------------------------------------------ sim state
    def _read_state(self, prev_y: list[float] | None = None) -> None:
        """x, y, v, lane-change state of every vehicle, as lists (ego first).  Per-value
        getters: faster than subscriptions with libsumo (bench/bench_env.py measures both).
        Lane-change state = sgn(lateral motion over the last step), 0 on a lane centre: a
        SUMO lane change moves a vehicle sideways at a constant rate until it is centred
        (this equals SUMO's sgn(lateral speed), which lingers on the completing step, and
        saves one getter per vehicle)."""
        fast, y_off = self._sim.fast, self._sim.lane0_y
        ids = self._ids
        pos = list(map(fast.get_position, ids))
        self._x = [p[0] for p in pos]
        self._y = ys = [p[1] - y_off for p in pos]
        if self._all_forward:      # speed * 1.0 is the speed: skip the multiplications
            self._v = list(map(fast.get_speed, ids))
        else:
            self._v = [s * d for s, d in zip(map(fast.get_speed, ids), self._dir)]
        if prev_y is None:
            self._lat = [0.0] * len(ids)
        elif ys == prev_y:          # nobody moved sideways (the usual step)
            self._lat = [0.0] * len(ids)
        else:
            lw = self.cfg.lane_width
            self._lat = [0.0 if y == p or abs(y / lw - round(y / lw)) * lw <= 1e-3 else
                         (1.0 if y > p else -1.0) for y, p in zip(ys, prev_y)]

    def _drop_arrived(self, arrived: set[str]) -> None:
        """Vehicles that reached the end of their road leave SUMO; drop them everywhere."""
        if EGO in arrived:
            self._done, self._ended_at = True, self._t
            raise SimulationError(f"the ego reached the end of the road (road_length "
                                  f"{self.cfg.road_length} m) in the episode with seed={self._seed}")
        keep = [i for i, v in enumerate(self._ids) if v not in arrived]
        for name in ("_ids", "_dir", "_len", "_wid", "_x", "_y", "_v", "_lat"):
            old = getattr(self, name)
            setattr(self, name, [old[i] for i in keep])

    def _observe(self) -> np.ndarray:
        return build_observation(self._x, self._y, self._v, self._lat, self.cfg)

    def close(self) -> None:
        self._done = True
        self._sim.close()


# ------------------------------------------------------ pure geometry (lists: ego first)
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
    """SPEC §2's normalised state in common/spaces.py's layout: vehicles within sensor_range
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


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="rpf.actors.highway_env:HighwayEnv")
