"""Legal actions: one action of each set that is exactly the same in a state (issue 25's arm L2).

Why: three situations make actions identical in effect, and a max over identical actions only
picks up the members' noise, a bias the Double-DQN target compounds over the horizon:
- during a lane change lateral commands are ignored (SPEC §1), so {0,4,7}, {1,5,8} and {2,6,9}
  are the same action (and, unless env.lc_cost_mid_change, the same reward);
- at the ego's top speed (25 m/s) +1 is clipped to 0;
- standing still (0 m/s) -1 and -4 are clipped to 0.
Each action maps to its equivalent of lowest index (`canonical`); the legal actions are those
that map to themselves.  With agent.legal_actions the actors choose among legal actions only, so
every stored action is legal, and the learner's Double-DQN target takes its argmax over the
legal actions of s'.

Everything follows from the observation (policy/spaces.py), exactly: the ego's lateral position
is at a lane centre except during a change (it moves a quarter lane per step), and its speed
feature is exactly -1 or 1 at the bounds.  Checked against the env's own lane-change counter
(tests/test_legal_actions.py).
"""
from __future__ import annotations

import numpy as np

from rpf.policy.spaces import ACTIONS, EGO, N_ACTIONS, STAY


def _index(acc: float, lat: int) -> int:
    return ACTIONS.index((acc, lat))


_ARANGE = np.arange(N_ACTIONS)
STAY_OF = np.array([_index(acc, STAY) for acc, _ in ACTIONS])                              # mid-change
PLUS_IS_ZERO = np.array([_index(0.0 if acc == 1.0 else acc, lat) for acc, lat in ACTIONS])   # at top speed
MINUS_IS_ZERO = np.array([_index(0.0 if acc < 0.0 else acc, lat) for acc, lat in ACTIONS])   # standing still
_LANE, _SPEED = EGO.start, EGO.start + 1


def _flags(obs: np.ndarray, n_lanes: int) -> np.ndarray:
    """obs [..., 128] -> int [...]: 4 * mid-change + 2 * top speed + standing still."""
    lane_pos = (obs[..., _LANE].astype(np.float64) + 1.0) * (n_lanes - 1) / 2.0    # lane index, fractional mid-change
    mid = np.abs(lane_pos - np.round(lane_pos)) > 1e-4
    speed = obs[..., _SPEED]
    return 4 * mid + 2 * (speed >= 1.0) + (speed <= -1.0)


def canonical_reference(obs: np.ndarray, n_lanes: int) -> np.ndarray:
    """The readable version of `canonical` (its executable reference): the three rules applied in turn."""
    obs = np.asarray(obs)
    lane_pos = (obs[..., _LANE].astype(np.float64) + 1.0) * (n_lanes - 1) / 2.0
    mid = np.abs(lane_pos - np.round(lane_pos)) > 1e-4
    out = np.broadcast_to(_ARANGE, obs.shape[:-1] + (N_ACTIONS,))
    out = np.where(mid[..., None], STAY_OF[out], out)
    out = np.where((obs[..., _SPEED] >= 1.0)[..., None], PLUS_IS_ZERO[out], out)
    return np.where((obs[..., _SPEED] <= -1.0)[..., None], MINUS_IS_ZERO[out], out)


# Why a table: a state's equivalences depend on its three flags only, so the 8 combinations are
# computed once and a state looks its row up.  The learner takes the legal set of every s' of
# every update (agent.legal_actions): the rules applied per state were 11% of its time.
_CANON = np.empty((8, N_ACTIONS), np.int64)
for _f in range(8):
    _out = _ARANGE
    if _f & 4:
        _out = STAY_OF[_out]
    if _f & 2:
        _out = PLUS_IS_ZERO[_out]
    if _f & 1:
        _out = MINUS_IS_ZERO[_out]
    _CANON[_f] = _out
_LEGAL = _CANON == _ARANGE


def canonical(obs: np.ndarray, n_lanes: int) -> np.ndarray:
    """obs [..., 128] -> [..., 10]: each action's exactly equivalent action of lowest index."""
    return _CANON[_flags(np.asarray(obs), n_lanes)]


def legal(obs: np.ndarray, n_lanes: int) -> np.ndarray:
    """obs [..., 128] -> bool [..., 10]: the actions that are their own canonical equivalent."""
    return _LEGAL[_flags(np.asarray(obs), n_lanes)]
