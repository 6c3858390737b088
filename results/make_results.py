"""Regenerate results/ from finished training runs: shipped models, curves, OOD runs, figures.

    .venv/bin/python results/make_results.py --rpf runs/rpf_s0 [--rpf runs/rpf_s1 ...] --dqn runs/dqn_s0 [...]
        [--out DIR] [--episodes N] [--no-gif]     (rpf-reproduce runs it after the grid: deploy/reproduce.py)

Per run: its newest checkpoint becomes results/models/<algo>_seed<seed>.pt, its
eval/history.csv is copied to results/runs/<algo>_seed<seed>/history.csv, and its
episodes.csv is summarised per 10,000 transitions (training_curve.csv).  Then, with the first
RPF and DQN runs: the safe policy on the 100 test episodes over a range of thresholds
(threshold_sweep.csv), the OOD suite with DQN, RPF greedy and RPF safe at the chosen c_v_safe
(results/ood/), the figures (results/figures/), and the fingerprint the reproduction test
checks (results/expected.json, evaluation/fingerprint.py).  Prints the tables RESULTS.md quotes and
writes them to OUT/tables.md (generated: with two or more seeds per algorithm, the seed spread of
results/seed_spread.py too; then results/headline.py's table and its three expectations).  --out
writes all of it elsewhere (the tests do), --episodes calibrates and sweeps on the first N test
episodes only.

Last, for every seed with both an RPF and a DQN run, the uncertainty benchmark the way SPEC §6
registered it (docs/evaluation.md): the RPF model's threshold for the registered safe rule, set in
closed loop (`rpf-eval --calibrate-rule`, stored beside the model), then the OOD benchmark on the
pair, --bench-instances per family (default 200) at --bench-seed (default 14: the instances and
candidate rules of the run that decided the rule, so a new seed's table lines up with seeds 0 and
1's ood_bench/seed<N>_b14/), into OUT/ood_bench/seed<N>_b<bench seed>/ (resumable: run again, it
goes on).  --bench-instances 0 skips both (the quick grids of the tests do).

Every shipped RPF model is calibrated the paper's way (policy/threshold.py: twice the mean c_v of
the chosen action on the test episodes, the paper: settled near 0.01 -> 0.02) and carries its
threshold beside it (models/<name>.c_v_safe.json); the OOD suite and the fingerprint use the first
RPF model's, unless --c-v-safe gives one.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from rpf.common.config import load_config
from rpf.common.run_dir import RunDir
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.evaluator import CheckpointEvaluator
from rpf.evaluation.figures import collect_histories, make_figures
from rpf.evaluation.fingerprint import fingerprint
from rpf.evaluation.ood.suite import run_ood_suite
from rpf.evaluation.outputs import json_ready, one_per_point, read_history, write_csv
from rpf.learner.episode_log import training_curve
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.registered_rule import CALIBRATION_BENCH_SEED
from rpf.policy.threshold import Calibration

RESULTS = Path(__file__).resolve().parent
_tables: list[str] = []


def emit(line: str = "") -> None:
    """A line of the tables: printed, and kept for OUT/tables.md."""
    print(line)
    _tables.append(line)
THRESHOLDS = (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0)


def ship_run(run: Path, out: Path) -> tuple[str, Path]:
    """Copy a run's newest checkpoint and curves into `out`; returns (name, shipped checkpoint)."""
    layout = RunDir(run)
    ckpt = layout.latest_checkpoint()
    if ckpt is None:
        raise SystemExit(f"{run}: no checkpoint")
    ck = read_acting_checkpoint(ckpt)
    name = f"{ck.algo}_seed{ck.seed}"
    models = out / "models"
    models.mkdir(parents=True, exist_ok=True)
    shipped = models / f"{name}.pt"
    shutil.copyfile(ckpt, shipped)
    runs = out / "runs" / name
    runs.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(layout.eval_history, runs / "history.csv")
    shutil.copyfile(layout.config, runs / "config.toml")
    write_csv(runs / "training_curve.csv", training_curve(layout.episodes_csv, 10_000))
    print(f"{name}: {ckpt} ({ck.transitions:,} transitions) -> {shipped}")
    return name, shipped


