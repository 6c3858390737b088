"""Out-of-distribution cases written as data: a TOML file of named cases.

Why data: a user who trained an agent wants to probe it in situations of their own, without
writing Python; `rpf-eval --ood --cases-file my_cases.toml` runs such a file exactly like the
built-in cases, which are themselves such a file (evaluation/data/ood_cases.toml, whose header
comment is the format's reference).  One table per case:

    [cut_in]
    network = "oneway"                   # or "twoway" (one oncoming lane on the left)
    steps = 20                           # decisions to run (fewer on a collision)
    ego = { lane = 0, position = 1000.0, speed = 25.0 }
    vehicles = [
      { lane = 1, position = 1030.0, speed = 20.0, desired_speed = 20.0, keep_lane = true },
    ]

Two optional fields serve generated instances (evaluation/ood/families.py) and their twins:
`novel = [0, 3]`, the indices of the vehicles that are the case's novel element (a twin is the
case without them and without its events), and `events`, scripted changes at a decision time t,
applied before the env step of t (`apply_events`, from run_episode's before_step hook):

    events = [ { t = 3, vehicle = 0, kind = "decel", value = 8.0 },    # m/s^2: decel and emergency decel
               { t = 3, vehicle = 0, kind = "speed", value = 0.5 },    # m/s: held from then on
               { t = 4, vehicle = 1, kind = "lane", value = 1 } ]      # a lane change into lane 1

A bad file is refused before anything runs, with a CaseFileError that names the file, the
case and the field (`my_cases.toml: case 'cut_in': vehicles[0].speed: expected a number,
got 'fast'`); whether the vehicles fit on the road of a config is checked by `check_cases`
with scenario.validate_scenario's messages, prefixed the same way.
"""
from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from rpf.common.config import EnvConfig
from rpf.highway.scenario import DIRECTIONS, FORWARD, EgoSpec, Scenario, ScenarioError, VehicleSpec, validate_scenario
from rpf.highway.sumo_net import NETWORKS
from rpf.policy.spaces import N_ACTIONS

BUILTIN_CASES_FILE = Path(__file__).resolve().parents[1] / "data" / "ood_cases.toml"
CASE_NAME = re.compile(r"[A-Za-z0-9_-]+")
DEFAULT_PICTURE_TIME, DEFAULT_VIEW = 10, (-60.0, 340.0)
_CASE_KEYS = {"description", "network", "steps", "ego", "vehicles", "picture_time", "view", "plotted_actions",
              "novel", "events"}
_EGO_KEYS = ("lane", "position", "speed")
_VEHICLE_KEYS = ("lane", "position", "speed", "desired_speed")
_VEHICLE_OPTIONAL = ("direction", "keep_lane", "length", "width")
_EVENT_KEYS = ("t", "vehicle", "kind", "value")
EVENT_KINDS = ("decel", "speed", "lane")
LANE_HOLD_S = 1000.0     # an event's lane change: SUMO keeps the vehicle in its new lane this long


class Event(NamedTuple):
    """A scripted change before the env step of decision time `t` (s) to scenario vehicle
    `vehicle` (its index): kind "decel" sets its deceleration and emergency deceleration to
    `value` m/s^2 (the emergency one never lowered), "speed" holds its speed at `value` m/s from
    then on (SUMO reaches it no faster than the vehicle's deceleration allows), "lane" starts a
    lane change into lane `value` (executed even where the vehicle's own lane changes are off)."""
    t: int
    vehicle: int
    kind: str
    value: float


class CaseFileError(ValueError):
    """A cases file that cannot be read, or a case in it with a missing or bad field."""


@dataclass(frozen=True)
class OODCase:
    """One case: the exact initial situation and how to run and draw it."""
    name: str
    scenario: Scenario
    steps: int                                  # decisions to run (fewer on collision)
    lane_changes_off: tuple[int, ...] = ()      # scenario vehicles whose SUMO lane changes are off
    picture_time: int = DEFAULT_PICTURE_TIME    # t of the top-down picture (the paper's: 12 s and 7 s)
    view: tuple[float, float] = DEFAULT_VIEW    # picture window, m relative to the ego's front
    plotted_actions: tuple[int, ...] = tuple(range(N_ACTIONS))
    description: str = ""
    novel: tuple[int, ...] = ()                 # scenario vehicles that are the novel element (for the twin)
    events: tuple[Event, ...] = ()              # scripted changes (apply_events); always part of the novelty


