"""`rpf-eval` (python -m rpf.evaluation.main): evaluation, OOD cases and figures.

    rpf-eval --checkpoint CKPT [--policy greedy|safe] [--c-v-safe X] [--episodes N] [--out DIR]
    rpf-eval --calibrate --checkpoint CKPT [--episodes N]     (the model's c_v_safe, stored beside it)
    rpf-eval --calibrate-rule --checkpoint CKPT              (the registered safe rule's theta, stored beside it)
    rpf-eval --sumo-driver [--episodes N] [--out DIR]        (the baseline through the same code)
    rpf-eval --watch RUN_DIR [--once] [--poll-s S]           (periodic evaluation during training)
    rpf-eval --ood-bench --checkpoint RPF_CKPT --dqn-checkpoint DQN_CKPT [--instances 200] [--out DIR]
                                                             (the OOD benchmark: docs/evaluation.md)
    rpf-eval --ood --checkpoint RPF_CKPT [--dqn-checkpoint DQN_CKPT] [--cases standstill,speeding]
             [--cases-file my_cases.toml]                    (your own cases: docs/evaluation.md)
    rpf-eval --figures RUN_DIR [RUN_DIR ...] [--out DIR] [--no-gif]

The config is --config if given, else RUN_DIR/config.toml (RUN_DIR = the folder above a
checkpoints/ folder, or --run-dir), else the defaults; --set overrides on top.  Outputs go to
RUN_DIR/eval, RUN_DIR/ood and RUN_DIR/figures unless --out says otherwise (no RUN_DIR: next to
the checkpoint).  The safe policy's threshold: --c-v-safe, else agent.c_v_safe when positive, else
the model's calibration (CKPT_STEM.c_v_safe.json beside it: --calibrate, or the evaluator during
training), else the paper's 0.02; the outputs say which (c_v_safe_source).  The safe policy's rule:
SPEC §6's registered one with the model's theta (CKPT_STEM.safe_rule.json: --calibrate-rule) unless
--c-v-safe is given or eval.safe_rule = "paper", else the paper's rule at c_v_safe; the outputs say
which (safe_rule, safe_rule_source).  Exit codes: 0 done,
1 failed (bad checkpoint, SUMO error, ...), 2 bad usage or config, 130 interrupted.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from rpf.common.cli import config_error, config_parser
from rpf.common.config import POLICY_RULES, ConfigError
from rpf.common.logs import setup_logging
from rpf.common.run_dir import RunDir
from rpf.common.shutdown import ShutdownFlag


def build_parser() -> argparse.ArgumentParser:
    p = config_parser("rpf-eval", __doc__.splitlines()[0],
                      formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--watch", metavar="RUN_DIR", help="evaluate every new checkpoint of a training run")
    mode.add_argument("--ood", action="store_true", help="run the out-of-distribution cases")
    mode.add_argument("--ood-bench", action="store_true",
                      help="the OOD benchmark: generated families of situations, every policy, c_v as a detector")
    mode.add_argument("--figures", metavar="RUN_DIR", nargs="+", help="make the paper's figures")
    mode.add_argument("--sumo-driver", action="store_true", help="evaluate the SUMO driver as an agent")
    mode.add_argument("--calibrate", action="store_true",
                      help="calibrate --checkpoint's c_v_safe the paper's way (2 x the mean c_v of the chosen "
                           "action, greedy, on the test episodes) and store it beside the checkpoint")
    mode.add_argument("--calibrate-rule", action="store_true",
                      help="set --checkpoint's threshold for the registered safe rule in closed loop (SPEC §6) and "
                           "store it beside the checkpoint, with the detectors' fit where there is none")
    p.add_argument("--checkpoint", help="checkpoint to evaluate (the RPF one with --ood)")
    p.add_argument("--dqn-checkpoint", help="with --ood: the DQN checkpoint to compare")
    p.add_argument("--run-dir", help="run directory (config.toml and default outputs)")
    p.add_argument("--out", help="output folder (default: RUN_DIR/eval, RUN_DIR/ood or RUN_DIR/figures)")
    p.add_argument("--policy", choices=POLICY_RULES, help="action rule (default eval.policy)")
    p.add_argument("--c-v-safe", type=float, help="safe-policy threshold (default: agent.c_v_safe if set, else "
                                                  "the model's calibration, else the paper's 0.02)")
    p.add_argument("--episodes", type=int, help="first N of the 100 test episodes (default eval.n_episodes)")
    p.add_argument("--cases", help="with --ood: comma-separated subset of the cases (built-in: standstill,"
                                   "speeding,oncoming)")
    p.add_argument("--cases-file", help="with --ood: a TOML file of your own cases, run instead of the built-in ones")
    p.add_argument("--ood-steps", type=int, help="with --ood: decisions per case (default per case)")
    p.add_argument("--instances", type=int, default=200, help="with --ood-bench: instances per family (default 200)")
    p.add_argument("--bench-seed", type=int, default=0, help="with --ood-bench: the families' seed (default 0)")
    p.add_argument("--once", action="store_true", help="with --watch: evaluate what is there, then exit")
    p.add_argument("--poll-s", type=float, help="with --watch: seconds between looks (default eval.poll_s)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p.add_argument("--no-gif", action="store_true", help="with --figures: skip the animations")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logger = setup_logging("eval")
    if not (args.watch or args.ood or args.ood_bench or args.figures or args.sumo_driver or args.checkpoint):
        parser.print_usage(sys.stderr)
        logger.error("nothing to do: give --checkpoint, --calibrate, --sumo-driver, --watch, --ood or --figures")
        return 2
    if args.ood and not args.checkpoint:
        logger.error("--ood needs --checkpoint (the RPF checkpoint)")
        return 2
    if args.ood_bench and not args.checkpoint:
        logger.error("--ood-bench needs --checkpoint (the RPF checkpoint) and, for its DQN rows, --dqn-checkpoint")
        return 2
    if args.ood_bench and args.instances < 1:
        logger.error("--instances must be >= 1, got %d", args.instances)
        return 2
    for flag, on in (("--calibrate", args.calibrate), ("--calibrate-rule", args.calibrate_rule)):
        if on and not args.checkpoint:
            logger.error("%s needs --checkpoint (an RPF checkpoint)", flag)
            return 2
        if on and (args.c_v_safe is not None or args.policy):
            logger.error("%s measures the threshold itself: it takes no --c-v-safe or --policy", flag)
            return 2
    if args.calibrate_rule and args.episodes is not None:
        logger.error("--calibrate-rule runs its registered calibration episodes: it takes no --episodes")
        return 2
    if args.cases_file and not args.ood:
        logger.error("--cases-file goes with --ood")
        return 2
    if args.episodes is not None and not 1 <= args.episodes <= 100:
        logger.error("--episodes must be in 1..100, got %d", args.episodes)
        return 2
    if args.c_v_safe is not None and not args.c_v_safe > 0:
        logger.error("--c-v-safe must be positive, got %r", args.c_v_safe)
        return 2
    # Imported here so --help and usage errors stay fast (SUMO, matplotlib).
    from rpf.common.checkpoint_file import CheckpointError
    from rpf.common.metrics import MetricsError
    from rpf.evaluation import outputs
    from rpf.highway.env import SimulationError
    from rpf.highway.scenario import ScenarioError

    stop = ShutdownFlag()
    try:
        return _run(args, logger, stop, outputs)
    except ConfigError as e:
        return config_error(parser, e)
    except (CheckpointError, ScenarioError, SimulationError, FileNotFoundError, ValueError, MetricsError) as e:
        logger.error("%s", e)
        return 1


def _run(args: argparse.Namespace, logger, stop: ShutdownFlag, outputs) -> int:
    """Checks the checkpoint files, then runs the one mode asked for.  `outputs` is
    rpf.evaluation.outputs, passed in because main imports it late (--help stays fast)."""
    from rpf.policy.acting_checkpoint import read_acting_checkpoint

    for flag in ("checkpoint", "dqn_checkpoint"):
        value = getattr(args, flag)
        if value is not None and not Path(value).is_file():
            raise FileNotFoundError(f"--{flag.replace('_', '-')} {value}: no such file")
        if value is not None:
            read_acting_checkpoint(value)        # fail fast on a corrupt file, before any SUMO run
    # argparse makes the mode flags exclusive; none of them: evaluate --checkpoint (main checked it is there)
    mode = next((m for m in _MODES if m != "evaluate" and getattr(args, m)), "evaluate")
    return _MODES[mode](args, logger, stop, outputs)


def _figures(args: argparse.Namespace, logger, stop: ShutdownFlag, outputs) -> int:
    run_dirs = [Path(d) for d in args.figures]
    cfg = outputs.resolve_config(RunDir(run_dirs[0]) if run_dirs[0].is_dir() else None, args.config, args.overrides)
    from rpf.evaluation.figures import make_figures

    made = make_figures(run_dirs, Path(args.out) if args.out else RunDir(run_dirs[0]).figures_dir, cfg,
                        gif=not args.no_gif)
    for p in made:
        print(p)
    return 0


def _watch(args: argparse.Namespace, logger, stop: ShutdownFlag, outputs) -> int:
    run_dir = RunDir(args.watch)
    if not run_dir.root.is_dir():
        raise FileNotFoundError(f"--watch {run_dir.root}: no such run directory")
    cfg = outputs.resolve_config(run_dir, args.config, args.overrides)
    from rpf.evaluation.eval_metrics import serve_eval_metrics
    from rpf.evaluation.evaluator import CheckpointEvaluator
    from rpf.evaluation.watch import watch

    rule = args.policy or cfg.eval.policy
    rules = (rule, "safe") if rule == "greedy" and cfg.eval.safe_policy else (rule,)
    metrics, ev_metrics = serve_eval_metrics(cfg, run_dir, rules)     # metrics.port: --watch only
    evaluator = CheckpointEvaluator(cfg, _cache_dir(cfg, run_dir.eval_dir), args.episodes,
                                    progress=False, stop=stop)
    board = None
    if cfg.tensorboard.enabled:
        from rpf.evaluation.board import EvalBoard

        board = EvalBoard(cfg, run_dir)
    try:
        n = watch(run_dir.root, evaluator, stop, args.poll_s if args.poll_s is not None else cfg.eval.poll_s,
                  once=args.once, rule=rule, on_summary=ev_metrics.on_summary, board=board)
    finally:
        evaluator.close()
        metrics.close()
        if board is not None:
            board.close()
    logger.info("watch ends after %d evaluations%s", n, f" ({stop.signal_name})" if stop.signal_name else "")
    return stop.exit_code()            # 0 only when the watch ended by itself (the run finished, --once)


def _target(args: argparse.Namespace, outputs):
    """The config, the checkpoint (None: --sumo-driver alone) and the RunDir that takes the outputs:
    --run-dir, else the checkpoint's run, else its folder (no checkpoint: the working directory)."""
    ckpt = Path(args.checkpoint) if args.checkpoint else None
    run_dir = RunDir(args.run_dir) if args.run_dir else (RunDir.of_checkpoint(ckpt) if ckpt else None)
    cfg = outputs.resolve_config(run_dir, args.config, args.overrides)
    return cfg, ckpt, run_dir or RunDir(ckpt.resolve().parent if ckpt else Path.cwd())


