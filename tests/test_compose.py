"""The deployment files, checked by real tools: deploy/docker-compose.yml by Debian's
docker-compose 1.29 (`config -q` must pass on it and fail on broken copies), the stack's
Prometheus config by promtool, and the container health check on real processes.
The stack itself runs under podman in `make deploy-test` (deploy/deploy_check.py).
"""
from __future__ import annotations

import ipaddress
import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from rpf.common.run_dir import RunDir
from rpf.deploy import healthcheck

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
SERVICES = {"replay", "learner", "actor", "eval", "prometheus"}

needs_compose = pytest.mark.skipif(shutil.which("docker-compose") is None,
                                   reason="docker-compose not installed (Debian package docker-compose)")


def _compose(path: Path, *args: str) -> subprocess.CompletedProcess:
    """docker-compose on `path`, relative paths resolved from deploy/ as for the real file."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RPF_", "COMPOSE_", "DOCKER_"))}
    return subprocess.run(["docker-compose", "-f", str(path), "--project-directory", str(DEPLOY), *args],
                          capture_output=True, text=True, env=env, timeout=60)


def _services(resolved: str) -> dict[str, str]:
    """Each service's block of `docker-compose config` output (services at 2 spaces)."""
    body = resolved.split("services:\n", 1)[1]
    body = re.split(r"^\S", body, maxsplit=1, flags=re.M)[0]          # up to the next top-level key
    return {m.group(1): m.group(2) for m in re.finditer(r"^  (\w+):\n((?:    .*\n)*)", body, re.M)}


@needs_compose
def test_compose_file_is_valid_and_complete():
    res = _compose(COMPOSE, "config", "-q")
    assert res.returncode == 0, res.stderr
    res = _compose(COMPOSE, "config")
    assert res.returncode == 0, res.stderr
    services = _services(res.stdout)
    assert set(services) == SERVICES
    for name, block in services.items():
        assert re.search(r"^    restart: (unless-stopped|on-failure)$", block, re.M), name
        assert re.search(r"^    stop_grace_period: \d+m?s$", block, re.M), name
        cpus = re.search(r"^    cpuset: '([0-9,-]+)'$", block, re.M)
        assert cpus and set(re.split(r"[,-]", cpus.group(1))) <= {"0", "1"}, f"{name}: two cores in all"
    assert re.search(r"cpuset: '1'", services["learner"]) and re.search(r"cpuset: '0'", services["replay"])
    for name in ("replay", "learner"):                       # health = the service's readiness marker
        assert f"rpf.deploy.healthcheck\n      - {name}" in services[name], services[name]
    for name in ("replay", "learner", "actor", "eval"):      # Prometheus reaches every role
        assert "metrics.host=0.0.0.0" in services[name] and "metrics.port=9400" in services[name]
    assert "run:/data/run" in services["learner"] and "run:/data/run" in services["replay"]
    for name, block in services.items():                     # every container on the stack's own network
        assert re.search(r"^    networks:\n      rpf: (null|\{\})$", block, re.M), f"{name}: {block}"
    subnet = re.search(r"^networks:\n  rpf:\n(?:    .*\n)*?\s+- subnet: (\S+)$", res.stdout, re.M)
    assert subnet and ipaddress.ip_network(subnet.group(1)).subnet_of(ipaddress.ip_network("198.18.0.0/15")), \
        res.stdout


@needs_compose
def test_compose_endpoints_come_from_the_environment():
    env = {**os.environ, "RPF_REPLAY_CONNECT": "tcp/198.18.0.1:7447", "RPF_CPUS_ACTOR": "1",
           "RPF_SUBNET": "198.18.7.0/24"}
    res = subprocess.run(["docker-compose", "-f", str(COMPOSE), "config"], capture_output=True, text=True,
                         env=env, timeout=60)
    assert res.returncode == 0, res.stderr
    services = _services(res.stdout)
    assert "transport.replay_listen=tcp/198.18.0.1:7447" in services["actor"]
    assert "transport.replay_listen=tcp/198.18.0.1:7447" in services["learner"]
    assert "cpuset: '1'" in services["actor"]
    assert "- subnet: 198.18.7.0/24" in res.stdout


