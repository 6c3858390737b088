"""rpf-eval --ood-bench: the OOD benchmark measured right (issue 36; SPEC §6 fixes what it decides).

    rpf-eval --ood-bench --checkpoint RPF --dqn-checkpoint DQN [--instances 200] [--bench-seed 0]
             [--out results/ood_bench/<pair>]

What it runs, per model pair (evaluation/ood/bench.py is the earlier benchmark, kept to replay the
committed results it made):
- instances: every family of evaluation/ood/families.ALL_FAMILIES, none starting in conflict
  (evaluation/ood/precheck.py redraws those; how many is reported), each with its twin control
  (the same instance, the novel element removed);
- negatives: fresh in-distribution episodes from seeds outside the training range and the test
  seeds (NEGATIVE_SEED_BASE), none starting in conflict;
- calibration: the test episodes (SPEC §4), never a negative: they fit the detectors
  (policy/detectors.fit_detectors) and set every candidate rule's theta to the departure budget
  (policy/budget.theta_at_budget);
- policies: DQN greedy, RPF greedy (its every step recorded: Q [K, A], the observation, the legal
  set, so that any detector can be rescored without a rerun), the SUMO driver, RPF safe as today
  (`rpf_safe`: the paper's rule on c_v at the model's c_v_safe) and each candidate rule
  (`rpf_safe:<rule>/<detector>/<fallback>`); the twins with DQN, RPF greedy and the SUMO driver.
Then evaluation/ood/bench_scores.py scores it: detectors on equal windows, bootstrap intervals,
TPR at 1% and 5% false-positive rate, warnings >= 2 s ahead, collisions with Wilson intervals,
exact McNemar against greedy RPF and DQN with Holm over the families.

Resumable: each (group, policy) is a file under OUT/work/ written when done.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rpf.actors.environment_loop import EpisodeResult, run_episode
from rpf.actors.policy_actor import PolicyActor, SumoDriverActor
from rpf.common.atomic import atomic_write
from rpf.common.config import RunConfig
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.ood import precheck
from rpf.evaluation.ood.cases import OODCase, apply_events
from rpf.evaluation.ood.closed_loop import Stopped, calibrate, departures
from rpf.evaluation.ood.families import ALL_FAMILIES, to_toml, twin
from rpf.evaluation.ood.suite import keep_lanes
from rpf.evaluation.outputs import json_ready
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.registered_rule import CALIBRATION_BENCH_SEED, FRESH_SEEDS, N_FRESH, TARGET
from rpf.policy.rules import SafeRule, rule_label
from rpf.policy.threshold import Threshold, resolve

log = logging.getLogger(__name__)
NEGATIVE_SEED_BASE = 3_000_000          # training seeds are < 1,000,000, test seeds 1,000,000 ..
BUDGET = 0.001                          # a candidate may depart from greedy on <= 0.1% of decisions
# The candidates, fixed in SPEC §6 before the runs: (kind, detector, hysteresis (leave, hold) or None,
# fallback); the first registration's six (bench seed 10) with `brake`, the second's (bench seed 11)
# add the `follow` fallback, the third's (bench seed 13) are the `sumo` fallback's (policy/fallbacks.py)
CANDIDATES: tuple[tuple[str, str, tuple[float, int] | None, str], ...] = (
    ("paper", "cv", None, "brake"), ("gate", "cv", None, "brake"), ("gate", "std_offset", None, "brake"),
    ("gate", "combined", None, "brake"), ("lcb", "std_d", None, "brake"), ("gate", "combined", (0.5, 3), "brake"),
    ("gate", "cv", None, "follow"), ("gate", "std_offset", None, "follow"), ("paper", "cv", None, "follow"),
    ("paper", "cv", None, "sumo"), ("gate", "cv", None, "sumo"), ("gate", "std_offset", None, "sumo"),
    ("gate", "combined", None, "sumo"), ("gate", "cv", (0.5, 3), "sumo"), ("gate", "combined", (0.5, 3), "sumo"))
# each registration's run evaluates its own candidates, so that its committed results regenerate;
# the fourth (bench seed 14) takes the third's gates with theta set in closed loop (closed_loop.py);
# the fifth (bench seed 15) runs the same candidates on fresh instances over four seeds' pairs
REGISTERED = {10: CANDIDATES[:6], 11: CANDIDATES[:9], 13: CANDIDATES[9:], 14: CANDIDATES[10:], 15: CANDIDATES[10:]}
# seeds whose thetas are set in closed loop: (fresh calibration episodes beside the test episodes,
# the departure target).  Both registrations calibrate on the same fresh episodes
# (registered_rule.FRESH_SEEDS), so a rule's theta is the one
# policy/registered_rule.py ships whichever bench seed's instances it is then judged on
CLOSED_LOOP = {CALIBRATION_BENCH_SEED: (N_FRESH, TARGET), 15: (N_FRESH, TARGET)}
TWIN_POLICIES = ("dqn", "rpf_greedy", "sumo_driver")
RECORDED = "rpf_greedy"


@dataclass(frozen=True)
class Item:
    """One episode to run: a generated case (its twin too) or an in-distribution seed."""
    name: str
    case: OODCase | None = None
    seed: int | None = None


def candidate_rule(kind: str, detector: str, hysteresis: tuple[float, int] | None, fallback: str = "brake",
                   theta: float = 1.0) -> SafeRule:
    leave, hold = hysteresis if hysteresis else (None, 0)
    return SafeRule(kind, theta, detector, leave, hold, fallback)


def candidates_for(bench_seed: int) -> tuple[tuple[str, str, tuple[float, int] | None, str], ...]:
    """The candidates a run at `bench_seed` evaluates: a registration's own at its seed (REGISTERED),
    every registered one elsewhere."""
    return REGISTERED.get(bench_seed, CANDIDATES)


def policy_name(rule: SafeRule) -> str:
    return f"rpf_safe:{rule_label(rule)}"


def novel_ids(case: OODCase) -> list[str]:
    """SUMO ids of the case's novel vehicles and of those its events act on."""
    return sorted({f"v{i:02d}" for i in case.novel} | {f"v{e.vehicle:02d}" for e in case.events})