def _ood(args: argparse.Namespace, logger, stop: ShutdownFlag, outputs) -> int:
    cfg, ckpt, base = _target(args, outputs)
    from rpf.evaluation.ood.suite import run_ood_suite

    cases = [c.strip() for c in args.cases.split(",") if c.strip()] if args.cases else None
    out = run_ood_suite(cfg, ckpt, Path(args.dqn_checkpoint) if args.dqn_checkpoint else None,
                        Path(args.out) if args.out else base.ood_dir, cases, args.c_v_safe, args.ood_steps,
                        cases_file=Path(args.cases_file) if args.cases_file else None)
    for row in out:
        keys = ("case", "agent", "collision", "off_road", "steps", "min_gap", "fallbacks")
        print(json.dumps(outputs.json_ready({k: row[k] for k in keys})))
    return 0


def _ood_bench(args: argparse.Namespace, logger, stop: ShutdownFlag, outputs) -> int:
    cfg, ckpt, base = _target(args, outputs)
    from rpf.evaluation.ood.benchmark import Benchmark, run

    if not args.dqn_checkpoint:
        logger.error("--ood-bench needs --dqn-checkpoint: DQN is a baseline of every comparison")
        return 2
    bench = Benchmark(cfg, ckpt, Path(args.dqn_checkpoint), args.instances, args.bench_seed, args.c_v_safe)
    logger.info("ood-bench: %d instances per family, seed %d, c_v_safe %s", args.instances, args.bench_seed,
                bench.threshold)
    bench_out = Path(args.out) if args.out else base.root / "ood_bench"
    summary = run(bench, bench_out, stop, progress=not args.no_progress)
    if summary is None:
        logger.warning("interrupted by %s: run the same command again to go on", stop.signal_name)
        return stop.exit_code(130)
    print((bench_out / "table.md").read_text(), end="")
    return 0


