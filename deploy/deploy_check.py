"""`make deploy-test`: the compose stack under podman for a few minutes, and its figures.

1. images: deploy/build_image.sh (a debootstrap base once, then podman's layer cache);
2. plain processes: rpf-train with SETTINGS, transitions/s over a steady-state window, then the
   same inside one cgroup weighing what podman's whole container group weighs (deploy_rates.py);
3. the stack (deploy/docker-compose.yml, ACTORS replicas), same SETTINGS, same window: transitions/s;
4. Prometheus in the stack scrapes every role (all targets up, rpf_* series from each job);
5. the learner's process SIGKILLed: restarted by its restart policy, healthy again, training goes on;
6. `down`: every container exits 0 within its stop_grace_period, the final checkpoint holds the
   last status, the replay snapshot was written, the readiness markers are gone.
Exit 0 when every check passed, else 1 naming what failed.  --splits measures other cpusets.
Stack mechanics (docker-compose against podman's API, health checks): deploy/podman_stack.py.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from rpf.deploy.deploy_rates import (
    CHOSEN_SPLIT,
    CheckFailed,
    Rate,
    measure,
    plain_rate,
    read_json,
    stack_env,
    stack_weight_cgroup,
    wait_for,
)
from rpf.deploy.podman_stack import DEPLOY, PodmanStack, StackError


def say(msg: str) -> None:
    print(f"deploy-test: {msg}", flush=True)


def up(stack: PodmanStack, actors: int) -> None:
    stack.compose("up", "-d", "--no-build", "--scale", f"actor={actors}", timeout=600)


def check_prometheus(stack: PodmanStack, actors: int) -> None:
    """Every target up (the actors found through DNS), rpf_* series from every job."""
    url = f"http://127.0.0.1:{stack.env['RPF_PROMETHEUS_PORT']}/api/v1"

    def get(path: str) -> dict:
        with urllib.request.urlopen(url + path, timeout=5) as r:
            return json.load(r)["data"]

    def all_up() -> list[dict] | None:
        try:
            targets = get("/targets")["activeTargets"]
        except OSError:
            return None
        jobs = [t["labels"]["job"] for t in targets if t["health"] == "up"]
        ok = all(j in jobs for j in ("replay", "learner", "eval")) and jobs.count("actor") == actors
        return targets if ok and len(jobs) == len(targets) else None
    try:
        targets = wait_for(all_up, 90, f"Prometheus to scrape every role ({actors} actors)", poll=3)
    except CheckFailed:
        shown = [(t["labels"]["job"], t["scrapeUrl"], t["health"], t["lastError"])
                 for t in get("/targets")["activeTargets"]]
        raise CheckFailed(f"Prometheus targets not all up: {shown}") from None
    query = urllib.request.quote('count by (job) ({__name__=~"rpf_.+"})')
    series = {r["metric"]["job"]: int(r["value"][1]) for r in get(f"/query?query={query}")["result"]}
    say(f"Prometheus (127.0.0.1:{stack.env['RPF_PROMETHEUS_PORT']}) scrapes {len(targets)} targets, all up: "
        + ", ".join(f"{t['labels']['job']} {t['scrapeUrl']}" for t in targets))
    say(f"rpf_* series per job: {series}")
    if set(series) != {"replay", "learner", "eval", "actor"}:
        raise CheckFailed(f"not every job exports rpf_* series: {series}")


def kill_and_restart(stack: PodmanStack, status: Path) -> None:
    """SIGKILL the learner's process from outside; its restart policy must bring it back."""
    name = stack.containers("learner")[0]
    wait_for(lambda: list((status.parent.parent / "checkpoints").glob("ckpt_*.pt")), 300,
             "a first checkpoint (the restarted learner resumes from it)")
    before = stack.inspect(name)
    pid, restarts = before["State"]["Pid"], before.get("RestartCount", 0)
    transitions = read_json(status).get("transitions", 0)
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)

    def restarted() -> bool:
        st = stack.inspect(name)
        return st["State"]["Running"] and st["State"]["Pid"] not in (0, pid) and st.get("RestartCount", 0) > restarts
    wait_for(restarted, 60, "the learner's restart", poll=0.2)
    t_run = time.monotonic() - t0
    wait_for(lambda: stack.inspect(name)["State"].get("Health", {}).get("Status") == "healthy", 180,
             "the restarted learner to be healthy", poll=0.5)
    t_healthy = time.monotonic() - t0
    wait_for(lambda: read_json(status).get("transitions", 0) > transitions + 500, 180, "training to go on")
    logs = stack.logs(name, since="5m")
    resumed = [line for line in logs.splitlines() if "resumed from" in line or "starting fresh" in line]
    say(f"SIGKILL of the learner (pid {pid}): running again after {t_run:.1f} s (restart count "
        f"{restarts} -> {stack.inspect(name).get('RestartCount')}), healthy after {t_healthy:.1f} s, "
        f"training went on past {transitions} transitions")
    say(f"  {resumed[-1].split(': ', 1)[-1] if resumed else 'no resume line in its log'}")


