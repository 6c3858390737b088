"""A collision the paper's rule causes, replayed (issue 36): in the registered benchmark
(results/ood_bench/seed0_b10, SPEC §6) the shipped seed-0 RPF model's safe policy, the paper's rule
at its calibrated c_v_safe, collides on hard_braking_004 where its greedy policy does not; the gate
rule on c_v, at its budget threshold, does not collide either, nor does the rule SPEC §6 chose
(policy/registered_rule.py, at the model's theta: results/models/rpf_seed0.safe_rule.json)."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import load_config
from rpf.evaluation.ood.families import instance, twin
from rpf.evaluation.ood.precheck import run_case, starts_clean
from rpf.highway.env import HighwayEnv
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.detectors import read_detectors
from rpf.policy.registered_rule import read_rule
from rpf.policy.rules import SafeRule

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "results" / "ood_bench" / "seed0_b10"
pytestmark = pytest.mark.slow


def _clean_instance(family: str, i: int, seed: int, cfg):
    """Instance i as the benchmark drew it: the first draw whose instance and twin start clean."""
    env = HighwayEnv(cfg.env, ego_driver="sumo")
    try:
        for attempt in range(20):
            case, _ = instance(family, i, seed, cfg.env, attempt)
            if starts_clean(env, case) and starts_clean(env, twin(case)):
                return case
    finally:
        env.close()
    raise AssertionError("no clean draw")


def test_the_paper_rule_collides_where_greedy_and_the_gate_do_not():
    cfg = load_config()
    meta = json.loads((BENCH / "summary.json").read_text())["meta"]
    case = _clean_instance("hard_braking", 4, meta["bench_seed"], cfg)
    model = REPO / "results" / "models" / "rpf_seed0.pt"
    ck = read_acting_checkpoint(model)
    registered = read_rule(model)
    gate = SafeRule(**meta["rules"]["rpf_safe:gate/cv/brake"])
    actors = {"rpf_greedy": PolicyActor(ck.net, "greedy", cfg.agent, c_v_safe=0.058, legal_lanes=ck.legal_lanes),
              "rpf_safe": PolicyActor(ck.net, "safe", cfg.agent, c_v_safe=0.058, legal_lanes=ck.legal_lanes),
              "gate": PolicyActor(ck.net, "safe", cfg.agent, c_v_safe=0.058, legal_lanes=ck.legal_lanes,
                                  safe_rule=gate),
              "registered": PolicyActor(ck.net, "safe", cfg.agent, c_v_safe=0.058, legal_lanes=ck.legal_lanes,
                                        safe_rule=registered, detectors=read_detectors(model), env_cfg=cfg.env)}
    env = HighwayEnv(cfg.env)
    try:
        res = {name: run_case(env, case, actor) for name, actor in actors.items()}
    finally:
        env.close()
    assert not res["rpf_greedy"].collision and not res["gate"].collision and not res["registered"].collision
    assert res["rpf_safe"].collision and res["rpf_safe"].fallbacks >= 1       # the rule departed, and hit
