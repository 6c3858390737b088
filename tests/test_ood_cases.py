"""OOD cases written as data: the shipped file of the built-in cases, a user's file run by
`rpf-eval --ood --cases-file` exactly like them (c_v and Q per action, collision, pictures),
and bad files refused naming the file, the case and the field."""
from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import pytest
import tomli_w

from eval_helpers import new_agent, save_run_checkpoint
from rpf.common.config import RunConfig
from rpf.evaluation import main as eval_main
from rpf.evaluation.ood.cases import BUILTIN_CASES_FILE, CaseFileError, check_cases, load_cases, parse_cases
from rpf.evaluation.ood.suite import CASES, run_ood_suite
from rpf.evaluation.outputs import read_csv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.highway.scenario import VehicleSpec, generate_training_scenario

CFG = RunConfig()
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "my_cases.toml"


def test_the_builtin_cases_are_the_shipped_file():
    assert list(CASES) == ["standstill", "speeding", "oncoming"] and CASES == load_cases(BUILTIN_CASES_FILE)
    check_cases(CASES, CFG.env)
    standstill = CASES["standstill"]
    assert standstill.steps == 30 and standstill.lane_changes_off == (0, 1, 2, 3, 4, 5)
    assert standstill.scenario.vehicles[0] == VehicleSpec(0, 1299.9, 0.0, 0.001)
    assert (standstill.picture_time, standstill.view, standstill.plotted_actions) == (12, (-40.0, 330.0), (0, 1, 2, 3))
    # oncoming: test episode 1,000,000 moved 2 km on, written out exactly, plus 5 oncoming cars
    base = generate_training_scenario(TEST_SEEDS[0], CFG.env)
    onc = CASES["oncoming"].scenario
    assert onc.network == "twoway" and onc.ego == dataclasses.replace(base.ego, position=base.ego.position + 2000.0)
    assert onc.vehicles[:25] == tuple(dataclasses.replace(v, position=v.position + 2000.0) for v in base.vehicles)
    assert [(v.direction, v.position - onc.ego.position, v.speed) for v in onc.vehicles[25:]] == [
        ("oncoming", d, 25.0) for d in (120.0, 300.0, 550.0, 850.0, 1200.0)]


def test_the_example_file_reads_as_written():
    cases = load_cases(EXAMPLE)
    check_cases(cases, CFG.env, EXAMPLE.name)
    jam, slow = cases["jam_ahead"], cases["slow_long_vehicle"]
    assert (jam.steps, jam.lane_changes_off, jam.picture_time, jam.view) == (40, (0, 1, 2), 15, (-60.0, 440.0))
    assert slow.scenario.vehicles[0] == VehicleSpec(0, 1150.0, 12.0, 12.0, length=30.0, width=2.5)
    assert slow.picture_time == 10 and slow.view == (-60.0, 340.0) and slow.plotted_actions == tuple(range(10))


GOOD = {"steps": 5, "ego": {"lane": 0, "position": 1000.0, "speed": 20.0},
        "vehicles": [{"lane": 1, "position": 1050.0, "speed": 20.0, "desired_speed": 22.0}]}


def _with(path: str, value) -> dict:
    """GOOD with one field set ('a.b' into tables, 'vehicles.0.x' into the first vehicle)."""
    case = tomllib.loads(tomli_w.dumps(GOOD))
    *parents, last = path.split(".")
    node = case
    for p in parents:
        node = node[int(p)] if p.isdigit() else node[p]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return case


@pytest.mark.parametrize("case, words", [
    (_with("stepz", 5), "case 'mine': unknown field(s) ['stepz']"),
    (_with("steps", KeyError), "case 'mine': missing field 'steps'"),
    (_with("steps", 0), "case 'mine': steps: must be >= 1, got 0"),
    (_with("network", "ring"), "case 'mine': network: expected one of ('oneway', 'twoway'), got 'ring'"),
    (_with("ego.speed", "fast"), "case 'mine': ego.speed: expected a number, got 'fast'"),
    (_with("ego.lane", 1.5), "case 'mine': ego.lane: expected a whole number, got 1.5"),
    (_with("ego.lane", KeyError), "case 'mine': ego: missing field(s) ['lane']"),
    (_with("vehicles.0.speed", "fast"), "case 'mine': vehicles[0].speed: expected a number, got 'fast'"),
    (_with("vehicles.0.desired_speed", KeyError), "case 'mine': vehicles[0]: missing field(s) ['desired_speed']"),
    (_with("vehicles.0.direction", "sideways"), "case 'mine': vehicles[0].direction: expected one of"),
    (_with("vehicles.0.keep_lane", "yes"), "case 'mine': vehicles[0].keep_lane: expected true or false, got 'yes'"),
    (_with("vehicles.0.colour", "red"), "case 'mine': vehicles[0]: unknown field(s) ['colour']"),
    (_with("vehicles", {"lane": 0}), "case 'mine': vehicles: expected a list of tables"),
    (_with("view", [100.0, -50.0]), "case 'mine': view: 'from' must be below 'to'"),
    (_with("plotted_actions", [0, 10]), "case 'mine': plotted_actions: actions are 0..9"),
])
def test_a_bad_case_is_refused_naming_the_case_and_field(case, words):
    with pytest.raises(CaseFileError) as err:
        parse_cases({"mine": case}, "my_cases.toml")
    assert str(err.value).startswith("my_cases.toml: ") and words in str(err.value), str(err.value)


