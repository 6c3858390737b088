"""rpf-train: the whole system on this machine, one command.

Starts the replay service, the learner, N actors and the periodic evaluator as separate
processes talking Zenoh over loopback; restarts any that dies; shows a live progress line;
on Ctrl-C (or SIGTERM) stops actors first, then the learner (final checkpoint) and replay
(snapshot).  Everything goes under one run directory (rpf.common.run_dir.RunDir).

Start order: replay, then the learner once replay is ready, then actors and the evaluator
once the learner is ready.  Ready means the service wrote its marker (rpf.deploy.wait_ready)
with the child's pid; a child that dies first, or is not ready within `--ready-timeout`,
ends the run at once with exit code 1 instead of leaving actors to talk to nobody.
"""
from __future__ import annotations

import argparse
import json
import logging
import secrets
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

from tqdm import tqdm

from rpf.common.cli import EXIT_BAD_CONFIG, config_error, config_parser, parse_config
from rpf.common.config import ALGOS, ConfigError, RunConfig, save_config
from rpf.common.logs import setup_logging
from rpf.common.metric_names import SUPERVISOR
from rpf.common.metrics import MetricsError, ProcessMetrics
from rpf.common.run_dir import RunDir
from rpf.common.shutdown import ShutdownFlag
from rpf.deploy.metrics_ports import check_free, check_listen_free, describe, metrics_ports
from rpf.deploy.progress import SteadyRate, progress_fields
from rpf.deploy.supervisor import ChildSpec, Supervisor
from rpf.deploy.wait_ready import NotReadyError, wait_ready
from rpf.evaluation.outputs import read_history
from rpf.wire.shards import all_shards

log = logging.getLogger(__name__)
PROGRESS_LOG_S = 30.0
# Generous: a first start on a machine compiles the learner's kernels, a replay restore
# reads a snapshot of up to ~0.5 GB, and CI machines are slow.  A child that dies is seen at once.
READY_TIMEOUT_S = 180.0
SERVICES = ("replay", "learner")        # started one after the other, each waited for (+ learner shards)
# After the learner finishes: how long the evaluator may take over the checkpoints still pending
# (the final one is written as the learner ends; 100 test episodes take ~20-60 s here).
FINAL_EVAL_TIMEOUT_S = 600.0


def learner_names(cfg: RunConfig) -> list[str]:
    """The learner processes: 'learner' (shard 0, or the only one), then 'learner-<i>' per shard."""
    return [sh.name for sh in all_shards(cfg)]


def services(cfg: RunConfig) -> list[str]:
    return ["replay", *learner_names(cfg)]


def child_specs(cfg: RunConfig, config_path: Path, n_actors: int, with_eval: bool,
                ports: dict[str, int] | None = None) -> list[ChildSpec]:
    """The processes of a local run, in start order; each with its /metrics port from `ports`."""
    py, conf = sys.executable, ["--config", str(config_path)]
    specs = [ChildSpec("replay", [py, "-m", "rpf.replay.service", *conf])]
    # A restarted learner (shard) continues from its newest checkpoint.
    specs += [ChildSpec(sh.name, [py, "-m", "rpf.learner.learner_worker", *conf, "--resume",
                                  *(["--set", f"learner.shard={sh.index}"] if sh.index else [])])
              for sh in all_shards(cfg)]
    specs += [ChildSpec(f"actor-{i}", [py, "-m", "rpf.actors.actor_worker", *conf, "--actor-id", str(i)])
              for i in range(n_actors)]
    if with_eval:
        specs.append(ChildSpec("eval", [py, "-m", "rpf.evaluation.main", *conf, "--watch", cfg.run_dir]))
    for s in specs:
        if s.name in (ports or {}):
            s.argv += ["--set", f"metrics.port={ports[s.name]}"]
    return specs


def read_status(run_dir: RunDir, name: str = "learner") -> dict | None:
    """A learner's status file: shard 0's (the run's progress) unless `name` says which shard."""
    try:
        return json.loads(run_dir.status(name).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def saved_run_id(run_dir: RunDir) -> str:
    """The run id in the run directory's config.toml ("" if none: a new run, or one older than run ids)."""
    try:
        return str(tomllib.loads(run_dir.config.read_text()).get("run_id", ""))
    except (FileNotFoundError, tomllib.TOMLDecodeError):
        return ""


def prepare_run_dir(cfg: RunConfig, resume: bool) -> Path:
    """Refuse to start over an existing run unless resuming; give the run its identity (a new
    one, or on --resume the one it had); write the resolved config."""
    run_dir = RunDir(cfg.run_dir)
    if not resume and (run_dir.latest_checkpoint() is not None or (
            run_dir.shard_checkpoints.is_dir() and any(run_dir.shard_checkpoints.iterdir()))):
        raise ConfigError(f"{run_dir.root} already holds a run (checkpoints/); pass --resume to continue it "
                          f"or --set run_dir=... for a new one")
    saved = saved_run_id(run_dir) if resume else ""
    if cfg.run_id and saved and cfg.run_id != saved:
        raise ConfigError(f"run_id {cfg.run_id!r} differs from {saved!r}, the id of the run in {run_dir.root}")
    cfg.run_id = cfg.run_id or saved or secrets.token_hex(6)
    run_dir.logs.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir.config)
    return run_dir.config


