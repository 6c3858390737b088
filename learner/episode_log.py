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
from rpf.wire.messages import EpisodeStatsMsg, WireError, decode

log = logging.getLogger(__name__)

COLUMNS = ("actor_id", "episode", "seed", "member", "ret", "length", "collision", "off_road",
           "near_collisions", "lane_changes", "cv_median", "cv_above_safe", "cv_nonfinite", "weight_version",
           "env_steps",
           "learner_version", "staleness", "c_v_safe")


def _cell(value: float | None) -> str:
    return "" if value is None else f"{value:.6f}"


class EpisodeLog:
    """Thread-safe sink for EpisodeStatsMsg: CSV rows plus a window of recent episodes.  A
    resumed run's file keeps its header: columns it lacks (from a later version) are left out."""

    def __init__(self, path: Path | None, window: int = 100):
        """`path` None: no file (a learner shard other than 0: shard 0 keeps the run's episodes.csv)."""
        self.path = None if path is None else Path(path)
        self._file, self._csv = None, None
        if self.path is not None:
            new = not self.path.exists() or self.path.stat().st_size == 0
            columns = list(COLUMNS)
            if not new:
                with open(self.path, newline="") as f:
                    columns = next(csv.reader(f), None) or columns
            self._file = open(self.path, "a", newline="")
            self._csv = csv.DictWriter(self._file, fieldnames=columns, extrasaction="ignore")
            if new:
                self._csv.writeheader()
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
            if self._csv is not None:
                self._csv.writerow(dict(zip(COLUMNS, (
                    m.actor_id, m.episode, m.seed, m.member, f"{m.ret:.4f}", m.length, int(m.collision),
                    int(m.off_road), m.near_collisions, m.lane_changes, _cell(m.cv_median), _cell(m.cv_above_safe),
                    m.cv_nonfinite,
                    m.weight_version, m.env_steps, self.learner_version, staleness,
                    "" if m.c_v_safe is None else f"{m.c_v_safe:g}"))))
            self._recent.append(m)
            self._staleness.append(staleness)
            self._env_steps[m.actor_id] = m.env_steps
            self.episodes += 1

    def flush(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.flush()

    def summary(self) -> dict:
        """The recent window (None where there are no episodes yet): means of return, length and
        lane changes; the shares of episodes that ended in a collision or off the road (together:
        recent_collision_share, and each); for c_v of the chosen actions the median of the
        episodes' medians, the 99th percentile of their 99th percentiles, the share of steps at or
        above c_v_safe and the count of non-finite values."""
        with self._lock:
            recent = list(self._recent)
            stale = list(self._staleness)
            steps = sum(self._env_steps.values())
        out = {"episodes": self.episodes, "rejected_episode_msgs": self.rejected,
               "actor_env_steps": steps, "recent_return": None, "recent_collision_share": None,
               "recent_cv_median": None, "recent_cv_above_safe": None, "recent_cv_nonfinite": 0,
               "recent_length": None, "staleness_mean": None, "recent_collision_only_share": None,
               "recent_off_road_share": None, "recent_lane_changes": None, "recent_cv_p99": None}
        if recent:
            medians = [m.cv_median for m in recent if m.cv_median is not None]
            p99s = [m.cv_p99 for m in recent if m.cv_p99 is not None]
            above = [(m.cv_above_safe, m.length) for m in recent if m.cv_above_safe is not None]
            out.update(recent_return=float(np.mean([m.ret for m in recent])),
                       recent_collision_share=float(np.mean([m.collision or m.off_road for m in recent])),
                       recent_length=float(np.mean([m.length for m in recent])),
                       recent_collision_only_share=float(np.mean([m.collision for m in recent])),
                       recent_off_road_share=float(np.mean([m.off_road for m in recent])),
                       recent_lane_changes=float(np.mean([m.lane_changes for m in recent])),
                       recent_cv_p99=float(np.percentile(p99s, 99)) if p99s else None,
                       recent_cv_median=float(np.median(medians)) if medians else None,
                       recent_cv_above_safe=(float(np.average([a for a, _ in above], weights=[n for _, n in above]))
                                             if above and sum(n for _, n in above) else None),
                       recent_cv_nonfinite=int(sum(m.cv_nonfinite for m in recent)),
                       staleness_mean=float(np.mean(stale)))
        return out

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()


def training_curve(path: Path, window: int) -> list[dict]:
    """episodes.csv summarised per `window` transitions: transitions so far, episodes, mean return,
    collision or off-road share, median of the episodes' median c_v ("" where the run's
    episodes.csv predates the cv_median column, or K=1)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out, steps, bucket = [], 0, []
    for r in rows:
        steps += int(r["length"])
        bucket.append(r)
        if steps >= (len(out) + 1) * window:
            cv = [float(b["cv_median"]) for b in bucket if b.get("cv_median")]
            out.append({"transitions": steps, "episodes": len(bucket),
                        "mean_return": float(np.mean([float(b["ret"]) for b in bucket])),
                        "collision_or_off_road_share": float(np.mean([b["collision"] == "1" or b["off_road"] == "1"
                                                                      for b in bucket])),
                        "cv_median": float(np.median(cv)) if cv else ""})
            bucket = []
    return out
