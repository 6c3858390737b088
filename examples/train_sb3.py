"""Stable-Baselines3's DQN on the SUMO highway, two envs in one process (pip install -e '.[sb3]').

    python examples/train_sb3.py [--timesteps 100000] [--learning-starts 1000] [--out dqn_highway]
"""
import argparse

from stable_baselines3 import DQN
from stable_baselines3.common.env_util import make_vec_env

import rpf.highway.env  # noqa: F401  (registers rpf/Highway-v0)

parser = argparse.ArgumentParser(description="SB3 DQN on rpf/Highway-v0, two envs in one process")
parser.add_argument("--timesteps", type=int, default=100_000)
parser.add_argument("--learning-starts", type=int, default=1_000)
parser.add_argument("--out", default="dqn_highway")
args = parser.parse_args()

env = make_vec_env("rpf/Highway-v0", n_envs=2)   # two envs in this process: libsumo and TraCI
model = DQN("MlpPolicy", env, learning_starts=args.learning_starts, verbose=1)
model.learn(total_timesteps=args.timesteps)
model.save(args.out)                              # DQN.load("dqn_highway") to use it
