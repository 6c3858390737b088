"""The OOD benchmark (evaluation/ood/families.py, ood_stats.py, ood_bench.py): seeded generators
of valid scenes outside the training ranges, its statistics, and a few real instances per family."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rpf.actors.environment_loop import run_episode
from rpf.actors.policy_actor import FunctionActor
from rpf.common.config import EnvConfig, load_config
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.ood import stats as st
from rpf.evaluation.ood.bench import IN_DIST, Bench
from rpf.evaluation.ood.cases import parse_cases
from rpf.evaluation.ood.families import FAMILIES, instances, to_toml
from rpf.evaluation.ood.suite import keep_lanes
from rpf.highway.env import HighwayEnv
from rpf.policy.spaces import SAFE_ACTION

REPO = Path(__file__).resolve().parents[1]
CFG = EnvConfig()


def test_the_generators_are_seeded_and_their_scenes_valid_and_outside_the_training_ranges():
    import tomllib

    for f in FAMILIES:
        a, b = instances(f, 30, 7, CFG), instances(f, 30, 7, CFG)
        assert [c.scenario for c, _ in a] == [c.scenario for c, _ in b]                  # seeded
        assert [c.scenario for c, _ in instances(f, 30, 8, CFG)] != [c.scenario for c, _ in a]
        assert instances(f, 5, 7, CFG)[4][0].scenario == a[4][0].scenario               # instance i alone
        back = parse_cases(tomllib.loads(to_toml([c for c, _ in a])), f)                 # the cases-file format
        assert [c.scenario for c in back.values()] == [c.scenario for c, _ in a]
        for case, p in a:
            vs = case.scenario.vehicles
            if f == "standstill":
                assert 1 <= p["stopped"] <= 3 and 220 <= p["distance_m"] <= 400
                stopped = [v for v in vs if v.speed == 0.0]
                assert len(stopped) == p["stopped"] and all(v.lane == case.scenario.ego.lane for v in stopped)
            elif f == "speeding":
                assert p["speeder_speed"] > CFG.v_max and max(v.speed for v in vs) > CFG.v_max
            else:
                assert case.scenario.network == "twoway" and any(v.direction == "oncoming" for v in vs)
    # every vehicle placed as generated, nothing overlapping at t = 0, in real SUMO
    env = HighwayEnv(CFG)
    try:
        for f in FAMILIES:
            for case, _ in instances(f, 5, 3, CFG):
                obs, _ = env.reset(options={"scenario": case.scenario})   # HighwayEnv checks every insertion
                assert np.isfinite(obs).all() and len(env.sumo.vehicle.getIDList()) == 1 + len(case.scenario.vehicles)
    finally:
        env.close()


def test_the_statistics():
    assert st.wilson(0, 10)[0] == 0.0 and st.wilson(10, 10)[1] == 1.0
    lo, hi = st.wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert st.auroc([1, 1, 1], [0, 0]) == 1.0 and st.auroc([0, 0], [1, 1]) == 0.0
    assert st.auroc([1, 0], [1, 0]) == 0.5 and math.isnan(st.auroc([], [1]))
    assert st.auroc([2.0, math.inf, math.nan], [1.0]) == 1.0                         # inf counts, NaN does not
    assert st.warning_s([0.01, 0.2, 0.3, 0.1], conflict=3, c_v_safe=0.1, step_length=1.0) == 2.0
    assert st.warning_s([0.01, 0.01], conflict=1, c_v_safe=0.1, step_length=1.0) is None
    assert st.warning_s([0.5], conflict=None, c_v_safe=0.1, step_length=1.0) is None


def test_a_policy_that_always_brakes_never_collides_on_standstill():
    env = HighwayEnv(CFG)
    brake = FunctionActor(lambda obs: SAFE_ACTION, "brake")
    try:
        results = []
        for case, _ in instances("standstill", 8, 0, CFG):
            results.append(run_episode(env, brake, scenario=case.scenario, max_steps=case.steps,
                                       after_reset=lambda c=case: keep_lanes(env.sumo, c.lane_changes_off)))
    finally:
        env.close()
    assert not any(r.collision or r.off_road for r in results)


def test_a_few_real_instances_per_family_with_the_shipped_models(tmp_path):
    cfg = load_config(REPO / "results" / "runs" / "rpf_seed0" / "config.toml", ["run_dir=/nonexistent"])
    bench = Bench(cfg, REPO / "results" / "models" / "rpf_seed0.pt", REPO / "results" / "models" / "dqn_seed0.pt",
                  n=2, seed=0)
    rows = bench.run(tmp_path, ShutdownFlag(), progress=False)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["meta"]["c_v_safe"] == 0.058 and summary["meta"]["c_v_safe_source"] == "calibrated"
    by = {(r["family"], r["policy"]): r for r in rows}
    assert {f for f, _ in by} == {*FAMILIES, IN_DIST}
    assert {"dqn", "rpf_greedy", "rpf_safe", "sumo_driver"} <= {p for _, p in by}
    for f in FAMILIES:
        r = by[(f, "rpf_greedy")]
        assert r["instances"] == 2
        assert 0 <= r["collision_rate_ci_low"] <= r["collision_rate"] <= r["collision_rate_ci_high"]
        assert 0 <= r["auroc_step_chosen"] <= 1 and (tmp_path / f"{f}.csv").exists()
        assert (tmp_path / "instances" / f"{f}.toml").exists()
    assert by[(IN_DIST, "rpf_greedy")]["instances"] == 4                      # 2 test + 2 fresh episodes
    # greedy never takes another action than its own; only the safe rule can switch
    assert all(by[(f, p)]["switch_share"] == 0 for f in (*FAMILIES, IN_DIST) for p in ("rpf_greedy", "dqn"))
    assert all(0 <= by[(f, p)]["switch_share"] <= 1 for f, p in by if p.startswith("rpf_safe"))
    assert (tmp_path / "roc.png").exists() and (tmp_path / "sweep.png").exists()
    table = (tmp_path / "table.md").read_text().splitlines()
    assert table[0].startswith("| family | DQN | RPF greedy | RPF safe (0.058) | SUMO driver |")
    assert [line.split(" | ")[0] for line in table[2:]] == ["| standstill", "| speeding", "| oncoming",
                                                            "| in distribution"]
    # resumable: a second run finds every (family, policy) done and only summarises
    assert bench.run(tmp_path, ShutdownFlag(), progress=False) == rows


@pytest.mark.parametrize("name, standstill_row", [
    ("earlier_build_seed0", "| standstill | 0.000 [0, 0.019] | 0.010 [0.003, 0.036] | 0.005 [0.001, 0.028] | "
                            "0.000 [0, 0.019] | 0.52 / 0.65 / 0.64 | 12% (median 1 s) |"),
    ("seed0_5m", "| standstill | 0.015 [0.005, 0.043] | 0.000 [0, 0.019] | 0.000 [0, 0.019] | "
                 "0.000 [0, 0.019] | 0.68 / 0.66 / 0.76 | 25% (median 2 s) |"),
    ("seed0_5m_bench1", "| standstill | 0.035 [0.017, 0.070] | 0.005 [0.001, 0.028] | 0.010 [0.003, 0.036] | "
                        "0.000 [0, 0.019] | 0.71 / 0.69 / 0.82 | 25% (median 2 s) |"),
    ("seed1_5m", "| standstill | 0.005 [0.001, 0.028] | 0.125 [0.086, 0.178] | "
                 "0.000 [0, 0.019] | 0.000 [0, 0.019] | 0.85 / 0.77 / 0.80 | 48% (median 9 s) |"),
])
def test_the_table_in_results_md_is_the_one_the_committed_summary_gives(name, standstill_row):
    """RESULTS.md quotes each committed benchmark's table (the shipped models', and this build's 5M
    seed-0 pair's): it is what table_lines makes of the summary.json beside it, word for word, and
    the table.md written beside it."""
    out = REPO / "results" / "ood_bench" / name
    summary = json.loads((out / "summary.json").read_text())
    lines = st.table_lines(summary["rows"])
    results_md = (REPO / "results" / "RESULTS.md").read_text()
    assert "\n".join(lines) in results_md
    assert (out / "table.md").read_text().strip() == "\n".join(lines).strip()
    assert lines[2] == standstill_row


def test_the_safe_rule_switches_to_a_worse_action_just_under_its_threshold():
    """RESULTS.md, 'The OOD benchmark on the shipped seed-0 models': in standstill_143 of bench
    seed 1 the safe policy's own collision starts at t = 11 with a switch, not a fallback: every
    stay action's c_v is over c_v_safe = 0.058 (the brake's 0.065), a left lane change's under it
    (0.056), so the rule takes the lane change (mean Q 75.9 against the brake's 85.4).  The margins
    are ~4% of the threshold, far beyond any CPU's rounding."""
    rpf_path = REPO / "results" / "models" / "rpf_seed0.pt"        # the grid's final checkpoint, shipped
    cfg = load_config(REPO / "results" / "runs" / "grid5m" / "rpf_seed0" / "config.toml", ["run_dir=/nonexistent"])
    bench = Bench(cfg, rpf_path, None, n=144, seed=1)
    assert bench.threshold.value == 0.058
    case = bench.items["standstill"][143]
    actors = bench.policies()
    env = HighwayEnv(cfg.env)
    try:
        res = {p: run_episode(env, actors[p][0], scenario=case.scenario, max_steps=case.steps, record_q=True,
                              after_reset=lambda: keep_lanes(env.sumo, case.lane_changes_off))
               for p in ("rpf_greedy", "rpf_safe")}
    finally:
        env.close()
    greedy, safe = res["rpf_greedy"], res["rpf_safe"]
    assert greedy.switches == 0 and greedy.fallbacks == 0 and not greedy.collision
    step = safe.steps[11]
    assert (step.action, step.greedy_action, step.fell_back) == (6, 3, False)          # -1/left for -4/stay
    assert step.cv[3] > 0.058 > step.cv[6] and step.q_mean[3] > step.q_mean[6] + 5
    assert safe.switches >= 1 and safe.collision


def test_seed_1s_greedy_standstill_collisions_replay_as_read_in_results_md(tmp_path):
    """RESULTS.md, 'The OOD benchmark on the seed-1 pair': results/standstill_collisions.py
    replays the 25 standstill instances where seed 1's greedy RPF policy collided; each collides
    again, every one in the ego's own lane with no lane change (too gentle braking, not a cut-in),
    and neither the safe policy nor the seed-0 model's greedy policy collides on any.  The
    committed CSV is the script's output; its discrete columns must come out again (the floats
    are rounded there and depend on the CPU's kernels only past that)."""
    import csv
    import subprocess
    import sys

    out = tmp_path / "collisions.csv"
    r = subprocess.run([sys.executable, str(REPO / "results" / "standstill_collisions.py"),
                        "--bench", str(REPO / "results" / "ood_bench" / "seed1_5m"),
                        "--checkpoint", str(REPO / "results" / "models" / "rpf_seed1.pt"),
                        "--config", str(REPO / "results" / "runs" / "grid5m" / "rpf_seed1" / "config.toml"),
                        "--other", str(REPO / "results" / "models" / "rpf_seed0.pt"), "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "25 rpf_greedy collisions of standstill" in r.stdout and "25 collide again" in r.stdout
    assert "by lane_changes: {0: 25}" in r.stdout and "rpf_safe collides on them: 0;" in r.stdout
    assert "the other model's greedy policy collides on them: 0" in r.stdout
    discrete = ("instance", "collided_again", "what", "where", "lane_changes", "brakes_last5",
                "rpf_safe_collision", "other_greedy_collision")
    got, want = ([{k: row[k] for k in discrete} for row in csv.DictReader(open(p))]
                 for p in (out, REPO / "results" / "ood_bench" / "seed1_5m" / "greedy_collisions.csv"))
    assert got == want
    assert all(row["where"].startswith("own lane") for row in got)


@pytest.mark.parametrize("name,column", [("ablation_b10_3m", 2), ("ablation_b0_3m", 3)])
def test_the_prior_scale_table_quotes_each_arms_committed_benchmark(name, column):
    """RESULTS.md's prior-scale table puts each arm's greedy collision rates on the four safety
    families side by side; each cell is what that arm's committed summary.json gives."""
    summary = json.loads((REPO / "results" / "ood_bench" / name / "summary.json").read_text())
    rates = {(r["family"], r["policy"]): r for r in summary["rows"]}
    results_md = (REPO / "results" / "RESULTS.md").read_text()
    table = results_md[results_md.index("| family | greedy RPF β = 50 (5M) | β = 10 | β = 0 |"):]
    for family in ("standstill", "cut_out", "hard_braking", "slow_obstacles"):
        row = next(line for line in table.splitlines() if line.startswith(f"| {family} |"))
        r = rates[(family, "rpf_greedy")]
        want = f"{r['collision_rate']:.3f} [{r['collision_rate_ci_low']:.3f}, {r['collision_rate_ci_high']:.3f}]"
        assert row.split(" | ")[column].strip() == want, (family, row)
