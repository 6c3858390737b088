"""rpf-train's live progress line, and an ETA a user can believe.

Why not tqdm's own estimate: before learning starts (replay.learning_starts, 50k) the actors
fill replay as fast as they can step, several times faster than the paper's replay ratio lets
them once the learner trains; an average that includes the warm-up promises the end hours too
early.  `SteadyRate` takes the rate over the last `window_s` seconds of the learning phase only.
"""
from __future__ import annotations

import collections
import time


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def fmt_duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    s = int(round(seconds))
    h, rest = divmod(s, 3600)
    return f"{h}h{rest // 60:02d}m" if h else f"{rest // 60}m{rest % 60:02d}s"


class SteadyRate:
    """Transitions per second over the recent learning phase, and the time to `total` at it."""

    def __init__(self, total: int, learning_starts: int, window_s: float = 300.0, min_span_s: float = 30.0):
        self.total, self.learning_starts = total, learning_starts
        self.window_s, self.min_span_s = window_s, min_span_s
        self._samples: collections.deque[tuple[float, int]] = collections.deque()

    def add(self, transitions: int, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if transitions < self.learning_starts:
            self._samples.clear()                   # warm-up: not the rate the run will keep
            return
        if self._samples and transitions < self._samples[-1][1]:
            self._samples.clear()                   # a restarted learner counts again from its checkpoint
        self._samples.append((now, transitions))
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.window_s:
            self._samples.popleft()

    def rate(self) -> float | None:
        """None until the learning phase has lasted min_span_s."""
        if len(self._samples) < 2:
            return None
        (t0, n0), (t1, n1) = self._samples[0], self._samples[-1]
        return (n1 - n0) / (t1 - t0) if t1 - t0 >= self.min_span_s and n1 > n0 else None

    def eta_s(self, transitions: int) -> float | None:
        r = self.rate()
        return None if r is None else max(0, self.total - transitions) / r


def progress_fields(st: dict, eta_s: float | None = None) -> dict[str, str]:
    """The live line: updates/s, stored transitions/s, env steps/s (episode-end granularity),
    recent return, collision share, median c_v of the chosen actions, the share of steps at or
    above the run's c_v_safe, and the safe rule in use with that threshold and its source
    (policy/rules.rule_label, policy/threshold.py); the ETA
    from the steady rate."""
    return {"upd/s": _fmt(st.get("updates_per_s"), ".0f"),
            "tr/s": _fmt(st.get("transitions_per_s"), ".0f"),
            "env/s": _fmt(st.get("env_steps_per_s"), ".0f"),
            "ret": _fmt(st.get("recent_return"), ".1f"),
            "col": _fmt(st.get("recent_collision_share"), ".2f"),
            "cv": _fmt(st.get("recent_cv_median"), ".4f"),
            "cv>safe": _fmt(st.get("recent_cv_above_safe"), ".2f"),
            "safe": "-" if st.get("c_v_safe") is None else
            f"{st.get('safe_rule', 'paper/cv/brake')} {st['c_v_safe']:g} ({st.get('c_v_safe_source')})",
            "ep": str(st.get("episodes", 0)),
            "eta": fmt_duration(eta_s)}
