"""rpf-reproduce: the paper's whole experiment, RPF and DQN x seeds, from one resumable command.

    rpf-reproduce [--root runs/reproduce] [--algos rpf,dqn] [--seeds 0,1,2,3] [--parallel N]
                  [--config F] [--set KEY=VALUE ...] [--no-results] [--results-out DIR]
                  [--results-bench N]
                  [--arm NAME=KEY=VALUE[,KEY=VALUE] ...]     (ablation arms: each run once per arm)
    rpf-reproduce --status [--root runs/reproduce]

Each run of the grid is an ordinary `rpf-train` run in ROOT/<algo>_seed<seed> (5M transitions at
the paper's settings unless --set says otherwise), started with --resume whenever its directory
holds a run already: so the command run again after an interruption, a kill or a reboot goes on
where each run stopped, and a finished run (its learner reached learner.total_transitions) is
left alone.  Runs go seed-major (seed 0 of every algorithm, then seed 1), the ones already started
first, one after the other or N at a time (default: one per 4 cores); the second at once listens
on the configured ports + 10, the third + 20.  When every run is done, results/make_results.py
regenerates the results (models, curves, calibrations, threshold sweep, OOD, figures, tables.md,
the fingerprint, and each seed's safe-rule calibration and OOD benchmark at --results-bench
instances per family, default 200, 0: none) from the grid, into results/ or --results-out.
--status prints per run: transitions done, the recent rate, the ETA and the newest evaluation.
Ctrl-C (or SIGTERM) stops the running runs cleanly (each writes its final checkpoint) and exits 130
(143); a run that fails ends the grid with exit 1.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from rpf.common.cli import EXIT_BAD_CONFIG, config_error, config_parser, parse_config
from rpf.common.config import ALGOS, ConfigError, RunConfig, load_config
from rpf.common.logs import setup_logging
from rpf.common.readiness import read_marker
from rpf.common.run_dir import RunDir
from rpf.common.shutdown import ShutdownFlag
from rpf.deploy.progress import fmt_duration
from rpf.evaluation.outputs import read_history

log = logging.getLogger(__name__)
MAKE_RESULTS = Path(__file__).resolve().parents[1] / "results" / "make_results.py"
REPORT_S = 60.0


@dataclass
class GridRun:
    algo: str
    seed: int
    root: Path
    arm: str = ""                         # an ablation arm's name ("": the grid has none)
    arm_sets: tuple[str, ...] = ()        # its --set overrides

    @property
    def name(self) -> str:
        return f"{self.algo}_seed{self.seed}" + (f"_{self.arm}" if self.arm else "")

    @property
    def dir(self) -> RunDir:
        return RunDir(self.root / self.name)

    def total(self, cfg: RunConfig) -> int:
        """The run's own learner.total_transitions once it has a config, else the grid's."""
        if self.dir.config.exists():
            return load_config(self.dir.config).learner.total_transitions
        return cfg.learner.total_transitions

    def transitions(self) -> int:
        """Transitions done: the newest checkpoint's (what a resume continues from)."""
        ckpts = self.dir.list_checkpoints()
        return ckpts[-1][0] if ckpts else 0

    def done(self, cfg: RunConfig) -> bool:
        return self.transitions() >= self.total(cfg)

    def running(self) -> bool:
        """Its learner serves now: a readiness marker whose process is alive (a clean stop removes
        the marker; one left by a killed learner names a dead pid)."""
        info = read_marker(self.dir.ready_marker("learner"))
        if not info or not isinstance(info.get("pid"), int):
            return False
        try:
            os.kill(info["pid"], 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True


def parse_arm(text: str) -> tuple[str, tuple[str, ...]]:
    """NAME=KEY=VALUE[,KEY=VALUE...] (or NAME= for the defaults) -> (NAME, sets)."""
    name, _, sets = text.partition("=")
    if not name or not name.replace("-", "").replace("_", "").isalnum():
        raise ConfigError(f"--arm {text!r}: expected NAME=KEY=VALUE[,KEY=VALUE...], NAME letters, digits, - or _")
    items = tuple(x for x in sets.split(",") if x)
    bad = [x for x in items if "=" not in x]
    if bad:
        raise ConfigError(f"--arm {text!r}: {bad[0]!r} is not KEY=VALUE")
    return name, items


def grid(root: Path, algos: list[str], seeds: list[int],
         arms: list[tuple[str, tuple[str, ...]]] | None = None) -> list[GridRun]:
    """Every algo x seed (x arm) of the grid, seed-major: seed 0 of every algorithm before seed 1,
    so the first comparison between the algorithms is there as early as the grid allows."""
    return [GridRun(a, s, root, arm, sets) for arm, sets in (arms or [("", ())]) for s in seeds for a in algos]


def shift_port(endpoint: str, offset: int) -> str:
    """PROTO/HOST:PORT with PORT + offset (a second run at once listens beside the configured ports)."""
    head, sep, port = endpoint.rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"endpoint {endpoint!r}: expected PROTO/HOST:PORT to give a second run ports of its own")
    return f"{head}:{int(port) + offset}"


