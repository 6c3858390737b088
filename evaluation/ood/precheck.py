"""No instance starts in conflict, and the pre-check of the families: who collides where.

    python -m rpf.evaluation.ood.precheck [--instances 50] [--bench-seed 0] [--model-seeds 0 1]
                                          [--families cut_out dense ...] [--out FILE]

An instance, or its twin (families.twin), whose first step under the SUMO driver already has a
near collision (info["near_collision"] non-empty after the step of t = 0) or a collision starts
in conflict: whatever a policy does then says nothing about the novelty.  `clean_instances`
redraws such an instance (attempt j of instance i is seeded [seed, family index, i, j]) and
counts the redraws; `clean_seeds` does the same for in-distribution episodes by skipping seeds.

`main` (issue 36's pre-check) runs N clean instances of each family and their twins, and N clean
test episodes, with DQN greedy, RPF greedy on the ensemble mean (the shipped models,
results/models/{dqn,rpf}_seed<S>.pt) and the SUMO driver, and prints a table of collisions (or
leaving the road) out of N with Wilson 95% intervals and the redraw counts.  The SUMO driver does
not depend on the model seed: its rows say "-".
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rpf.actors.environment_loop import EpisodeResult, run_episode
from rpf.actors.policy_actor import PolicyActor, SumoDriverActor
from rpf.common.config import EnvConfig, load_config
from rpf.evaluation.ood.cases import OODCase, apply_events
from rpf.evaluation.ood.families import ALL_FAMILIES, instance, twin
from rpf.evaluation.ood.stats import wilson
from rpf.evaluation.ood.suite import keep_lanes
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.acting_checkpoint import read_acting_checkpoint

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "results" / "models"
MAX_ATTEMPTS = 200          # draws of one instance before giving up on it
IN_DIST = "in_distribution"


def run_case(env: HighwayEnv, case: OODCase, actor: Any, steps: int | None = None) -> EpisodeResult:
    """One case with one actor: its keep-lane vehicles set after placement, its events applied."""
    return run_episode(env, actor, scenario=case.scenario, max_steps=steps or case.steps,
                       after_reset=lambda: keep_lanes(env.sumo, case.lane_changes_off),
                       before_step=lambda t: apply_events(env.sumo, case, t))


def _clean(res: EpisodeResult) -> bool:
    return not (res.collision or res.off_road or res.steps[0].near)


def starts_clean(env: HighwayEnv, case: OODCase) -> bool:
    """Whether the first step of `case` under the SUMO driver (`env`: ego_driver='sumo') has no
    near collision and no collision."""
    return _clean(run_case(env, case, SumoDriverActor(), steps=1))


def clean_instances(family: str, n: int, seed: int, cfg: EnvConfig, env: HighwayEnv,
                    max_attempts: int = MAX_ATTEMPTS) -> tuple[list[tuple[OODCase, dict]], int]:
    """The first `n` instances of `family` from `seed` whose first step is clean, they and their
    twins (starts_clean), each redrawn until it is: ([(case, params with "attempt")], how many
    draws were rejected).  `env`: a HighwayEnv(cfg, ego_driver='sumo'), reused (libsumo runs one
    simulation per process)."""
    if env.ego_driver != "sumo":
        raise ValueError(f"clean_instances needs HighwayEnv(ego_driver='sumo'), got ego_driver={env.ego_driver!r}")
    out, redrawn = [], 0
    for i in range(n):
        for j in range(max_attempts):
            case, params = instance(family, i, seed, cfg, attempt=j)
            if starts_clean(env, case) and starts_clean(env, twin(case)):
                out.append((case, {**params, "attempt": j}))
                break
            redrawn += 1
        else:
            raise RuntimeError(f"{family} instance {i} of seed {seed}: every one of {max_attempts} draws starts "
                               f"in conflict")
    return out, redrawn


def clean_seeds(seeds: Iterable[int], n: int, env: HighwayEnv) -> tuple[list[int], int]:
    """The first `n` of `seeds` whose episode's first step is clean under the SUMO driver (`env`:
    ego_driver='sumo'), and how many were skipped; fewer than `n` where `seeds` runs out."""
    if env.ego_driver != "sumo":
        raise ValueError(f"clean_seeds needs HighwayEnv(ego_driver='sumo'), got ego_driver={env.ego_driver!r}")
    out, skipped = [], 0
    for s in seeds:
        if len(out) == n:
            break
        if _clean(run_episode(env, SumoDriverActor(), seed=int(s), max_steps=1)):
            out.append(int(s))
        else:
            skipped += 1
    return out, skipped


def _failed(res: EpisodeResult) -> bool:
    return bool(res.collision or res.off_road)


def _rate(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"{k}/{n} [{lo:.3f}, {hi:.3f}]"


def precheck(n: int, seed: int, model_seeds: list[int], families: list[str], models: Path,
             log: Any = None) -> list[str]:
    """The pre-check's table as lines (markdown)."""
    cfg = load_config()
    say = (lambda msg: print(msg, file=log, flush=True)) if log is not None else (lambda msg: None)
    items: dict[str, tuple[list, list, str]] = {}       # family -> (instances, twins, redraw note)
    fails: dict[tuple[str, str, str], tuple[int, int]] = {}   # (family, policy, model seed) -> (novel, twin)
    env = HighwayEnv(cfg.env, ego_driver="sumo")
    try:
        for f in families:
            cases, redrawn = clean_instances(f, n, seed, cfg.env, env)
            touched = sum(p["attempt"] > 0 for _, p in cases)
            items[f] = ([c for c, _ in cases], [twin(c) for c, _ in cases], f"{redrawn} ({touched} inst.)")
            say(f"{f}: {n} clean instances, {redrawn} draws redrawn")
        seeds, skipped = clean_seeds(TEST_SEEDS, n, env)
        items[IN_DIST] = (seeds, [], f"{skipped} seeds skipped")
        sumo = SumoDriverActor()
        for f, (novel, twins, _) in items.items():
            fails[(f, "sumo_driver", "-")] = _run_all(env, sumo, novel, twins, cfg.env.max_steps)
            say(f"{f} / sumo_driver: {fails[(f, 'sumo_driver', '-')]}")
    finally:
        env.close()
    env = HighwayEnv(cfg.env)
    try:
        for ms in model_seeds:
            for algo in ("dqn", "rpf"):
                ck = read_acting_checkpoint(models / f"{algo}_seed{ms}.pt")
                actor = PolicyActor(ck.net, "greedy", cfg.agent, legal_lanes=ck.legal_lanes)
                name = "dqn" if algo == "dqn" else "rpf_greedy"
                for f, (novel, twins, _) in items.items():
                    fails[(f, name, str(ms))] = _run_all(env, actor, novel, twins, cfg.env.max_steps)
                    say(f"{f} / {name} / seed {ms}: {fails[(f, name, str(ms))]}")
    finally:
        env.close()
    lines = [f"Pre-check (issue 36): {n} clean instances per family (bench seed {seed}) and their twins, "
             f"{n} clean test episodes; collisions or off-road / N [Wilson 95%]",
             "redrawn: draws rejected because the instance or its twin started in conflict (in how many "
             "instances); in distribution: test seeds skipped so",
             "", "| family | policy | model seed | novel | twin | redrawn |", "| --- | --- | --- | --- | --- | --- |"]
    for f, (novel, twins, note) in items.items():
        for (ff, p, ms), (k_novel, k_twin) in fails.items():
            if ff == f:
                twin_cell = _rate(k_twin, len(twins)) if twins else "-"
                lines.append(f"| {f} | {p} | {ms} | {_rate(k_novel, len(novel))} | {twin_cell} | {note} |")
    return lines