@pytest.mark.parametrize("case, words", [
    (_with("vehicles.0.lane", 3), "my_cases.toml: case 'mine': vehicles[0].lane 3 does not exist"),
    ({**GOOD, "vehicles": [{"lane": 0, "position": 1003.0, "speed": 20.0, "desired_speed": 20.0}]},
     "case 'mine': ego (x 984..1000) and vehicles[0] (x 998.2..1003) overlap"),
    (_with("vehicles.0.direction", "oncoming"), "case 'mine': vehicles[0].direction 'oncoming' needs network='twoway'"),
    (_with("ego.speed", 30.0), "case 'mine': ego.speed 30.0 out of range [0, 25.0]"),
])
def test_a_case_that_does_not_fit_the_road_is_refused_before_running(case, words):
    cases = parse_cases({"mine": case}, "my_cases.toml")       # the file reads; the road refuses it
    with pytest.raises(CaseFileError) as err:
        check_cases(cases, CFG.env, "my_cases.toml")
    assert words in str(err.value), str(err.value)


def test_unreadable_files_and_names_are_refused(tmp_path):
    with pytest.raises(CaseFileError, match="nope.toml: no such file"):
        load_cases(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[mine\nsteps = 3\n")
    with pytest.raises(CaseFileError, match="bad.toml is not valid TOML"):
        load_cases(bad)
    with pytest.raises(CaseFileError, match="bad.toml: no case in the file"):
        parse_cases({}, "bad.toml")
    with pytest.raises(CaseFileError, match=r"case 'my case': a case name may hold only letters"):
        parse_cases({"my case": GOOD}, "bad.toml")
    with pytest.raises(CaseFileError, match=r"case 'mine': expected a table"):
        parse_cases({"mine": 3}, "bad.toml")


@pytest.fixture(scope="module")
def rpf_checkpoint(tmp_path_factory):
    return save_run_checkpoint(tmp_path_factory.mktemp("ckpt") / "rpf", new_agent("rpf", seed=5), 50_000)


def test_rpf_eval_runs_a_cases_file_like_the_builtin_cases(rpf_checkpoint, tmp_path, capsys):
    rpf, out = rpf_checkpoint, tmp_path / "ood"
    code = eval_main.main(["--ood", "--checkpoint", str(rpf), "--cases-file", str(EXAMPLE), "--cases", "jam_ahead",
                           "--ood-steps", "4", "--out", str(out)])
    assert code == 0
    assert '"case": "jam_ahead", "agent": "rpf_safe"' in capsys.readouterr().out
    assert sorted(p.name for p in out.glob("*.csv")) == ["jam_ahead_rpf_greedy.csv", "jam_ahead_rpf_safe.csv"]
    for agent in ("rpf_greedy", "rpf_safe"):
        steps = read_csv(out / f"jam_ahead_{agent}.csv")
        assert len(steps) == 4 and {f"cv_{a}" for a in range(10)} | {f"q_{a}" for a in range(10)} <= set(steps[0])
    # A built-in case copied into a user's file gives the built-in run's files exactly (every
    # number, every frame: rpf-eval --figures draws the pictures from these files; its drawing
    # of a case is tests/test_figures.py's), and a user's case gives files of the same shape.
    mine = tmp_path / "copy.toml"
    mine.write_text(tomli_w.dumps({"standstill": tomllib.loads(BUILTIN_CASES_FILE.read_text())["standstill"]}))
    run_ood_suite(CFG, rpf, None, tmp_path / "copy", steps=4, cases_file=mine)
    run_ood_suite(CFG, rpf, None, tmp_path / "builtin", cases=["standstill"], steps=4)
    for agent in ("rpf_greedy", "rpf_safe"):
        for suffix in (".csv", ".json"):
            copied, builtin = (tmp_path / d / f"standstill_{agent}{suffix}" for d in ("copy", "builtin"))
            assert copied.read_text() == builtin.read_text()
        report, builtin = (json.loads(p.read_text()) for p in (out / f"jam_ahead_{agent}.json", builtin))
        assert set(report) == set(builtin) and len(report["frames"]) == 5 and report["case"] == "jam_ahead"
        assert report["description"] == "stopped cars across all three lanes 400 m ahead"


def test_rpf_eval_refuses_a_bad_cases_file_naming_case_and_field(rpf_checkpoint, tmp_path, capfd):
    rpf = rpf_checkpoint
    bad = tmp_path / "my_cases.toml"
    bad.write_text(tomli_w.dumps({"mine": _with("vehicles.0.speed", "fast")}))
    assert eval_main.main(["--ood", "--checkpoint", str(rpf), "--cases-file", str(bad)]) == 1
    assert "my_cases.toml: case 'mine': vehicles[0].speed: expected a number, got 'fast'" in capfd.readouterr().err
    assert eval_main.main(["--checkpoint", str(rpf), "--cases-file", str(bad)]) == 2     # only with --ood
    assert "--cases-file goes with --ood" in capfd.readouterr().err