def apply_events(ls: Any, case: OODCase, t: int) -> None:
    """The events of `case` at decision time `t`, in the running simulation `ls` (HighwayEnv.sumo),
    in the case's order; call it before the env step of t (run_episode's before_step).  A vehicle
    that has left the road is skipped.  Vehicle ids: 'vNN' by scenario index
    (scenario.insert_scenario)."""
    due = [e for e in case.events if e.t == t]
    if not due:
        return
    veh = ls.vehicle
    present = set(veh.getIDList())
    for e in due:
        vid = f"v{e.vehicle:02d}"
        if vid not in present:
            continue
        if e.kind == "decel":
            veh.setDecel(vid, float(e.value))
            veh.setEmergencyDecel(vid, max(float(e.value), veh.getEmergencyDecel(vid)))
        elif e.kind == "speed":
            veh.setSpeed(vid, float(e.value))
        elif e.kind == "lane":
            veh.changeLane(vid, int(e.value), LANE_HOLD_S)
        else:
            raise ValueError(f"case {case.name!r}: unknown event kind {e.kind!r}; expected one of {EVENT_KINDS}")


def load_cases(path: str | Path) -> dict[str, OODCase]:
    """Every case of the TOML file at `path`, in file order."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise CaseFileError(f"cases file {p}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CaseFileError(f"cases file {p} cannot be read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise CaseFileError(f"cases file {p} is not valid TOML: {e}") from None
    return parse_cases(data, p.name)


def builtin_cases() -> dict[str, OODCase]:
    """standstill, speeding, oncoming: SPEC §4's cases, from the file shipped with the package."""
    return load_cases(BUILTIN_CASES_FILE)


def parse_cases(data: dict[str, Any], source: str) -> dict[str, OODCase]:
    """The cases of a parsed TOML document; `source` names it in errors."""
    if not data:
        raise CaseFileError(f"{source}: no case in the file (one [name] table per case)")
    out = {}
    for name, table in data.items():
        where = f"{source}: case {name!r}"
        if not CASE_NAME.fullmatch(name):
            raise CaseFileError(f"{where}: a case name may hold only letters, digits, '_' and '-' "
                                f"(it names the output files)")
        if not isinstance(table, dict):
            raise CaseFileError(f"{where}: expected a table ([{name}] with its fields), got {table!r}")
        out[name] = _parse_case(name, table, where)
    return out


def check_cases(cases: dict[str, OODCase], cfg: EnvConfig, source: str = "") -> None:
    """Whether every case can be placed on the road of `cfg` (lanes, positions, speeds,
    overlaps); a CaseFileError naming the case and the field otherwise."""
    for name, case in cases.items():
        where = f"{source + ': ' if source else ''}case {name!r}"
        try:
            validate_scenario(case.scenario, cfg)
        except ScenarioError as e:
            raise CaseFileError(f"{where}: {e}") from None
        for i, e in enumerate(case.events):
            if e.kind == "lane" and not 0 <= e.value < cfg.n_lanes:
                raise CaseFileError(f"{where}: events[{i}].value: lane {e.value:g} does not exist: lanes are "
                                    f"0..{cfg.n_lanes - 1}")