def down_cleanly(stack: PodmanStack, vol: Path) -> None:
    t0 = time.time()
    stack.down()
    took = time.time() - t0
    codes = stack.died_events(t0 - 1)
    say(f"down: {took:.1f} s; exit codes {dict(codes)}")
    # a clean stop on `down`'s SIGTERM exits 128 + 15 (common/shutdown.py); 0 would be a finished learner
    bad = {n: c for n, c in codes if c not in (0, 128 + signal.SIGTERM)}
    if bad:
        raise CheckFailed(f"containers did not stop cleanly: {bad}")
    last = read_json(vol / "status" / "learner.json").get("transitions")
    ckpts = sorted((vol / "checkpoints").glob("ckpt_*.pt"))
    snap = vol / "replay" / "snapshot.bin"
    markers = sorted(p.name for p in (vol / "status").glob("*.ready"))
    say(f"  final checkpoint {ckpts[-1].name if ckpts else None} (last status: {last} transitions); "
        f"replay snapshot {snap.stat().st_size / 1e6:.1f} MB written {snap.stat().st_mtime - t0:+.1f} s after "
        f"down began; readiness markers left: {markers or 'none'}")
    if not ckpts or ckpts[-1].name != f"ckpt_{last:010d}.pt" or snap.stat().st_mtime < t0 or markers:
        raise CheckFailed("down did not leave a final checkpoint, a fresh snapshot and no markers")


def stack_run(split: str, window: float, actors: int, full: bool) -> Rate:
    """One stack run: rate over the window; with `full` also the Prometheus, SIGKILL and down checks."""
    with PodmanStack(f"rpfdt{os.getpid()}", stack_env(split)) as stack:
        try:
            up(stack, actors)
            vol = stack.volume_dir("run")
            status = vol / "status" / "learner.json"
            learner = stack.containers("learner")[0]

            def pids() -> dict[str, int]:      # host pids of each container's process, by service
                names = [n for n in stack.containers() if "prometheus" not in n]
                return {n.split("_", 1)[1]: stack.inspect(n)["State"]["Pid"] for n in names}
            rate = measure(status, window, lambda: stack.inspect(learner)["State"]["Status"] != "exited", pids)
            if full:
                check_prometheus(stack, actors)
                kill_and_restart(stack, status)
                down_cleanly(stack, vol)
            return rate
        finally:
            stack.down("-v", "--remove-orphans")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="deploy-test", description=__doc__.splitlines()[0])
    p.add_argument("--window", type=float, default=60, help="seconds of steady state measured per run (60)")
    p.add_argument("--actors", type=int, default=2, help="actor replicas and rpf-train actors (2)")
    p.add_argument("--split", default=CHOSEN_SPLIT, help=f"the stack's cpusets (default {CHOSEN_SPLIT})")
    p.add_argument("--splits", default="", help="';'-separated cpuset splits to measure as well, "
                   "e.g. 'learner=1,replay=1,actor=0,eval=0,prometheus=0'")
    p.add_argument("--no-build", action="store_true", help="use the images as they are")
    a = p.parse_args(argv)
    if a.window <= 0 or a.actors < 1:
        p.error(f"--window must be > 0 and --actors >= 1, got {a.window} and {a.actors}")
    try:
        stack_env(a.split), [stack_env(x) for x in a.splits.split(";") if x.strip()]
    except ValueError as e:
        p.error(str(e))
    try:
        if not a.no_build:
            subprocess.run([str(DEPLOY / "build_image.sh")], check=True)
        say(f"{a.actors} actors, evaluator on, windows of {a.window:.0f} s, run back to back")
        plain = plain_rate(a.window, a.actors)
        say(f"plain processes (rpf-train, no cpusets): {plain.line()}")
        with stack_weight_cgroup() as group:
            if group is not None:
                fair = plain_rate(a.window, a.actors, group)
                say(f"plain processes in one cgroup with the stack's weight: {fair.line()}")
        ours = stack_run(a.split, a.window, a.actors, full=True)
        say(f"containers ({a.split}): {ours.line()}")
        say(f"containers / plain processes = {ours.transitions_per_s / max(plain.transitions_per_s, 1e-9):.2f}"
            + (f"; / plain in one cgroup = {ours.transitions_per_s / max(fair.transitions_per_s, 1e-9):.2f}"
               if group is not None else ""))
        for split in filter(None, (x.strip() for x in a.splits.split(";"))):
            r = stack_run(split, a.window, a.actors, full=False)
            say(f"containers ({split}): {r.line()} "
                f"({r.transitions_per_s / max(ours.transitions_per_s, 1e-9):.2f} x {a.split})")
    except (CheckFailed, StackError, subprocess.CalledProcessError) as e:
        say(f"FAILED: {e}")
        return 1
    say("passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
