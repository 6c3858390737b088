"""A gate's theta set in closed loop (evaluation/ood/closed_loop.py): the search's logic on a fake
run, the exactness it rests on (below an episode's greedy maximum the gate is greedy) on real
libsumo, and a tiny closed-loop benchmark end to end on the shipped seed-0 pair."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rpf.actors.environment_loop import run_episode
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import AgentConfig, EnvConfig, load_config
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.ood import benchmark
from rpf.evaluation.ood.closed_loop import closed_loop_theta
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.registered_rule import CALIBRATION_BENCH_SEED, FRESH_SEEDS
from rpf.policy.rules import SafeRule

REPO = Path(__file__).resolve().parents[1]
MAXIMA = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
LENGTHS = np.full(5, 100)


def _fake_run(calls):
    def run(rule, episodes):
        calls.append((rule.theta, list(episodes)))
        return 10 * len(episodes), 100 * len(episodes)       # 10 departures per alarmed episode
    return run


def test_theta_is_the_smallest_maximum_within_the_target():
    calls = []
    theta, share, trials = closed_loop_theta(SafeRule("gate", 1.0, fallback="sumo"), MAXIMA, LENGTHS,
                                             _fake_run(calls), target=0.025)
    assert theta == 0.4 and share == pytest.approx(10 / 500)          # one episode alarmed: 2% <= 2.5%
    assert all(eps == [i for i, m in enumerate(MAXIMA) if m > th] for th, eps in calls)   # only the alarmed are run
    assert trials == len(calls) + 1                                   # the top needs no run
    theta, share, _ = closed_loop_theta(SafeRule("gate", 1.0), MAXIMA, LENGTHS, _fake_run([]), target=0.5)
    assert theta == 0.1 and share == pytest.approx(40 / 500)          # down to the lowest maximum


def test_refused_where_it_is_not_exact_or_cannot_hold():
    with pytest.raises(ValueError, match="gates only"):
        closed_loop_theta(SafeRule("paper", 1.0), MAXIMA, LENGTHS, _fake_run([]), 0.01)
    with pytest.raises(ValueError, match="target"):
        closed_loop_theta(SafeRule("gate", 1.0), MAXIMA, LENGTHS, _fake_run([]), 0.0)
    with pytest.raises(ValueError, match="one maximum and one length"):
        closed_loop_theta(SafeRule("gate", 1.0), MAXIMA, LENGTHS[:3], _fake_run([]), 0.01)


@pytest.mark.slow
def test_below_its_greedy_maximum_a_gate_is_greedy_and_above_it_departs():
    ck = read_acting_checkpoint(REPO / "results" / "models" / "rpf_seed0.pt")
    cfg = AgentConfig()
    env = HighwayEnv(EnvConfig())
    try:
        greedy = run_episode(env, PolicyActor(ck.net, "greedy", cfg, c_v_safe=0.058, legal_lanes=ck.legal_lanes),
                             seed=TEST_SEEDS[1], record_q=True)
        top = max(s.cv[s.action] for s in greedy.steps)

        def gate(theta):
            actor = PolicyActor(ck.net, "safe", cfg, c_v_safe=0.058, legal_lanes=ck.legal_lanes,
                                safe_rule=SafeRule("gate", theta, fallback="sumo"))
            return run_episode(env, actor, seed=TEST_SEEDS[1], record_q=True)
        at = gate(top)
        below = gate(float(np.nextafter(top, 0)))
    finally:
        env.close()
    assert [s.action for s in at.steps] == [s.action for s in greedy.steps] and not any(s.handover for s in at.steps)
    assert any(s.handover for s in below.steps)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_tiny_closed_loop_benchmark_sets_each_gate_in_closed_loop(tmp_path, monkeypatch):
    models = tmp_path / "models"
    models.mkdir()
    for name in ("rpf_seed0.pt", "rpf_seed0.c_v_safe.json", "dqn_seed0.pt"):
        shutil.copy(REPO / "results" / "models" / name, models / name)
    monkeypatch.setitem(benchmark.REGISTERED, 6, benchmark.CANDIDATES[10:12])      # two gates with `sumo`
    monkeypatch.setitem(benchmark.CLOSED_LOOP, 6, (3, 0.0005))
    cfg = load_config(None, [f"run_dir={tmp_path / 'run'}"])
    bench = benchmark.Benchmark(cfg, models / "rpf_seed0.pt", models / "dqn_seed0.pt", n=1, seed=6, n_calibration=3)
    out = tmp_path / "bench"
    summary = benchmark.run(bench, out, ShutdownFlag(), progress=False)
    notes = json.loads((out / "calibration.json").read_text())
    assert [n["policy"] for n in notes] == ["rpf_safe:gate/cv/sumo", "rpf_safe:gate/std_offset/sumo"]
    for n in notes:
        assert n["episodes"] == 6 and n["closed_loop_share"] <= 0.0005 and n["theta"] > 0
        assert summary["meta"]["rules"][n["policy"]]["theta"] == n["theta"]
    extra = json.loads((out / "items.json").read_text())["seeds"]["calibration_extra"]
    assert len(extra) == 3 and all(s in FRESH_SEEDS for s in extra)        # whatever the bench seed
    assert {r["policy"] for r in summary["rows"]} >= {"rpf_safe:gate/cv/sumo", "rpf_safe:gate/std_offset/sumo"}


def test_the_fifth_registration_judges_the_fourths_rules_on_its_calibration():
    """Bench seed 15 (SPEC §6, the fifth registration) runs the fourth's candidates, calibrated in
    closed loop on the same fresh episodes, so its thetas are the ones `--calibrate-rule` ships."""
    assert benchmark.REGISTERED[15] == benchmark.REGISTERED[CALIBRATION_BENCH_SEED]
    assert benchmark.CLOSED_LOOP[15] == benchmark.CLOSED_LOOP[CALIBRATION_BENCH_SEED]