def status_rows(runs: list[GridRun], cfg: RunConfig) -> list[dict]:
    """Per run: transitions done, the recent rate (while it runs), ETA, the newest evaluation."""
    rows = []
    for r in runs:
        total, done = r.total(cfg), r.transitions()
        st, rate, running = {}, None, r.running()
        try:
            st = json.loads(r.dir.status("learner").read_text())
            rate = st.get("transitions_per_s") if running else None
        except (FileNotFoundError, json.JSONDecodeError):
            pass
        now = max(done, int(st.get("transitions", 0) or 0))
        greedy = [h for h in read_history(r.dir.eval_history) if h.get("policy", "greedy") == "greedy"]
        last = max(greedy, key=lambda h: float(h.get("transitions") or 0), default=None)
        state = "done" if done >= total else ("running" if running else ("stopped" if now else "not started"))
        rows.append({"run": r.name, "state": state, "transitions": now, "total": total,
                     "rate": rate, "eta_s": (total - now) / rate if rate and now < total else None,
                     "last_eval": None if last is None else {k: last.get(k) for k in (
                         "nominal_transitions", "collision_free_share", "normalised_return", "cv_mean")}})
    return rows


def print_status(runs: list[GridRun], cfg: RunConfig, out=sys.stdout) -> None:
    print("| run | state | transitions | rate (/s) | ETA | newest evaluation |", file=out)
    print("| --- | --- | --- | --- | --- | --- |", file=out)
    for row in status_rows(runs, cfg):
        ev = row["last_eval"]
        ev_text = "-" if ev is None else (f"{int(float(ev['nominal_transitions'] or 0)):,}: collision-free "
                                          f"{float(ev['collision_free_share']):.2f}, normalised return "
                                          f"{float(ev['normalised_return']):.3f}")
        rate = "-" if row["rate"] is None else f"{row['rate']:.0f}"
        print(f"| {row['run']} | {row['state']} | {row['transitions']:,} / {row['total']:,} | {rate} | "
              f"{fmt_duration(row['eta_s'])} | {ev_text} |", file=out)


def train_argv(r: GridRun, slot: int, cfg_path: str | None, overrides: list[str], base: RunConfig) -> list[str]:
    argv = [sys.executable, "-m", "rpf.deploy.launcher", "--run-dir", str(r.dir.root), "--algo", r.algo,
            "--set", f"seed={r.seed}"]
    if cfg_path:
        argv += ["--config", cfg_path]
    for o in [*overrides, *r.arm_sets]:
        argv += ["--set", o]
    if slot:                                # a second run at once: the configured ports + 10 per slot
        for key in ("replay_listen", "learner_listen"):
            eps = ",".join(shift_port(e, 10 * slot) for e in getattr(base.transport, key))
            argv += ["--set", f"transport.{key}={eps}"]
        if base.metrics.base_port:
            argv += ["--set", f"metrics.base_port={base.metrics.base_port + 100 * slot}"]
    if r.dir.config.exists():
        argv.append("--resume")
    return argv


def pending(runs: list[GridRun], cfg: RunConfig) -> list[GridRun]:
    """The unfinished runs in the order they go: those already started first (what a grid run again
    was doing goes on before anything new starts), otherwise in grid order."""
    todo = [r for r in runs if not r.done(cfg)]
    return sorted(todo, key=lambda r: not r.dir.config.exists())


def run_grid(runs: list[GridRun], cfg: RunConfig, cfg_path: str | None, overrides: list[str], parallel: int,
             shutdown: ShutdownFlag) -> int:
    """Every unfinished run, `parallel` at a time; 0 when all are done."""
    todo = pending(runs, cfg)
    for r in runs:
        if r not in todo:
            log.info("%s: done (%d transitions)", r.name, r.transitions())
    active: dict[int, tuple[GridRun, subprocess.Popen]] = {}
    last_report = time.monotonic()
    failed: str | None = None
    while (todo or active) and not shutdown.requested and failed is None:
        for slot in range(parallel):
            if slot not in active and todo:
                r = todo.pop(0)
                r.dir.logs.mkdir(parents=True, exist_ok=True)
                argv = train_argv(r, slot, cfg_path, overrides, cfg)
                log.info("%s: %s (slot %d): %s", r.name, "resuming" if "--resume" in argv else "starting", slot,
                         " ".join(argv[1:]))
                with open(r.dir.logs / "rpf-train.out", "ab") as out:
                    active[slot] = (r, subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT))
        shutdown.wait(1.0)
        for slot, (r, proc) in list(active.items()):
            code = proc.poll()
            if code is None:
                continue
            del active[slot]
            if code == 0 and r.done(cfg):
                log.info("%s: finished (%d transitions)", r.name, r.transitions())
            elif not shutdown.requested:
                failed = f"{r.name}: rpf-train exited {code} at {r.transitions()} transitions (see {r.dir.logs})"
        if time.monotonic() - last_report > REPORT_S and active:
            last_report = time.monotonic()
            for row in status_rows([r for r, _ in active.values()], cfg):
                log.info("%s: %d/%d transitions, %s/s, ETA %s", row["run"], row["transitions"], row["total"],
                         "-" if row["rate"] is None else f"{row['rate']:.0f}", fmt_duration(row["eta_s"]))
    for _, proc in active.values():                 # a signal or a failure: stop the others cleanly
        proc.send_signal(signal.SIGINT)
    for r, proc in active.values():
        try:
            proc.wait(timeout=600)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.info("%s: stopped at %d transitions (run again to resume)", r.name, r.transitions())
    if failed:
        log.error("%s", failed)
        return 1
    return 0 if all(r.done(cfg) for r in runs) else shutdown.exit_code(130)


