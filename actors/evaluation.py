"""Evaluation (SPEC §4): run a policy on the fixed test episodes and summarise what it did.

One episode runner serves the test episodes, the out-of-distribution cases and the recorded
episodes of the figures, so every number comes out of the same code path.  An agent is
anything with `act(obs) -> Decision`:
  - `NetworkAgent`: a checkpoint's ensemble.  rule "greedy" = argmax of the ensemble mean with
    no threshold (the paper's test runs; for a DQN checkpoint, K=1, that is its single member);
    rule "safe" = SPEC §3's deployed policy (learner/policy.safe_action, fallback a_safe).
  - `SumoDriverAgent`: SUMO's own driver (the env must be HighwayEnv(ego_driver="sumo"), which
    ignores the action): evaluating it here must give normalised return 1.0.
c_v of the chosen action is NaN where it is undefined (K=1, SUMO driver).  The continuous
confidence 1 - (c_v - c_v_min)/(c_v_safe - c_v_min) is reported unclipped, per step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Protocol

import numpy as np

from rpf.actors.highway_env import HighwayEnv
from rpf.actors.scenario import Scenario
from rpf.actors.trajectory import ego_gaps, read_frame
from rpf.common.shutdown import ShutdownFlag
from rpf.common.spaces import SAFE_ACTION
from rpf.learner.policy import confidence, ensemble_stats, greedy_action, safe_action

RULES = ("greedy", "safe")


@dataclass
class Decision:
    action: int
    fell_back: bool = False           # the safe rule found no action with c_v < c_v_safe
    q: np.ndarray | None = None       # [K, A] of every member, None for the SUMO driver


class Agent(Protocol):
    name: str

    def act(self, obs: np.ndarray) -> Decision: ...


class QNetwork(Protocol):
    k: int

    def q_values(self, obs: np.ndarray) -> np.ndarray: ...


class NetworkAgent:
    """A Q-ensemble (learner/policy.ActingNetwork or anything with q_values(obs) -> [K, A])."""

    def __init__(self, net: QNetwork, rule: str = "greedy", c_v_safe: float = 0.02, name: str = ""):
        if rule not in RULES:
            raise ValueError(f"policy rule must be one of {RULES}, got {rule!r}")
        if rule == "safe" and net.k < 2:
            raise ValueError(f"the safe policy needs an ensemble (K >= 2) for c_v; this network has K={net.k}")
        if not (isinstance(c_v_safe, (int, float)) and c_v_safe > 0 and math.isfinite(c_v_safe)):
            raise ValueError(f"c_v_safe must be a positive finite number, got {c_v_safe!r}")
        self.net, self.rule, self.c_v_safe = net, rule, float(c_v_safe)
        self.name = name or rule

    def act(self, obs: np.ndarray) -> Decision:
        q = self.net.q_values(obs)
        if self.rule == "safe":
            action, fell_back = safe_action(q, self.c_v_safe)
            return Decision(action, fell_back, q)
        return Decision(greedy_action(q.mean(axis=0)), False, q)


class SumoDriverAgent:
    """SUMO drives the ego; the action sent is ignored by HighwayEnv(ego_driver='sumo')."""
    name = "sumo_driver"

    def act(self, obs: np.ndarray) -> Decision:
        return Decision(SAFE_ACTION)


@dataclass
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


def _check_env_fits(env: HighwayEnv, agent: Agent) -> None:
    want = "sumo" if isinstance(agent, SumoDriverAgent) else "agent"
    if env.ego_driver != want:
        raise ValueError(f"agent {agent.name!r} needs HighwayEnv(ego_driver={want!r}), "
                         f"the env has ego_driver={env.ego_driver!r}")


def run_episode(env: HighwayEnv, agent: Agent, *, seed: int | None = None, scenario: Scenario | None = None,
                c_v_min: float = 0.01, c_v_safe: float = 0.02, max_steps: int | None = None,
                record_q: bool = False, record_frames: bool = False,
                after_reset: Callable[[], None] | None = None) -> EpisodeResult:
    """One episode: test episode `seed`, or `scenario` placed exactly.  `after_reset` runs once
    after placement (e.g. to switch off lane changes of scenario vehicles in libsumo).
    `max_steps` ends the episode earlier than the env's own limit.  With `record_frames`
    (needs libsumo, which the env holds) every world state is kept and the minimum gaps
    are computed."""
    _check_env_fits(env, agent)
    if (seed is None) == (scenario is None):
        raise ValueError("run_episode needs exactly one of seed= or scenario=")
    obs, info = env.reset(seed=seed) if scenario is None else env.reset(options={"scenario": scenario})
    if after_reset is not None:
        after_reset()
    cfg = env.cfg
    frames = [read_frame(cfg)] if record_frames else None
    speed, ret, t, done = float(info["ego_speed"]), 0.0, 0, False
    res = EpisodeResult(seed=info["seed"], ret=0.0, length=0, collision=False, off_road=False,
                        lane_changes=0, near_time_gap=0, near_emergency_brake=0, frames=frames)
    limit = cfg.max_steps if max_steps is None else max_steps
    while not done and t < limit:
        d = agent.act(obs)
        cv_all = cv_chosen = conf = None
        if d.q is not None and d.q.shape[0] > 1:
            mean, _, cv_all = ensemble_stats(d.q)
            cv_chosen = float(cv_all[d.action])
            conf = float(confidence(cv_chosen, c_v_min, c_v_safe))
        obs, reward, terminated, truncated, info = env.step(d.action)
        rec = StepRecord(t=t, action=int(d.action), fell_back=bool(d.fell_back), ego_speed=speed,
                         cv_chosen=math.nan if cv_chosen is None else cv_chosen,
                         confidence=math.nan if conf is None else conf, reward=float(reward),
                         near=list(info["near_collision"]))
        if record_q and d.q is not None:
            rec.q_mean = d.q.mean(axis=0).astype(float).tolist()
            rec.cv = cv_all.astype(float).tolist() if cv_all is not None else [math.nan] * d.q.shape[1]
        res.steps.append(rec)
        ret += reward
        t += 1
        speed = float(info["ego_speed"])
        res.collision |= bool(info["collision"])
        res.off_road |= bool(info["off_road"])
        res.lane_changes += bool(info["lane_change_started"])
        res.near_time_gap += "time_gap" in info["near_collision"]
        res.near_emergency_brake += "emergency_brake" in info["near_collision"]
        if frames is not None:
            frames.append(read_frame(cfg))
        done = terminated or truncated
    res.ret, res.length = float(ret), t
    if frames is not None:
        gaps = [ego_gaps(f, cfg) for f in frames]
        res.min_gap_ahead = min(g[0] for g in gaps)
        res.min_gap_behind = min(g[1] for g in gaps)
    return res


def run_test_episodes(env: HighwayEnv, agent: Agent, seeds: Iterable[int], *, c_v_min: float = 0.01,
                      c_v_safe: float = 0.02, progress: bool = False, stop: ShutdownFlag | None = None,
                      desc: str = "evaluation") -> list[EpisodeResult]:
    """The episodes of `seeds` in order; `stop` ends early (the caller sees fewer results)."""
    seeds = list(seeds)
    it: Iterable[int] = seeds
    if progress:
        from tqdm import tqdm
        it = tqdm(seeds, desc=desc, unit="episode", leave=False)
    out = []
    for seed in it:
        if stop is not None and stop.requested:
            break
        out.append(run_episode(env, agent, seed=seed, c_v_min=c_v_min, c_v_safe=c_v_safe))
    return out


def cv_stats(values: Iterable[float] | np.ndarray, prefix: str = "cv_") -> dict[str, float]:
    """mean, std (population), percentiles 1 and 99 and max of the finite c_v values (NaN
    when there are none), and how many were not finite (inf: an ensemble mean of exactly 0)."""
    arr = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=np.float64)
    nan_or_inf = ~np.isfinite(arr)
    fin = arr[~nan_or_inf]
    out = {f"{prefix}nonfinite": int(np.isinf(arr).sum())}
    if fin.size == 0:
        out.update({f"{prefix}{k}": math.nan for k in ("mean", "std", "p1", "p99", "max")})
    else:
        out.update({f"{prefix}mean": float(fin.mean()), f"{prefix}std": float(fin.std()),
                    f"{prefix}p1": float(np.percentile(fin, 1)), f"{prefix}p99": float(np.percentile(fin, 99)),
                    f"{prefix}max": float(fin.max())})
    return out


def normalised_return(mean_return: float, sumo_mean_return: float) -> float:
    if not (math.isfinite(sumo_mean_return) and sumo_mean_return > 0):
        raise ValueError(f"the SUMO driver's mean return must be positive to normalise by it, "
                         f"got {sumo_mean_return!r}")
    return mean_return / sumo_mean_return


def summarise(results: list[EpisodeResult], sumo_returns: dict[int, float]) -> dict[str, Any]:
    """Overall figures: share of collision-free episodes (neither a collision nor leaving the
    road, both of which end an episode with r_col), mean return normalised by the SUMO
    driver's mean return on the SAME episodes, c_v of the chosen action pooled over all steps."""
    if not results:
        raise ValueError("no episode to summarise")
    missing = [r.seed for r in results if r.seed not in sumo_returns]
    if missing:
        raise ValueError(f"no SUMO-driver return for seeds {missing[:5]}")
    mean_ret = float(np.mean([r.ret for r in results]))
    sumo_mean = float(np.mean([sumo_returns[r.seed] for r in results]))
    all_cv = np.concatenate([r.cv_chosen for r in results])
    conf = np.array([s.confidence for r in results for s in r.steps], dtype=np.float64)
    n_steps = sum(r.length for r in results)
    out: dict[str, Any] = {
        "n_episodes": len(results), "n_steps": n_steps,
        "collision_free_share": float(np.mean([not (r.collision or r.off_road) for r in results])),
        "collisions": int(sum(r.collision for r in results)), "off_road": int(sum(r.off_road for r in results)),
        "mean_return": mean_ret, "sumo_mean_return": sumo_mean,
        "normalised_return": normalised_return(mean_ret, sumo_mean),
        "fallback_share": sum(r.fallbacks for r in results) / max(n_steps, 1),
        "near_time_gap": int(sum(r.near_time_gap for r in results)),
        "near_emergency_brake": int(sum(r.near_emergency_brake for r in results)),
        "lane_changes": int(sum(r.lane_changes for r in results)),
    }
    out.update(cv_stats(all_cv))
    fin = conf[np.isfinite(conf)]
    out["confidence_mean"] = float(fin.mean()) if fin.size else math.nan
    out["confidence_min"] = float(fin.min()) if fin.size else math.nan
    return out


def episode_rows(results: list[EpisodeResult], sumo_returns: dict[int, float]) -> list[dict[str, Any]]:
    """One row per episode for episodes.csv."""
    rows = []
    for r in results:
        sumo = sumo_returns.get(r.seed, math.nan)
        row = {"seed": r.seed, "return": r.ret, "sumo_return": sumo, "length": r.length,
               "collision": int(r.collision), "off_road": int(r.off_road), "lane_changes": r.lane_changes,
               "near_time_gap": r.near_time_gap, "near_emergency_brake": r.near_emergency_brake,
               "fallbacks": r.fallbacks}
        row.update(cv_stats(r.cv_chosen))
        rows.append(row)
    return rows


def step_rows(results: list[EpisodeResult]) -> list[dict[str, Any]]:
    """One row per decision for steps.csv (c_v and confidence of the chosen action)."""
    return [{"seed": r.seed, "t": s.t, "action": s.action, "fell_back": int(s.fell_back),
             "ego_speed": s.ego_speed, "cv_chosen": s.cv_chosen, "confidence": s.confidence,
             "reward": s.reward, "near": "+".join(s.near)} for r in results for s in r.steps]
