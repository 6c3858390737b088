"""Stable-Baselines3 on the env (the `sb3` extra, installed by `make` and so in CI): the
example trains DQN a few hundred steps on two envs in one process (libsumo + TraCI), SB3's own
env checker passes, and its default make_vec_env(n_envs=4) steps.  Skipped without the extra."""
from __future__ import annotations

import runpy
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

sb3 = pytest.importorskip("stable_baselines3", reason="the sb3 extra is not installed: pip install -e '.[sb3]'")
from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402

from rpf.highway.env import ENV_ID  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "train_sb3.py"


def test_the_example_trains_dqn_on_two_envs(tmp_path, monkeypatch):
    out = tmp_path / "dqn_highway"
    argv = [str(EXAMPLE), "--timesteps", "300", "--learning-starts", "100", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    ran = runpy.run_path(str(EXAMPLE), run_name="__main__")
    vec = ran["env"]
    try:
        assert vec.num_envs == 2 and vec.get_attr("backend") == ["libsumo", "traci"]
        assert ran["model"].num_timesteps >= 300 and ran["model"]._n_updates > 0     # it trained
        model = sb3.DQN.load(out.with_suffix(".zip"))
        obs = vec.reset()
        actions, _ = model.predict(obs, deterministic=True)
        assert actions.shape == (2,) and all(0 <= a < 10 for a in actions)
        vec.step(actions)
    finally:
        vec.close()


def test_sb3_env_checker_and_its_default_vector_env_of_four():
    env = gym.make(ENV_ID)
    try:
        check_env(env.unwrapped)
    finally:
        env.close()
    vec = make_vec_env(ENV_ID, n_envs=4, seed=3)       # DummyVecEnv: 4 envs in this process
    try:
        obs = vec.reset()
        assert obs.shape == (4, 128)
        obs, rewards, dones, infos = vec.step(np.zeros(4, dtype=np.int64))
        assert rewards.shape == (4,) and len(infos) == 4
    finally:
        vec.close()