def _log_tail(path: Path, lines: int = 8) -> str:
    try:
        return "".join(path.read_text(errors="replace").splitlines(keepends=True)[-lines:]).rstrip()
    except FileNotFoundError:
        return ""


def start_services(sup: Supervisor, run_dir: RunDir, names: list[str], timeout_s: float,
                   shutdown: ShutdownFlag) -> str | None:
    """Start each service and wait for its readiness marker before the next (each later one
    fails if an earlier one dies meanwhile: the learner needs replay).  Returns None
    when all serve, else why not to go on (a signal; a service that exited 0 before serving,
    e.g. a resumed learner with no transitions left).  Raises NotReadyError otherwise."""
    started: dict[str, subprocess.Popen] = {}
    for name in names:
        run_dir.ready_marker(name).unlink(missing_ok=True)     # an earlier run's, now meaningless
        sup.start(name)
        try:
            info = wait_ready(run_dir.ready_marker(name), sup.process(name), timeout_s, shutdown,
                              depends_on=started)
        except NotReadyError as e:
            if e.exit_code == 0:
                return f"{name} finished before it served (exit code 0)"
            tail = _log_tail(run_dir.log(name))
            raise NotReadyError(f"{name} did not become ready: {e}; see {run_dir.log(name)}"
                                + (f"; its last lines:\n{tail}" if tail else ""), e.exit_code) from None
        if info is None:
            return f"{shutdown.signal_name} while starting {name}"
        log.info("%s ready (pid %d, endpoints %s)", name, info["pid"], info.get("endpoints"))
        started[name] = sup.process(name)
    return None