def step_row(res: EpisodeResult, seen: list[bool]) -> dict[str, Any]:
    """What the scores need of one run: outcome, per decision whether a conflict followed, whether
    the novel element was observed, whether the action departed from greedy."""
    steps = res.steps
    conflict = [bool(s.near) for s in steps]
    if (res.collision or res.off_road) and steps:
        conflict[-1] = True
    return {"collision": bool(res.collision), "off_road": bool(res.off_road), "return": res.ret,
            "steps": res.length, "near_steps": res.near_collisions, "fallbacks": res.fallbacks,
            "departures": departures(steps),
            "conflict": conflict, "seen": seen[:len(steps)], "cv_chosen": [s.cv_chosen for s in steps]}


def episode_arrays(res: EpisodeResult) -> dict[str, np.ndarray]:
    """One recorded episode's steps as arrays: every member's Q, the observation, the legal set, the action."""
    s = res.steps
    # a greedy actor's candidates are the legal actions (policy/rules.choose_action)
    return {"q": np.stack([x.q_all for x in s]).astype(np.float32), "obs": np.stack([x.obs for x in s]),
            "legal": np.array([x.candidates for x in s], dtype=bool),
            "action": np.array([x.action for x in s], np.int8)}


class Benchmark:
    """The models, items and policies of one benchmark run (the module docstring)."""

    def __init__(self, cfg: RunConfig, rpf_path: Path, dqn_path: Path, n: int, seed: int,
                 c_v_safe: float | None = None, n_calibration: int = len(TEST_SEEDS)):
        if not 1 <= n_calibration <= len(TEST_SEEDS):
            raise ValueError(f"n_calibration must be in 1..{len(TEST_SEEDS)}, got {n_calibration}")
        self.cfg, self.n, self.seed, self.n_calibration = cfg, n, seed, n_calibration
        self.rpf, self.dqn = read_acting_checkpoint(rpf_path), read_acting_checkpoint(dqn_path)
        if self.rpf.k < 2 or self.dqn.k != 1:
            raise ValueError(f"--checkpoint must be an RPF ensemble (K={self.rpf.k}) and --dqn-checkpoint a "
                             f"single network (K={self.dqn.k})")
        self.threshold: Threshold = resolve(cfg.agent, c_v_safe, self.rpf.calibration)

    # ---------------------------------------------------------------- items
    def items(self, env: HighwayEnv, out: Path) -> dict[str, list[Item]]:
        """{group: items}: each family, its twins (<family>_twin), `negatives` and `calibration`;
        made once and kept in OUT/items.json (and OUT/instances/<family>.toml to replay)."""
        path = out / "items.json"
        if path.exists():
            return self._load_items(path)
        groups: dict[str, list[Item]] = {}
        redrawn: dict[str, int] = {}
        for f in ALL_FAMILIES:
            clean, redrawn[f] = precheck.clean_instances(f, self.n, self.seed, self.cfg.env, env)
            cases = [c for c, _ in clean]
            groups[f] = [Item(c.name, case=c) for c in cases]
            groups[f"{f}_twin"] = [Item(t.name, case=t) for t in map(twin, cases)]
            (out / "instances").mkdir(parents=True, exist_ok=True)
            (out / "instances" / f"{f}.toml").write_text(to_toml(cases + [twin(c) for c in cases]))
        base = NEGATIVE_SEED_BASE + 100_000 * self.seed
        seeds, redrawn["negatives"] = precheck.clean_seeds(range(base, base + 100_000), self.n, env)
        groups["negatives"] = [Item(f"seed_{s}", seed=s) for s in seeds]
        groups["calibration"] = [Item(f"seed_{s}", seed=s) for s in TEST_SEEDS[:self.n_calibration]]
        if self.seed in CLOSED_LOOP:
            seeds, redrawn["calibration_extra"] = precheck.clean_seeds(FRESH_SEEDS, CLOSED_LOOP[self.seed][0], env)
            groups["calibration_extra"] = [Item(f"seed_{s}", seed=s) for s in seeds]
        with atomic_write(path, "w") as fh:
            fh.write(json.dumps({"redrawn": redrawn, "groups": {g: [i.name for i in its] for g, its in groups.items()},
                                 "seeds": {g: [i.seed for i in its] for g, its in groups.items()
                                           if its and its[0].seed is not None}}))
        return groups

    def _load_items(self, path: Path) -> dict[str, list[Item]]:
        from rpf.evaluation.ood.cases import load_cases

        data = json.loads(path.read_text())
        out: dict[str, list[Item]] = {}
        for g, names in data["groups"].items():
            if g in data["seeds"]:
                out[g] = [Item(n, seed=s) for n, s in zip(names, data["seeds"][g])]
            else:
                cases = load_cases(path.parent / "instances" / f"{g.removesuffix('_twin')}.toml")
                out[g] = [Item(n, case=cases[n]) for n in names]
        return out

    # ---------------------------------------------------------------- policies
    def base_policies(self) -> dict[str, Any]:
        a, rpf = self.cfg.agent, self.rpf
        return {"dqn": PolicyActor(self.dqn.net, "greedy", a, legal_lanes=self.dqn.legal_lanes),
                "rpf_greedy": PolicyActor(rpf.net, "greedy", a, c_v_safe=self.threshold, legal_lanes=rpf.legal_lanes),
                "sumo_driver": SumoDriverActor(),
                "rpf_safe": PolicyActor(rpf.net, "safe", a, c_v_safe=self.threshold, legal_lanes=rpf.legal_lanes)}

    def candidate_policies(self, rules: list[SafeRule], fitted) -> dict[str, Any]:
        a, rpf = self.cfg.agent, self.rpf
        return {policy_name(r): PolicyActor(rpf.net, "safe", a, c_v_safe=self.threshold, legal_lanes=rpf.legal_lanes,
                                            safe_rule=r, detectors=fitted, env_cfg=self.cfg.env) for r in rules}

    # ---------------------------------------------------------------- running
    def rollouts(self, env: HighwayEnv, actor: Any, items: list[Item], record: bool, stop: ShutdownFlag,
                 bar=None) -> tuple[list[dict[str, Any]], dict[str, np.ndarray] | None] | None:
        """Every item with `actor`: the rows and, with `record`, the steps' arrays concatenated
        (with `episode` and `t` columns).  None when stopped."""
        rows, arrays = [], []
        for item in items:
            if stop.requested:
                return None
            seen: list[bool] = []
            ids = novel_ids(item.case) if item.case is not None and not item.name.endswith("_twin") else []

            def before(t: int, case=item.case, ids=ids, seen=seen) -> None:
                if case is not None:
                    apply_events(env.sumo, case, t)
                seen.append(_visible(env, ids, case, t))

            if item.case is None:
                res = run_episode(env, actor, seed=item.seed, max_steps=self.cfg.env.max_steps, record_q=True,
                                  before_step=before)
            else:
                res = run_episode(env, actor, scenario=item.case.scenario, max_steps=item.case.steps, record_q=True,
                                  after_reset=lambda c=item.case: keep_lanes(env.sumo, c.lane_changes_off),
                                  before_step=before)
            rows.append({"item": item.name, **step_row(res, seen)})
            if record and res.steps:
                a = episode_arrays(res)
                a["episode"] = np.full(len(res.steps), len(rows) - 1, np.int32)
                a["t"] = np.arange(len(res.steps), dtype=np.int32)
                arrays.append(a)
            if bar is not None:
                bar.update(1)
        joined = None if not record else {k: np.concatenate([a[k] for a in arrays]) for k in arrays[0]} if arrays \
            else {}
        return rows, joined


