"""What a training actor exports to Prometheus (names and meaning: common/metric_names.py ACTOR).

Why per episode: the actor runs ~4,000 env steps/s, so nothing here runs per step.  At each
episode end `ActorMetrics.on_episode` adds the EpisodeResult's tallies to plain lists indexed
by the member acted on and puts the episode's per-step c_v of the chosen action into a
histogram in one numpy call; the rest (env steps, weight version, writer counters) is read
from the worker's counters() when Prometheus scrapes.
"""
from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rpf.actors.environment_loop import EpisodeResult
from rpf.common.metric_names import ACTOR, NEAR_REASONS, Metric
from rpf.common.metrics import BulkHistogram, ProcessMetrics
from rpf.policy.rules import rule_label
from rpf.policy.threshold import Threshold

log = logging.getLogger(__name__)
RATE_WINDOW_S = 10.0
_BY_NAME = {m.name: m for m in ACTOR}


def _histogram(name: str) -> BulkHistogram:
    m: Metric = _BY_NAME[name]
    return BulkHistogram(m.buckets)


class ActorMetrics:
    """Per-episode tallies of one actor by member k (k < K, so the label set is bounded), its
    histograms, and the counters() of the worker, exported under the label actor=<id>."""

    def __init__(self, metrics: ProcessMetrics, actor_id: int, k: int, counters: Callable[[], dict]):
        self._counters = counters
        self._lock = threading.Lock()
        self.tally: dict[str, list[int]] = {name: [0] * k for name in
                                            ("episodes", "collisions", "off_road", "failed", "lane_changes")}
        self.near = {(m, r): 0 for m in range(k) for r in NEAR_REASONS}
        self.returns = _histogram("rpf_actor_episode_return")
        self.lengths = _histogram("rpf_actor_episode_length_steps")
        self.cv = _histogram("rpf_actor_chosen_action_cv")
        for h in (self.returns, self.lengths, self.cv):
            h.touch()
        self.cv_nonfinite = 0
        self.cv_above_safe = 0                 # steps at or above the threshold in use (non-finite included)
        self.threshold: Threshold | None = None
        self._ends: collections.deque[tuple[float, int]] = collections.deque()
        metrics.add(self.read, ACTOR, {"actor": actor_id})

    def on_episode(self, member: int, res: EpisodeResult, env_steps: int, threshold: Threshold) -> None:
        """One finished episode acted on member `member`; `env_steps`: the actor's total now;
        `threshold`: the c_v_safe its steps count against."""
        t = self.tally
        failed = res.collision or res.off_road
        cv = res.cv_chosen
        finite = cv[np.isfinite(cv)]
        defined = cv[~np.isnan(cv)]
        with self._lock:
            t["episodes"][member] += 1
            t["collisions"][member] += res.collision
            t["off_road"][member] += res.off_road
            t["failed"][member] += failed
            t["lane_changes"][member] += res.lane_changes
            self.near[(member, "time_gap")] += res.near_time_gap
            self.near[(member, "emergency_brake")] += res.near_emergency_brake
            self.cv_nonfinite += int(np.isinf(cv).sum())       # NaN: c_v undefined (K=1), not counted
            if defined.size:
                self.cv_above_safe += int(np.count_nonzero(~(defined < threshold.value)))
                self.threshold = threshold
            now = time.monotonic()
            self._ends.append((now, env_steps))
            while len(self._ends) > 2 and now - self._ends[1][0] >= RATE_WINDOW_S:
                self._ends.popleft()
        self.returns.observe(res.ret)
        self.lengths.observe(res.length)
        if finite.size:
            self.cv.observe_many(finite)

    def recent_steps_per_s(self) -> float | None:
        with self._lock:
            if len(self._ends) < 2:
                return None
            (t0, s0), (t1, s1) = self._ends[0], self._ends[-1]
        return (s1 - s0) / (t1 - t0) if t1 > t0 else None

    def read(self) -> dict[str, Any]:
        c = dict(self._counters())
        with self._lock:
            c.update({name: list(v) for name, v in self.tally.items()})
            c.update(near=dict(self.near), cv_nonfinite=self.cv_nonfinite, cv_above_safe=self.cv_above_safe,
                     c_v_safe=None if self.threshold is None else self.threshold.value,
                     c_v_safe_source=None if self.threshold is None else self.threshold.source,
                     safe_rule=rule_label(None))
        c.update(returns=self.returns, lengths=self.lengths, cv=self.cv,
                 recent_steps_per_s=self.recent_steps_per_s())
        return c
