"""The SUMO highway as a Gymnasium env (SPEC §1-2), id "rpf/Highway-v0".

One step = one second of SUMO.  The ego truck is ours: each step its speed is set to
clip(v0 + a*dt, 0, ego_v_max) (speed mode 0, so SUMO never alters it) and a lateral command
starts a SUMO lane change (lane-change mode 0, so SUMO never changes lanes by itself) that
lasts lc_duration steps and cannot be aborted; lateral commands during it are ignored and
cost nothing (with env.lc_cost_mid_change, the authors' rule, each costs r_lc).  With
ego_driver="sumo" the ego is SUMO's own Krauss/LC2013 truck (tau = t_gap)
and the action is ignored: the SUMO driver baseline, scored by the same reward code.
`step(action, sumo_drives=True)` hands one step of the agent's ego to that driver (the `sumo`
fallback, policy/fallbacks.py): SUMO's speed and lane-change modes and tau = t_gap for the step,
then the agent's control again; a lane change SUMO starts runs its course like one of the agent's,
and info["action"] is the action table's nearest description of what SUMO did.

Observation: policy/spaces.py layout, built by `build_observation` (x = front bumper x,
y = lateral offset from the centre of forward lane 0, v = signed longitudinal velocity,
lane-change state = sgn(lateral motion), 0 once a vehicle sits on a lane centre).
The per-step geometry (observation, overlaps, near collisions) is highway/observation.py.
Reward per step (info["reward_terms"]): v0/ego_v_max; r_col on collision or leaving the road
(terminal); r_near at most once, not terminal (on a terminal step only r_col applies; the
raw reasons still appear in info["near_collision"]); r_lc when a lane change starts
(a lateral command out of the outer lanes starts one too, and ends off the road).
"""
from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from rpf.common.config import ConfigError, EnvConfig, env_config
from rpf.highway.episode_seeds import TRAINING_SEED_LIMIT
from rpf.highway.observation import build_observation, detect_near_collisions, ego_overlaps
from rpf.highway.scenario import EGO_ID as EGO
from rpf.highway.scenario import Scenario, ScenarioError, generate_training_scenario, insert_scenario, validate_scenario
from rpf.highway.sumo_net import SumoSimulation
from rpf.policy.spaces import ACTIONS, N_ACTIONS, OBS_DIM

ENV_ID = "rpf/Highway-v0"
EGO_DRIVERS = ("agent", "sumo")
SUMO_SPEED_MODE, SUMO_LANE_CHANGE_MODE = 31, 1621   # SUMO's defaults: what the SUMO driver's ego runs with
RENDER_FPS = 4       # frames (= simulated seconds) per second of a recorded video: the GIFs' speed-up
_POSITIVE = ("n_lanes", "lane_width", "start_zone", "road_length", "v_min", "ego_v_max", "ego_length",
             "ego_width", "car_length", "car_width", "car_decel", "sensor_range", "max_steps", "step_length")
_NON_NEGATIVE = ("n_vehicles", "ego_start_speed", "min_insert_gap", "lc_duration", "t_gap", "a_emergency")


class SimulationError(RuntimeError):
    """SUMO failed during an episode; the message names the episode's seed and step."""


def check_env_config(cfg: EnvConfig) -> None:
    """The value ranges the env needs (a type alone cannot say them), as ConfigErrors naming
    env.<key>: the same for a TOML file, --set and gym.make options."""
    for name in _POSITIVE:
        if not getattr(cfg, name) > 0:
            raise ConfigError(f"env.{name} must be > 0, got {getattr(cfg, name)!r}")
    for name in _NON_NEGATIVE:
        if not getattr(cfg, name) >= 0:
            raise ConfigError(f"env.{name} must be >= 0, got {getattr(cfg, name)!r}")
    if not cfg.v_min < cfg.v_max:
        raise ConfigError(f"env.v_min ({cfg.v_min!r}) must be below env.v_max ({cfg.v_max!r})")
    for lo, hi in (("ego_start_speed", "ego_v_max"), ("start_zone", "road_length")):
        if getattr(cfg, lo) > getattr(cfg, hi):
            raise ConfigError(f"env.{lo} ({getattr(cfg, lo)!r}) must be at most env.{hi} ({getattr(cfg, hi)!r})")