def _visible(env: HighwayEnv, ids: list[str], case: OODCase | None, t: int) -> bool:
    """Whether the novel element is in the ego's observation at decision t: a novel vehicle within
    sensor range, or an event that has taken effect (its step is over)."""
    if case is not None and any(e.t < t for e in case.events):
        return True
    if not ids:
        return False
    veh = env.sumo.vehicle
    present = set(veh.getIDList())
    x0 = veh.getPosition("ego")[0]
    return any(abs(veh.getPosition(i)[0] - x0) <= env.cfg.sensor_range for i in ids if i in present)


def work_stem(group: str, policy: str) -> str:
    """A work file's name: group and policy, with '/' and '.' spelled out (a file name holds neither)."""
    return f"{group}__{policy}".replace("/", "~").replace(".", "_")


def save_work(work: Path, group: str, policy: str, rows: list[dict[str, Any]],
              arrays: dict[str, np.ndarray] | None) -> None:
    stem = work_stem(group, policy)
    if arrays:
        np.savez_compressed(work / f"{stem}.npz", **arrays)
    with atomic_write(work / f"{stem}.json", "w", durable=False) as fh:       # last: it marks the pair done
        fh.write(json.dumps(json_ready({"group": group, "policy": policy, "rows": rows})))


def load_work(path: Path) -> tuple[str, str, list[dict[str, Any]], dict[str, np.ndarray] | None]:
    """(group, policy, rows, arrays) of the work file `path` (its .json; the .npz beside it)."""
    data = json.loads(path.read_text())
    for r in data["rows"]:
        r["cv_chosen"] = [math.nan if v is None else v for v in r["cv_chosen"]]
    npz = path.with_name(path.stem + ".npz")
    return data["group"], data["policy"], data["rows"], (dict(np.load(npz)) if npz.exists() else None)


