"""Prometheus export: the project's only door to prometheus_client.

Why scrape-time collection: every role already keeps its counters in one place (replay's
ReplayCounters and status(), the learner's LearnerCounters and status(), the actor's
counters(), the supervisor), so a role hands `ProcessMetrics.add` a `read()` function and a
table of common/metric_names.py, and the numbers are read only when Prometheus asks (every
few seconds), never per step.  What must be observed as it happens (per-episode returns,
c_v of every chosen action, update times) goes into a `BulkHistogram`: numpy bucket counts,
one call per episode for a whole episode's values.  Measured side by side (2-core machine): an
actor's whole per-episode update costs 40-55 µs, ~0.15% of a 100-step episode (~31 ms), where
one prometheus_client Histogram.observe per step costs 120-215 µs for the c_v alone.

One registry per process (not prometheus_client's global one), so tests can hold several
roles' metrics in one interpreter.  `serve()` starts the /metrics HTTP server on
metrics.host:metrics.port on a daemon thread; port 0 serves nothing.
"""
from __future__ import annotations

import bisect
import logging
import math
import random
import socket
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, PlatformCollector, ProcessCollector, generate_latest, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from rpf.common.config import MetricsConfig
from rpf.common.metric_names import COUNTER, GAUGE, HISTOGRAM, Metric

log = logging.getLogger(__name__)


class MetricsError(RuntimeError):
    """The /metrics endpoint cannot be served (the port is taken, the host is not local...)."""


class BulkHistogram:
    """A Prometheus histogram (cumulative `le` buckets, sum, count) per label set, fed whole
    arrays at a time.  Values must be finite: one NaN or inf would poison the sum for good,
    so they are refused (callers count what they leave out)."""

    def __init__(self, buckets: Sequence[float]):
        b = [float(x) for x in buckets]
        if not b or b != sorted(set(b)) or not all(math.isfinite(x) for x in b):
            raise ValueError(f"histogram buckets must be finite and strictly increasing, got {buckets!r}")
        self.bounds = b
        self._edges = np.array(b, dtype=np.float64)
        self._lock = threading.Lock()
        self._series: dict[tuple[str, ...], list] = {}     # labels -> [counts[len(b)+1], sum]

    def _get(self, labels: tuple[str, ...]) -> list:
        s = self._series.get(labels)
        if s is None:
            s = self._series[labels] = [np.zeros(len(self.bounds) + 1, np.int64), 0.0]
        return s

    def observe(self, value: float, labels: tuple[str, ...] = ()) -> None:
        """One finite value (le semantics: a value equal to a bound lies in that bucket)."""
        if not math.isfinite(value):
            raise ValueError(f"histogram value must be finite, got {value!r}")
        i = bisect.bisect_left(self.bounds, value)
        with self._lock:
            s = self._get(labels)
            s[0][i] += 1
            s[1] += value

    def observe_many(self, values: np.ndarray, labels: tuple[str, ...] = ()) -> None:
        """Many finite values at once."""
        values = np.asarray(values, dtype=np.float64)
        if not np.isfinite(values).all():
            raise ValueError(f"histogram values must be finite, got {values[~np.isfinite(values)][:3]!r}")
        idx = np.searchsorted(self._edges, values, side="left")
        add = np.bincount(idx, minlength=len(self.bounds) + 1)
        with self._lock:
            s = self._get(labels)
            s[0] += add
            s[1] += float(values.sum())

    def touch(self, labels: tuple[str, ...] = ()) -> None:
        """Make the series exist (all zero) before its first observation."""
        with self._lock:
            self._get(labels)

    def snapshot(self) -> list[tuple[tuple[str, ...], list[tuple[str, float]], float]]:
        """(labels, cumulative [(le, count)] ending with +Inf, sum) per series."""
        les = [_le(b) for b in self.bounds] + ["+Inf"]
        with self._lock:
            items = [(k, v[0].copy(), v[1]) for k, v in self._series.items()]
        return [(k, list(zip(les, np.cumsum(c).astype(float).tolist())), s) for k, c, s in items]


def _le(bound: float) -> str:
    return repr(float(bound))


def _expand(value: Any, n_free: int) -> Iterable[tuple[tuple[str, ...], Any]]:
    """A read() value as (free label values, number) pairs (see common/metric_names.py)."""
    if value is None:
        return []
    if n_free == 0:
        return [((), value)]
    if isinstance(value, dict):
        return [((tuple(str(x) for x in k) if isinstance(k, tuple) else (str(k),)), v) for k, v in value.items()]
    if isinstance(value, list | tuple):
        return [((str(i),), v) for i, v in enumerate(value)]
    raise TypeError(f"a labelled metric needs a list or dict, got {type(value).__name__}")


