"""Test checkpoints and run directories for the evaluation tests (not a test module).

Checkpoints are made with the real learner (EnsembleAgent + save_checkpoint), named and
annotated like the training run's: RUN_DIR/checkpoints/ckpt_<transitions:010d>.pt with extra
{"transitions", "updates", "algo", "seed"}.  A "short real run" trains for a few hundred
updates on transitions collected from the real env with random actions.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from rpf.common.config import AgentConfig, load_config, save_config
from rpf.common.run_dir import RunDir
from rpf.highway.env import HighwayEnv
from rpf.learner.agent import EnsembleAgent
from rpf.learner.checkpoint import save_checkpoint
from rpf.policy.spaces import N_ACTIONS


def new_agent(algo: str = "rpf", seed: int = 0, overrides: dict | None = None) -> EnsembleAgent:
    return EnsembleAgent(AgentConfig(algo=algo, **(overrides or {})), seed=seed)


def save_run_checkpoint(run_dir: Path, agent: EnsembleAgent, transitions: int, seed: int = 0) -> Path:
    path = RunDir(run_dir).checkpoint(transitions)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, agent, {"transitions": transitions, "updates": agent.updates,
                                  "algo": agent.cfg.algo, "seed": seed})
    return path


def write_run_config(run_dir: Path, overrides: list[str]) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(load_config(None, [f"run_dir={run_dir}", *overrides]), run_dir / "config.toml")


def collect_random_transitions(n_episodes: int = 4, seed: int = 0) -> dict[str, np.ndarray]:
    """(obs, action, reward, next_obs, terminated) from random-action episodes (opens an env)."""
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {k: [] for k in ("obs", "action", "reward", "next_obs", "terminated")}
    env = HighwayEnv()
    try:
        for ep in range(n_episodes):
            obs, _ = env.reset(seed=10 * seed + ep)
            done = False
            while not done:
                # mostly stay in lane: uniform random actions leave the road within a few steps
                a = int(rng.integers(4) if rng.random() < 0.9 else rng.integers(4, N_ACTIONS))
                nxt, r, term, trunc, _ = env.step(a)
                for k, v in zip(rows, (obs, a, r, nxt, term)):
                    rows[k].append(v)
                obs, done = nxt, term or trunc
    finally:
        env.close()
    return {"obs": np.array(rows["obs"], np.float32), "action": np.array(rows["action"], np.int64),
            "reward": np.array(rows["reward"], np.float32), "next_obs": np.array(rows["next_obs"], np.float32),
            "terminated": np.array(rows["terminated"], np.bool_)}


def train(agent: EnsembleAgent, data: dict[str, np.ndarray], updates: int, rng: np.random.Generator) -> None:
    k, b, n = agent.k, agent.cfg.batch_size, len(data["action"])
    for _ in range(updates):
        idx = rng.integers(n, size=(k, b))
        agent.update_tensors(*(torch.from_numpy(data[f][idx]) for f in
                               ("obs", "action", "reward", "next_obs", "terminated")))


def short_real_run(run_dir: Path, algo: str, data: dict[str, np.ndarray], n_checkpoints: int = 3,
                   updates_per_checkpoint: int = 100, seed: int = 0, overrides: list[str] = ()) -> list[Path]:
    """A run directory with config.toml and `n_checkpoints` checkpoints about 50k transitions
    apart, `updates_per_checkpoint` real updates between them.  Like a real run's, the exact
    counts overshoot the multiples of the interval by a few transitions, differently per seed."""
    write_run_config(run_dir, [f"agent.algo={algo}", f"seed={seed}", *overrides])
    agent = EnsembleAgent(AgentConfig(algo=algo, target_update_period=50), seed=seed)
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(1, n_checkpoints + 1):
        train(agent, data, updates_per_checkpoint, rng)
        paths.append(save_run_checkpoint(run_dir, agent, 50_000 * i + 7 + 13 * seed + i, seed))
    return paths