@needs_compose
def test_the_shards_override_adds_learner_shard_1_beside_the_learner():
    """deploy/docker-compose.shards.yml (issue 27): shard 1 in the learner's network namespace (it
    listens on 7449, where actors look for it) and replay's /dev/shm, with its own health check."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("RPF_", "COMPOSE_", "DOCKER_"))}
    env["RPF_SET"] = "--set learner.shards=2"
    res = subprocess.run(["docker-compose", "-f", str(COMPOSE), "-f", str(DEPLOY / "docker-compose.shards.yml"),
                          "config"], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 0, res.stderr
    services = _services(res.stdout.replace("learner-1:", "learner_1:"))
    assert set(services) == SERVICES | {"learner_1"}
    shard = services["learner_1"]
    assert "network_mode: service:learner" in shard and "ipc: service:replay" in shard, shard
    assert "--shard 1/2" in shard and "learner.shards=2" in shard and "learner.shards=2" in services["actor"]
    assert "rpf.deploy.healthcheck\n      - learner-1" in shard, shard
    assert "prometheus-compose-shards.yml" in services["prometheus"]          # scrapes shard 1 as well
    assert "prometheus-compose.yml" not in services["prometheus"], services["prometheus"]


BREAKAGES = {
    "misspelled key": ("    command: >-\n      rpf-replay", "    comand: >-\n      rpf-replay", "comand"),
    "wrong type": ('    cpuset: "${RPF_CPUS_LEARNER:-1}"', "    cpuset: [1]", "cpuset"),
    "undeclared volume": ("volumes: [run:/data/run]\n    depends_on", "volumes: [nope:/data/run]\n    depends_on",
                          "nope"),
    "bad yaml": ("services:\n", "services:\n  - [\n", "yaml"),
}


@needs_compose
@pytest.mark.parametrize("case", sorted(BREAKAGES))
def test_compose_config_fails_on_a_broken_copy(case, tmp_path):
    old, new, named = BREAKAGES[case]
    text = COMPOSE.read_text()
    assert text.count(old) == 1, f"{case}: the region to break is not in docker-compose.yml any more"
    broken = tmp_path / "docker-compose.yml"
    broken.write_text(text.replace(old, new))
    res = _compose(broken, "config", "-q")
    assert res.returncode != 0, f"{case}: docker-compose accepted a broken file"
    assert named in res.stderr.lower(), res.stderr


@pytest.mark.skipif(shutil.which("promtool") is None, reason="promtool not installed (Debian package prometheus)")
def test_stack_prometheus_config_is_valid(tmp_path):
    for name in ("prometheus-compose.yml", "prometheus-compose-shards.yml"):
        res = subprocess.run(["promtool", "check", "config", str(DEPLOY / name)],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, name + res.stdout + res.stderr
    assert '"learner:9400", "learner:9401"' in (DEPLOY / "prometheus-compose-shards.yml").read_text()
    broken = tmp_path / "prometheus.yml"
    broken.write_text((DEPLOY / "prometheus-compose.yml").read_text().replace("type: A", "type: Q"))
    res = subprocess.run(["promtool", "check", "config", str(broken)], capture_output=True, text=True, timeout=60)
    assert res.returncode != 0


def test_dockerfile_installs_every_package_directory():
    """A new room in pyproject's package-dir must reach the image too."""
    dirs = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"].values())
    copied = set(re.findall(r"^COPY (\w+)/ \1/$", (DEPLOY / "Dockerfile").read_text(), re.M))
    assert dirs <= copied, f"deploy/Dockerfile does not COPY {sorted(dirs - copied)}"
    assert re.search(r"^ARG BASE=\S+$", (DEPLOY / "Dockerfile").read_text(), re.M)


@pytest.fixture
def sleeper():
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    time.sleep(0.05)
    yield proc
    proc.kill()
    proc.wait()


def _marker(run_dir: RunDir, role: str, pid: int) -> Path:
    path = run_dir.ready_marker(role)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"role": role, "pid": pid, "endpoints": {}}))
    return path


def test_healthcheck_takes_only_a_marker_written_by_the_running_process(tmp_path, sleeper):
    run_dir = RunDir(tmp_path)
    assert "no readiness marker" in healthcheck.check(run_dir, "replay", sleeper.pid)
    marker = _marker(run_dir, "replay", sleeper.pid)
    assert healthcheck.check(run_dir, "replay", sleeper.pid) is None
    learner = _marker(run_dir, "learner", sleeper.pid + 1)
    assert "pid" in healthcheck.check(run_dir, "learner", sleeper.pid)             # another process's
    learner.write_text(marker.read_text())
    assert "not 'learner'" in healthcheck.check(run_dir, "learner", sleeper.pid)   # another role's content
    # What a SIGKILLed predecessor leaves: a marker with the same pid (1 in a container), written before
    # this process started.
    started = healthcheck.process_start_time(sleeper.pid)
    os.utime(marker, (started - 5, started - 5))
    assert "earlier instance" in healthcheck.check(run_dir, "replay", sleeper.pid)


def test_healthcheck_command_exit_codes(tmp_path, sleeper):
    cmd = [sys.executable, "-m", "rpf.deploy.healthcheck", "learner", "--run-dir", str(tmp_path),
           "--pid", str(sleeper.pid)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 1 and "no readiness marker" in res.stdout
    _marker(RunDir(tmp_path), "learner", sleeper.pid)
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "serving" in res.stdout, res.stdout + res.stderr


def test_the_image_build_takes_its_debian_mirror_from_the_machines_apt_sources(tmp_path):
    """deploy/build_image.sh debootstraps from the bookworm mirror apt itself uses (deb822 .sources
    or one-line .list files; the security archive is not a mirror), or DEBIAN_MIRROR."""
    def mirror(apt: Path, **env: str) -> subprocess.CompletedProcess:
        clean = {k: v for k, v in os.environ.items() if k != "DEBIAN_MIRROR"}
        return subprocess.run([str(DEPLOY / "build_image.sh"), "--print-mirror"], capture_output=True, text=True,
                              env={**clean, "APT_DIR": str(apt), **env}, timeout=30)

    deb822, one_line, empty = (tmp_path / n for n in ("deb822", "one_line", "empty"))
    for d in (deb822, one_line, empty):
        (d / "sources.list.d").mkdir(parents=True)
    (deb822 / "sources.list.d" / "debian.sources").write_text(
        "Types: deb\nURIs: http://security.example/debian-security\nSuites: bookworm-security\nComponents: main\n\n"
        "Types: deb\nURIs: http://mirror.example/debian\nSuites: bookworm bookworm-updates\nComponents: main\n")
    (one_line / "sources.list").write_text("deb http://security.example/debian-security bookworm-security main\n"
                                           "deb [arch=amd64] http://other.example/debian bookworm main\n")
    assert mirror(deb822).stdout.strip() == "http://mirror.example/debian"
    assert mirror(one_line).stdout.strip() == "http://other.example/debian"
    assert mirror(empty).returncode != 0
    assert mirror(empty, DEBIAN_MIRROR="http://given.example/debian").stdout.strip() == "http://given.example/debian"
    assert "deb.debian.org" not in (DEPLOY / "build_image.sh").read_text()