def supervise(cfg: RunConfig, sup: Supervisor, shutdown: ShutdownFlag) -> int:
    """Poll children and status until the learner finishes or a signal; returns exit code."""
    run_dir = RunDir(cfg.run_dir)
    total = cfg.learner.total_transitions
    interactive = sys.stderr.isatty()
    # tqdm's own rate and remaining time include the warm-up: the ETA comes from SteadyRate instead
    bar = tqdm(total=total, unit="tr", dynamic_ncols=True, mininterval=1.0, disable=not interactive, file=sys.stderr,
               bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
    steady = SteadyRate(total, cfg.replay.learning_starts)
    last_line = time.monotonic()
    try:
        while not shutdown.wait(1.0):
            sup.poll()
            st = read_status(run_dir)
            if st is not None:
                bar.n = min(total, int(st.get("transitions", 0)))
                steady.add(bar.n)
                fields = progress_fields(st, steady.eta_s(bar.n))
                bar.set_postfix(fields, refresh=False)
                bar.refresh()
                if not interactive and time.monotonic() - last_line >= PROGRESS_LOG_S:
                    last_line = time.monotonic()   # no terminal (a log file, CI): a line now and then
                    log.info("%d/%d transitions, %s", st.get("transitions", 0), total,
                             ", ".join(f"{k} {v}" for k, v in fields.items()))
            if all(sup.finished(n) for n in learner_names(cfg)):
                log.info("learner%s finished: %d transitions", "s" if cfg.learner.shards > 1 else "", bar.n)
                return 0
            if any(sup.restarts(n) > 20 for n in services(cfg)):
                log.error("a learner or replay keeps dying; see %s", run_dir.logs)
                return 1
    finally:
        bar.close()
    log.info("%s: stopping all processes", shutdown.signal_name)
    return 0


def unevaluated(run_dir: RunDir) -> list[str]:
    """Checkpoints of the run without a greedy row in eval/history.csv, oldest first."""
    done = {r["checkpoint"] for r in read_history(run_dir.eval_history) if r.get("policy", "greedy") == "greedy"}
    return [p.name for _, p in run_dir.list_checkpoints() if p.name not in done]


def wait_for_evaluations(run_dir: RunDir, sup: Supervisor, shutdown: ShutdownFlag, timeout_s: float) -> None:
    """Why: the learner writes its final checkpoint as it ends, and stopping the evaluator right
    then lost that checkpoint's evaluation (a finished 5M run without its 5M row).  So after a
    normal finish the evaluator gets up to `timeout_s` to catch up, unless it exits or a signal
    comes; what is still missing is named, with the command that evaluates it."""
    pending = unevaluated(run_dir)
    if pending:
        log.info("waiting for the evaluator: %d checkpoint(s) pending, newest %s", len(pending), pending[-1])
    deadline = time.monotonic() + timeout_s
    while pending and sup.alive("eval") and time.monotonic() < deadline and not shutdown.wait(1.0):
        pending = unevaluated(run_dir)
    if pending:
        log.warning("%d checkpoint(s) not evaluated (newest %s); `rpf-eval --config %s --watch %s --once` "
                    "evaluates them", len(pending), pending[-1], run_dir.config, run_dir.root)


def build_parser() -> argparse.ArgumentParser:
    p = config_parser("rpf-train", __doc__.splitlines()[0])
    p.add_argument("--resume", action="store_true", help="continue the run in run_dir")
    p.add_argument("--algo", choices=ALGOS, help="shorthand for --set agent.algo=...")
    p.add_argument("--actors", type=int, help="shorthand for --set actor.n_actors=N")
    p.add_argument("--run-dir", help="shorthand for --set run_dir=DIR")
    p.add_argument("--no-eval", action="store_true", help="no periodic evaluation process")
    p.add_argument("--ready-timeout", type=float, default=READY_TIMEOUT_S, metavar="SECONDS",
                   help=f"how long replay and the learner each may take to serve (default {READY_TIMEOUT_S:g})")
    return p


def shorthand_overrides(args: argparse.Namespace) -> list[str]:
    """--algo, --actors, --run-dir as `--set`s (they win over the user's `--set`s)."""
    extra = [f"agent.algo={args.algo}"] if args.algo else []
    extra += [f"actor.n_actors={args.actors}"] if args.actors is not None else []
    return extra + ([f"run_dir={args.run_dir}"] if args.run_dir else [])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, cfg = parse_config(parser, argv, shorthand_overrides)
    if cfg is None:
        return EXIT_BAD_CONFIG
    try:
        if cfg.actor.n_actors < 1:
            raise ConfigError(f"actor.n_actors must be >= 1, got {cfg.actor.n_actors}")
        if not args.ready_timeout > 0:
            raise ConfigError(f"--ready-timeout must be > 0, got {args.ready_timeout}")
        names = [*services(cfg), *(f"actor-{i}" for i in range(cfg.actor.n_actors)),
                 *([] if args.no_eval else ["eval"])]
        ports = metrics_ports(cfg, names)
        check_free(cfg, ports)
        check_listen_free(cfg)
        config_path = prepare_run_dir(cfg, args.resume)
    except ConfigError as e:
        return config_error(parser, e)
    run_dir = RunDir(cfg.run_dir)
    setup_logging("train", cfg.log_level, str(run_dir.log("train")))
    specs = child_specs(cfg, config_path, cfg.actor.n_actors, not args.no_eval, ports)
    shutdown = ShutdownFlag()
    sup = Supervisor(specs, run_dir.logs)
    metrics = ProcessMetrics("train", cfg.metrics, port=ports.get("train", 0))
    metrics.add(sup.metrics_state, SUPERVISOR)
    try:
        metrics.serve()
    except MetricsError as e:
        log.error("%s", e)
        return 1
    log.info("run %s (id %s): %s, %d actors, %d transitions; logs in %s", cfg.run_dir, cfg.run_id, cfg.agent.algo,
             cfg.actor.n_actors, cfg.learner.total_transitions, run_dir.logs)
    log.info("%s", describe(cfg, ports))
    code = 1
    try:
        not_started = start_services(sup, run_dir, services(cfg), args.ready_timeout, shutdown)
        if not_started is None:
            for spec in specs:
                if spec.name not in services(cfg):
                    sup.start(spec.name)
            code = supervise(cfg, sup, shutdown)
            if code == 0 and all(sup.finished(n) for n in learner_names(cfg)) and not args.no_eval:
                for spec in specs:
                    if spec.name.startswith("actor"):
                        sup.stop(spec.name, timeout_s=60.0)
                wait_for_evaluations(run_dir, sup, shutdown, FINAL_EVAL_TIMEOUT_S)
        else:
            log.info("%s: stopping", not_started)
            code = 0
    except NotReadyError as e:
        log.error("%s", e)
    finally:
        order = [s.name for s in specs if s.name.startswith("actor")] + \
                [s.name for s in specs if s.name == "eval"] + [*learner_names(cfg), "replay"]
        codes = sup.stop_all(order, timeout_s=60.0)
        # 128 + SIGTERM: the clean stop our SIGTERM asked for (common/shutdown.py)
        bad = {n: c for n, c in codes.items() if c not in (None, 0, 128 + signal.SIGTERM)}
        if bad:
            log.warning("children exited non-zero at shutdown: %s", bad)
        metrics.close()
    return code


if __name__ == "__main__":
    sys.exit(main())