def run(bench: Benchmark, out: Path, stop: ShutdownFlag, progress: bool = True) -> dict[str, Any] | None:
    """The whole benchmark into OUT (resumable: what OUT/work holds is not run again); then the
    scores (evaluation/ood/bench_scores.py).  None when stopped."""
    from rpf.evaluation.ood import bench_scores
    from rpf.policy.detectors import fit_detectors, read_detectors, write_detectors

    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)
    env = HighwayEnv(bench.cfg.env, ego_driver="sumo")
    try:
        groups = bench.items(env, out)
    finally:
        env.close()
    candidates = candidates_for(bench.seed)
    per_group = {g: len(TWIN_POLICIES) if g.endswith("_twin") else 4 + len(candidates) for g in groups}
    total = sum(len(groups[g]) * k for g, k in per_group.items() if not g.startswith("calibration"))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=total, unit="episode", desc="ood-bench")

    def do(env: HighwayEnv, group: str, name: str, actor: Any, record: bool) -> bool:
        if (work / f"{work_stem(group, name)}.json").exists():
            if bar is not None and not group.startswith("calibration"):
                bar.update(len(groups[group]))
            return True
        got = bench.rollouts(env, actor, groups[group], record, stop, None if group.startswith("calibration") else bar)
        if got is None:
            return False
        save_work(work, group, name, *got)
        return True

    calibration = work / f"{work_stem('calibration', RECORDED)}.json"
    env = None
    try:
        for driver in ("agent", "sumo"):
            env = HighwayEnv(bench.cfg.env, ego_driver=driver)
            policies = {n: a for n, a in bench.base_policies().items() if getattr(a, "ego_driver", "agent") == driver}
            if driver == "agent":
                calibrating = [g for g in ("calibration", "calibration_extra") if g in groups]
                if not all(do(env, g, RECORDED, policies[RECORDED], True) for g in calibrating):
                    return None
                fitted = read_detectors(bench.rpf.path)
                if fitted is None:
                    *_, arrays = load_work(calibration)
                    fitted = fit_detectors(arrays["q"], arrays["obs"], arrays["legal"])
                    write_detectors(bench.rpf.path, fitted)
                rules = bench_scores.budget_rules(calibration, fitted, bench.rpf.legal_lanes, candidates, BUDGET,
                                                  bench.cfg.env)
                if bench.seed in CLOSED_LOOP:
                    rules = closed_loop_rules(bench, env, out, groups, rules, fitted, stop)
                    if rules is None:
                        return None
                (out / "rules.json").write_text(json.dumps([dataclasses.asdict(r) for r in rules], indent=1) + "\n")
                policies.update(bench.candidate_policies(rules, fitted))
            for group in groups:
                if group.startswith("calibration"):
                    continue
                for name, actor in policies.items():
                    if group.endswith("_twin") and name not in TWIN_POLICIES:
                        continue
                    if not do(env, group, name, actor, record=name == RECORDED):
                        return None
            env.close()
            env = None
    finally:
        if env is not None:
            env.close()
        if bar is not None:
            bar.close()
    return bench_scores.summarise(bench, out, groups)