def make_results(runs: list[GridRun], out: str | None, episodes: int | None, bench: int | None = None) -> int:
    if not MAKE_RESULTS.exists():
        log.error("%s is not here (an installed package has no results/): run it from a clone", MAKE_RESULTS)
        return 1
    argv = [sys.executable, str(MAKE_RESULTS)]
    for r in runs:
        argv += [f"--{r.algo}", str(r.dir.root)]
    if any(r.arm for r in runs):
        log.error("the results come from a grid of algorithms x seeds, not of ablation arms: use --no-results")
        return 1
    if out:
        argv += ["--out", out]
    if episodes:
        argv += ["--episodes", str(episodes), "--no-gif"]
    if bench is not None:
        argv += ["--bench-instances", str(bench)]
    log.info("regenerating the results: %s", " ".join(argv[1:]))
    return subprocess.run(argv, env={**os.environ, "PYTHONPATH": str(MAKE_RESULTS.parent)}).returncode


def build_parser() -> argparse.ArgumentParser:
    p = config_parser("rpf-reproduce", __doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                      epilog=__doc__)
    p.add_argument("--root", default="runs/reproduce", help="where the grid's run directories go")
    p.add_argument("--algos", default="rpf,dqn", help=f"comma-separated, of {ALGOS}")
    p.add_argument("--seeds", default="0,1,2,3", help="comma-separated run seeds (default: the four of issue 37)")
    p.add_argument("--parallel", type=int, default=max(1, (os.cpu_count() or 1) // 4),
                   help="runs at once (default: one per 4 cores)")
    p.add_argument("--arm", action="append", default=[], metavar="NAME=KEY=VALUE[,KEY=VALUE]",
                   help="an ablation arm (repeatable): every algo x seed once per arm, in <algo>_seed<seed>_<NAME>")
    p.add_argument("--status", action="store_true", help="print where each run is, then exit")
    p.add_argument("--no-results", action="store_true", help="do not regenerate the results at the end")
    p.add_argument("--results-out", help="where make_results writes (default: results/)")
    p.add_argument("--results-episodes", type=int, help="make_results on the first N test episodes (quick grids)")
    p.add_argument("--results-bench", type=int, help="make_results' OOD benchmark: instances per family "
                                                     "(default 200; 0: none)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, cfg = parse_config(parser, argv)
    if cfg is None:
        return EXIT_BAD_CONFIG
    try:
        algos = [a for a in args.algos.split(",") if a]
        if not algos or any(a not in ALGOS for a in algos):
            raise ConfigError(f"--algos: expected some of {ALGOS}, got {args.algos!r}")
        try:
            seeds = [int(s) for s in args.seeds.split(",") if s]
        except ValueError:
            raise ConfigError(f"--seeds: expected comma-separated integers, got {args.seeds!r}") from None
        if not seeds or args.parallel < 1:
            raise ConfigError("--seeds needs at least one seed and --parallel at least 1")
        if args.results_bench is not None and args.results_bench < 0:
            raise ConfigError(f"--results-bench: expected 0 (none) or more, got {args.results_bench}")
    except ConfigError as e:
        return config_error(parser, e)
    try:
        arms = [parse_arm(a) for a in args.arm]
        load_config(args.config, [*args.overrides, *(x for _, sets in arms for x in sets)])   # every key exists
    except ConfigError as e:
        return config_error(parser, e)
    runs = grid(Path(args.root), algos, seeds, arms)
    if args.status:
        print_status(runs, cfg)
        return 0
    Path(args.root).mkdir(parents=True, exist_ok=True)
    setup_logging("reproduce", cfg.log_level, str(Path(args.root) / "reproduce.log"))
    shutdown = ShutdownFlag()
    log.info("grid of %d runs in %s, %d at a time", len(runs), args.root, args.parallel)
    code = run_grid(runs, cfg, args.config, args.overrides, args.parallel, shutdown)
    if code != 0:
        return code
    log.info("all %d runs done", len(runs))
    print_status(runs, cfg, sys.stderr)
    return 0 if args.no_results else make_results(runs, args.results_out, args.results_episodes, args.results_bench)


if __name__ == "__main__":
    sys.exit(main())
