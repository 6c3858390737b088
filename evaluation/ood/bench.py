"""rpf-eval --ood-bench: the out-of-distribution benchmark over generated situations.

    rpf-eval --ood-bench --checkpoint RPF --dqn-checkpoint DQN [--instances 200] [--bench-seed 0]
             [--out results/ood_bench]

Every instance of each family (evaluation/ood/families.py: standstill, speeding, oncoming; and
in distribution, the first min(100, instances) test episodes and `instances` fresh
training-distribution episodes) is run with every policy: DQN greedy, RPF greedy on the ensemble
mean, RPF safe at the model's calibrated c_v_safe and at the sweep's thresholds (SWEEP x that
value), and the SUMO driver.  Per family and policy (evaluation/ood/stats.py): the collision (or
off-road) rate and near-collision rate with Wilson 95% intervals, mean return, fallback share; for
RPF also the AUROC of c_v between the family and in distribution, and the warning time before the
first conflict.  The sweep gives one curve per family: collision rate against the in-distribution
fallback share it costs.

Resumable: each (family, policy) is a file under OUT/work/, written when done, so a run stopped
(Ctrl-C) and started again runs only what is missing.  Writes OUT/instances/<family>.toml (every
instance as a case: `rpf-eval --ood --cases-file OUT/instances/standstill.toml --cases
standstill_017` replays one), OUT/<family>.csv (a row per instance and policy), OUT/summary.json
(the rows) and the ROC and sweep figures (evaluation/ood/bench_figures.py).
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np

from rpf.actors.environment_loop import EpisodeResult, run_episode
from rpf.actors.policy_actor import PolicyActor, SumoDriverActor
from rpf.common.atomic import atomic_write
from rpf.common.config import RunConfig
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.ood import stats as st
from rpf.evaluation.ood.families import FAMILIES, instances, to_toml
from rpf.evaluation.ood.suite import keep_lanes
from rpf.evaluation.outputs import json_ready, write_csv, write_json
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS, TRAINING_SEED_LIMIT
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.threshold import Threshold, resolve

log = logging.getLogger(__name__)
IN_DIST = "in_distribution"
SWEEP = (0.5, 0.7, 1.4, 2.0, 3.0)          # x the calibrated c_v_safe (1.0 is the policy rpf_safe itself)


def record(res: EpisodeResult, c_v_safe: float | None, step_length: float) -> dict[str, Any]:
    """What the statistics need of one run: outcome, counts, c_v per decision, first conflict."""
    conflict = next((s.t for s in res.steps if s.near), None)
    if (res.collision or res.off_road) and conflict is None:
        conflict = res.length - 1
    cv_chosen = [s.cv_chosen for s in res.steps]
    out = {"collision": bool(res.collision), "off_road": bool(res.off_road), "return": res.ret,
           "steps": res.length, "near_steps": res.near_collisions, "fallbacks": res.fallbacks,
           "switches": res.switches,
           "first_conflict": conflict, "cv_chosen": cv_chosen,
           # over the actions the model may take (an actor on legal actions recorded the others as NaN)
           "cv_max": [float(np.nanmax(s.cv)) if s.cv is not None and np.isfinite(s.cv).any() else math.nan
                      for s in res.steps]}
    out["warning_s"] = None if c_v_safe is None else st.warning_s(cv_chosen, conflict, c_v_safe, step_length)
    return out


def _load(path: Path) -> list[dict[str, Any]]:
    """A work file back (JSON wrote NaN as null)."""
    rows = json.loads(path.read_text())
    for r in rows:
        for key in ("cv_chosen", "cv_max"):
            r[key] = [math.nan if v is None else v for v in r[key]]
    return rows


class Bench:
    """The models, the instances and the policies of one benchmark run."""

    def __init__(self, cfg: RunConfig, rpf_path: Path, dqn_path: Path | None, n: int, seed: int,
                 c_v_safe: float | None = None):
        self.cfg, self.n, self.seed = cfg, n, seed
        self.rpf, self.dqn = read_acting_checkpoint(rpf_path), read_acting_checkpoint(dqn_path) if dqn_path else None
        if self.rpf.k < 2:
            raise ValueError(f"--checkpoint {rpf_path} holds a K={self.rpf.k} network; the benchmark needs the "
                             f"RPF ensemble there (a DQN checkpoint goes to --dqn-checkpoint)")
        self.threshold: Threshold = resolve(cfg.agent, c_v_safe, self.rpf.calibration)
        self.cases = {f: instances(f, n, seed, cfg.env) for f in FAMILIES}
        rng = np.random.default_rng([seed, 99])
        fresh = [int(s) for s in rng.integers(TRAINING_SEED_LIMIT, size=n)]
        self.items: dict[str, list] = {f: [c for c, _ in self.cases[f]] for f in FAMILIES}
        self.items[IN_DIST] = list(TEST_SEEDS[:min(n, len(TEST_SEEDS))]) + fresh

    def policies(self) -> dict[str, tuple[Any, float | None]]:
        """name -> (actor, the c_v_safe its warnings are measured at)."""
        a, t = self.cfg.agent, self.threshold.value
        out: dict[str, tuple[Any, float | None]] = {}
        if self.dqn is not None:
            out["dqn"] = (PolicyActor(self.dqn.net, "greedy", a, legal_lanes=self.dqn.legal_lanes), None)
        out["rpf_greedy"] = (PolicyActor(self.rpf.net, "greedy", a, c_v_safe=self.threshold,
                                         legal_lanes=self.rpf.legal_lanes), t)
        out["rpf_safe"] = (PolicyActor(self.rpf.net, "safe", a, c_v_safe=self.threshold,
                                       legal_lanes=self.rpf.legal_lanes), t)
        for f in SWEEP:
            th = Threshold(float(f"{t * f:.3g}"), "override", f"{f:g} x the calibrated {t:g} (the sweep)")
            out[f"rpf_safe@{th.value:g}"] = (PolicyActor(self.rpf.net, "safe", a, c_v_safe=th,
                                                         legal_lanes=self.rpf.legal_lanes), th.value)
        out["sumo_driver"] = (SumoDriverActor(), None)
        return out

    def run(self, out: Path, stop: ShutdownFlag, progress: bool = True) -> list[dict[str, Any]] | None:
        """Every (family, policy) not in OUT/work yet; then the summary.  None when interrupted."""
        work = out / "work"
        work.mkdir(parents=True, exist_ok=True)
        for f in FAMILIES:
            (out / "instances").mkdir(exist_ok=True)
            (out / "instances" / f"{f}.toml").write_text(to_toml(self.items[f]))
        policies = self.policies()
        todo = [(f, p) for p in policies for f in self.items if not (work / f"{f}__{p}.json").exists()]
        total = sum(len(self.items[f]) for f, _ in todo)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=total, unit="episode", desc="ood-bench")
        env, env_driver = None, None
        try:
            for f, p in todo:
                actor, c_v_safe = policies[p]
                driver = getattr(actor, "ego_driver", "agent")
                if env is None or driver != env_driver:            # libsumo: one env at a time
                    if env is not None:
                        env.close()
                    env, env_driver = HighwayEnv(self.cfg.env, ego_driver=driver), driver
                results = []
                for item in self.items[f]:
                    if stop.requested:
                        return None
                    res = (run_episode(env, actor, seed=item, max_steps=self.cfg.env.max_steps, record_q=True)
                           if isinstance(item, int) else
                           run_episode(env, actor, scenario=item.scenario, max_steps=item.steps, record_q=True,
                                       after_reset=lambda e=env, it=item: keep_lanes(e.sumo, it.lane_changes_off)))
                    results.append(record(res, c_v_safe, self.cfg.env.step_length))
                    if bar is not None:
                        bar.update(1)
                with atomic_write(work / f"{f}__{p}.json", "w", durable=False) as fh:
                    fh.write(json.dumps(json_ready(results)))
        finally:
            if env is not None:
                env.close()
            if bar is not None:
                bar.close()
        return self.summarise(out, policies)

    def summarise(self, out: Path, policies: dict) -> list[dict[str, Any]]:
        work = out / "work"
        res = {(f, p): _load(work / f"{f}__{p}.json") for f in self.items for p in policies}
        rows = []
        for f in self.items:
            for p, (_, c_v_safe) in policies.items():
                row = st.policy_row(f, p, res[(f, p)], c_v_safe)
                if p.startswith("rpf") and f != IN_DIST:
                    row.update(st.detector_fields(res[(f, p)], res[(IN_DIST, p)]))
                rows.append(row)
            write_csv(out / f"{f}.csv", self._instance_rows(f, policies, res))
        meta = {"rpf": str(self.rpf.path), "dqn": str(self.dqn.path) if self.dqn else None,
                "instances": self.n, "seed": self.seed, **self.threshold.as_dict(), "sweep": list(SWEEP)}
        write_json(out / "summary.json", {"meta": meta, "rows": rows})
        (out / "table.md").write_text("\n".join(st.table_lines(rows)) + "\n")
        from rpf.evaluation.ood.bench_figures import bench_figures

        bench_figures(out, res, rows, list(self.items), self.threshold.value)
        return rows

    def _instance_rows(self, f: str, policies: dict, res: dict) -> list[dict[str, Any]]:
        params = {c.name: p for c, p in self.cases.get(f, [])}
        rows = []
        for p in policies:
            for item, r in zip(self.items[f], res[(f, p)]):
                name = item if isinstance(item, int) else item.name
                cv = st.before(r["cv_chosen"], r["first_conflict"])
                rows.append({"instance": name, "policy": p, "collision": int(r["collision"]),
                             "off_road": int(r["off_road"]), "near_steps": r["near_steps"], "return": r["return"],
                             "steps": r["steps"], "fallbacks": r["fallbacks"], "switches": r.get("switches"),
                             "first_conflict": r["first_conflict"],
                             "cv_chosen_max_before_conflict": max(cv, default=math.nan), "warning_s": r["warning_s"],
                             **params.get(name, {})})
        return rows