def _calibrate(args: argparse.Namespace, logger, stop: ShutdownFlag, outputs) -> int:
    cfg, ckpt, base = _target(args, outputs)
    out_dir = Path(args.out) if args.out else base.eval_dir
    from dataclasses import asdict

    from rpf.evaluation.evaluator import CheckpointEvaluator
    from rpf.policy.threshold import calibration_path

    evaluator = CheckpointEvaluator(cfg, _cache_dir(cfg, out_dir), args.episodes, progress=not args.no_progress,
                                    stop=stop)
    try:
        cal = evaluator.calibrate(ckpt)
    finally:
        evaluator.close()
    if cal is None:
        logger.warning("interrupted by %s", stop.signal_name)
        return stop.exit_code(130)
    logger.info("c_v_safe %g (2 x c_v mean %.4f over %d test episodes) written to %s", cal.c_v_safe, cal.cv_mean,
                cal.n_episodes, calibration_path(ckpt))
    print(json.dumps(asdict(cal)))
    return 0


def _calibrate_rule(args: argparse.Namespace, logger, stop: ShutdownFlag, outputs) -> int:
    """The registered safe rule's theta for --checkpoint, set in closed loop and stored beside it."""
    cfg, ckpt, _ = _target(args, outputs)
    from dataclasses import asdict

    from rpf.evaluation.rule_calibration import Stopped, calibrate_rule
    from rpf.policy.registered_rule import rule_path

    try:
        rule, how = calibrate_rule(cfg, ckpt, stop)
    except Stopped:
        logger.warning("interrupted by %s", stop.signal_name)
        return stop.exit_code(130)
    logger.info("%s: theta %g written to %s", rule.name, rule.theta, rule_path(ckpt))
    print(json.dumps({"rule": asdict(rule), **{k: v for k, v in how.items() if k != "fresh_seeds"}}))
    return 0


