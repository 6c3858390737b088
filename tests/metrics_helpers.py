"""Shared by the metrics tests (not a test module): reading exposition text, promtool."""
from __future__ import annotations

import shutil
import subprocess

from prometheus_client.parser import text_string_to_metric_families

PROMTOOL = shutil.which("promtool")
GET_PROMTOOL = "promtool not installed: `apt-get update && apt-get install prometheus` (Debian's package, 2.42)"


def samples(text: str) -> dict[tuple[str, tuple], float]:
    """Exposition text -> {(sample name, sorted labels): value}."""
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for fam in text_string_to_metric_families(text) for s in fam.samples}


def promtool_check_metrics(text: str) -> None:
    """`promtool check metrics` (lint of names, types, help) must accept `text`."""
    r = subprocess.run([PROMTOOL, "check", "metrics"], input=text, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