def closed_loop_rules(bench: Benchmark, env: HighwayEnv, out: Path, groups: dict[str, list[Item]],
                      open_loop: list[SafeRule], fitted, stop: ShutdownFlag) -> list[SafeRule] | None:
    """Each candidate's theta set in closed loop (evaluation/ood/closed_loop.py) on the calibration
    episodes (the test episodes and the fresh ones, greedy's records of both) to CLOSED_LOOP's
    target; OUT/calibration.json keeps the open-loop theta beside it.  None when stopped."""
    work = out / "work"
    records = [load_work(work / f"{work_stem(g, RECORDED)}.json") for g in ("calibration", "calibration_extra")]
    items = groups["calibration"] + groups["calibration_extra"]
    lengths = np.array([r["steps"] for _, _, rows, _ in records for r in rows])
    offset = len(records[0][2])
    arrays = {k: np.concatenate([records[0][3][k], records[1][3][k] + (offset if k == "episode" else 0)])
              for k in ("q", "obs", "legal", "episode")}
    target = CLOSED_LOOP[bench.seed][1]

    def run_rule(rule: SafeRule, episodes) -> tuple[int, int]:
        actor = bench.candidate_policies([rule], fitted)[policy_name(rule)]
        got = bench.rollouts(env, actor, [items[e] for e in episodes], False, stop)
        if got is None:
            raise Stopped
        return sum(r["departures"] for r in got[0]), sum(r["steps"] for r in got[0])

    rules, notes = [], []
    for rule in open_loop:
        try:
            set_rule, found = calibrate(rule, arrays, lengths, fitted, bench.rpf.legal_lanes, run_rule, target)
        except Stopped:
            return None
        rules.append(set_rule)
        notes.append({"policy": policy_name(rule), "open_loop_theta": rule.theta, **found})
        log.info("%s: theta %.4g in closed loop (open loop %.4g), departures %.4f%% of the calibration decisions, "
                 "%d trials", policy_name(rule), found["theta"], rule.theta, 100 * found["closed_loop_share"],
                 found["trials"])
    (out / "calibration.json").write_text(json.dumps(notes, indent=1) + "\n")
    return rules