class _TableCollector:
    """Exposes one table of metrics from one read() function at each scrape."""

    def __init__(self, role: str, read: Callable[[], dict], table: Sequence[Metric], const: dict[str, str],
                 started: float):
        self.role, self.read, self.table, self.started = role, read, table, started
        self.const_names, self.const_values = tuple(const), tuple(str(v) for v in const.values())

    def describe(self) -> list:
        return []                     # no registration-time read: read() may not work before start

    def collect(self) -> Iterable:
        try:
            s = dict(self.read())
        except Exception:
            log.exception("metrics: reading the %s state for a scrape failed", self.role)
            raise
        s.update(now=time.time(), started=self.started)
        for m in self.table:
            value = m.value(s) if callable(m.value) else s.get(m.value)
            free = m.labels[len(self.const_names):]
            if m.kind == HISTOGRAM:
                fam = HistogramMetricFamily(m.name, m.help, labels=list(m.labels))
                for labels, buckets, total in (value.snapshot() if value is not None else []):
                    fam.add_metric([*self.const_values, *labels], buckets, total)
            else:
                cls = CounterMetricFamily if m.kind == COUNTER else GaugeMetricFamily
                fam = cls(m.name, m.help, labels=list(m.labels))
                for labels, v in _expand(value, len(free)):
                    if v is not None:
                        fam.add_metric([*self.const_values, *labels], float(v))
            yield fam


class ProcessMetrics:
    """The metrics of one process: a registry with the process collector, the role tables
    added with `add`, and (with `serve`) the HTTP endpoint."""

    def __init__(self, role: str, cfg: MetricsConfig, port: int | None = None):
        self.role, self.host = role, cfg.host
        self.port = cfg.port if port is None else port
        self.started = time.time()
        self.registry = CollectorRegistry(auto_describe=False)
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        self._server = None
        self._thread: threading.Thread | None = None
        self.url: str | None = None

    def add(self, read: Callable[[], dict], table: Sequence[Metric], const_labels: dict[str, Any] | None = None
            ) -> None:
        """Export `table` from `read()` (called at each scrape, on the server's thread: it must be
        thread-safe).  `const_labels` are the first labels of every metric of the table."""
        const = dict(const_labels or {})
        for m in table:
            if m.kind not in (COUNTER, GAUGE, HISTOGRAM) or tuple(m.labels[:len(const)]) != tuple(const):
                raise ValueError(f"metric {m.name}: kind {m.kind!r} or labels {m.labels} do not fit "
                                 f"the constant labels {tuple(const)}")
        self.registry.register(_TableCollector(self.role, read, table, const, self.started))

    def text(self) -> str:
        """The exposition a scrape would get now."""
        return generate_latest(self.registry).decode()

    def serve(self) -> str | None:
        """Start the endpoint when the port is not 0; returns its URL (None: no endpoint).
        Raises MetricsError naming host, port and the config key when it cannot bind."""
        if self.port == 0:
            return None
        if not 0 < self.port < 65536:
            raise MetricsError(f"metrics.port {self.port} is not a TCP port (1..65535, or 0 for none)")
        try:
            self._server, self._thread = start_http_server(self.port, self.host, registry=self.registry)
        except OSError as e:
            raise MetricsError(f"cannot serve /metrics on {self.host}:{self.port} (metrics.host, metrics.port): "
                               f"{e.strerror or e}") from None
        self.url = f"http://{_url_host(self.host)}:{self.port}/metrics"
        log.info("serving Prometheus metrics on %s", self.url)
        return self.url

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def endpoint_url(host: str, port: int) -> str:
    return f"http://{_url_host(host)}:{port}/metrics"


def port_is_free(host: str, port: int) -> bool:
    """Whether a TCP listener could bind host:port now (the launcher checks before starting)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # as the HTTP server does
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_base_port(offsets: Iterable[int], host: str = "127.0.0.1", tries: int = 200) -> int:
    """A metrics.base_port whose base+offset ports were all free a moment ago (tests, benchmarks:
    parallel runs must not collide on the default 9400)."""
    offsets = list(offsets)
    rng = random.Random()
    for _ in range(tries):
        base = rng.randrange(20000, 60000)
        if all(port_is_free(host, base + o) for o in offsets):
            return base
    raise MetricsError(f"no free block of ports for offsets {offsets} on {host}")
