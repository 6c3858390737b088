"""The env on its two SUMO backends: libsumo (in this process) and TraCI (the eclipse-sumo
wheel's `sumo` program as a child process): the same numbers, several envs per process, the
child process ended with the env, and clear errors where a backend cannot run."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from rpf.common.config import EnvConfig
from rpf.evaluation.ood.suite import CASES, keep_lanes
from rpf.highway import sumo_net
from rpf.highway.env import HighwayEnv, SimulationError
from rpf.highway.scenario import EgoSpec, Scenario, VehicleSpec
from rpf.highway.trajectory import read_frame

CFG = EnvConfig()


@pytest.fixture
def pair():
    """A libsumo env and a TraCI env, open side by side."""
    a = HighwayEnv(CFG, backend="libsumo")
    b = HighwayEnv(CFG, backend="traci")
    yield a, b
    b.close()
    a.close()


def trace(env: HighwayEnv, actions, seed=None, scenario=None, keep=()) -> list:
    """Everything an episode gives: observations (bit for bit), rewards, flags, infos, frames."""
    obs, info = env.reset(seed=seed) if scenario is None else env.reset(options={"scenario": scenario})
    keep_lanes(env.sumo, keep)
    out = [obs.tobytes(), repr(sorted(info.items())), env.frame()]
    for a in actions:
        obs, r, term, trunc, info = env.step(int(a))
        out += [obs.tobytes(), r, term, trunc, repr(sorted(info.items())), env.frame()]
        if term or trunc:
            break
    return out


def test_same_seeds_same_episodes_on_both_backends(pair):
    lib, tra = pair
    assert (lib.backend, tra.backend) == ("libsumo", "traci")
    rng = np.random.default_rng(3)
    lengths = []
    for seed in range(12):                         # random policy: lane changes, collisions, off-road
        actions = rng.integers(0, 10, 100)
        a, b = trace(lib, actions, seed), trace(tra, actions, seed)
        assert a == b, f"seed {seed}"
        lengths.append(len(a))
    assert max(lengths) > 3 * 6 and min(lengths) < max(lengths)      # short and long episodes
    for name in ("standstill", "oncoming"):       # keep_lane cars; the two-way network; arrivals
        case = CASES[name]
        a = trace(lib, [0] * case.steps, scenario=case.scenario, keep=case.lane_changes_off)
        b = trace(tra, [0] * case.steps, scenario=case.scenario, keep=case.lane_changes_off)
        assert a == b, name


def test_sumo_driver_mode_is_the_same_on_both_backends():
    lib, tra = HighwayEnv(CFG, ego_driver="sumo"), HighwayEnv(CFG, ego_driver="sumo", backend="traci")
    try:
        for seed in (1_000_000, 1_000_001):
            assert trace(lib, [0] * 100, seed) == trace(tra, [0] * 100, seed)
    finally:
        tra.close()
        lib.close()


def test_frame_is_what_sumo_holds(pair):
    for env in pair:
        sc = Scenario(ego=EgoSpec(0, 500.0, 25.0), network="twoway",
                      vehicles=(VehicleSpec(0, 30.0, 20.0, 20.0, "oncoming"), VehicleSpec(1, 560.0, 20.0, 22.5)))
        env.reset(options={"scenario": sc})
        for _ in range(3):                          # the oncoming car leaves the road at step 2
            env.step(0)
            ours, sumo = env.frame(), read_frame(CFG, env.sumo)
            assert [r["id"] for r in ours["vehicles"]] == [r["id"] for r in sumo["vehicles"]]
            for mine, theirs in zip(ours["vehicles"], sumo["vehicles"]):
                numbers = {k: v for k, v in theirs.items() if k != "id"}   # desired: speedFactor * 100
                assert {k: v for k, v in mine.items() if k != "id"} == pytest.approx(numbers, rel=1e-12)
        assert [r["id"] for r in env.frame()["vehicles"]] == ["ego", "v01"]


def test_traci_env_ends_its_sumo_process_and_files():
    env = HighwayEnv(CFG, backend="traci")
    server, tmp = env._sim._server, env._sim._tmp.name
    env.reset(seed=0)
    assert server.proc.poll() is None
    env.close()
    assert server.proc.poll() is not None and not __import__("os").path.exists(tmp)
    env.close()                                     # twice is fine
    dropped = HighwayEnv(CFG, backend="traci")      # not closed: garbage collection ends it
    proc = dropped._sim._server.proc
    del dropped
    assert proc.wait(timeout=10) is not None


FORKED_CHILD_CLOSES = """
import multiprocessing, os
from rpf.highway.env import HighwayEnv
envs = [HighwayEnv(backend="libsumo"), HighwayEnv(backend="traci")]
for env in envs:
    env.reset(seed=5)
