"""Observation layout and action table: the one definition every part shares.

The observation is one flat float32 vector so that replay, the wire and the network
all see a single array per state:

    [ ego (3) | vehicle slots (25 x 4) | presence mask (25) ]

ego      = lane 2*y0/y_max - 1, speed 2*v0/v_max_ego - 1, lane-change state sgn(v_y0)
slot i   = (x_i - x0)/x_sensor, (y_i - y0)/y_max, (v_i - v0)/(v_max - v_min), sgn(v_yi)
mask i   = 1.0 where slot i holds an observed vehicle, 0.0 where it is empty

Empty slots have all four features 0.0 and mask 0.0; the network excludes them from its
max-pool, so their content can never change its output.  Slots are filled nearest first
(by |x_i - x0|).  Every element lies in [-1, 1].
"""
from __future__ import annotations

import math

N_EGO_FEATURES = 3
N_SLOTS = 25
N_VEHICLE_FEATURES = 4

EGO = slice(0, N_EGO_FEATURES)
VEHICLES = slice(N_EGO_FEATURES, N_EGO_FEATURES + N_SLOTS * N_VEHICLE_FEATURES)
MASK = slice(VEHICLES.stop, VEHICLES.stop + N_SLOTS)
OBS_DIM = MASK.stop  # 128

# (longitudinal acceleration m/s^2, lateral command) in the SPEC's index order.
STAY, LEFT, RIGHT = 0, 1, -1
ACTIONS: tuple[tuple[float, int], ...] = (
    (0.0, STAY), (1.0, STAY), (-1.0, STAY), (-4.0, STAY),
    (0.0, LEFT), (1.0, LEFT), (-1.0, LEFT),
    (0.0, RIGHT), (1.0, RIGHT), (-1.0, RIGHT),
)
N_ACTIONS = len(ACTIONS)
SAFE_ACTION = 3  # stay in lane, -4 m/s^2
ACTION_NAMES = tuple(
    f"{acc:+g}/{ {STAY: 'stay', LEFT: 'left', RIGHT: 'right'}[lat] }" for acc, lat in ACTIONS
)

# --- the Q-network's layer shapes (SPEC §3), shared by the learner and the torch-free acting model.
# Per member: vehicle slot (4) -> 32 ReLU -> 32 ReLU, max-pool over present slots; concat with ego (3)
# -> 64 ReLU -> 64 ReLU -> 11 = [V, A_0..A_9].  Weights are [in, out] (x @ W), biases [out].
HIDDEN_VEHICLE = 32
HIDDEN = 64
N_HEAD = 1 + N_ACTIONS  # V and the 10 advantages
LAYER_SHAPES: dict[str, tuple[int, ...]] = {
    "w1": (N_VEHICLE_FEATURES, HIDDEN_VEHICLE), "b1": (HIDDEN_VEHICLE,),
    "w2": (HIDDEN_VEHICLE, HIDDEN_VEHICLE), "b2": (HIDDEN_VEHICLE,),
    "w3": (HIDDEN_VEHICLE + N_EGO_FEATURES, HIDDEN), "b3": (HIDDEN,),
    "w4": (HIDDEN, HIDDEN), "b4": (HIDDEN,),
    "w5": (HIDDEN, N_HEAD), "b5": (N_HEAD,),
}
PARAMS_PER_MEMBER = sum(math.prod(s) for s in LAYER_SHAPES.values())


def flat_size(k: int) -> int:
    """Length of the name-major flat parameter vector of K members (every name's [K, ...] block
    contiguous, in LAYER_SHAPES order): the layout of the learner's tensors and checkpoints."""
    return k * PARAMS_PER_MEMBER
