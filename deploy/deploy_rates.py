"""Throughput of the training system, as plain processes and as the compose stack (make deploy-test).

Both run the same SETTINGS; a window of steady state (after STEADY_UPDATES learner updates)
gives transitions/s and updates/s from the learner's status file, and each role's CPU share
from /proc over the same window.  Why the CPU figures too: on a shared machine other work
takes cores at random, so wall-clock rates vary with it; the learner's CPU milliseconds per
update say whether a container itself costs anything.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from rpf.wire.transport import free_tcp_port

SETTINGS = {"replay.learning_starts": "2000", "replay.capacity": "100000", "learner.checkpoint_every": "2000",
            "learner.total_transitions": "100000000", "eval.n_episodes": "5"}
SERVICES = ("replay", "learner", "actor", "eval", "prometheus")
CHOSEN_SPLIT = "learner=1,replay=0,actor=0,eval=0,prometheus=0"
STEADY_UPDATES = 1000          # the window starts once the learner has done this many updates
TICK = os.sysconf("SC_CLK_TCK")


class CheckFailed(RuntimeError):
    """A deploy-test check did not pass (the message says which and why)."""


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def wait_for(pred: Callable[[], object], timeout: float, what: str, poll: float = 1.0) -> object:
    """pred()'s first true value, polling; CheckFailed after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() > deadline:
            raise CheckFailed(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll)


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, all its threads (host pids: podman runs rootful)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / TICK


@dataclass
class Rate:
    transitions_per_s: float
    updates_per_s: float
    cpu: dict[str, float]          # role -> share of one core over the window (actors summed)

    def line(self) -> str:
        per_update = 1000 * self.cpu.get("learner", float("nan")) / max(self.updates_per_s, 1e-9)
        per_transition = 1000 * sum(self.cpu.values()) / max(self.transitions_per_s, 1e-9)
        return (f"{self.transitions_per_s:.0f} transitions/s, {self.updates_per_s:.0f} updates/s; CPU % of a core: "
                + ", ".join(f"{r} {100 * c:.0f}" for r, c in sorted(self.cpu.items()))
                + f"; learner {per_update:.1f} CPU-ms per update, all roles {per_transition:.1f} CPU-ms per transition")


def measure(status: Path, window: float, alive: Callable[[], bool], pids: Callable[[], dict[str, int]]) -> Rate:
    """The rates over `window` seconds of steady state; `pids()` names each process (actor-0 ...)."""
    def ready() -> bool:
        if not alive():
            raise CheckFailed("the system stopped before the measuring window")
        return read_json(status).get("updates", 0) >= STEADY_UPDATES
    wait_for(ready, 300, f"{STEADY_UPDATES} learner updates")
    procs = pids()
    t0, s0, c0 = time.monotonic(), read_json(status), {n: cpu_seconds(p) for n, p in procs.items()}
    time.sleep(window)
    t1, s1, c1 = time.monotonic(), read_json(status), {n: cpu_seconds(p) for n, p in procs.items()}
    dt = t1 - t0
    cpu: dict[str, float] = {}
    for name in procs:
        role = re.sub(r"[-_]\d+$", "", name)
        cpu[role] = cpu.get(role, 0.0) + (c1[name] - c0[name]) / dt
    return Rate((s1["transitions"] - s0["transitions"]) / dt, (s1["updates"] - s0["updates"]) / dt, cpu)


def plain_rate(window: float, actors: int, cgroup: Path | None = None) -> Rate:
    """The same system as plain processes (rpf-train, with its evaluator), on loopback, no
    cpusets; all of them in `cgroup` (a cgroup v1 cpu group) if given."""
    with tempfile.TemporaryDirectory(prefix="rpf-plain-") as d:
        run = Path(d) / "run"
        sets = {**SETTINGS, "run_dir": str(run), "metrics.base_port": "0",
                "transport.replay_listen": f"tcp/127.0.0.1:{free_tcp_port()}",
                "transport.learner_listen": f"tcp/127.0.0.1:{free_tcp_port()}"}
        args = [sys.executable, "-m", "rpf.deploy.launcher", "--actors", str(actors)]
        for k, v in sets.items():
            args += ["--set", f"{k}={v}"]
        if cgroup is not None:       # join it first: every child rpf-train starts is then in it too
            args = ["sh", "-c", f'echo $$ > {cgroup}/cgroup.procs && exec "$@"', "sh", *args]
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

        def pids() -> dict[str, int]:
            log = (run / "logs" / "train.log").read_text()
            return {n: int(p) for n, p in re.findall(r"started (\S+) \(pid (\d+)\)", log)}
        try:
            return measure(run / "status" / "learner.json", window, lambda: proc.poll() is None, pids)
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(120)


@contextlib.contextmanager
def stack_weight_cgroup() -> Iterator[Path | None]:
    """A cpu cgroup beside podman's libpod_parent (cgroup v1, this machine), or None elsewhere.

    Why: podman puts every container under libpod_parent, which as a whole weighs as much as
    ONE process of the root group (cpu.shares 1024).  Where other work runs (this machine is
    shared), plain processes in the root group each get that weight, so plain vs containers
    would compare the scheduler, not the containers.  Plain processes in a group of their own
    (same shares) compete as the stack does."""
    parent = Path("/sys/fs/cgroup/cpu/libpod_parent")
    if not (parent / "cpu.shares").exists():
        yield None
        return
    group = parent.parent / f"rpf_plain_{os.getpid()}"
    group.mkdir()
    try:
        (group / "cpu.shares").write_text((parent / "cpu.shares").read_text())
        yield group
    finally:
        group.rmdir()


def split_env(split: str) -> dict[str, str]:
    """'learner=1,replay=0,...' -> the RPF_CPUS_* variables of docker-compose.yml."""
    env = {}
    for item in split.split(","):
        name, _, cpus = item.partition("=")
        if name.strip() not in SERVICES or not re.fullmatch(r"[0-9][0-9,-]*", cpus.strip()):
            raise ValueError(f"cpuset split: {item!r} is not SERVICE=CPUS with SERVICE one of {SERVICES}")
        env[f"RPF_CPUS_{name.strip().upper()}"] = cpus.strip()
    return env


def stack_env(split: str) -> dict[str, str]:
    """docker-compose.yml's variables for a run with SETTINGS and cpuset `split`."""
    sets = " ".join(f"--set {k}={v}" for k, v in SETTINGS.items())
    return {"RPF_SET": sets, "RPF_PROMETHEUS_PORT": str(free_tcp_port()), **split_env(split)}