child = multiprocessing.get_context("fork").Process(target=lambda: [env.close() for env in envs])
child.start()
child.join(timeout=60)
assert child.exitcode == 0, child.exitcode
for env in envs:
    for _ in range(5):
        env.step(0)                     # still running, on both backends
    assert os.path.isdir(env._sim._tmp.name)
assert envs[1]._sim._server.proc.poll() is None
print("parent's simulations untouched")
"""


def test_a_forked_child_leaves_its_parents_simulations_alone():
    """AsyncVectorEnv forks by default on Linux: a child holding copies of the parent's envs
    must not end the parent's SUMO process nor delete its files when it closes them.  (In a
    fresh interpreter: forking the pytest process, with other tests' threads, is not the case.)"""
    done = subprocess.run([sys.executable, "-c", FORKED_CHILD_CLOSES], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "untouched" in done.stdout, done.stderr


def test_sumo_failures_on_traci_name_the_seed_and_step(pair):
    _, env = pair
    env.reset(seed=42)
    env.step(0)
    env.sumo.vehicle.remove("v03")                 # the env's view of the simulation is now wrong
    with pytest.raises(SimulationError, match="seed=42 at step 2"):
        env.step(0)
    env.reset(seed=43)
    env._sim._server.proc.kill()                   # SUMO dies under the env
    env._sim._server.proc.wait()
    with pytest.raises(SimulationError, match="seed=43 at step 1"):
        env.step(0)


def test_bad_backend_and_impossible_backends_are_clear(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match=r"backend must be one of \('auto', 'libsumo', 'traci'\), got 'sumo'"):
        HighwayEnv(CFG, backend="sumo")
    monkeypatch.setitem(sys.modules, "sumo", None)           # no eclipse-sumo wheel
    with pytest.raises(sumo_net.SumoStartError, match="`sumo` program of the eclipse-sumo wheel.*pip install"):
        HighwayEnv(CFG, backend="traci")
    monkeypatch.undo()
    monkeypatch.setitem(sys.modules, "traci", None)                    # no traci package
    monkeypatch.delitem(sys.modules, "rpf.highway.sumo_traci")
    with pytest.raises(sumo_net.SumoStartError, match="TraCI backend cannot be loaded.*pip install eclipse-sumo"):
        HighwayEnv(CFG, backend="traci")
    monkeypatch.undo()
    real = sumo_net.sumo_options
    monkeypatch.setattr(sumo_net, "sumo_options", lambda *a: [*real(*a), "--no-such-option", "1"])
    with pytest.raises(sumo_net.SumoStartError, match="did not start serving TraCI.*no-such-option"):
        HighwayEnv(CFG, backend="traci")
    monkeypatch.undo()
    monkeypatch.setattr(sumo_net, "network_path", lambda *a: tmp_path / "missing.net.xml")
    with pytest.raises(sumo_net.SumoStartError, match="traci.*missing.net.xml.*pip install eclipse-sumo"):
        HighwayEnv(CFG, backend="traci")
    monkeypatch.undo()
    HighwayEnv(CFG, backend="traci").close()       # the failed starts left nothing behind
