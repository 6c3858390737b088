"""rpf-train: the whole system on this machine, one command.

Starts the replay service, the learner, N actors and the periodic evaluator as separate
processes talking Zenoh over loopback; restarts any that dies; shows a live progress line;
on Ctrl-C (or SIGTERM) stops actors first, then the learner (final checkpoint) and replay
(snapshot).  Everything goes under one run directory: config.toml (resolved), logs/,
checkpoints/, replay/, episodes.csv, status/, eval/.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from tqdm import tqdm

from rpf.common.config import ConfigError, RunConfig, add_config_args, load_config, save_config
from rpf.common.logs import setup_logging
from rpf.common.shutdown import ShutdownFlag
from rpf.common.supervisor import ChildSpec, Supervisor
from rpf.learner.learner_worker import latest_checkpoint

log = logging.getLogger(__name__)
PROGRESS_LOG_S = 30.0


def child_specs(cfg: RunConfig, config_path: Path, n_actors: int, with_eval: bool) -> list[ChildSpec]:
    """The processes of a local run, in start order."""
    py, conf = sys.executable, ["--config", str(config_path)]
    specs = [ChildSpec("replay", [py, "-m", "rpf.replay.service", *conf]),
             # A restarted learner continues from its newest checkpoint.
             ChildSpec("learner", [py, "-m", "rpf.learner.learner_worker", *conf, "--resume"])]
    specs += [ChildSpec(f"actor-{i}", [py, "-m", "rpf.actors.actor_worker", *conf, "--actor-id", str(i)])
              for i in range(n_actors)]
    if with_eval:
        specs.append(ChildSpec("eval", [py, "-m", "rpf.actors.eval_main", *conf, "--watch", cfg.run_dir]))
    return specs


def read_status(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / "status" / "learner.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def progress_fields(st: dict) -> dict[str, str]:
    """The live line: updates/s, stored transitions/s, env steps/s (episode-end granularity),
    recent return, collision share, mean c_v."""
    return {"upd/s": _fmt(st.get("updates_per_s"), ".0f"),
            "tr/s": _fmt(st.get("transitions_per_s"), ".0f"),
            "env/s": _fmt(st.get("env_steps_per_s"), ".0f"),
            "ret": _fmt(st.get("recent_return"), ".1f"),
            "col": _fmt(st.get("recent_collision_share"), ".2f"),
            "cv": _fmt(st.get("recent_cv_mean"), ".4f"),
            "ep": str(st.get("episodes", 0))}


def prepare_run_dir(cfg: RunConfig, resume: bool) -> Path:
    run_dir = Path(cfg.run_dir)
    if not resume and latest_checkpoint(run_dir) is not None:
        raise ConfigError(f"{run_dir} already holds a run (checkpoints/); pass --resume to continue it "
                          f"or --set run_dir=... for a new one")
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    path = run_dir / "config.toml"
    save_config(cfg, path)
    return path


def supervise(cfg: RunConfig, sup: Supervisor, shutdown: ShutdownFlag, names: list[str]) -> int:
    """Poll children and status until the learner finishes or a signal; returns exit code."""
    run_dir = Path(cfg.run_dir)
    total = cfg.learner.total_transitions
    interactive = sys.stderr.isatty()
    bar = tqdm(total=total, unit="tr", dynamic_ncols=True, smoothing=0.1, mininterval=1.0,
               disable=not interactive, file=sys.stderr)
    last_line = time.monotonic()
    try:
        while not shutdown.wait(1.0):
            sup.poll()
            st = read_status(run_dir)
            if st is not None:
                bar.n = min(total, int(st.get("transitions", 0)))
                bar.set_postfix(progress_fields(st), refresh=False)
                bar.refresh()
                if not interactive and time.monotonic() - last_line >= PROGRESS_LOG_S:
                    last_line = time.monotonic()   # no terminal (a log file, CI): a line now and then
                    log.info("%d/%d transitions, %s", st.get("transitions", 0), total,
                             ", ".join(f"{k} {v}" for k, v in progress_fields(st).items()))
            if sup.finished("learner"):
                log.info("learner finished: %d transitions", bar.n)
                return 0
            if sup.restarts("learner") > 20 or sup.restarts("replay") > 20:
                log.error("learner or replay keeps dying; see %s", run_dir / "logs")
                return 1
    finally:
        bar.close()
    log.info("%s: stopping all processes", shutdown.signal_name)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="rpf-train", description=__doc__.splitlines()[0])
    add_config_args(p)
    p.add_argument("--resume", action="store_true", help="continue the run in run_dir")
    p.add_argument("--algo", choices=("rpf", "dqn"), help="shorthand for --set agent.algo=...")
    p.add_argument("--actors", type=int, help="shorthand for --set actor.n_actors=N")
    p.add_argument("--run-dir", help="shorthand for --set run_dir=DIR")
    p.add_argument("--no-eval", action="store_true", help="no periodic evaluation process")
    args = p.parse_args(argv)
    extra = [f"agent.algo={args.algo}"] * bool(args.algo) + [f"actor.n_actors={args.actors}"] * bool(args.actors)
    extra += [f"run_dir={args.run_dir}"] * bool(args.run_dir)
    setup_logging("train")
    try:
        cfg = load_config(args.config, args.overrides + extra)
        if cfg.actor.n_actors < 1:
            raise ConfigError(f"actor.n_actors must be >= 1, got {cfg.actor.n_actors}")
        config_path = prepare_run_dir(cfg, args.resume)
    except ConfigError as e:
        log.error("%s", e)
        return 2
    setup_logging("train", cfg.log_level, str(Path(cfg.run_dir) / "logs" / "train.log"))
    specs = child_specs(cfg, config_path, cfg.actor.n_actors, not args.no_eval)
    shutdown = ShutdownFlag()
    sup = Supervisor(specs, Path(cfg.run_dir) / "logs")
    log.info("run %s: %s, %d actors, %d transitions; logs in %s", cfg.run_dir, cfg.agent.algo,
             cfg.actor.n_actors, cfg.learner.total_transitions, Path(cfg.run_dir) / "logs")
    code = 1
    try:
        for spec in specs:
            sup.start(spec.name)
            if spec.name in ("replay", "learner"):
                time.sleep(0.5)         # let the services listen before their clients connect
        code = supervise(cfg, sup, shutdown, [s.name for s in specs])
    finally:
        order = [s.name for s in specs if s.name.startswith("actor")] + \
                [s.name for s in specs if s.name == "eval"] + ["learner", "replay"]
        codes = sup.stop_all(order, timeout_s=60.0)
        bad = {n: c for n, c in codes.items() if c not in (None, 0)}
        if bad:
            log.warning("children exited non-zero at shutdown: %s", bad)
    return code


if __name__ == "__main__":
    sys.exit(main())
