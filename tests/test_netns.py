"""Actors on other hosts, on one machine: two network namespaces joined by a veth pair.

The "service host" namespace runs rpf-replay and rpf-learner listening on its own address,
the "actor host" namespace an rpf-actor connecting to them with explicit Zenoh endpoints:
the commands of docs/distributed.md, "Actors on other hosts".  Passes when the actor's transitions arrive in
replay (the learner reports replay's insert count, and the only source is the actor) and
weights newer than the first come back to the actor (its episode rows carry them).  Addresses
come from 198.18.0.0/15 (reserved for such tests); names are unique per run; the namespaces
(and with them the veth pair) are deleted at the end, also on failure.
"""
from __future__ import annotations

import csv
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from security_helpers import make_ca, make_credentials, make_server_cert

from rpf.common.config import load_config, save_config
from rpf.common.run_dir import RunDir
from rpf.deploy.wait_ready import wait_ready

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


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


def _security(secure: bool, hosts: TwoHosts, d: Path) -> tuple[str, dict[str, list[str]]]:
    """(endpoint scheme, config overrides per kind of process: "service", "actor", and the
    strangers "no_tls", "wrong_ca", "wrong_password") for docs/distributed.md."""
    if not secure:
        return "tcp", {"service": [], "actor": []}
    ca = make_ca(d)
    crt, key = make_server_cert(d, ca, [hosts.service_ip])
    other_ca = make_ca(d, "other")
    svc_pw, svc_dict = make_credentials(d, "service", "svc-secret", {"service": "svc-secret", "actor7": "a7-secret"})
    act_pw, act_dict = make_credentials(d, "actor7", "a7-secret", {"service": "svc-secret"})
    bad_pw, _ = make_credentials(d, "intruder", "guess", {"service": "svc-secret"})
    actor = [f"transport.tls_root_ca={ca[0]}", "transport.auth_user=actor7",
             f"transport.auth_password_file={act_pw}", f"transport.auth_dictionary_file={act_dict}"]
    service = [f"transport.tls_root_ca={ca[0]}", f"transport.tls_certificate={crt}", f"transport.tls_private_key={key}",
               "transport.auth_user=service", f"transport.auth_password_file={svc_pw}",
               f"transport.auth_dictionary_file={svc_dict}"]
    return "tls", {"service": service, "actor": actor,
                   "wrong_ca": [x.replace(str(ca[0]), str(other_ca[0])) for x in actor],
                   "wrong_password": [x.replace(str(act_pw), str(bad_pw)) for x in actor]}