def history_table(name: str, run: Path) -> None:
    emit(f"\n{name}: evaluation on the test episodes (greedy)")
    emit("| transitions | collision-free | normalised return | c_v mean | c_v p99 |")
    emit("| --- | --- | --- | --- | --- |")
    rows = [r for (_, policy), r in one_per_point(read_history(RunDir(run).eval_history)).items() if policy == "greedy"]
    for r in rows:
        emit(f"| {int(r['nominal_transitions'] or r['transitions']):,} | {float(r['collision_free_share']):.2f} | "
              f"{float(r['normalised_return']):.3f} | {float(r['cv_mean']):.4f} | {float(r['cv_p99']):.4f} |")


def calibrate(models: list[Path], cfg, out: Path, episodes: int | None) -> dict[Path, Calibration]:
    """Each shipped RPF model's c_v_safe, the paper's way, stored beside it (policy/threshold.py)."""
    ev = CheckpointEvaluator(cfg, out / "cache", episodes)
    try:
        return {m: ev.calibrate(m) for m in models}
    finally:
        ev.close()


def threshold_sweep(rpf: Path, cfg, out: Path, episodes: int | None) -> list[dict]:
    """The greedy policy at the final checkpoint, then the safe policy at each threshold."""
    ev = CheckpointEvaluator(cfg, out / "cache", episodes)
    try:
        rows = [{"policy": "greedy", "c_v_safe": "", **_brief(ev.evaluate(rpf, "greedy"))}]
        for t in THRESHOLDS:
            rows.append({"policy": "safe", "c_v_safe": t, **_brief(ev.evaluate(rpf, "safe", t))})
    finally:
        ev.close()
    return rows


def _brief(s: dict) -> dict:
    keys = ("collision_free_share", "normalised_return", "fallback_share", "cv_mean", "cv_p1", "cv_p99")
    return {k: s[k] for k in keys}


def seed_spread_lines(rpf: list[str], dqn: list[str]) -> None:
    """Claim 2 in numbers (results/seed_spread.py) where an algorithm has two or more seeds."""
    from seed_spread import spread, summary_lines

    for algo, runs in (("rpf", rpf), ("dqn", dqn)):
        if len(runs) > 1:
            groups = collect_histories([Path(r) for r in runs])
            for line in summary_lines(algo, spread(groups.get(algo, []), 0), 0):
                emit(line)


def headline_lines(runs: list[str]) -> None:
    """Issue 25's headline per algorithm and seed, and its three expectations (results/headline.py)."""
    from headline import headline

    emit()
    try:
        for line in headline([Path(r) for r in runs]):
            emit(line)
    except SystemExit as e:                 # a run without a greedy evaluation: say so, make the rest
        emit(f"headline: {e}")


def seed_pairs(shipped: dict[str, Path]) -> list[tuple[int, Path, Path]]:
    """(seed, RPF model, DQN model) for every seed shipped with both algorithms, by seed."""
    by_seed: dict[int, dict[str, Path]] = {}
    for name, path in shipped.items():
        algo, _, seed = name.partition("_seed")
        by_seed.setdefault(int(seed), {})[algo] = path
    return [(s, m["rpf"], m["dqn"]) for s, m in sorted(by_seed.items()) if {"rpf", "dqn"} <= m.keys()]