class HighwayEnv(gymnasium.Env):
    """Gymnasium env on its own SUMO simulation (close() it to end SUMO).

    `gym.make(ENV_ID, **options)` passes everything here: `options` are EnvConfig fields
    (n_vehicles=10, v_max=30.0, sensor_range=150.0, ...) on top of `env_cfg` (default the
    paper's), read and refused exactly as the TOML [env] table (common/config.env_config).
    `backend`: "auto" (libsumo for the first env of a process, TraCI for every further one),
    "libsumo" or "traci" (highway/sumo_net.py); both give the same numbers.  `render_mode`
    "rgb_array": render() returns the top-down picture of the figures (highway/render.py)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, env_cfg: EnvConfig | None = None, ego_driver: str = "agent",
                 network: str = "oneway", *, backend: str = "auto", render_mode: str | None = None,
                 **options: Any):
        if ego_driver not in EGO_DRIVERS:
            raise ValueError(f"ego_driver must be one of {EGO_DRIVERS}, got {ego_driver!r}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        if env_cfg is not None and not isinstance(env_cfg, EnvConfig):
            raise TypeError(f"env_cfg must be an EnvConfig, got {type(env_cfg).__name__}")
        self.cfg = env_config(options, env_cfg) if options else (env_cfg if env_cfg is not None else EnvConfig())
        check_env_config(self.cfg)
        self.ego_driver = ego_driver
        self.render_mode = render_mode
        self._ego_ours = ego_driver == "agent"
        self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32)
        self.action_space = gymnasium.spaces.Discrete(N_ACTIONS)
        self._lc_steps = int(round(self.cfg.lc_duration / self.cfg.step_length))
        self._sim = SumoSimulation(self.cfg, network, backend)
        self._ls = self._sim.ls
        self._sumo_errors = self._sim.errors
        self._renderer: Any = None
        self._ids: list[str] = []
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
        self._sim.fast.untrack()              # TraCI: unsubscribe before insert_scenario removes them
        self._ids = []
        self._sim.use_network(sc.network)
        ego_type = "ego" if self.ego_driver == "agent" else "ego_sumo"
        fast = self._sim.fast
        self._ids, self._dir, self._len, self._wid = insert_scenario(
            self._ls, sc, self.cfg, ego_type, ego_ours=self._ego_ours, add=fast.add)
        fast.track(self._ids)
        self._desired = [self.cfg.ego_v_max] + [v.desired_speed for v in sc.vehicles]
        self._all_forward = all(d > 0 for d in self._dir)
        self._read_state()
        want = [sc.ego.position] + [v.position for v in sc.vehicles]
        for vid, x, w in zip(self._ids, self._x, want):
            if abs(x - w) > 1e-6:
                raise ScenarioError(f"{vid} was inserted at x={x} instead of {w} (seed {sc.seed})")

    # ------------------------------------------------------------------------------ step
    def step(self, action: Any, *, sumo_drives: bool = False):
        """One second.  `sumo_drives`: the SUMO driver drives the agent's ego this step (the action
        is ignored; an ego_driver='sumo' env is SUMO's on every step anyway)."""
        a = action if type(action) is int and 0 <= action < N_ACTIONS else self._check_action(action)
        if self._done:
            when = "before the first reset()" if self._ended_at is None else \
                f"after the episode ended at step {self._ended_at}"
            raise RuntimeError(f"step() called {when}; call reset() first")
        cfg, ls = self.cfg, self._ls
        handed = sumo_drives and self._ego_ours
        acc, lat = (0.0, 0) if handed else ACTIONS[a]
        lc_started = off_road = False
        lc_before = self._lc_left
        try:
            if handed:
                self._hand_to_sumo(True)
            elif self._ego_ours:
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
            if handed:
                self._hand_to_sumo(False)
            fast = self._sim.fast
            if fast.arrived_number():
                self._drop_arrived(set(fast.arrived_ids()))
            px, py, pv, plat = self._x, self._y, self._v, self._lat
            self._read_state(py)
            sumo_collision = EGO in fast.colliding_ids()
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
        elif handed:
            lc_started = lat_now[0] != 0.0 and lc_before == 0
            if lc_started:            # SUMO began a lane change: it runs its course as the agent's would
                self._ego_lane += int(lat_now[0])
                self._lc_left = self._lc_steps - 1
            a = nearest_action((v[0] - pv[0]) / cfg.step_length, int(lat_now[0]) if lc_started else 0)
        dirs, lengths, widths = self._dir, self._len, self._wid
        collision = sumo_collision or ego_overlaps(x, y, dirs, lengths, widths)
        near = detect_near_collisions(px, py, pv, x, y, v, dirs, lengths, widths, cfg)
        terminated = collision or off_road
        truncated = not terminated and t >= cfg.max_steps
        v0 = v[0]
        speed_term = v0 / cfg.ego_v_max
        col_term = cfg.r_col if terminated else 0.0
        near_term = cfg.r_near if near and not terminated else 0.0
        # r_lc for a lane change started; with env.lc_cost_mid_change (the authors' rule) for every
        # lateral command, also one the ongoing change ignores
        charged = lc_started or (cfg.lc_cost_mid_change and self._ego_ours and not handed and lat != 0)
        lc_term = cfg.r_lc if charged else 0.0
        if terminated or truncated:
            self._done, self._ended_at = True, t
        info = {"seed": self._seed, "step": t, "ego_speed": v0, "action": a, "sumo_drove": handed,
                "collision": collision, "off_road": off_road, "near_collision": near,
                "lane_change_started": lc_started, "lane_changing": lat_now[0] != 0.0,
                "reward_terms": {"speed": speed_term, "collision": col_term,
                                 "near_collision": near_term, "lane_change": lc_term}}
        reward = speed_term + col_term + near_term + lc_term
        return build_observation(x, y, v, lat_now, cfg), reward, terminated, truncated, info

    def _hand_to_sumo(self, give: bool) -> None:
        """Give the ego's next step to the SUMO driver (its modes, speed and tau = t_gap), or take
        it back (modes 0, the agent's headway type tau)."""
        veh, cfg = self._ls.vehicle, self.cfg
        if give:
            veh.setSpeedMode(EGO, SUMO_SPEED_MODE)
            veh.setLaneChangeMode(EGO, SUMO_LANE_CHANGE_MODE)
            veh.setTau(EGO, cfg.t_gap)
            veh.setSpeed(EGO, -1.0)
        else:
            veh.setSpeedMode(EGO, 0)
            veh.setLaneChangeMode(EGO, 0)
            veh.setTau(EGO, cfg.car_tau)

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
        for name in ("_ids", "_dir", "_len", "_wid", "_x", "_y", "_v", "_lat", "_desired"):
            old = getattr(self, name)
            setattr(self, name, [old[i] for i in keep])

    def _observe(self) -> np.ndarray:
        return build_observation(self._x, self._y, self._v, self._lat, self.cfg)

    # ------------------------------------------------------------------ what SUMO holds
    @property
    def backend(self) -> str:
        """"libsumo" or "traci": which backend this env's simulation runs on."""
        return self._sim.backend

    @property
    def sumo(self) -> Any:
        """The simulation's API (the libsumo module or a traci Connection, with the same calls):
        for reading or changing this env's simulation, as the OOD cases and the tests do."""
        return self._sim.ls

    def frame(self) -> dict[str, Any]:
        """The world state in highway/trajectory.py's frame format (ego first), from the state
        the env read this step: no SUMO call (tests compare it with trajectory.read_frame)."""
        return {"vehicles": [
            {"id": vid, "x": x, "y": y, "v": v, "desired": desired, "length": length, "width": width,
             "direction": int(d)}
            for vid, x, y, v, desired, length, width, d in zip(
                self._ids, self._x, self._y, self._v, self._desired, self._len, self._wid, self._dir)]}

    def render(self) -> np.ndarray:
        """The top-down picture of this step (HxWx3 uint8), following the ego; an empty road
        before the first reset."""
        if self.render_mode != "rgb_array":
            raise RuntimeError(f"render() needs render_mode='rgb_array' (this env has {self.render_mode!r}): "
                               f"gym.make({ENV_ID!r}, render_mode='rgb_array')")
        if self._renderer is None:
            # matplotlib is imported here, not at the top: a training actor never renders
            from rpf.highway.render import FrameRenderer
            self._renderer = FrameRenderer(self.cfg)
        return self._renderer.draw(self.frame() if self._ids else {"vehicles": []}, self._sim.network or "oneway",
                                   f"t = {self._t} s")

    def close(self) -> None:
        self._done = True
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._sim.close()


def nearest_action(acc: float, lateral: int) -> int:
    """The action of the table closest to acceleration `acc` (m/s^2) with lateral command `lateral`
    (+1, 0, -1): how a step SUMO drove is written down (ties to the lower index)."""
    options = [i for i, (_, lat) in enumerate(ACTIONS) if lat == lateral]
    return min(options, key=lambda i: (abs(ACTIONS[i][0] - acc), i))


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="rpf.highway.env:HighwayEnv")
