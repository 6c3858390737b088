"""What a safe rule does instead of the greedy action: its fallback, a policy too (issue 36).

    brake   a_safe: -4 m/s^2 in the lane (SPEC §3), its legal equivalent
    follow  the in-lane action a car-follower would take behind the observed leader: the largest
            of +1, 0, -1, -4 m/s^2 that does not exceed the acceleration SUMO's Krauss model
            (tau = env.car_tau, b = env.car_decel) allows towards its safe speed
            v_safe = v_l + (g - v_l tau) / ((v + v_l) / (2 b) + tau), -4 where none does
    sumo    the SUMO driver drives the step (HighwayEnv.step(..., sumo_drives=True)): SUMO's own
            Krauss and LC2013 with tau = t_gap on the true state, the same driver as the SUMO driver
            baseline, which collides in none of the benchmark's instances.  Its action is known only
            after the step (info["action"]); before it, the rule's nominal fallback is a_safe's legal
            equivalent, and every hand-over counts as a departure from greedy (policy/budget.py)

Why `follow`: the first registered benchmark (results/RESULTS.md) found that a gate falling back
to full braking avoids every collision but costs in-distribution return, because -4 m/s^2 brakes
harder than most alarms need.  `follow` brakes only as hard as the gap to the leader asks.  It is
computed from the observation alone (policy/spaces.py's layout, de-normalised with the env's
constants), so it needs no simulator: it is not the SUMO driver's own action (which also changes
lanes), only its longitudinal model on what the agent sees.  A leader's relative speed is clipped
in the state (SPEC §2), so a stopped car seen at more than 20 m/s relative looks faster than it is.

Why `sumo`: the second registered benchmark found `follow` colliding where greedy would not, for
exactly that reason (the clipped state).  The authors' later code hands control to a backup policy
instead; SUMO's driver sees the simulation itself, not the clipped observation, so it is that
backup here.  It needs the simulator, so it exists only where an env runs the episode.
"""
from __future__ import annotations

import numpy as np

from rpf.common.config import EnvConfig
from rpf.policy.spaces import ACTIONS, EGO, MASK, N_SLOTS, N_VEHICLE_FEATURES, SAFE_ACTION, STAY, VEHICLES

FALLBACKS = ("brake", "follow", "sumo")
HANDS_OVER = ("sumo",)         # fallbacks that hand the step to the SUMO driver
# the in-lane actions by acceleration, strongest first: what `follow` chooses among
_IN_LANE = sorted(((acc, i) for i, (acc, lat) in enumerate(ACTIONS) if lat == STAY), reverse=True)


def krauss_acceleration(v: float, gap: float | None, v_leader: float, env: EnvConfig) -> float:
    """The acceleration towards min(Krauss safe speed, the ego's top speed) over one step, m/s^2
    (no leader: towards the top speed)."""
    v_target = env.ego_v_max
    if gap is not None:
        tau, b = env.car_tau, env.car_decel
        v_safe = v_leader + (gap - v_leader * tau) / ((v + v_leader) / (2.0 * b) + tau)
        v_target = min(v_target, v_safe)
    return (v_target - v) / env.step_length


def leader(obs: np.ndarray, env: EnvConfig) -> tuple[float, float, float | None]:
    """(ego speed m/s, leader's speed m/s, bumper gap m or None): the nearest present vehicle ahead
    whose lateral offset is under half a lane, from the normalised observation."""
    obs = np.asarray(obs, dtype=np.float64)
    v0 = (obs[EGO.start + 1] + 1.0) / 2.0 * env.ego_v_max
    y_max = (env.n_lanes - 1) * env.lane_width or env.lane_width
    veh = obs[VEHICLES].reshape(N_SLOTS, N_VEHICLE_FEATURES)
    present = obs[MASK] > 0.5
    ahead = present & (veh[:, 0] > 0) & (np.abs(veh[:, 1] * y_max) < env.lane_width / 2.0)
    if not ahead.any():
        return v0, 0.0, None
    i = int(np.flatnonzero(ahead)[np.argmin(veh[ahead, 0])])
    gap = max(0.0, veh[i, 0] * env.sensor_range - env.car_length)
    return v0, max(0.0, v0 + veh[i, 2] * (env.v_max - env.v_min)), gap


def follow_action(obs: np.ndarray, env: EnvConfig, canon: np.ndarray | None = None) -> int:
    """The `follow` fallback's action in this state (its legal equivalent with `canon`)."""
    v0, v_l, gap = leader(obs, env)
    a = krauss_acceleration(v0, gap, v_l, env)
    action = next((i for acc, i in _IN_LANE if acc <= a + 1e-9), SAFE_ACTION)
    return action if canon is None else int(canon[action])


def fallback_action(name: str, obs: np.ndarray, env: EnvConfig | None, canon: np.ndarray | None = None) -> int:
    """The action of fallback `name` (FALLBACKS) in this state."""
    if name in ("brake", *HANDS_OVER):          # sumo: a_safe is the nominal action (the module docstring)
        return SAFE_ACTION if canon is None else int(canon[SAFE_ACTION])
    if name == "follow":
        if env is None:
            raise ValueError("the follow fallback needs the env's constants (an EnvConfig)")
        return follow_action(obs, env, canon)
    raise ValueError(f"fallback must be one of {FALLBACKS}, got {name!r}")
