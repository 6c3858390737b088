"""AsyncVectorEnv runs for tests/test_gym_api.py, each in a fresh interpreter (not a test module).

Why a fresh interpreter: AsyncVectorEnv forks by default, and forking the pytest process,
which holds the threads of other tests (torch, zenoh), is not what a user's script does.

    python tests/vector_workers.py [CONTEXT]   -> one JSON line
"""
from __future__ import annotations

import hashlib
import json
import sys

import gymnasium as gym
import numpy as np

from rpf.common.config import EnvConfig
from rpf.highway.env import ENV_ID, HighwayEnv

STEPS, SEED = 40, 11


def make() -> gym.Env:
    return gym.make(ENV_ID)


def run_vector(envs) -> dict:
    """Four envs on the same seed and actions: whether all rows stayed equal, how many
    episodes ended (autoreset), and a digest of the first row's observations and rewards."""
    obs, _ = envs.reset(seed=[SEED] * envs.num_envs)
    h, same, ends = hashlib.sha256(obs[0].tobytes()), bool((obs == obs[0]).all()), 0
    rng = np.random.default_rng(0)
    for _ in range(STEPS):
        obs, rewards, term, trunc, _ = envs.step(np.full(envs.num_envs, rng.integers(10)))
        same &= bool((obs == obs[0]).all() and (rewards == rewards[0]).all() and ((term | trunc) == term[0]).all())
        ends += int(term[0] or trunc[0])
        h.update(obs[0].tobytes() + rewards[:1].tobytes())
    return {"backends": list(envs.get_attr("backend")), "same": same, "ends": ends, "digest": h.hexdigest()}


def main(context: str | None) -> dict:
    envs = gym.vector.AsyncVectorEnv([make] * 4, context=context)
    try:
        four = run_vector(envs)
    finally:
        envs.close()
    held = HighwayEnv(EnvConfig())            # this process holds libsumo while it forks
    try:
        envs = gym.vector.AsyncVectorEnv([make] * 2, context=context)
        try:
            obs, _ = envs.reset(seed=[4, 4])
            held_obs, _ = held.reset(seed=4)
            while_held = {"backends": list(envs.get_attr("backend")), "same_as_parent": bool((obs == held_obs).all())}
        finally:
            envs.close()
    finally:
        held.close()
    return {"four": four, "while_held": while_held}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1] if len(sys.argv) > 1 else None)))
