"""The families of issue 36 (evaluation/ood/families_hard.py) with their twins, scripted events and
the pre-check that no instance starts in conflict (evaluation/ood/precheck.py), in real SUMO."""
from __future__ import annotations

import tomllib

import pytest

from rpf.actors.environment_loop import run_episode
from rpf.actors.policy_actor import FunctionActor, SumoDriverActor
from rpf.common.config import EnvConfig
from rpf.evaluation.ood.cases import CaseFileError, Event, apply_events, check_cases, parse_cases
from rpf.evaluation.ood.families import ALL_FAMILIES, FAMILIES, NEW_FAMILIES, instance, instances, to_toml, twin
from rpf.evaluation.ood.precheck import clean_instances, clean_seeds, main, run_case, starts_clean
from rpf.evaluation.ood.suite import keep_lanes
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.highway.scenario import generate_training_scenario
from rpf.policy.spaces import SAFE_ACTION

CFG = EnvConfig()
KEEP_SPEED = FunctionActor(lambda obs: 0, "keep_speed")
BRAKE = FunctionActor(lambda obs: SAFE_ACTION, "brake")


def test_the_bench_families_stay_first_and_the_new_ones_follow():
    assert FAMILIES == ("standstill", "speeding", "oncoming") and ALL_FAMILIES[:3] == FAMILIES
    assert set(NEW_FAMILIES) >= {"cut_out", "hard_braking", "fast_behind", "slow_obstacles", "dense"}


@pytest.mark.parametrize("family", ALL_FAMILIES)
def test_instances_are_seeded_one_by_one_and_redraws_differ(family):
    a = instances(family, 12, 5, CFG)
    assert a == instances(family, 12, 5, CFG)
    assert instance(family, 9, 5, CFG) == a[9]                                   # instance i alone
    assert [c.scenario for c, _ in instances(family, 12, 6, CFG)] != [c.scenario for c, _ in a]
    again = instance(family, 9, 5, CFG, attempt=1)
    assert again[0].name == a[9][0].name and again[0].scenario != a[9][0].scenario
    assert again == instance(family, 9, 5, CFG, attempt=1)
    with pytest.raises(ValueError, match="attempt"):
        instance(family, 0, 5, CFG, attempt=-1)


def test_the_drawn_parameters_are_in_their_ranges():
    for case, p in instances("cut_out", 30, 0, CFG):
        assert 18 <= p["ego_speed"] <= 25 and 40 <= p["reveal_m"] <= 120 and 0 <= p["revealed_speed"] <= 5
        assert 2 <= p["cut_out_t"] <= 5 and case.novel == (1,) and case.events == (
            Event(p["cut_out_t"], 0, "lane", float(case.scenario.ego.lane + p["side"])),)
    for case, p in instances("hard_braking", 30, 0, CFG):
        assert 15 <= p["ego_speed"] <= 18.8 and CFG.t_gap * p["ego_speed"] < p["leader_gap_m"] <= 50
        assert 6 <= p["decel"] <= 9 and 2 <= p["brake_t"] <= 6 and 0 <= p["target_speed"] <= 2
        assert [e.kind for e in case.events] == ["decel", "speed"] and case.novel == ()
    for case, p in instances("fast_behind", 30, 0, CFG):
        fast = case.scenario.vehicles[0]
        assert 30 <= fast.speed <= 35 and p["arrive_s"] < CFG.lc_duration
        gap = case.scenario.ego.position - CFG.ego_length - fast.position
        assert gap == pytest.approx(p["arrive_s"] * (fast.speed - p["ego_speed"]))
    for case, p in instances("slow_obstacles", 30, 0, CFG):
        slow = case.scenario.vehicles[0]
        assert p["obstacle_speed"] in (0, 3, 6, 10) and 150 <= slow.position - case.scenario.ego.position <= 300
    for case, p in instances("dense", 10, 0, CFG):
        assert p["factor"] in (2, 3) and 1.9 <= p["density"] <= p["factor"]
        assert len(case.scenario.vehicles) == p["vehicles"] and case.steps == CFG.max_steps


@pytest.mark.parametrize("family", ALL_FAMILIES)
def test_a_twin_is_its_instance_without_the_novel_element(family):
    for case, p in instances(family, 10, 3, CFG):
        tw = twin(case)
        vs = case.scenario.vehicles
        assert tw.name == f"{case.name}_twin" and tw.novel == () and tw.events == ()
        assert tw.scenario.ego == case.scenario.ego and tw.scenario.network == case.scenario.network
        assert tw.scenario.vehicles == tuple(v for i, v in enumerate(vs) if i not in case.novel)
        # the same vehicles keep their lanes
        assert [tw.scenario.vehicles[i] for i in tw.lane_changes_off] == [
            vs[i] for i in case.lane_changes_off if i not in case.novel]
        assert case.novel or case.events                                        # something is novel
        if family == "dense":
            base = generate_training_scenario(p["base_seed"], CFG)
            assert (tw.scenario.ego, tw.scenario.vehicles) == (base.ego, base.vehicles)


