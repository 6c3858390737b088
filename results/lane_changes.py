"""Where RPF's return goes: lane changes of the shipped models on the 100 test episodes, RPF
greedy on the ensemble mean, RPF acting on one member per episode (as its actors do in
training), and DQN.

    .venv/bin/python results/lane_changes.py

Each lane change started costs 1 (SPEC §3, r_lc), so this separates "drives slower" from
"changes lanes more" in the gap between RPF's and DQN's normalised returns (RESULTS.md, Claim 1).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from rpf.actors.environment_loop import run_test_episodes
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import load_config
from rpf.evaluation.evaluator import CheckpointEvaluator
from rpf.evaluation.summaries import summarise
from rpf.policy.acting_checkpoint import read_acting_checkpoint

RESULTS = Path(__file__).resolve().parent


def main() -> int:
    expected = json.loads((RESULTS / "expected.json").read_text())
    c_v_safe = float(expected["c_v_safe"])
    models = {a: RESULTS.parent / expected["models"][a] for a in ("rpf", "dqn")}
    cfg = load_config(RESULTS / "runs" / models["rpf"].stem / "config.toml", ["run_dir=/nonexistent"])
    ev = CheckpointEvaluator(cfg, RESULTS / "cache")
    print("| model | action rule | collision-free | normalised return | mean return | lane changes per episode |")
    print("| --- | --- | --- | --- | --- | --- |")
    try:
        for algo, rules in (("rpf", ("greedy", "member")), ("dqn", ("greedy",))):
            ck = read_acting_checkpoint(models[algo])
            for rule in rules:
                actor = PolicyActor(ck.net, rule, rng=np.random.default_rng(0), c_v_safe=c_v_safe,
                                    legal_lanes=ck.legal_lanes)
                # the evaluator's env is long enough for the value calibration: end at the test length
                res = run_test_episodes(ev.env, actor, ev.seeds, max_steps=cfg.env.max_steps)
                s = summarise(res, ev.sumo_returns)
                print(f"| {models[algo].name} | {rule} | {s['collision_free_share']:.2f} | "
                      f"{s['normalised_return']:.3f} | {s['mean_return']:.1f} | {s['lane_changes'] / len(res):.2f} |")
    finally:
        ev.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
