"""How long evaluation takes: the 100 test episodes for an RPF (K=10) and a DQN checkpoint,
greedy and safe, the SUMO driver's returns computed and then read from the cache, and the
OOD suite.  Freshly initialised checkpoints (episodes end early where they crash, so steps/s
is the comparable figure).  Prints the figures; bounded well under 2 minutes.

    python bench/bench_eval.py
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rpf.common.config import ALGOS, AgentConfig, RunConfig
from rpf.common.run_dir import RunDir
from rpf.evaluation.evaluator import CheckpointEvaluator
from rpf.evaluation.ood.suite import run_ood_suite
from rpf.evaluation.outputs import sumo_driver_returns
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.learner.agent import EnsembleAgent
from rpf.learner.checkpoint import save_checkpoint


def main() -> None:
    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args()   # --help without running
    cfg = RunConfig()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        paths = {}
        for algo in ALGOS:
            paths[algo] = RunDir(tmp / algo).checkpoint(50_000)
            paths[algo].parent.mkdir(parents=True)
            agent = EnsembleAgent(AgentConfig(algo=algo))
            save_checkpoint(paths[algo], agent, {"transitions": 50_000, "updates": 0, "algo": algo, "seed": 0})
        t0 = time.perf_counter()
        sumo_driver_returns(cfg.env, TEST_SEEDS, tmp / "cache")
        t_sumo = time.perf_counter() - t0
        t0 = time.perf_counter()
        sumo_driver_returns(cfg.env, TEST_SEEDS, tmp / "cache")
        t_cached = time.perf_counter() - t0
        print(f"SUMO driver, 100 test episodes: {t_sumo:.2f} s computed, {t_cached * 1e3:.1f} ms from the cache")
        ev = CheckpointEvaluator(cfg, tmp / "cache")
        try:
            for algo, rule in (("rpf", "greedy"), ("rpf", "safe"), ("dqn", "greedy")):
                s = ev.evaluate(paths[algo], rule)
                print(f"{algo} {rule:6s} 100 test episodes: {s['wall_s']:.2f} s wall, {s['n_steps']} steps, "
                      f"{s['n_steps'] / s['wall_s']:.0f} steps/s (incl. loading the checkpoint)")
        finally:
            ev.close()
        t0 = time.perf_counter()
        rows = run_ood_suite(cfg, paths["rpf"], paths["dqn"], tmp / "ood")
        print(f"OOD suite, 3 cases x 3 agents: {time.perf_counter() - t0:.2f} s, "
              f"{sum(r['steps'] for r in rows)} steps")


if __name__ == "__main__":
    main()
