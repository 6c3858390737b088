"""Episode statistics from the actors: appended to the run's episodes.csv, summarised for progress.

Receives EpisodeStatsMsg on a Zenoh callback thread; the CSV is the durable record (a
restarted learner appends to it), the recent window feeds the progress line and status.
"""
from __future__ import annotations

import collections
import csv
import logging
import threading
from pathlib import Path

import numpy as np

from rpf.common.logs import RateLimitedLog
from rpf.common.wire import EpisodeStatsMsg, WireError, decode

log = logging.getLogger(__name__)

COLUMNS = ("actor_id", "episode", "seed", "member", "ret", "length", "collision", "off_road",
           "near_collisions", "lane_changes", "cv_mean", "weight_version", "env_steps",
           "learner_version", "staleness")


class EpisodeLog:
    """Thread-safe sink for EpisodeStatsMsg: CSV rows plus a window of recent episodes."""

    def __init__(self, path: Path, window: int = 100):
        self.path = Path(path)
        new = not self.path.exists() or self.path.stat().st_size == 0
        self._file = open(self.path, "a", newline="")
        self._csv = csv.writer(self._file)
        if new:
            self._csv.writerow(COLUMNS)
            self._file.flush()
        self._lock = threading.Lock()
        self._recent: collections.deque[EpisodeStatsMsg] = collections.deque(maxlen=window)
        self._staleness: collections.deque[int] = collections.deque(maxlen=window)
        self._env_steps: dict[int, int] = {}          # newest cumulative env steps per actor
        self.episodes = 0
        self.rejected = 0
        self.learner_version = 0                        # set by the learner as it broadcasts
        self._rlog = RateLimitedLog(log)

    def on_message(self, raw: bytes) -> None:
        try:
            msg = decode(raw, EpisodeStatsMsg, 1 << 16)
        except WireError as e:
            with self._lock:
                self.rejected += 1
            self._rlog.warning(e.reason, "rejected episode statistics: %s", e)
            return
        self.add(msg)

    def add(self, m: EpisodeStatsMsg) -> None:
        with self._lock:
            staleness = self.learner_version - m.weight_version
            self._csv.writerow((m.actor_id, m.episode, m.seed, m.member, f"{m.ret:.4f}", m.length,
                                int(m.collision), int(m.off_road), m.near_collisions, m.lane_changes,
                                "" if m.cv_mean is None else f"{m.cv_mean:.6f}", m.weight_version,
                                m.env_steps, self.learner_version, staleness))
            self._recent.append(m)
            self._staleness.append(staleness)
            self._env_steps[m.actor_id] = m.env_steps
            self.episodes += 1

    def flush(self) -> None:
        with self._lock:
            self._file.flush()

    def summary(self) -> dict:
        """Means over the recent window (None where there are no episodes yet)."""
        with self._lock:
            recent = list(self._recent)
            stale = list(self._staleness)
            steps = sum(self._env_steps.values())
        out = {"episodes": self.episodes, "rejected_episode_msgs": self.rejected,
               "actor_env_steps": steps, "recent_return": None, "recent_collision_share": None,
               "recent_cv_mean": None, "recent_length": None, "staleness_mean": None}
        if recent:
            cvs = [m.cv_mean for m in recent if m.cv_mean is not None]
            out.update(recent_return=float(np.mean([m.ret for m in recent])),
                       recent_collision_share=float(np.mean([m.collision or m.off_road for m in recent])),
                       recent_length=float(np.mean([m.length for m in recent])),
                       recent_cv_mean=float(np.mean(cvs)) if cvs else None,
                       staleness_mean=float(np.mean(stale)))
        return out

    def close(self) -> None:
        with self._lock:
            self._file.close()
