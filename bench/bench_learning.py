"""Learning, small but real: a short RPF run on the highway task vs a random policy.

Runs rpf-train (replay, learner, 2 actors, periodic evaluator) for --transitions (default
100,000) with learning starting at --learning-starts (default 10,000, shorter than the paper's
50,000 so that a short run learns), evaluating every --eval-every transitions on the fixed
100 test episodes.  Prints the random policy's figures on the same test episodes, the
evaluation curve (eval/history.csv) and the training-episode curve (episodes.csv) per window.

Usage: python bench/bench_learning.py [--transitions 100000] [--run-dir runs/bench_learning] [--set KEY=VALUE]
"""
from __future__ import annotations

import argparse
import csv
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from rpf.actors.environment_loop import run_test_episodes
from rpf.actors.policy_actor import FunctionActor
from rpf.common.config import ALGOS, EnvConfig
from rpf.common.metrics import free_base_port
from rpf.common.run_dir import RunDir
from rpf.evaluation.outputs import sumo_driver_returns
from rpf.evaluation.summaries import summarise
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.learner.episode_log import training_curve
from rpf.policy.spaces import N_ACTIONS
from rpf.wire.transport import free_tcp_port


def random_actor(seed: int = 0) -> FunctionActor:
    rng = np.random.default_rng(seed)
    return FunctionActor(lambda obs: int(rng.integers(N_ACTIONS)), "random")


def random_baseline(cache: Path) -> dict:
    env_cfg = EnvConfig()
    sumo = sumo_driver_returns(env_cfg, TEST_SEEDS, cache)
    env = HighwayEnv(env_cfg)
    try:
        return summarise(run_test_episodes(env, random_actor(), TEST_SEEDS), sumo)
    finally:
        env.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--transitions", type=int, default=100_000)
    p.add_argument("--learning-starts", type=int, default=10_000)
    p.add_argument("--eval-every", type=int, default=20_000)
    p.add_argument("--run-dir", default="runs/bench_learning")
    p.add_argument("--algo", default="rpf", choices=ALGOS)
    p.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                   help="a further config override for the run, e.g. learner.target_helper=false")
    a = p.parse_args()
    run_dir = Path(a.run_dir)
    layout = RunDir(run_dir)
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    base = random_baseline(run_dir)
    cmd = [sys.executable, "-m", "rpf.deploy.launcher", "--run-dir", str(run_dir), "--algo", a.algo,
           "--set", f"transport.replay_listen=tcp/127.0.0.1:{free_tcp_port()}",
           "--set", f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
           "--set", "transport.namespace=benchlearn",
           "--set", f"metrics.base_port={free_base_port([0, 1, 2, 3, 10, 11])}",   # as a real run, off 9400
           "--set", f"learner.total_transitions={a.transitions}",
           "--set", f"learner.checkpoint_every={a.eval_every}",
           "--set", f"replay.learning_starts={a.learning_starts}"]
    for item in a.extra:
        cmd += ["--set", item]
    code = subprocess.call(cmd)
    if code != 0:
        print(f"rpf-train exited with {code}")
        return code
    subprocess.call([sys.executable, "-m", "rpf.evaluation.main", "--watch", str(run_dir), "--once"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)   # any checkpoint not yet evaluated
    print(f"\nrandom policy on the 100 test episodes: collision-free {base['collision_free_share']:.2f}, "
          f"normalised return {base['normalised_return']:.3f} (SUMO driver mean return {base['sumo_mean_return']:.2f})")
    print(f"\n{a.algo} evaluation on the 100 test episodes (greedy on the ensemble mean; safe: with the "
          f"fallback above c_v_safe, its share of steps):")
    print("| transitions | policy | collision-free | normalised return | c_v mean | c_v p99 | fallback share |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    with open(layout.eval_history) as f:
        hist = sorted(csv.DictReader(f), key=lambda r: int(r["transitions"]))
    for r in hist:
        print(f"| {int(r['transitions']):,} | {r['policy']} | {float(r['collision_free_share']):.2f} | "
              f"{float(r['normalised_return']):.3f} | {float(r['cv_mean']):.4f} | {float(r['cv_p99']):.4f} | "
              f"{float(r['fallback_share']):.4f} |")
    print(f"\n{a.algo} training episodes (the acting member's greedy policy), per 10,000 transitions:")
    print("| transitions | episodes | mean return | collision or off-road share |")
    print("| --- | --- | --- | --- |")
    for w in training_curve(layout.episodes_csv, 10_000):
        print(f"| {w['transitions']:,} | {w['episodes']} | {w['mean_return']:.2f} | "
              f"{w['collision_or_off_road_share']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