def _run_all(env: HighwayEnv, actor: Any, novel: list, twins: list, max_steps: int) -> tuple[int, int]:
    """Collisions (or off-road) over the instances (cases, or seeds run max_steps) and over the twins."""
    def one(item: Any) -> bool:
        if isinstance(item, int):
            return _failed(run_episode(env, actor, seed=item, max_steps=max_steps))
        return _failed(run_case(env, item, actor))
    return sum(map(one, novel)), sum(map(one, twins))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rpf.evaluation.ood.precheck", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Every instance and twin starts clean: evaluation/ood/precheck.clean_instances.")
    p.add_argument("--instances", type=int, default=50, help="instances per family, and test episodes (default 50)")
    p.add_argument("--bench-seed", type=int, default=0, help="the families' seed (default 0)")
    p.add_argument("--model-seeds", type=int, nargs="+", default=[0, 1],
                   help="seeds of the shipped models {dqn,rpf}_seed<S>.pt (default 0 1)")
    p.add_argument("--families", nargs="+", default=list(ALL_FAMILIES), choices=ALL_FAMILIES, metavar="FAMILY",
                   help=f"families to run (default all: {' '.join(ALL_FAMILIES)})")
    p.add_argument("--models", type=Path, default=MODELS, help=f"folder of the models (default {MODELS})")
    p.add_argument("--out", type=Path, default=None, help="also write the table to this file")
    a = p.parse_args(argv)
    if a.instances < 1:
        p.error(f"--instances must be >= 1, got {a.instances}")
    lines = precheck(a.instances, a.bench_seed, a.model_seeds, a.families, a.models, log=sys.stderr)
    text = "\n".join(lines) + "\n"
    print(text, end="")
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
