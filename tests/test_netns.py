"""Actors on other hosts, on one machine: two network namespaces joined by a veth pair.

The "service host" namespace runs rpf-replay and rpf-learner listening on its own address,
the "actor host" namespace an rpf-actor connecting to them with explicit Zenoh endpoints:
the commands of README "Actors on other hosts".  Passes when the actor's transitions arrive in
replay (the learner reports replay's insert count, and the only source is the actor) and
weights newer than the first come back to the actor (its episode rows carry them).  Addresses
come from 198.18.0.0/15 (reserved for such tests); names are unique per run; the namespaces
(and with them the veth pair) are deleted at the end, also on failure.
"""
from __future__ import annotations

import csv
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rpf.common.config import load_config, save_config
from rpf.common.run_dir import RunDir
from rpf.deploy.readiness import wait_ready

pytestmark = pytest.mark.timeout(180)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, check=check)


def _netns_usable() -> str | None:
    """Why this test cannot run here, or None."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no `ip` command (Debian package iproute2)"
    if _ip("netns", "list", check=False).returncode != 0:
        return "`ip netns` is not available"
    return None


class TwoHosts:
    """Two namespaces, `service` and `actor`, joined by a veth pair with 198.18.X.1 / .2."""

    def __init__(self):
        tag = f"{os.getpid() % 10000:04d}{secrets.token_hex(2)}"
        self.service, self.actor = f"rpf-{tag}-svc", f"rpf-{tag}-act"
        self.veth = (f"vr{tag}s", f"vr{tag}a")
        subnet = secrets.randbelow(2 * 256 * 64)              # one /30 of 198.18.0.0/15
        base = (198 << 24) | (18 << 16) | (subnet << 2)
        self.service_ip, self.actor_ip = (".".join(str((base + i) >> s & 255) for s in (24, 16, 8, 0))
                                          for i in (1, 2))

    def create(self) -> None:
        for ns in (self.service, self.actor):
            _ip("netns", "add", ns)
        _ip("link", "add", self.veth[0], "type", "veth", "peer", "name", self.veth[1])
        for ns, dev, addr in ((self.service, self.veth[0], self.service_ip), (self.actor, self.veth[1], self.actor_ip)):
            _ip("link", "set", dev, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def delete(self) -> list[str]:
        """Remove everything this run made; returns what is still there (should be nothing)."""
        for ns in (self.service, self.actor):
            _ip("netns", "del", ns, check=False)
        _ip("link", "del", self.veth[0], check=False)          # only if it never left this namespace
        names = _ip("netns", "list", check=False).stdout + _ip("link", "show", check=False).stdout
        return [n for n in (self.service, self.actor, *self.veth) if n in names]

    def run(self, ns: str, args: list[str], log: Path) -> subprocess.Popen:
        """A process inside namespace `ns` (`ip netns exec` execs in place: the pid is the process's)."""
        return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *args],
                                stdout=open(log, "w"), stderr=subprocess.STDOUT)


@pytest.fixture
def hosts():
    why = _netns_usable()
    if why:
        pytest.skip(why)
    h = TwoHosts()
    try:
        try:
            h.create()
        except subprocess.CalledProcessError as e:
            if "not permitted" in e.stderr or "denied" in e.stderr:      # root without CAP_NET_ADMIN
                pytest.skip(f"cannot create network namespaces here: {e.stderr.strip()}")
            raise
        yield h
    finally:
        left = h.delete()
        assert not left, f"left behind: {left}"


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _episodes(run_dir: RunDir) -> list[dict]:
    try:
        with open(run_dir.episodes_csv) as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        return []


def test_actor_in_another_namespace_feeds_replay_and_gets_weights(hosts, tmp_path):
    # Fresh namespaces: nothing else listens there, so the usual ports are free by construction.
    replay_ep, learner_ep = f"tcp/{hosts.service_ip}:7447", f"tcp/{hosts.service_ip}:7448"
    cfg = load_config(None, [f"run_dir={tmp_path / 'run'}", f"transport.namespace=ns{os.getpid()}",
                             f"transport.replay_listen={replay_ep}", f"transport.learner_listen={learner_ep}",
                             "replay.learning_starts=200", "replay.capacity=20000", "replay.prefault=false",
                             "learner.broadcast_every=20", "learner.total_transitions=1000000",
                             "agent.target_update_period=500", "metrics.port=0"])
    conf = tmp_path / "config.toml"
    save_config(cfg, conf)
    run_dir = RunDir(cfg.run_dir)
    procs: list[subprocess.Popen] = []
    try:
        procs.append(hosts.run(hosts.service, ["-m", "rpf.replay.service", "--config", str(conf)], tmp_path / "r.log"))
        wait_ready(run_dir.ready_marker("replay"), procs[-1], timeout_s=60)
        procs.append(hosts.run(hosts.service, ["-m", "rpf.learner.learner_worker", "--config", str(conf)],
                               tmp_path / "l.log"))
        wait_ready(run_dir.ready_marker("learner"), procs[-1], timeout_s=90, depends_on={"replay": procs[0]})
        actor = hosts.run(hosts.actor, ["-m", "rpf.actors.actor_worker", "--config", str(conf), "--actor-id", "7"],
                          tmp_path / "a.log")
        procs.insert(0, actor)
        deadline = time.monotonic() + 120
        while not any(int(r["weight_version"]) > 0 for r in _episodes(run_dir)):
            assert all(p.poll() is None for p in procs), "a process died; see its log in " + str(tmp_path)
            assert time.monotonic() < deadline, "no episode acted on updated weights within 120 s"
            time.sleep(0.5)
    finally:
        _stop(procs)
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in "rla"}
    assert f"listening on ['{replay_ep}']" in logs["r"]
    snapshot = [line for line in logs["r"].splitlines() if "snapshot" in line and "transitions" in line]
    assert snapshot and " 0 transitions" not in snapshot[-1], logs["r"][-2000:]     # replay stored the actor's
    assert "acting with weights version" in logs["a"], logs["a"][-2000:]
    rows = _episodes(run_dir)
    assert {r["actor_id"] for r in rows} == {"7"}
    assert max(int(r["weight_version"]) for r in rows) > 0                        # weights came back
    assert all(p.returncode == 128 + signal.SIGTERM for p in procs), [p.returncode for p in procs]   # clean stops