def _config(base: list[str], extra: list[str], path: Path) -> Path:
    save_config(load_config(None, base + extra), path)
    return path


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "tls_auth"])
def test_actor_in_another_namespace_feeds_replay_and_gets_weights(hosts, tmp_path, secure):
    """Plain: the commands of docs/distributed.md.  tls_auth: the same over TLS with user/password; strangers
    in the actor's namespace (without TLS, trusting another CA, with a wrong password) can
    neither insert, nor receive weights, nor query status."""
    scheme, sec = _security(secure, hosts, tmp_path)
    # Fresh namespaces: nothing else listens there, so the usual ports are free by construction.
    replay_ep, learner_ep = f"{scheme}/{hosts.service_ip}:7447", f"{scheme}/{hosts.service_ip}:7448"
    base = [f"run_dir={tmp_path / 'run'}", f"transport.namespace=ns{os.getpid()}",
            f"transport.replay_listen={replay_ep}", f"transport.learner_listen={learner_ep}",
            "replay.learning_starts=200", "replay.capacity=20000", "replay.prefault=false",
            "learner.broadcast_every=20", "learner.total_transitions=1000000",
            "agent.target_update_period=500", "metrics.port=0", "actor.weights_timeout_s=15"]
    conf = _config(base, sec["service"], tmp_path / "config.toml")
    actor_conf = _config(base, sec["actor"], tmp_path / "actor.toml")
    run_dir = RunDir(tmp_path / "run")
    procs: list[subprocess.Popen] = []
    try:
        procs.append(hosts.run(hosts.service, ["-m", "rpf.replay.service", "--config", str(conf)], tmp_path / "r.log"))
        wait_ready(run_dir.ready_marker("replay"), procs[-1], timeout_s=60)
        procs.append(hosts.run(hosts.service, ["-m", "rpf.learner.learner_worker", "--config", str(conf)],
                               tmp_path / "l.log"))
        wait_ready(run_dir.ready_marker("learner"), procs[-1], timeout_s=90, depends_on={"replay": procs[0]})
        actor = hosts.run(hosts.actor, ["-m", "rpf.actors.actor_worker", "--config", str(actor_conf),
                                        "--actor-id", "7"], tmp_path / "a.log")
        procs.insert(0, actor)
        deadline = time.monotonic() + 120
        while not any(int(r["weight_version"]) > 0 for r in _episodes(run_dir)):
            assert all(p.poll() is None for p in procs), "a process died; see its log in " + str(tmp_path)
            assert time.monotonic() < deadline, "no episode acted on updated weights within 120 s"
            time.sleep(0.5)
        strangers = _strangers(hosts, base, sec, replay_ep, tmp_path) if secure else {}
    finally:
        _stop(procs)
    for name, (proc, query) in strangers.items():
        log = (tmp_path / f"{name}.log").read_text()
        assert proc.returncode == 1 and "no weights" in log, (name, proc.returncode, log[-1500:])   # none received
        assert query.returncode == 0 and "status: None" in query.stdout, (name, query.stdout, query.stderr[-1500:])
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in "rla"}
    assert f"listening on ['{replay_ep}']" in logs["r"]
    snapshot = [line for line in logs["r"].splitlines() if "snapshot" in line and "transitions" in line]
    assert snapshot and " 0 transitions" not in snapshot[-1], logs["r"][-2000:]     # replay stored the actor's
    assert "acting with weights version" in logs["a"], logs["a"][-2000:]
    rows = _episodes(run_dir)
    assert {r["actor_id"] for r in rows} == {"7"}                                 # strangers inserted nothing
    assert max(int(r["weight_version"]) for r in rows) > 0                        # weights came back
    assert all(p.returncode == 128 + signal.SIGTERM for p in procs), [p.returncode for p in procs]   # clean stops


def _strangers(hosts: TwoHosts, base: list[str], sec: dict[str, list[str]], replay_ep: str, d: Path) -> dict:
    """Actors without the right credentials, run to their weights time-out, and a status query
    by each; returns name -> (actor process, query result)."""
    kinds = {"no_tls": [f"transport.replay_listen={replay_ep.replace('tls/', 'tcp/')}",
                        f"transport.learner_listen={replay_ep.replace('tls/', 'tcp/').replace(':7447', ':7448')}"],
             "wrong_ca": sec["wrong_ca"], "wrong_password": sec["wrong_password"]}
    procs = {}
    for i, (name, extra) in enumerate(kinds.items()):
        conf = _config(base, extra, d / f"{name}.toml")
        procs[name] = (conf, hosts.run(hosts.actor, ["-m", "rpf.actors.actor_worker", "--config", str(conf),
                                                     "--actor-id", str(20 + i)], d / f"{name}.log"))
    query = ("import sys; from rpf.common.config import load_config; from rpf.wire.transport import Transport; "
             "from rpf.replay.client import replay_status; cfg = load_config(sys.argv[1], []); "
             "t = Transport.for_role(cfg.transport, 'client'); print('status:', replay_status(t, cfg, timeout=3)); "
             "t.close()")
    out = {}
    for name, (conf, proc) in procs.items():
        q = subprocess.run(["ip", "netns", "exec", hosts.actor, sys.executable, "-c", query, str(conf)],
                           capture_output=True, text=True, timeout=60)
        proc.wait(60)
        out[name] = (proc, q)
    return out


