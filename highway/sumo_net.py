"""The SUMO road networks: generated once with `netconvert`, shipped as data.

libsumo has no `netconvert`, so the `.net.xml` files for the default geometry are generated
by `main()` here (with eclipse-sumo's `netconvert`) and shipped in `highway/data/`; runtime
never needs netconvert for the default config.  A config with another geometry (lanes,
lane width, length) is generated on first use into a cache folder, which does need
eclipse-sumo; without it the error says how to get it.

Two networks, both a straight road along +x starting at x = 0:
  - "oneway": edge `highway`, `n_lanes` lanes (training, SPEC §1);
  - "twoway": the same plus edge `oncoming` (x from road_length to 0) with one lane,
    on the left of the forward lanes (the out-of-distribution 'oncoming' case, SPEC §4).
Lane 0 is the rightmost lane of each edge.  Run `python -m rpf.highway.sumo_net` to
regenerate the shipped files.

`SumoSimulation` starts SUMO with every option of SPEC §1, on one of two backends that give
the same numbers: libsumo (SUMO in this process, a C++ singleton: one simulation per process)
or TraCI (the eclipse-sumo wheel's `sumo` program as a child process, highway/sumo_traci.py).
By default the first simulation of a process takes libsumo and every further one TraCI; asking
for libsumo while another simulation holds it raises SimulationBusyError instead of silently
sharing or corrupting the first.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import os
import shutil
import subprocess
import sys
import tempfile
import weakref
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

DATA_DIR = Path(__file__).resolve().parent / "data"
FORWARD_EDGE = "highway"
ONCOMING_EDGE = "oncoming"
ONCOMING_LANES = 1
ROAD_SPEED_LIMIT = 100.0   # m/s; a car's desired speed is its speedFactor times this
NETWORKS = ("oneway", "twoway")
INSTALL_HINT = "pip install eclipse-sumo libsumo"


class NetworkError(RuntimeError):
    """A network file cannot be found or generated."""


def network_filename(network: str, n_lanes: int, lane_width: float, road_length: float) -> str:
    """File name that encodes the geometry, so a stale file is never used for another config."""
    if network not in NETWORKS:
        raise NetworkError(f"unknown network {network!r}; expected one of {NETWORKS}")
    return f"highway_{network}_{n_lanes}x{lane_width:g}m_{road_length:g}m.net.xml"


def _plain_xml(network: str, n_lanes: int, lane_width: float, road_length: float) -> tuple[str, str]:
    nodes = (
        "<nodes>\n"
        '  <node id="start" x="0.0" y="0.0" type="priority"/>\n'
        f'  <node id="end" x="{road_length:.2f}" y="0.0" type="priority"/>\n'
        "</nodes>\n"
    )
    edges = [
        f'  <edge id="{FORWARD_EDGE}" from="start" to="end" numLanes="{n_lanes}" '
        f'width="{lane_width}" speed="{ROAD_SPEED_LIMIT}" spreadType="right"/>'
    ]
    if network == "twoway":
        edges.append(
            f'  <edge id="{ONCOMING_EDGE}" from="end" to="start" numLanes="{ONCOMING_LANES}" '
            f'width="{lane_width}" speed="{ROAD_SPEED_LIMIT}" spreadType="right"/>'
        )
    return nodes, "<edges>\n" + "\n".join(edges) + "\n</edges>\n"


def generate_network(out_path: Path, network: str, n_lanes: int, lane_width: float,
                     road_length: float, netconvert: str | None = None) -> Path:
    """Write the network with netconvert (needs eclipse-sumo); returns `out_path`."""
    if n_lanes < 1 or lane_width <= 0 or road_length <= 0:
        raise NetworkError(f"bad geometry: n_lanes={n_lanes}, lane_width={lane_width}, "
                           f"road_length={road_length}")
    exe = netconvert or shutil.which("netconvert") or _netconvert_next_to_python()
    if exe is None:
        raise NetworkError(f"netconvert not found, needed to build {out_path.name}; "
                           f"install SUMO's tools with: {INSTALL_HINT}")
    nodes, edges = _plain_xml(network, n_lanes, lane_width, road_length)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        nod, edg = Path(tmp, "road.nod.xml"), Path(tmp, "road.edg.xml")
        nod.write_text(nodes)
        edg.write_text(edges)
        tmp_out = Path(tmp, out_path.name)
        cmd = [exe, "--node-files", str(nod), "--edge-files", str(edg), "--output-file", str(tmp_out),
               "--offset.disable-normalization", "true", "--no-turnarounds", "true",
               "--no-internal-links", "true", "--output.street-names", "false",
               "--precision", "2", "--xml-validation", "never", "--no-warnings", "true"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise NetworkError(f"netconvert failed ({proc.returncode}) for {out_path.name}: "
                               f"{proc.stderr.strip() or proc.stdout.strip()}")
        # Drop the header comment (it names tmp paths and the date) so the file is reproducible.
        text = tmp_out.read_text()
        start = text.find("<net ")
        # write-then-rename: processes generating the same file at once never see half of it
        part = out_path.with_name(f"{out_path.name}.{os.getpid()}.part")
        part.write_text('<?xml version="1.0" encoding="UTF-8"?>\n' + text[start:])
        os.replace(part, out_path)
    return out_path


def _netconvert_next_to_python() -> str | None:
    cand = Path(sys.executable).with_name("netconvert")
    return str(cand) if cand.exists() else None


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rpf-highway" / "networks"


def network_path(network: str, n_lanes: int, lane_width: float, road_length: float) -> Path:
    """Path of the network file for this geometry: shipped file, cached file, or newly generated."""
    name = network_filename(network, n_lanes, lane_width, road_length)
    for path in (DATA_DIR / name, _cache_dir() / name):
        if path.exists():
            return _checked(path)
    try:
        return _checked(generate_network(_cache_dir() / name, network, n_lanes, lane_width, road_length))
    except NetworkError as e:
        raise NetworkError(f"no shipped network {name} for this geometry, and generating it "
                           f"failed: {e}") from e


def _checked(path: Path) -> Path:
    """libsumo 1.28 crashes the process (segfault) on malformed XML: parse it first (~1 ms)."""
    try:
        root = ElementTree.parse(path).getroot()
    except ElementTree.ParseError as e:
        raise NetworkError(f"{path} is not a valid network file ({e}); delete it to regenerate, "
                           f"or reinstall the package") from e
    if root.tag != "net":
        raise NetworkError(f"{path} is not a valid network file (root <{root.tag}>, expected <net>)")
    return path


class SumoStartError(RuntimeError):
    """libsumo or the `sumo` program is missing, or SUMO refused to start."""


class SimulationBusyError(RuntimeError):
    """libsumo was asked for while another simulation holds it in this process."""


_active: weakref.ref | None = None   # the SumoSimulation holding libsumo, if any
BACKENDS = ("auto", "libsumo", "traci")


def import_libsumo() -> Any:
    try:
        import libsumo
    except ImportError as e:
        raise SumoStartError(f"libsumo is not importable ({e}); install SUMO with: {INSTALL_HINT}") from e
    return libsumo


def vtypes_xml(cfg: Any) -> str:
    """The vehicle types: 'car' (surrounding traffic), 'ego' (agent-driven: SUMO never acts
    on it, speed/lane-change modes 0) and 'ego_sumo' (the SUMO driver baseline: same truck,
    tau = t_gap).  Krauss sigma 0, LC2013 with strategic changes off and no cooperation; as in
    the authors' code (SPEC §5) no pull to the right (lcKeepRight 0) and the same wish to
    overtake on either side (lcSpeedGainRight 1, SUMO's default being 0.1)."""
    common = ('sigma="0" speedFactor="1" speedDev="0" carFollowModel="Krauss" '
              'laneChangeModel="LC2013" lcStrategic="-1" lcCooperative="0" '
              'lcKeepRight="0" lcSpeedGainRight="1.0"')
    car = (f'<vType id="car" vClass="passenger" length="{cfg.car_length}" width="{cfg.car_width}" '
           f'minGap="{cfg.min_gap}" accel="{cfg.car_accel}" decel="{cfg.car_decel}" '
           f'emergencyDecel="{cfg.car_emergency_decel}" tau="{cfg.car_tau}" '
           f'maxSpeed="{ROAD_SPEED_LIMIT}" {common}/>')
    truck = (f'vClass="trailer" length="{cfg.ego_length}" width="{cfg.ego_width}" minGap="{cfg.min_gap}" '
             f'accel="{cfg.ego_accel}" decel="{cfg.ego_decel}" emergencyDecel="{cfg.ego_emergency_decel}" '
             f'maxSpeed="{cfg.ego_v_max}" {common}')
    return (f'<additional>\n  {car}\n  <vType id="ego" tau="{cfg.car_tau}" {truck}/>\n'
            f'  <vType id="ego_sumo" tau="{cfg.t_gap}" {truck}/>\n</additional>\n')


def sumo_options(cfg: Any, net_file: Path, additional_file: Path) -> list[str]:
    """SPEC §1's options, plus: collisions = physical overlap (mingap-factor 0), our vehicles
    inserted exactly as given (insertion checks off), no teleports, fixed seed, quiet."""
    return ["-n", str(net_file), "-a", str(additional_file),
            "--step-length", str(cfg.step_length), "--lanechange.duration", str(cfg.lc_duration),
            "--lanechange.overtake-right", "true", "--collision.action", "warn",
            "--collision.mingap-factor", "0", "--insertion-checks", "none",
            "--time-to-teleport", "-1", "--seed", str(cfg.sumo_seed), "--begin", "0", "--end", "1e12",
            "--no-warnings", "true", "--no-step-log", "true", "--duration-log.disable", "true",
            "--xml-validation", "never"]


class SumoSimulation:
    """One SUMO simulation on one of NETWORKS, with routes 'fwd' and 'onc', on a backend:
    "libsumo" (SUMO in this process: fastest, but one per process), "traci" (the eclipse-sumo
    `sumo` program as a child process on a free loopback port: any number, highway/sumo_traci.py)
    or "auto" (libsumo while no other simulation holds it in this process, else TraCI).
    `ls` is the backend's API (the libsumo module or a traci Connection; the same calls),
    `errors` its exception types, `fast` its per-step calls."""

    def __init__(self, cfg: Any, network: str = "oneway", backend: str = "auto"):
        global _active
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        busy = _active is not None and _active() is not None
        if backend == "auto":
            backend = "traci" if busy else "libsumo"
        elif backend == "libsumo" and busy:
            raise SimulationBusyError(
                "a libsumo simulation is already open in this process (libsumo runs one per process); "
                "close() the other HighwayEnv first, or make this one with backend='traci' (or 'auto')")
        self.backend = backend
        self.cfg = cfg
        self._tmp = tempfile.TemporaryDirectory(prefix="rpf-sumo-")
        self._types = Path(self._tmp.name, "vtypes.add.xml")
        self._types.write_text(vtypes_xml(cfg))
        self.network = ""
        self._closed = False
        self._server: Any = None
        try:
            if backend == "libsumo":
                self.ls = import_libsumo()
                self.errors = (self.ls.TraCIException, self.ls.FatalTraCIError)
                _active = weakref.ref(self)
            else:
                sumo_traci = import_traci_backend()
                self._server = sumo_traci.TraciServer(Path(self._tmp.name, "sumo.log"))
                self.errors = sumo_traci.ERRORS
            self._start(network)
        except BaseException:
            self.close()
            raise
        self._finalizer = weakref.finalize(self, _release, getattr(self, "ls", None), self._server, self._tmp,
                                           os.getpid())

    def _start(self, network: str) -> None:
        net = network_path(network, self.cfg.n_lanes, self.cfg.lane_width, self.cfg.road_length)
        opts = sumo_options(self.cfg, net, self._types)
        try:
            if self.network:
                self.ls.load(opts)
            elif self._server is None:
                self.ls.start(["sumo", *opts])
            else:
                self.ls = self._server.start(opts)
            self.ls.route.add("fwd", [FORWARD_EDGE])     # (TraCI: SUMO loads the files only now)
            if network == "twoway":
                self.ls.route.add("onc", [ONCOMING_EDGE])
            shape = self.ls.lane.getShape(f"{FORWARD_EDGE}_0")
        except self.errors as e:
            said = f" (SUMO said: {self._server.log_tail()})" if self._server is not None else ""
            raise SumoStartError(f"SUMO ({self.backend}) failed to start on {net.name}: {e}{said}. If SUMO is "
                                 f"missing or broken, install it with: {INSTALL_HINT}") from e
        self.network = network
        self.lane0_y = float(shape[0][1])   # world y of the rightmost forward lane's centre
        if self._server is None:
            self.fast = FastVehicleCalls(self.ls)
        else:
            self.fast = import_traci_backend().TraciVehicleCalls(self.ls)

    def use_network(self, network: str) -> None:
        """Reload SUMO on `network` if it is not the one loaded (a few ms; all vehicles go)."""
        if network != self.network:
            self._start(network)

    def close(self) -> None:
        global _active
        if self._closed:
            return
        self._closed = True
        if _active is not None and _active() is self:
            _active = None
        finalizer = getattr(self, "_finalizer", None)
        if finalizer is not None:
            finalizer()
        else:
            _release(getattr(self, "ls", None), self._server, self._tmp, os.getpid())


class FastVehicleCalls:
    """The per-step/per-reset vehicle calls, bound once.  libsumo.vehicle.getPosition,
    getSpeed and add are Python wrappers around functions of the compiled `libsumo._libsumo`
    (add also str()s every argument); with 26 vehicles these wrappers are ~3% of an episode,
    so the compiled functions are called directly (same results and exceptions: the wrappers
    only forward).  `add` takes the depart values already as strings, formatted as the public
    add would (str() of each argument).  Any private name missing (another libsumo build):
    the public calls, with the same signatures."""

    def __init__(self, ls: Any):
        private = getattr(ls, "_libsumo", None)
        names = ("vehicle_getPosition", "vehicle_getSpeed", "vehicle_add")
        self.private = private is not None and all(hasattr(private, n) for n in names)
        if self.private:
            self.get_position = private.vehicle_getPosition
            self.get_speed = private.vehicle_getSpeed
            self.add = private.vehicle_add
        else:
            self.get_position, self.get_speed, self.add = ls.vehicle.getPosition, ls.vehicle.getSpeed, ls.vehicle.add
        sim = ls.simulation
        self.arrived_number, self.arrived_ids = sim.getArrivedNumber, sim.getArrivedIDList
        self.colliding_ids = sim.getCollidingVehiclesIDList
        self.track = self.untrack = _no_subscriptions   # per-value getters (the TraCI backend subscribes)


def _no_subscriptions(*_: Any) -> None:
    return None


def import_traci_backend() -> Any:
    """highway/sumo_traci.py, imported on first use: it imports traci and sumolib (~0.15 s),
    which a process on libsumo alone (a training actor) never needs."""
    try:
        return importlib.import_module("rpf.highway.sumo_traci")
    except ImportError as e:
        raise SumoStartError(f"the TraCI backend cannot be loaded ({e}); install SUMO's Python "
                             f"packages with: {INSTALL_HINT}") from e


def _release(ls: Any, server: Any, tmp: tempfile.TemporaryDirectory, owner_pid: int) -> None:
    """Close the simulation and delete its files, in the process that made it only: a forked
    child (AsyncVectorEnv's default on Linux) inherits copies of its parent's envs, and must not
    end the parent's SUMO or delete its files."""
    if os.getpid() != owner_pid:
        return
    if server is not None:
        server.close()
    elif ls is not None:
        try:
            ls.close()
        except (ls.TraCIException, ls.FatalTraCIError):
            pass  # not running (failed start): nothing to close
    tmp.cleanup()


def file_digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def main(argv: list[str] | None = None) -> int:
    """Regenerate the shipped network files for the default EnvConfig geometry, and the longer
    one-way road of the value calibration (evaluation/value_calibration.py, 13 km)."""
    from rpf.common.config import EnvConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-dir", default=str(DATA_DIR))
    args = parser.parse_args(argv)
    cfg = EnvConfig()
    for net in NETWORKS:
        path = Path(args.out_dir) / network_filename(net, cfg.n_lanes, cfg.lane_width, cfg.road_length)
        generate_network(path, net, cfg.n_lanes, cfg.lane_width, cfg.road_length)
        print(f"wrote {path} sha256:{file_digest(path)}")
    long_road = 13_000.0                    # evaluation/value_calibration.VALUE_ROAD_M (this room may not import it)
    path = Path(args.out_dir) / network_filename("oneway", cfg.n_lanes, cfg.lane_width, long_road)
    generate_network(path, "oneway", cfg.n_lanes, cfg.lane_width, long_road)
    print(f"wrote {path} sha256:{file_digest(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
