"""The SUMO driver baseline on real libsumo: same episodes, same reward, no collisions."""
from __future__ import annotations

import libsumo
import numpy as np
import pytest

from rpf.common.config import EnvConfig
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation import sumo_driver
from rpf.evaluation.sumo_driver import run_sumo_driver_episode, run_sumo_driver_episodes
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS

CFG = EnvConfig()


@pytest.mark.slow
def test_sumo_driver_completes_the_100_test_episodes_without_collision():
    results = run_sumo_driver_episodes(TEST_SEEDS, CFG)
    assert [r.seed for r in results] == list(TEST_SEEDS)
    assert not [r.seed for r in results if r.collision]
    assert all(r.length == CFG.max_steps for r in results)
    mean = float(np.mean([r.ret for r in results]))
    print(f"SUMO driver mean return over the 100 test episodes: {mean:.3f}")
    assert -10.0 * CFG.max_steps < mean <= CFG.max_steps
    # one episode on its own gives the same result: the episodes are fully determined by the seed
    again = run_sumo_driver_episode(TEST_SEEDS[7], CFG)
    assert again == results[7]


def test_sumo_driver_sees_the_same_episode_as_the_agent():
    env = HighwayEnv(CFG)
    try:
        agent_obs, _ = env.reset(seed=TEST_SEEDS[3])
    finally:
        env.close()
    env = HighwayEnv(CFG, ego_driver="sumo")
    try:
        sumo_obs, _ = env.reset(seed=TEST_SEEDS[3])
        assert np.array_equal(agent_obs, sumo_obs)
        assert libsumo.vehicle.getTypeID("ego") == "ego_sumo"
        assert libsumo.vehicle.getTau("ego") == pytest.approx(CFG.t_gap)
        assert libsumo.vehicle.getLength("ego") == pytest.approx(CFG.ego_length)
        assert libsumo.vehicle.getMaxSpeed("ego") == pytest.approx(CFG.ego_v_max)
    finally:
        env.close()


def test_sumo_driver_ignores_the_action_and_is_scored_by_the_env():
    env = HighwayEnv(CFG, ego_driver="sumo")
    try:
        traj = []
        for action in (0, 9):
            env.reset(seed=5)
            traj.append([env.step(action)[1:4] for _ in range(20)])
        assert traj[0] == traj[1]
        env.reset(seed=5)
        _, r, *_, info = env.step(0)
        terms = info["reward_terms"]
        assert r == pytest.approx(sum(terms.values()))
        assert terms["speed"] == pytest.approx(libsumo.vehicle.getSpeed("ego") / CFG.ego_v_max)
        with pytest.raises(ValueError, match="action must be an int"):
            env.step(12)
    finally:
        env.close()


def test_run_episode_refuses_an_agent_env():
    env = HighwayEnv(CFG)
    try:
        with pytest.raises(ValueError, match="ego_driver='sumo'"):
            sumo_driver.run_sumo_driver_on_env(env, 0)
    finally:
        env.close()


def test_main_prints_returns_and_mean(capsys, monkeypatch):
    monkeypatch.setattr(sumo_driver, "ShutdownFlag", lambda: ShutdownFlag(install=False))
    assert sumo_driver.main(["--episodes", "3"]) == 0
    out = capsys.readouterr().out
    assert out.count("seed 100000") == 3 and "mean return" in out
    assert sumo_driver.main(["--episodes", "0"]) == 2