def _parse_case(name: str, t: dict[str, Any], where: str) -> OODCase:
    unknown = sorted(set(t) - _CASE_KEYS)
    if unknown:
        raise CaseFileError(f"{where}: unknown field(s) {unknown}; a case has {sorted(_CASE_KEYS)}")
    for key in ("steps", "ego"):
        if key not in t:
            raise CaseFileError(f"{where}: missing field {key!r}")
    network = t.get("network", "oneway")
    if network not in NETWORKS:
        raise CaseFileError(f"{where}: network: expected one of {NETWORKS}, got {network!r}")
    steps = _int(t["steps"], f"{where}: steps", 1)
    ego_t = _table(t["ego"], f"{where}: ego", _EGO_KEYS, ())
    ego = EgoSpec(lane=_int(ego_t["lane"], f"{where}: ego.lane", 0),
                  position=_number(ego_t["position"], f"{where}: ego.position"),
                  speed=_number(ego_t["speed"], f"{where}: ego.speed"))
    rows = t.get("vehicles", [])
    if not isinstance(rows, list):
        raise CaseFileError(f"{where}: vehicles: expected a list of tables, got {rows!r}")
    vehicles, keep = [], []
    for i, row in enumerate(rows):
        w = f"{where}: vehicles[{i}]"
        v = _table(row, w, _VEHICLE_KEYS, _VEHICLE_OPTIONAL)
        direction = v.get("direction", FORWARD)
        if direction not in DIRECTIONS:
            raise CaseFileError(f"{w}.direction: expected one of {DIRECTIONS}, got {direction!r}")
        if not isinstance(v.get("keep_lane", False), bool):
            raise CaseFileError(f"{w}.keep_lane: expected true or false, got {v['keep_lane']!r}")
        if v.get("keep_lane", False):
            keep.append(i)
        vehicles.append(VehicleSpec(
            lane=_int(v["lane"], f"{w}.lane", 0), position=_number(v["position"], f"{w}.position"),
            speed=_number(v["speed"], f"{w}.speed"), desired_speed=_number(v["desired_speed"], f"{w}.desired_speed"),
            direction=direction,
            length=_number(v["length"], f"{w}.length") if "length" in v else None,
            width=_number(v["width"], f"{w}.width") if "width" in v else None))
    view = t.get("view", list(DEFAULT_VIEW))
    if not isinstance(view, list) or len(view) != 2:
        raise CaseFileError(f"{where}: view: expected [from, to] in m around the ego, got {view!r}")
    lo, hi = (_number(x, f"{where}: view") for x in view)
    if not lo < hi:
        raise CaseFileError(f"{where}: view: 'from' must be below 'to', got {view!r}")
    plotted = t.get("plotted_actions", list(range(N_ACTIONS)))
    if not isinstance(plotted, list) or not plotted:
        raise CaseFileError(f"{where}: plotted_actions: expected a list of actions 0..{N_ACTIONS - 1}, got {plotted!r}")
    actions = tuple(_int(a, f"{where}: plotted_actions", 0) for a in plotted)
    if max(actions) >= N_ACTIONS:
        raise CaseFileError(f"{where}: plotted_actions: actions are 0..{N_ACTIONS - 1}, got {plotted!r}")
    description = t.get("description", "")
    if not isinstance(description, str):
        raise CaseFileError(f"{where}: description: expected a string, got {description!r}")
    novel = t.get("novel", [])
    if not isinstance(novel, list):
        raise CaseFileError(f"{where}: novel: expected a list of vehicle indices, got {novel!r}")
    novel_idx = tuple(_index(i, f"{where}: novel", len(vehicles)) for i in novel)
    return OODCase(name=name, scenario=Scenario(ego=ego, vehicles=tuple(vehicles), network=network), steps=steps,
                   lane_changes_off=tuple(keep),
                   picture_time=_int(t.get("picture_time", DEFAULT_PICTURE_TIME), f"{where}: picture_time", 0),
                   view=(lo, hi), plotted_actions=actions, description=description, novel=novel_idx,
                   events=_events(t.get("events", []), where, len(vehicles)))


def _events(rows: Any, where: str, n_vehicles: int) -> tuple[Event, ...]:
    if not isinstance(rows, list):
        raise CaseFileError(f"{where}: events: expected a list of tables, got {rows!r}")
    out = []
    for i, row in enumerate(rows):
        w = f"{where}: events[{i}]"
        e = _table(row, w, _EVENT_KEYS, ())
        if e["kind"] not in EVENT_KINDS:
            raise CaseFileError(f"{w}.kind: expected one of {EVENT_KINDS}, got {e['kind']!r}")
        value = _number(e["value"], f"{w}.value")
        if e["kind"] == "lane" and (value != int(value) or value < 0):
            raise CaseFileError(f"{w}.value: a lane is a whole number >= 0, got {e['value']!r}")
        if e["kind"] == "decel" and not value > 0:
            raise CaseFileError(f"{w}.value: a deceleration is > 0 m/s^2, got {e['value']!r}")
        if e["kind"] == "speed" and not value >= 0:
            raise CaseFileError(f"{w}.value: a speed is >= 0 m/s, got {e['value']!r}")
        out.append(Event(_int(e["t"], f"{w}.t", 0), _index(e["vehicle"], f"{w}.vehicle", n_vehicles),
                         e["kind"], value))
    return tuple(out)


def _index(value: Any, where: str, n: int) -> int:
    i = _int(value, where, 0)
    if i >= n:
        raise CaseFileError(f"{where}: vehicle index {i} out of range: the case has {n} vehicle(s)")
    return i


def _table(value: Any, where: str, required: tuple[str, ...], optional: tuple[str, ...]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise CaseFileError(f"{where}: expected a table {{ {', '.join(f'{k} = ...' for k in required)} }}, "
                            f"got {value!r}")
    unknown = sorted(set(value) - set(required) - set(optional))
    if unknown:
        raise CaseFileError(f"{where}: unknown field(s) {unknown}; expected {list(required + optional)}")
    missing = [k for k in required if k not in value]
    if missing:
        raise CaseFileError(f"{where}: missing field(s) {missing}")
    return value


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CaseFileError(f"{where}: expected a number, got {value!r}")
    return float(value)


def _int(value: Any, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CaseFileError(f"{where}: expected a whole number, got {value!r}")
    if value < minimum:
        raise CaseFileError(f"{where}: must be >= {minimum}, got {value!r}")
    return value
