"""Suite-wide: no silent skips.

A test that needs a real part the machine lacks (Prometheus, docker-compose, root for network
namespaces or mounts) skips with a reason that says what enables it; at the end of the run every
skipped test is named with that reason, so `make test` never quietly tests less than CI does.
`make test` installs the Debian tools first where it can (tests/install_tools.sh: root and apt).
"""
from __future__ import annotations

import os

# Each pytest-xdist worker (make test runs two) draws its free ports from a range of its own
# (wire/transport.free_tcp_port), below the kernel's ephemeral ports: no two workers' runs meet.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")
if _WORKER.startswith("gw") and _WORKER[2:].isdigit():
    _lo = 20000 + 2000 * int(_WORKER[2:])
    os.environ.setdefault("RPF_PORT_RANGE", f"{_lo}-{_lo + 2000}")

ENABLE = {          # a skip reason's subject -> the command that enables the test
    "promtool": "sudo tests/install_tools.sh   (Debian's prometheus: server and promtool)",
    "prometheus": "sudo tests/install_tools.sh   (Debian's prometheus: server and promtool)",
    "docker-compose": "sudo tests/install_tools.sh   (Debian's docker-compose, to validate the compose file)",
    "network namespaces": "run make test as root with CAP_NET_ADMIN (ip netns, veth; Debian's iproute2)",
    "needs root": "run make test as root (it mounts a tmpfs and a read-only bind of its own)",
    "sb3": "pip install -e '.[sb3]'   (make setup installs it)",
    "x86-64": "run on an x86-64 machine",
}


def _enabler(reason: str) -> str:
    for key, command in ENABLE.items():
        if key in reason:
            return command
    return "see the reason"


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    skipped = terminalreporter.stats.get("skipped", [])
    if not skipped:
        return
    terminalreporter.section(f"{len(skipped)} skipped test(s): what each needs", sep="-", yellow=True)
    for rep in skipped:
        reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
        reason = reason.removeprefix("Skipped: ")
        terminalreporter.write_line(f"{rep.nodeid}\n    {reason}\n    enable: {_enabler(reason)}")
