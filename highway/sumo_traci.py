"""The TraCI backend: SUMO's own `sumo` program as a child process, driven over a socket.

Why a second backend: libsumo is SUMO linked into this process as a C++ singleton, so it runs
one simulation per process, and Gymnasium's check_env, SyncVectorEnv and Stable-Baselines3's
DummyVecEnv all make several envs in one process.  Every further env therefore runs the
`sumo` binary that the eclipse-sumo wheel ships (the same SUMO version as libsumo: the same
numbers, tests/test_env_backends.py compares them), started on a free loopback port and
ended with the env.

Why subscriptions: over a socket every TraCI call is a round trip (~100 us on this machine),
and the env's per-step read (position and speed of 26 vehicles) would be 52 of them.  Each
vehicle is subscribed to both values once per episode, and the simulation to its arrived and
colliding vehicles, so SUMO sends them all in its answer to the step: a step is two round
trips (setSpeed, simulationStep).  A subscribed vehicle must be unsubscribed before it is
removed (else the next step reports an error); one that arrives is dropped by SUMO itself.

`traci` (and `sumolib`, which it imports: ~0.15 s) is imported only when a TraCI env is made,
so processes that only use libsumo (the training actors) never load it.
"""
from __future__ import annotations

import importlib.util
import os
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

import traci
import traci.constants as tc

from rpf.highway.sumo_net import SumoStartError

START_TIMEOUT_S = 30.0
PORT_TRIES = 3
VEHICLE_VARS = (tc.VAR_POSITION, tc.VAR_SPEED)
SIM_VARS = (tc.VAR_ARRIVED_VEHICLES_NUMBER, tc.VAR_ARRIVED_VEHICLES_IDS, tc.VAR_COLLIDING_VEHICLES_IDS)
ERRORS = (traci.TraCIException, traci.FatalTraCIError)


class TraciStartError(SumoStartError):
    """The `sumo` program is missing or did not start serving TraCI."""


def sumo_binary() -> Path:
    """The `sumo` program of the installed eclipse-sumo wheel (found without importing it:
    importing `sumo` sets SUMO_HOME in this process's environment)."""
    spec = importlib.util.find_spec("sumo")
    if spec is None or spec.origin is None:
        raise TraciStartError("the TraCI backend needs the `sumo` program of the eclipse-sumo wheel, which is "
                              "not installed; install it with: pip install eclipse-sumo")
    exe = Path(spec.origin).parent / "bin" / "sumo"
    if not os.access(exe, os.X_OK):
        raise TraciStartError(f"the eclipse-sumo wheel has no runnable `sumo` program at {exe}; "
                              f"reinstall it with: pip install --force-reinstall eclipse-sumo")
    return exe


def free_port() -> int:
    """A TCP port that was free on 127.0.0.1 a moment ago (SUMO binds it next; a lost race is
    retried with another port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class TraciServer:
    """One `sumo` child process serving TraCI on a free loopback port, and its connection."""

    def __init__(self, log_path: Path):
        self.log_path = log_path
        self.proc: subprocess.Popen | None = None
        self.conn: Any = None
        self.owner_pid = os.getpid()

    def start(self, sumo_args: list[str]) -> Any:
        """Start `sumo sumo_args` and connect; returns the traci Connection."""
        exe = sumo_binary()
        env = dict(os.environ)
        env.setdefault("SUMO_HOME", str(exe.parent.parent))   # as the wheel's own `sumo` command sets it
        last = ""
        for _ in range(PORT_TRIES):
            port = free_port()
            with open(self.log_path, "ab") as log:
                # own session: a Ctrl-C in the terminal reaches Python, which closes the env; if
                # Python dies, SUMO sees its socket close and quits by itself
                self.proc = subprocess.Popen([str(exe), *sumo_args, "--remote-port", str(port)],
                                             stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                             env=env, start_new_session=True)
            self.conn = self._connect(port)
            if self.conn is not None:
                return self.conn
            last = self.log_tail()
            if "bind" not in last.lower() and "address" not in last.lower():
                break                              # not a lost port race: do not retry
        raise TraciStartError(f"SUMO ({exe}) did not start serving TraCI: {last or 'no message'}")

    def _connect(self, port: int) -> Any:
        """Poll until SUMO listens (~50 ms); None if it exited first."""
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            try:
                return traci.connect(port, numRetries=0, host="127.0.0.1", proc=self.proc)
            except traci.FatalTraCIError:
                pass                               # not listening yet
            except traci.TraCIException:
                return None                        # "TraCI server already finished"
            if self.proc.poll() is not None:
                return None
            time.sleep(0.005)
        self.kill()
        raise TraciStartError(f"SUMO did not accept a TraCI connection on port {port} within "
                              f"{START_TIMEOUT_S:.0f} s: {self.log_tail() or 'no message'}")

    def log_tail(self) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
        except FileNotFoundError:
            return ""
        return " | ".join(line.strip() for line in lines[-6:])[-800:]

    def close(self) -> None:
        """Ask SUMO to quit and wait for it; kill it if it does not.  In a forked child that
        inherited this object nothing is done: the simulation is its parent's."""
        if os.getpid() != self.owner_pid:
            return
        conn, self.conn = self.conn, None
        if conn is not None:
            try:
                conn.close(wait=False)             # the wait below has a time limit; traci's has none
            except (*ERRORS, OSError):
                pass                               # SUMO already gone: nothing to close
        if self.proc is not None:
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.kill()

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


class TraciVehicleCalls:
    """sumo_net.FastVehicleCalls for TraCI: the same calls, answered from subscriptions that
    SUMO sends with each step (see the module docstring).  A vehicle SUMO does not know raises
    traci.TraCIException, as its getter would."""

    private = False

    def __init__(self, conn: Any):
        veh = conn.vehicle
        self.add = veh.add
        self._results = veh.getSubscriptionResults
        self._subscribed = veh.getAllSubscriptionResults
        self._subscribe, self._unsubscribe = veh.subscribe, veh.unsubscribe
        conn.simulation.subscribe(SIM_VARS)
        self._sim = conn.simulation.getSubscriptionResults

    def get_position(self, vid: str) -> tuple[float, float]:
        try:
            return self._results(vid)[tc.VAR_POSITION]
        except KeyError:
            raise traci.TraCIException(f"Vehicle '{vid}' is not known.") from None

    def get_speed(self, vid: str) -> float:
        try:
            return self._results(vid)[tc.VAR_SPEED]
        except KeyError:
            raise traci.TraCIException(f"Vehicle '{vid}' is not known.") from None

    def arrived_number(self) -> int:
        return self._sim()[tc.VAR_ARRIVED_VEHICLES_NUMBER]

    def arrived_ids(self) -> tuple[str, ...]:
        return self._sim()[tc.VAR_ARRIVED_VEHICLES_IDS]

    def colliding_ids(self) -> tuple[str, ...]:
        return self._sim()[tc.VAR_COLLIDING_VEHICLES_IDS]

    def track(self, ids: list[str]) -> None:
        """Subscribe the episode's vehicles (SUMO answers each with its current values)."""
        for vid in ids:
            self._subscribe(vid, VEHICLE_VARS)

    def untrack(self) -> None:
        """Unsubscribe every subscribed vehicle still in the simulation, before they are removed."""
        for vid in list(self._subscribed()):
            self._unsubscribe(vid)