def non_inferiority(bench: Benchmark, out: Path, rule: SafeRule, n: int, stop: ShutdownFlag,
                    progress: bool = True) -> dict[str, Any] | None:
    """The winner against RPF greedy on `n` fresh in-distribution episodes (seeds NEGATIVE_SEED_BASE
    + 100,000 x bench seed + 50,000 on, none starting in conflict): collisions, the share of
    decisions departing from greedy, mean return and its ratio to greedy's; OUT/non_inferiority.json."""
    from rpf.policy.detectors import read_detectors

    fitted = read_detectors(bench.rpf.path)
    env = HighwayEnv(bench.cfg.env, ego_driver="sumo")
    try:
        base = NEGATIVE_SEED_BASE + 100_000 * bench.seed + 50_000
        seeds, skipped = precheck.clean_seeds(range(base, base + 50_000), n, env)
    finally:
        env.close()
    items = [Item(f"seed_{s}", seed=s) for s in seeds]
    name = policy_name(rule)
    actors = {"rpf_greedy": bench.base_policies()["rpf_greedy"], name: bench.candidate_policies([rule], fitted)[name]}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=2 * len(items), unit="episode", desc="non-inferiority")
    env = HighwayEnv(bench.cfg.env)
    try:
        res = {}
        for p, actor in actors.items():
            got = bench.rollouts(env, actor, items, False, stop, bar)
            if got is None:
                return None
            res[p] = got[0]
    finally:
        env.close()
        if bar is not None:
            bar.close()
    g, w = res["rpf_greedy"], res[name]
    ret_g, ret_w = float(np.mean([r["return"] for r in g])), float(np.mean([r["return"] for r in w]))
    summary = {"policy": name, "rule": dataclasses.asdict(rule), "episodes": len(items), "skipped_in_conflict": skipped,
               "collisions": sum(r["collision"] or r["off_road"] for r in w),
               "greedy_collisions": sum(r["collision"] or r["off_road"] for r in g),
               "departure_share": sum(r["departures"] for r in w) / max(1, sum(r["steps"] for r in w)),
               "mean_return": ret_w, "greedy_mean_return": ret_g, "return_ratio": ret_w / ret_g if ret_g else math.nan}
    with atomic_write(out / "non_inferiority.json", "w") as fh:
        fh.write(json.dumps(json_ready(summary), indent=1) + "\n")
    return summary
