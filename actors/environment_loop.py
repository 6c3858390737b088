"""The one episode loop (Acme's EnvironmentLoop): training, test episodes, OOD cases, figures.

Every episode of the system runs here, so the `info` keys of HighwayEnv are tallied in one
place and every number (training statistics, test results, OOD traces, recorded pictures)
comes out of the same code path.  The actor (actors/core.Actor) chooses; a training actor
hands each step to its adder in `observe`, an evaluating actor has none.

Per step: actor.update() (new weights, if any), actor.select_action(obs), env.step,
actor.observe(...), and a StepRecord of the decision: c_v of the chosen action and the
continuous confidence 1 - (c_v - c_v_min)/(c_v_safe - c_v_min) with the actor's own c_v_min and
c_v_safe (its threshold), NaN where undefined (K=1, SUMO driver, an actor without a threshold),
reported unclipped.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rpf.actors.core import Actor
from rpf.common.shutdown import ShutdownFlag
from rpf.highway.env import HighwayEnv
from rpf.highway.scenario import Scenario
from rpf.highway.trajectory import ego_gaps, read_frame
from rpf.policy import confidence, ensemble_stats
from rpf.policy.spaces import ACTIONS


@dataclass(slots=True)
class StepRecord:
    """One decision at time t (s) and what the step that followed it gave."""
    t: int
    action: int
    fell_back: bool
    ego_speed: float                  # at decision time
    cv_chosen: float                  # NaN where undefined
    confidence: float                 # NaN where undefined
    reward: float
    near: list[str]
    cv: list[float] | None = None     # c_v of every action (with record_q)
    q_mean: list[float] | None = None
    q_members: np.ndarray | None = None   # [K] each member's Q of the chosen action (None: no network)
    lane_change: int = 0              # a lane change started: its direction (+1 left, -1 right), else 0
    greedy_action: int | None = None  # with record_q: what greedy on the ensemble mean would have chosen
    candidates: list[bool] | None = None  # with record_q: the actions the rule took the best of
    q_all: np.ndarray | None = None   # with record_q: float32 [K, A], every member's Q of every action
    obs: np.ndarray | None = None     # with record_q: the observation decided on (any detector rescores)
    handover: bool = False            # the SUMO driver drove this step (the `sumo` fallback); `action` is
                                      # the action table's description of what it did


@dataclass
class EpisodeResult:
    seed: int | None
    ret: float
    length: int
    collision: bool
    off_road: bool
    lane_changes: int
    near_time_gap: int
    near_emergency_brake: int
    steps: list[StepRecord] = field(default_factory=list)
    frames: list[dict[str, Any]] | None = None   # world states t = 0..length (record_frames)
    min_gap_ahead: float = math.nan
    min_gap_behind: float = math.nan

    @property
    def cv_chosen(self) -> np.ndarray:
        return np.array([s.cv_chosen for s in self.steps], dtype=np.float64)

    @property
    def fallbacks(self) -> int:
        return sum(s.fell_back for s in self.steps)

    @property
    def switches(self) -> int:
        """Decisions that took another action than greedy on the ensemble mean without falling back
        (the safe rule's other choice among the actions under its threshold); 0 where unrecorded."""
        return sum(not s.fell_back and s.greedy_action is not None and s.action != s.greedy_action
                   for s in self.steps)

    @property
    def near_collisions(self) -> int:
        """Steps with at least one near collision (r_near is paid at most once per step)."""
        return sum(bool(s.near) for s in self.steps)

    def cv_p99(self) -> float | None:
        """99th percentile of the finite c_v of the chosen actions; None where there is none."""
        cv = self.cv_chosen
        finite = cv[np.isfinite(cv)]
        return float(np.percentile(finite, 99)) if finite.size else None

    def cv_summary(self, c_v_safe: float) -> tuple[float | None, float | None, int]:
        """c_v of the chosen actions: (median of the finite values, share of steps at or above
        c_v_safe, how many were not finite); (None, None, 0) where undefined (K=1, no network).
        An infinite c_v (ensemble mean exactly 0) counts as above the threshold."""
        cv = self.cv_chosen
        defined = cv[~np.isnan(cv)]
        if defined.size == 0:
            return None, None, 0
        finite = defined[np.isfinite(defined)]
        median = float(np.median(finite)) if finite.size else None
        return median, float(np.mean(~(defined < c_v_safe))), int(defined.size - finite.size)


def _check_env_fits(env: HighwayEnv, actor: Actor) -> None:
    want = getattr(actor, "ego_driver", "agent")
    if env.ego_driver != want:
        raise ValueError(f"actor {actor.name!r} needs HighwayEnv(ego_driver={want!r}), "
                         f"the env has ego_driver={env.ego_driver!r}")


def run_episode(env: HighwayEnv, actor: Actor, *, seed: int | None = None, scenario: Scenario | None = None,
                max_steps: int | None = None,
                record_q: bool = False, record_frames: bool = False,
                after_reset: Callable[[], None] | None = None,
                before_step: Callable[[int], None] | None = None) -> EpisodeResult:
    """One episode: test or training episode `seed`, or `scenario` placed exactly.  `after_reset`
    runs once after placement (e.g. to switch off lane changes of scenario vehicles in libsumo);
    `before_step(t)` before each env step, after the decision of time t (e.g. a case's scripted
    events: evaluation/ood/cases.apply_events).
    `max_steps` ends the episode earlier than the env's own limit.  With `record_frames` every
    world state is kept (read from the env's SUMO) and the minimum gaps are computed."""
    _check_env_fits(env, actor)
    if (seed is None) == (scenario is None):
        raise ValueError("run_episode needs exactly one of seed= or scenario=")
    obs, info = env.reset(seed=seed) if scenario is None else env.reset(options={"scenario": scenario})
    if after_reset is not None:
        after_reset()
    actor.observe_first(obs)
    cfg = env.cfg
    c_v_min, c_v_safe = getattr(actor, "c_v_min", None), getattr(actor, "c_v_safe", None)
    frames = [read_frame(cfg, env.sumo)] if record_frames else None
    speed, t, done = float(info["ego_speed"]), 0, False
    res = EpisodeResult(seed=info["seed"], ret=0.0, length=0, collision=False, off_road=False,
                        lane_changes=0, near_time_gap=0, near_emergency_brake=0, frames=frames)
    limit = cfg.max_steps if max_steps is None else max_steps
    while not done and t < limit:
        actor.update()
        d = actor.select_action(obs)
        cv_all, cv_chosen, conf = None, math.nan, math.nan
        if d.q is not None and d.q.shape[0] > 1:
            cv_all = ensemble_stats(d.q)[2]
            cv_chosen = float(cv_all[d.action])
            if c_v_safe is not None and c_v_min is not None:
                conf = float(confidence(cv_chosen, c_v_min, c_v_safe))
        if before_step is not None:
            before_step(t)
        if d.handover:
            next_obs, reward, terminated, truncated, info = env.step(d.action, sumo_drives=True)
            done_action = int(info["action"])               # what the SUMO driver did
            if cv_all is not None:
                cv_chosen = float(cv_all[done_action])
                if c_v_safe is not None and c_v_min is not None:
                    conf = float(confidence(cv_chosen, c_v_min, c_v_safe))
        else:
            next_obs, reward, terminated, truncated, info = env.step(d.action)
            done_action = int(d.action)
        actor.observe(obs, d, reward, next_obs, terminated, truncated)
        near = info["near_collision"]
        rec = StepRecord(t, done_action, bool(d.fell_back), speed, cv_chosen, conf, float(reward), list(near),
                         q_members=None if d.q is None else d.q[:, done_action].astype(np.float64),
                         lane_change=ACTIONS[done_action][1] if info["lane_change_started"] else 0,
                         handover=bool(d.handover))
        if record_q and d.q is not None:
            rec.q_mean = d.q.mean(axis=0).astype(float).tolist()
            cv = cv_all.astype(float).tolist() if cv_all is not None else [math.nan] * d.q.shape[1]
            # an illegal action's c_v is no statistic of the decision (policy/legal_actions.py)
            rec.cv = cv if d.legal is None else [c if ok else math.nan for c, ok in zip(cv, d.legal)]
            rec.greedy_action = d.greedy
            rec.candidates = None if d.candidates is None else d.candidates.tolist()
            rec.q_all, rec.obs = np.array(d.q, dtype=np.float32), np.array(obs, dtype=np.float32)
        res.steps.append(rec)
        res.ret += float(reward)
        t += 1
        speed = float(info["ego_speed"])
        res.collision |= bool(info["collision"])
        res.off_road |= bool(info["off_road"])
        res.lane_changes += bool(info["lane_change_started"])
        res.near_time_gap += "time_gap" in near
        res.near_emergency_brake += "emergency_brake" in near
        if frames is not None:
            frames.append(read_frame(cfg, env.sumo))
        obs = next_obs
        done = terminated or truncated
    res.length = t
    if frames is not None:
        gaps = [ego_gaps(f, cfg) for f in frames]
        res.min_gap_ahead = min(g[0] for g in gaps)
        res.min_gap_behind = min(g[1] for g in gaps)
    return res


def run_test_episodes(env: HighwayEnv, actor: Actor, seeds: Iterable[int], *,
                      progress: bool = False, stop: ShutdownFlag | None = None,
                      desc: str = "evaluation", max_steps: int | None = None) -> list[EpisodeResult]:
    """The episodes of `seeds` in order; `stop` ends early (the caller sees fewer results).
    `max_steps` ends each earlier than the env's own limit."""
    seeds = list(seeds)
    it: Iterable[int] = seeds
    if progress:
        from tqdm import tqdm
        it = tqdm(seeds, desc=desc, unit="episode", leave=False)
    out = []
    for seed in it:
        if stop is not None and stop.requested:
            break
        out.append(run_episode(env, actor, seed=seed, max_steps=max_steps))
    return out
