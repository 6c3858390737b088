"""deploy/docker-compose.yml on podman, on a machine with no Docker engine (this project's).

    python -m rpf.deploy.podman_stack up [--actors N] [--project P]   run the stack until Ctrl-C, then `down`

Why docker-compose against podman's Docker-compatible API rather than podman-compose: Debian's
podman-compose 1.0.3 silently drops `cpuset`, `stop_grace_period` and `--scale` (read in its
source), so what ran would not be what the file says.  Debian's docker-compose 1.29 (the one CI
validates the file with) honours all of them through `podman system service`.  Two gaps of
podman 4.3 here are filled by `PodmanStack`: its settings (runc, lowered ulimits: docs/deployment.md)
come from deploy/containers.conf via CONTAINERS_CONF, and, with no systemd to schedule health
checks, a thread runs `podman healthcheck run` on the project's containers every few seconds
(so `depends_on: condition: service_healthy` works).  Restart policies need nothing: conmon and
podman restart a container whose process dies.  Needs root, podman, runc and docker-compose.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from rpf.common.logs import setup_logging
from rpf.common.shutdown import ShutdownFlag

log = logging.getLogger(__name__)
DEPLOY = Path(__file__).resolve().parent
COMPOSE_FILE = DEPLOY / "docker-compose.yml"
CONTAINERS_CONF = DEPLOY / "containers.conf"
HEALTH_TICK_S = 5.0
TOOLS = {"podman": "podman", "runc": "runc", "docker-compose": "docker-compose"}


class StackError(RuntimeError):
    """The stack could not be started or driven (a missing tool, a failing compose command)."""


def missing_tools() -> list[str]:
    """Debian packages to install before a stack can run here (empty: none)."""
    return [pkg for tool, pkg in TOOLS.items() if shutil.which(tool) is None]


class PodmanStack:
    """One compose project on podman: its API service, docker-compose calls, health checks."""

    def __init__(self, project: str, env: dict[str, str] | None = None,
                 compose_files: Sequence[Path] = (COMPOSE_FILE,)):
        if missing_tools():
            raise StackError(f"needs {' '.join(missing_tools())} (apt-get install them)")
        if os.geteuid() != 0:
            raise StackError("podman here runs rootful: run as root")
        self.project, self.compose_files = project, list(compose_files)
        self._tmp = Path(tempfile.mkdtemp(prefix=f"{project}-"))
        self.socket = self._tmp / "podman.sock"
        self.env = {**os.environ, "CONTAINERS_CONF": os.environ.get("CONTAINERS_CONF", str(CONTAINERS_CONF)),
                    "DOCKER_HOST": f"unix://{self.socket}", "COMPOSE_PROJECT_NAME": project,
                    **(env or {})}
        self._service: subprocess.Popen | None = None
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick_health, name="health", daemon=True)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the API service on a socket of our own and the health-check thread."""
        self._service = subprocess.Popen(["podman", "system", "service", "--time=0", f"unix://{self.socket}"],
                                         env=self.env, stdout=subprocess.DEVNULL,
                                         stderr=open(self._tmp / "service.log", "w"))
        deadline = time.monotonic() + 30
        while not self.socket.exists():
            if self._service.poll() is not None or time.monotonic() > deadline:
                raise StackError(f"podman system service did not start: {(self._tmp / 'service.log').read_text()}")
            time.sleep(0.1)
        self._ticker.start()

    def close(self) -> None:
        """Stop the health checks and the API service (containers are the caller's: `down`)."""
        self._stop.set()
        if self._ticker.is_alive():
            self._ticker.join(HEALTH_TICK_S + 30)
        if self._service is not None and self._service.poll() is None:
            self._service.terminate()
            try:
                self._service.wait(30)
            except subprocess.TimeoutExpired:
                self._service.kill()
                self._service.wait()
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> PodmanStack:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ commands
    def compose(self, *args: str, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
        """docker-compose -f FILE... ARGS against podman; StackError on failure if `check`."""
        files = [a for f in self.compose_files for a in ("-f", str(f))]
        cmd = ["docker-compose", *files, "--ansi", "never", *args]
        res = subprocess.run(cmd, env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and res.returncode != 0:
            raise StackError(f"docker-compose {' '.join(args)} failed ({res.returncode}): "
                             f"{(res.stderr or res.stdout)[-2000:]}")
        return res

    def down(self, *args: str, timeout: float = 900) -> subprocess.CompletedProcess:
        """`docker-compose down ARGS`, and once more if containers are left.  Why: compose
        removes the stopped containers in parallel, and podman refuses to remove replay while
        the learner, which joined replay's IPC namespace (`ipc: service:replay`), still exists;
        the second pass finds the learner gone and takes replay, the network and volumes."""
        res = self.compose("down", *args, timeout=timeout, check=False)
        if self.containers():
            res = self.compose("down", *args, timeout=timeout, check=False)
        if res.returncode != 0 or self.containers():
            raise StackError(f"docker-compose down left {self.containers()}: {res.stderr[-2000:]}")
        return res

    def podman(self, *args: str, timeout: float = 60, check: bool = True) -> str:
        res = subprocess.run(["podman", *args], env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and res.returncode != 0:
            raise StackError(f"podman {' '.join(args)} failed ({res.returncode}): {res.stderr[-2000:]}")
        return res.stdout

    def containers(self, service: str | None = None) -> list[str]:
        """Names of the project's containers (of one service), running or not."""
        args = ["ps", "-a", "--format", "{{.Names}}", "--filter", f"label=com.docker.compose.project={self.project}"]
        if service:
            args += ["--filter", f"label=com.docker.compose.service={service}"]
        return sorted(self.podman(*args).split())

    def logs(self, name: str, since: str = "10m") -> str:
        """A container's output (podman passes the container's stderr through on its own)."""
        res = subprocess.run(["podman", "logs", "--since", since, name], env=self.env, capture_output=True,
                             text=True, timeout=60)
        return res.stdout + res.stderr

    def inspect(self, name: str) -> dict:
        return json.loads(self.podman("inspect", name))[0]

    def volume_dir(self, volume: str) -> Path:
        """Where the project's named `volume` lies on this host (podman runs rootful)."""
        return Path(json.loads(self.podman("volume", "inspect", f"{self.project}_{volume}"))[0]["Mountpoint"])

    def died_events(self, since: float) -> list[tuple[str, int]]:
        """(container, exit code) of every container of the project that ended since `since`
        (podman leaves the exit code out of the event when it is 0)."""
        out = self.podman("events", "--stream=false", "--since", str(int(since)), "--filter", "event=died",
                          "--filter", f"label=com.docker.compose.project={self.project}", "--format", "json")
        return [(e["Name"], int(e.get("ContainerExitCode", 0))) for e in map(json.loads, out.splitlines())]

    def _tick_health(self) -> None:
        """What systemd timers do for podman elsewhere: run each container's health check."""
        while not self._stop.wait(HEALTH_TICK_S):
            try:
                for name in self.podman("ps", "--format", "{{.Names}}", "--filter",
                                        f"label=com.docker.compose.project={self.project}").split():
                    if self.inspect(name)["Config"].get("Healthcheck"):
                        self.podman("healthcheck", "run", name, check=False)
            except (StackError, subprocess.TimeoutExpired, json.JSONDecodeError, IndexError) as e:
                log.debug("health tick: %s", e)     # a container going away mid-tick


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="podman_stack", description=__doc__.splitlines()[0])
    p.add_argument("command", choices=["up"], help="up: start the stack, keep its health checks, `down` on Ctrl-C")
    p.add_argument("--actors", type=int, default=2, help="actor replicas (default 2)")
    p.add_argument("--project", default="rpf", help="compose project name (default rpf)")
    p.add_argument("--volumes", action="store_true", help="with the final down: remove the named volumes too")
    args = p.parse_args(argv)
    setup_logging("stack", "INFO")
    if args.actors < 1:
        log.error("--actors must be >= 1, got %d", args.actors)
        return 2
    shutdown = ShutdownFlag()
    try:
        with PodmanStack(args.project) as stack:
            try:
                stack.compose("up", "-d", "--no-build", "--scale", f"actor={args.actors}")
                log.info("stack %s up: %s; Ctrl-C stops it", args.project, ", ".join(stack.containers()))
                while not shutdown.wait(3600):
                    pass
            finally:
                log.info("stopping the stack (final checkpoint and snapshot first)")
                stack.down(*(["-v"] if args.volumes else []))
    except StackError as e:
        log.error("%s", e)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
