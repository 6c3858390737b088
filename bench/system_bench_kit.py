"""The pieces bench/bench_system.py and bench/bench_parallel.py share: not a bench (no main).

Both start whole training systems (rpf-train, or its replay service and actors) side by side on
one host: each needs its own free Zenoh ports, namespace and /metrics block, and reads a role's
status file.  Both import this as a sibling module (bench/ is sys.path[0] when a bench runs as a
script); neither bench imports the other.
"""
from __future__ import annotations

import json

from rpf.common.metrics import free_base_port
from rpf.common.run_dir import RunDir
from rpf.wire.transport import free_tcp_port


def endpoints(ns: str) -> list[str]:
    """Free Zenoh ports and a free /metrics block (as in a real run, but never meeting another run on 9400)."""
    return ["--set", f"transport.replay_listen=tcp/127.0.0.1:{free_tcp_port()}",
            "--set", f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}",
            "--set", f"transport.namespace={ns}",
            "--set", f"metrics.base_port={free_base_port([0, 1, 2, 3, *range(10, 26), 201])}"]


def read_status(run_dir: RunDir, name: str = "learner") -> dict:
    """A role's status/<name>.json, {} while it has none (or is half written)."""
    try:
        return json.loads(run_dir.status(name).read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}
