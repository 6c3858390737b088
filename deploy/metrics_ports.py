"""Where rpf-train's processes serve /metrics: one port per child from metrics.base_port;
and the check that the run's Zenoh listen endpoints are free before anything starts.

Layout (common/config.py MetricsConfig): replay base, learner base+1, eval base+2, rpf-train
itself base+3 (its supervisor's restarts), actor i base+10+i, learner shard i > 0 base+200+i;
base_port 0: no endpoints.
Each child gets `--set metrics.port=N`; metrics.port itself is not rpf-train's key, so a
non-zero one is refused rather than silently overridden.  The ports are checked before
anything starts: an actor whose port is taken would otherwise die and be restarted forever.
"""
from __future__ import annotations

import re

from rpf.common.config import ConfigError, RunConfig
from rpf.common.metrics import endpoint_url, port_is_free
from rpf.wire.transport import shard_endpoints

OFFSETS = {"replay": 0, "learner": 1, "eval": 2, "train": 3}
ACTOR_OFFSET = 10
SHARD_OFFSET = 200


def metrics_ports(cfg: RunConfig, names: list[str]) -> dict[str, int]:
    """Port per process name ("replay", "learner", "eval", "train", "actor-<i>"); {} when
    metrics.base_port is 0.  Raises ConfigError for ports out of range."""
    m = cfg.metrics
    if m.port != 0:
        raise ConfigError(f"metrics.port={m.port}: rpf-train gives each process its port from "
                          f"metrics.base_port (set that instead, 0 for no endpoints)")
    if m.base_port == 0:
        return {}
    out = {}
    for name in [*names, "train"]:
        if name.startswith("actor-"):
            off = ACTOR_OFFSET + int(name.split("-", 1)[1])
        elif name.startswith("learner-"):
            off = SHARD_OFFSET + int(name.split("-", 1)[1])
        else:
            off = OFFSETS[name]
        out[name] = m.base_port + off
    if not 0 < m.base_port or max(out.values()) > 65535:
        raise ConfigError(f"metrics.base_port={m.base_port}: the ports {min(out.values())}..{max(out.values())} "
                          f"must lie in 1..65535 (0: no endpoints)")
    return out


def check_free(cfg: RunConfig, ports: dict[str, int]) -> None:
    """Raise ConfigError naming every taken port (another run, or make train, holds them)."""
    taken = {n: p for n, p in ports.items() if not port_is_free(cfg.metrics.host, p)}
    if taken:
        listed = ", ".join(f"{n} {p}" for n, p in taken.items())
        raise ConfigError(f"metrics ports in use on {cfg.metrics.host}: {listed}; pick another "
                          f"metrics.base_port (now {cfg.metrics.base_port}) or 0 for no endpoints")


def describe(cfg: RunConfig, ports: dict[str, int]) -> str:
    if not ports:
        return "no /metrics endpoints (metrics.base_port=0)"
    return "metrics: " + ", ".join(f"{n} {endpoint_url(cfg.metrics.host, p)}" for n, p in ports.items())


_TCP_ENDPOINT = re.compile(r"(?:tcp|tls)/\[?([^\]]+?)\]?:(\d+)")


def check_listen_free(cfg: RunConfig) -> None:
    """Raise ConfigError naming each taken Zenoh listen endpoint: most likely another run is
    there, and this run's services would die on start while its actors reached that one."""
    t = cfg.transport
    taken = []
    learners = [ep for i in range(cfg.learner.shards) for ep in shard_endpoints(t.learner_listen, i)]
    for key, endpoints in (("replay_listen", t.replay_listen), ("learner_listen", learners)):
        for ep in endpoints:
            m = _TCP_ENDPOINT.fullmatch(ep)
            if m and int(m.group(2)) != 0 and not port_is_free(m.group(1), int(m.group(2))):
                taken.append(f"transport.{key} {ep}")
    if taken:
        raise ConfigError(f"Zenoh endpoints in use: {', '.join(taken)} (another run? two runs on one "
                          f"machine need their own transport.replay_listen and transport.learner_listen)")