def ood_benchmarks(pairs: list[tuple[int, Path, Path]], cfg, out: Path, instances: int, bench_seed: int,
                   episodes: int | None) -> int:
    """Each pair's safe-rule calibration and OOD benchmark (the module docstring); 130 when stopped."""
    from rpf.evaluation.ood.benchmark import Benchmark, run
    from rpf.evaluation.rule_calibration import Stopped, calibrate_rule
    from rpf.highway.episode_seeds import TEST_SEEDS

    stop = ShutdownFlag()
    for seed, rpf, dqn in pairs:
        try:
            rule, _ = calibrate_rule(cfg, rpf, stop)
        except Stopped:
            return stop.exit_code(130)
        emit(f"\n{rpf.name}: the registered safe rule {rule.name}, theta {rule.theta:g}")
        bench = Benchmark(cfg, rpf, dqn, instances, bench_seed, n_calibration=episodes or len(TEST_SEEDS))
        where = out / "ood_bench" / f"seed{seed}_b{bench_seed}"
        print(f"seed {seed}: the OOD benchmark, {instances} instances per family -> {where}")
        if run(bench, where, stop, progress=True) is None:
            return stop.exit_code(130)
        emit(f"\nseed {seed}: the OOD benchmark ({where.relative_to(out)}/table.md)")
        for line in (where / "table.md").read_text().splitlines():
            emit(line)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rpf", action="append", required=True, help="an RPF run directory (repeatable)")
    p.add_argument("--dqn", action="append", required=True, help="a DQN run directory (repeatable)")
    p.add_argument("--c-v-safe", type=float, help="threshold for the safe policy (default: the first RPF model's "
                                                  "calibration)")
    p.add_argument("--out", default=str(RESULTS), help="where the results go (default: results/)")
    p.add_argument("--episodes", type=int, help="test episodes for the calibration and the sweep (default all 100)")
    p.add_argument("--no-gif", action="store_true")
    p.add_argument("--bench-instances", type=int, default=200,
                   help="the OOD benchmark's instances per family on each seed's pair (0: no benchmark)")
    p.add_argument("--bench-seed", type=int, default=CALIBRATION_BENCH_SEED,
                   help=f"the OOD benchmark's families' seed (default {CALIBRATION_BENCH_SEED}, the rule's decision's)")
    a = p.parse_args(argv)
    if a.bench_instances < 0:
        p.error(f"--bench-instances: expected 0 (no benchmark) or more, got {a.bench_instances}")
    out = Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    _tables.clear()
    shipped = {}
    for run in [*a.rpf, *a.dqn]:
        name, path = ship_run(Path(run), out)
        shipped[name] = path
        history_table(name, Path(run))
    rpf_ckpt, dqn_ckpt = (shipped[next(n for n in shipped if n.startswith(algo))] for algo in ("rpf", "dqn"))
    cfg = load_config(RunDir(a.rpf[0]).config)
    calibrations = calibrate([p for n, p in shipped.items() if n.startswith("rpf")], cfg, out, a.episodes)
    emit()
    for model, cal in calibrations.items():
        emit(f"{model.name}: c_v of the chosen action, mean {cal.cv_mean:.4f} -> c_v_safe {cal.c_v_safe:g}")
    c_v_safe = a.c_v_safe or calibrations[rpf_ckpt].c_v_safe
    sweep = threshold_sweep(rpf_ckpt, cfg, out, a.episodes)
    write_csv(out / "threshold_sweep.csv", sweep)
    emit("\n| policy | c_v_safe | collision-free | normalised return | fallback share |")
    emit("| --- | --- | --- | --- | --- |")
    for r in sweep:
        emit(f"| {r['policy']} | {r['c_v_safe']} | {r['collision_free_share']:.2f} | {r['normalised_return']:.3f} | "
             f"{r['fallback_share']:.4f} |")
    shutil.rmtree(out / "ood", ignore_errors=True)
    rows = run_ood_suite(cfg, rpf_ckpt, dqn_ckpt, out / "ood", None, c_v_safe)
    emit(f"\nOOD cases at c_v_safe {c_v_safe:g}")
    emit("| case | agent | collision | off road | steps | min gap (m) | fallbacks |")
    emit("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        emit(f"| {r['case']} | {r['agent']} | {r['collision']} | {r['off_road']} | {r['steps']} | "
             f"{r['min_gap']:.1f} | {r['fallbacks']} |")
    seed_spread_lines(a.rpf, a.dqn)
    headline_lines([*a.rpf, *a.dqn])
    # the output folder itself as the last "run": its ood/ folder gives the OOD figures
    made = make_figures([*(Path(r) for r in [*a.rpf, *a.dqn]), out], out / "figures", cfg, gif=not a.no_gif)
    print(f"\n{len(made)} figures in {out / 'figures'}")
    expected = fingerprint(rpf_ckpt, dqn_ckpt, cfg)
    expected["models"] = {"rpf": str(rpf_ckpt.relative_to(out.parent)), "dqn": str(dqn_ckpt.relative_to(out.parent))}
    (out / "expected.json").write_text(json.dumps(json_ready(expected), indent=1, allow_nan=False) + "\n")
    print(f"fingerprint for tests/test_shipped_results.py in {out / 'expected.json'}")
    code = ood_benchmarks(seed_pairs(shipped), cfg, out, a.bench_instances, a.bench_seed, a.episodes) \
        if a.bench_instances else 0
    (out / "tables.md").write_text("# Tables generated by results/make_results.py (do not edit)\n"
                                   + "\n".join(_tables) + "\n")
    print(f"tables in {out / 'tables.md'}")
    return code


if __name__ == "__main__":
    sys.exit(main())