def test_two_learner_shards_in_two_namespaces_train_one_ensemble(hosts, tmp_path):
    """Issue 27, across hosts: replay and learner shard 0 in the service namespace, shard 1 and an
    actor in the other (docs/distributed.md, "Learner shards").  Passes when both shards train
    on batches from replay, each shard's weights reach the actor (its acting mix has both parts
    past their first version), and the actor's transitions arrive in replay."""
    replay_ep = f"tcp/{hosts.service_ip}:7447"
    base = [f"run_dir={tmp_path / 'run'}", f"transport.namespace=sh{os.getpid()}",
            f"transport.replay_listen={replay_ep}", f"transport.learner_listen=tcp/{hosts.service_ip}:7448",
            "replay.learning_starts=200", "replay.capacity=20000", "replay.prefault=false",
            "learner.broadcast_every=20", "learner.total_transitions=1000000", "learner.shards=2",
            "agent.target_update_period=500", "metrics.port=0", "actor.weights_timeout_s=30"]
    conf = _config(base, [], tmp_path / "config.toml")
    # shard 1 listens on its own host (its learner_listen's port + 1: 7449); actors reach it through connect
    shard1_conf = _config(base, [f"transport.learner_listen=tcp/{hosts.actor_ip}:7448", "learner.shard=1"],
                          tmp_path / "shard1.toml")
    actor_conf = _config(base, [f"transport.connect=tcp/{hosts.actor_ip}:7449"], tmp_path / "actor.toml")
    run_dir = RunDir(tmp_path / "run")
    procs: list[subprocess.Popen] = []
    try:
        procs.append(hosts.run(hosts.service, ["-m", "rpf.replay.service", "--config", str(conf)], tmp_path / "r.log"))
        wait_ready(run_dir.ready_marker("replay"), procs[-1], timeout_s=60)
        procs.append(hosts.run(hosts.service, ["-m", "rpf.learner.learner_worker", "--config", str(conf)],
                               tmp_path / "l0.log"))
        procs.append(hosts.run(hosts.actor, ["-m", "rpf.learner.learner_worker", "--config", str(shard1_conf)],
                               tmp_path / "l1.log"))
        for name, p in (("learner", procs[1]), ("learner-1", procs[2])):
            wait_ready(run_dir.ready_marker(name), p, timeout_s=120, depends_on={"replay": procs[0]})
        procs.insert(0, hosts.run(hosts.actor, ["-m", "rpf.actors.actor_worker", "--config", str(actor_conf),
                                                "--actor-id", "7"], tmp_path / "a.log"))

        def shard_updates(name: str) -> int:
            try:
                return int(json.loads(run_dir.status(name).read_text()).get("updates", 0))
            except (FileNotFoundError, json.JSONDecodeError):
                return 0
        deadline = time.monotonic() + 150
        while not (shard_updates("learner") > 100 and shard_updates("learner-1") > 100
                   and any(int(r["weight_version"]) > 0 for r in _episodes(run_dir))):
            assert all(p.poll() is None for p in procs), "a process died; see its log in " + str(tmp_path)
            assert time.monotonic() < deadline, "both shards did not train and reach the actor within 150 s"
            time.sleep(0.5)
    finally:
        _stop(procs)
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in ("r", "l0", "l1", "a")}
    assert f"listening on ['{replay_ep}']" in logs["r"]
    assert "shard 1/2 (members 5..9 of 10)" in logs["r"], logs["r"][-2000:]      # shard 1's credits crossed over
    assert "acting with weights version" in logs["a"], logs["a"][-2000:]
    assert {r["actor_id"] for r in _episodes(run_dir)} == {"7"}
    assert all(p.returncode == 128 + signal.SIGTERM for p in procs), [p.returncode for p in procs]