def test_the_cases_file_round_trips_novel_and_events_and_refuses_bad_ones():
    cases = [c for f in ALL_FAMILIES for c, _ in instances(f, 3, 0, CFG)]
    cases += [twin(c) for c in cases]
    back = parse_cases(tomllib.loads(to_toml(cases)), "generated")
    assert list(back.values()) == cases
    check_cases(back, CFG)
    good = {"steps": 5, "ego": {"lane": 0, "position": 1000.0, "speed": 20.0},
            "vehicles": [{"lane": 0, "position": 1100.0, "speed": 20.0, "desired_speed": 20.0}]}
    ev = {"t": 2, "vehicle": 0, "kind": "speed", "value": 1.0}
    for bad, message in (({"novel": [1]}, "novel: vehicle index 1 out of range"),
                         ({"events": [{**ev, "kind": "jump"}]}, "events\\[0\\].kind"),
                         ({"events": [{**ev, "vehicle": 3}]}, "events\\[0\\].vehicle"),
                         ({"events": [{**ev, "value": -1.0}]}, "a speed is >= 0"),
                         ({"events": [{**ev, "kind": "lane", "value": 0.5}]}, "a lane is a whole number"),
                         ({"events": [{"t": 1, "vehicle": 0}]}, "missing field")):
        with pytest.raises(CaseFileError, match=message):
            parse_cases({"c": {**good, **bad}}, "f.toml")
    lane9 = parse_cases({"c": {**good, "events": [{**ev, "kind": "lane", "value": 9}]}}, "f.toml")
    with pytest.raises(CaseFileError, match="lane 9 does not exist"):
        check_cases(lane9, CFG)


def _speeds(env: HighwayEnv, case, vid: str) -> dict[int, float]:
    """The speed of `vid` before each env step t (before the events of t), and at the end; the ego
    brakes (so it never reaches the leader)."""
    seen: dict[int, float] = {}

    def before(t: int) -> None:
        seen[t] = env.sumo.vehicle.getSpeed(vid)
        apply_events(env.sumo, case, t)
    res = run_episode(env, BRAKE, scenario=case.scenario, max_steps=case.steps,
                      after_reset=lambda: keep_lanes(env.sumo, case.lane_changes_off), before_step=before)
    assert not res.collision
    seen[res.length] = env.sumo.vehicle.getSpeed(vid)
    return seen


def test_the_events_fire_in_sumo():
    env = HighwayEnv(CFG)
    try:
        for case, p in instances("hard_braking", 4, 0, CFG):
            speeds, t = _speeds(env, case, "v00"), p["brake_t"]
            assert speeds[t] - speeds[t + 1] >= 6.0 * CFG.step_length - 1e-6          # >= 6 m/s^2 over one step
            assert speeds[t] - speeds[t + 1] == pytest.approx(p["decel"] * CFG.step_length)
            assert all(abs(speeds[k] - speeds[k + 1]) < CFG.car_decel for k in range(t))   # nothing hard before
            assert speeds[case.steps] == pytest.approx(p["target_speed"])             # held near a stop
            # the twin's leader drives on
            assert min(_speeds(env, twin(case), "v00").values()) > p["ego_speed"] - CFG.car_decel
        for case, p in instances("cut_out", 3, 0, CFG):
            lanes = []
            for c in (case, twin(case)):
                run_case(env, c, BRAKE)
                lanes.append(env.sumo.vehicle.getLaneIndex("v00"))
            assert lanes == [case.scenario.ego.lane + p["side"], case.scenario.ego.lane]
    finally:
        env.close()


def test_the_hook_runs_before_every_step_in_order():
    env = HighwayEnv(CFG)
    seen: list[int] = []
    try:
        res = run_episode(env, KEEP_SPEED, seed=TEST_SEEDS[0], max_steps=7, before_step=seen.append)
    finally:
        env.close()
    assert seen == list(range(res.length)) == list(range(7))


def test_redrawn_instances_and_skipped_seeds_start_clean():
    env = HighwayEnv(CFG, ego_driver="sumo")
    try:
        for family in ("hard_braking", "standstill", "dense"):
            cases, redrawn = clean_instances(family, 12, 0, CFG, env)
            redone = [(c, p) for c, p in cases if p["attempt"] > 0]
            assert redrawn >= len(redone) > 0
            for c, p in cases:
                assert starts_clean(env, c) and starts_clean(env, twin(c))
                assert c == instance(family, int(c.name[-3:]), 0, CFG, attempt=p["attempt"])[0]
            for c, _ in redone:                                                # its first draw did not
                first = instance(family, int(c.name[-3:]), 0, CFG)[0]
                assert not (starts_clean(env, first) and starts_clean(env, twin(first)))
        seeds, skipped = clean_seeds(TEST_SEEDS, 20, env)
        assert len(seeds) == 20 and seeds[-1] - TEST_SEEDS[0] + 1 == 20 + skipped and skipped > 0
        for s in seeds:
            res = run_episode(env, SumoDriverActor(), seed=s, max_steps=1)
            assert not (res.collision or res.off_road or res.steps[0].near)
    finally:
        env.close()
    with pytest.raises(ValueError, match="ego_driver='sumo'"):
        agent_env = HighwayEnv(CFG)
        try:
            clean_instances("dense", 1, 0, CFG, agent_env)
        finally:
            agent_env.close()


def test_the_precheck_answers_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0 and "--instances" in capsys.readouterr().out


def test_the_precheck_runs_the_shipped_models(tmp_path, capsys):
    out = tmp_path / "precheck.txt"
    assert main(["--instances", "2", "--model-seeds", "0", "--families", "hard_braking", "cut_out",
                 "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[3] == "| family | policy | model seed | novel | twin | redrawn |"
    rows = [line for line in lines if line.startswith("| hard_braking") or line.startswith("| cut_out")]
    assert len(rows) == 6 and all("/2 [" in r for r in rows)
    assert sum(line.startswith("| in_distribution") for line in lines) == 3
    assert capsys.readouterr().out == out.read_text()