def _sumo_driver(args: argparse.Namespace, logger, stop: ShutdownFlag, outputs) -> int:
    """SUMO's driver through the agents' code path: its normalised return must be 1.0."""
    cfg, _, base = _target(args, outputs)
    out_dir = Path(args.out) if args.out else base.eval_dir
    from rpf.actors.environment_loop import run_test_episodes
    from rpf.actors.policy_actor import SumoDriverActor
    from rpf.evaluation.evaluator import eval_seeds
    from rpf.evaluation.summaries import episode_rows, summarise
    from rpf.highway.env import HighwayEnv

    seeds = eval_seeds(args.episodes or cfg.eval.n_episodes)
    returns = outputs.sumo_driver_returns(cfg.env, seeds, _cache_dir(cfg, out_dir), progress=not args.no_progress)
    env = HighwayEnv(cfg.env, ego_driver="sumo")
    try:
        results = run_test_episodes(env, SumoDriverActor(), seeds, progress=not args.no_progress, stop=stop,
                                    desc="SUMO driver as agent")
    finally:
        env.close()
    if len(results) < len(seeds):
        return _print_summary(None, logger, stop, outputs)
    summary = {"checkpoint": None, "algo": "sumo_driver", "policy": "sumo", "seeds": seeds}
    summary.update(summarise(results, returns))
    outputs.write_json(out_dir / "sumo_driver" / "summary.json", summary)
    outputs.write_csv(out_dir / "sumo_driver" / "episodes.csv", episode_rows(results, returns))
    return _print_summary(summary, logger, stop, outputs)


def _evaluate(args: argparse.Namespace, logger, stop: ShutdownFlag, outputs) -> int:
    cfg, ckpt, base = _target(args, outputs)
    out_dir = Path(args.out) if args.out else base.eval_dir
    from rpf.evaluation.evaluator import CheckpointEvaluator

    evaluator = CheckpointEvaluator(cfg, _cache_dir(cfg, out_dir), args.episodes,
                                    progress=not args.no_progress, stop=stop)
    try:
        summary = evaluator.evaluate(ckpt, args.policy or cfg.eval.policy, args.c_v_safe, out_dir)
    finally:
        evaluator.close()
    return _print_summary(summary, logger, stop, outputs)


def _print_summary(summary: dict | None, logger, stop: ShutdownFlag, outputs) -> int:
    """The summary as one JSON line (without its seeds); None means the run was interrupted."""
    if summary is None:
        logger.warning("interrupted by %s", stop.signal_name)
        return stop.exit_code(130)
    print(json.dumps(outputs.json_ready({k: v for k, v in summary.items() if k != "seeds"})))
    return 0


def _cache_dir(cfg, default: Path) -> Path:
    return Path(cfg.eval.cache_dir) if cfg.eval.cache_dir else default


# Each mode flag (its argparse dest) to its function; "evaluate" (--checkpoint alone) comes last, the fallback.
_MODES: dict[str, Callable[..., int]] = {"figures": _figures, "watch": _watch, "ood": _ood, "ood_bench": _ood_bench,
                                        "calibrate": _calibrate, "calibrate_rule": _calibrate_rule,
                                        "sumo_driver": _sumo_driver, "evaluate": _evaluate}


def cli() -> None:
    sys.exit(main())


if __name__ == "__main__":
    cli()
