"""Is an ensemble's overestimation the max in its target?  The test registered in docs/SPEC.md §6.

Why: RPF's values run past the returns (overestimation ratio ~1.3 at 5M) while DQN's level near 1.
RESULTS.md's explanation is that the max in the Double-DQN target turns the members' errors at s'
into a positive bias that compounds over the horizon, and that this needs errors which correlate
with the argmax, which the loss does not show.  This script measures it along the greedy policy
pi's own episodes, with an exact identity per member k (Q_k = f_k + beta p_k, legal actions as in
training, a_t pi's action, T the episode's length up to the value reference's horizon):

    Q_k(s_0, a_0) - G = A_k + B_k + T_k
    A_k = sum_{t<T-1} gamma^t delta_k,t,   delta_k,t = Q_k(s_t, a_t) - r_t - gamma max_a' Q_k(s_t+1, a')
    B_k = sum_{1<=t<=T-1} gamma^t gap_k,t, gap_k,t = max_a' Q_k(s_t, a') - Q_k(s_t, a_t) >= 0
    T_k = gamma^(T-1) (Q_k(s_T-1, a_T-1) - r_T-1)

A is what the member's own one-step targets leave unexplained on pi's states (what the loss
sees), B what its own max adds over the action pi takes, T the last step.  B also counts any real
advantage of the member's choice over pi's; `branch` measures that part on drawn (k, t): replay the
episode to t, take the member's argmax, follow pi to the horizon.

    python results/max_bias.py --checkpoint results/models/rpf_seed0.pt [--config RUN/config.toml]
        [--episodes 100] [--out results/max_bias/rpf_seed0.json]
    python results/max_bias.py --levels results/runs/grid5m/rpf_seed0 [RUN ...]
    python results/max_bias.py --report results/max_bias/rpf_seed0.json     # its figures again, no SUMO

`--levels` answers the registration's question 1 per run: the least-squares slope of the greedy
overestimation ratio over the evaluations at 4M-5M, per million transitions ("levels" at <= 0.05).

Prints the decomposition and the registered figures (s = mean B / mean e with its episode
bootstrap interval, f the real-advantage share of B with its interval over the draws); `--out`
writes them as JSON.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
from ablation_table import points

from rpf.actors.environment_loop import run_episode
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import RunConfig, load_config
from rpf.evaluation.outputs import to_float
from rpf.evaluation.value_calibration import value_env_config
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.policy.acting_checkpoint import read_acting_checkpoint

LEVEL_FROM, LEVEL_TO, LEVEL_SLOPE_MAX = 4_000_000, 5_000_000, 0.05   # question 1 (SPEC §6)
BRANCH_T_MAX = 230          # a branch starts early enough that >= 230 steps follow it (gamma^230 ~ 0.1)
N_BOOT = 2000


@dataclasses.dataclass
class Episode:
    """One recorded greedy episode: every member's Q of every action at every decision."""
    seed: int
    q: np.ndarray            # [T, K, A]
    legal: np.ndarray        # [T, A] bool
    action: np.ndarray       # [T]
    reward: np.ndarray       # [T]
    obs: np.ndarray          # [T, ...]
    terminal: bool           # the last step ended the episode (collision, off road); else cut at the horizon


def decompose(q: np.ndarray, legal: np.ndarray, action: np.ndarray, reward: np.ndarray,
              gamma: float) -> dict[str, np.ndarray]:
    """The module docstring's identity for every member: A, B, T [K], the error Q_k(s_0, a_0) - G [K],
    and gap [T, K].  Terminal or cut, the last step's term is the same expression (module docstring)."""
    q = np.asarray(q, np.float64)
    n = len(action)
    if n == 0:
        raise ValueError("an episode with no steps has nothing to decompose")
    chosen = q[np.arange(n), :, action]                              # [T, K]
    best = np.where(legal[:, None, :], q, -np.inf).max(axis=2)      # [T, K] each member's own max
    if not np.all(legal[np.arange(n), action]):
        raise ValueError("an action the policy took is not in its step's legal set")
    gap = best - chosen
    disc = gamma ** np.arange(n)
    delta = chosen[:-1] - reward[:-1, None] - gamma * best[1:]      # [T-1, K]
    a = (disc[:-1, None] * delta).sum(axis=0)
    b = (disc[1:, None] * gap[1:]).sum(axis=0)
    t = disc[-1] * (chosen[-1] - reward[-1])
    g = float((disc * reward).sum())
    return {"A": a, "B": b, "T": t, "error": chosen[0] - g, "gap": gap, "G": np.array(g)}


def record(env: HighwayEnv, actor: PolicyActor, seed: int, horizon: int) -> Episode:
    res = run_episode(env, actor, seed=seed, max_steps=horizon, record_q=True)
    if res.length < horizon and not (res.collision or res.off_road):
        raise RuntimeError(f"episode {seed} ended at {res.length} < {horizon} steps without a collision")
    s = res.steps
    return Episode(seed, np.stack([x.q_all for x in s]), np.array([x.candidates for x in s], bool),
                   np.array([x.action for x in s]), np.array([x.reward for x in s]), np.stack([x.obs for x in s]),
                   res.length < horizon)


class BranchActor:
    """pi, but at decision t the given action: one branch of a recorded episode (module docstring).
    Checks that the world at t is the recorded one (the env and pi are deterministic)."""

    def __init__(self, actor: PolicyActor, t: int, action: int, obs_at_t: np.ndarray):
        self.actor, self.t, self.action, self.obs_at_t, self.i = actor, t, action, obs_at_t, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.actor, name)

    def observe_first(self, obs) -> None:
        self.i = 0
        self.actor.observe_first(obs)

    def select_action(self, obs):
        d = self.actor.select_action(obs)
        if self.i == self.t:
            if not np.allclose(obs, self.obs_at_t, atol=1e-6):
                raise RuntimeError(f"the replay's world at t = {self.t} is not the recorded one")
            d = dataclasses.replace(d, action=self.action)
        self.i += 1
        return d


def draw(episode: Episode, gap: np.ndarray, gamma: float, rng: np.random.Generator) -> tuple[int, int] | None:
    """One (t, k) with the member's argmax != pi's action and t < BRANCH_T_MAX, probability ∝ gamma^t gap."""
    w = gap[:BRANCH_T_MAX] * (gamma ** np.arange(min(len(gap), BRANCH_T_MAX)))[:, None]
    w = np.where(w > 1e-9, w, 0.0)
    if w.sum() <= 0:
        return None
    i = rng.choice(w.size, p=(w / w.sum()).ravel())
    return divmod(int(i), gap.shape[1])


def branch(env: HighwayEnv, actor: PolicyActor, ep: Episode, t: int, k: int | None, horizon: int, gamma: float,
           rng: np.random.Generator | None = None) -> float:
    """adv: the discounted return from t with member k's argmax at t and pi after, minus pi's own.
    k None: a legal action other than pi's drawn uniformly with `rng` instead (the control)."""
    if k is None:
        a = int(rng.choice([x for x in np.flatnonzero(ep.legal[t]) if x != ep.action[t]]))
    else:
        a = int(np.argmax(np.where(ep.legal[t], ep.q[t, k], -np.inf)))
    res = run_episode(env, BranchActor(actor, t, a, ep.obs[t]), seed=ep.seed, max_steps=horizon)
    mine, pis = np.array([x.reward for x in res.steps][t:]), ep.reward[t:]
    return float((mine * gamma ** np.arange(len(mine))).sum() - (pis * gamma ** np.arange(len(pis))).sum())


def boot_ratio(num: np.ndarray, den: np.ndarray, rng: np.random.Generator) -> tuple[float, float]:
    """95% bootstrap interval of sum(num)/sum(den) over resampled items."""
    idx = rng.integers(len(num), size=(N_BOOT, len(num)))
    r = num[idx].sum(axis=1) / den[idx].sum(axis=1)
    return float(np.percentile(r, 2.5)), float(np.percentile(r, 97.5))


def analyse(cfg: RunConfig, checkpoint: Path, n_episodes: int, branches: bool = True,
            progress=None, control: bool = False) -> dict[str, Any]:
    """The registered figures; `control` adds, at each drawn t, a branch on a random other legal
    action (added after seed 0's result: is a member's choice better than pi's, or any deviation?)."""
    ck = read_acting_checkpoint(checkpoint)
    gamma, horizon = cfg.agent.gamma, cfg.eval.value_horizon
    env = HighwayEnv(value_env_config(cfg.env, horizon))
    actor = PolicyActor(ck.net, "greedy", cfg.agent, legal_lanes=ck.legal_lanes)
    rng, control_rng = np.random.default_rng(0), np.random.default_rng(2)
    rows, draws = [], []
    try:
        for i, seed in enumerate(list(TEST_SEEDS)[:n_episodes]):
            ep = record(env, actor, seed, horizon)
            d = decompose(ep.q, ep.legal, ep.action, ep.reward, gamma)
            row = {"seed": seed, "steps": len(ep.action), "terminal": ep.terminal, "G": float(d["G"]),
                   "error": float(d["error"].mean()), "A": float(d["A"].mean()), "B": float(d["B"].mean()),
                   "T": float(d["T"].mean()), "member_error": d["error"].tolist(),
                   "differs_share": float(np.mean(d["gap"] > 1e-9))}
            rows.append(row)
            pick = draw(ep, d["gap"], gamma, rng) if branches and ck.k > 1 else None
            if pick is not None:
                t, k = pick
                draws.append({"seed": seed, "t": t, "k": k, "gap": float(d["gap"][t, k]),
                              "adv": branch(env, actor, ep, t, k, horizon, gamma)})
                if control:
                    draws[-1]["adv_random"] = branch(env, actor, ep, t, None, horizon, gamma, control_rng)
            if progress:
                progress(i + 1, row)
    finally:
        env.close()
    return summarise(rows, draws, ck.k, str(checkpoint))


def summarise(rows: list[dict], draws: list[dict], k: int, name: str) -> dict[str, Any]:
    rng = np.random.default_rng(1)
    ok = [r for r in rows if r["G"] >= 1.0]
    e, b = np.array([r["error"] for r in ok]), np.array([r["B"] for r in ok])
    out: dict[str, Any] = {"checkpoint": name, "k": k, "episodes": len(rows), "episodes_used": len(ok),
                           "G_low_left_out": len(rows) - len(ok)}
    for key in ("error", "A", "B", "T", "G", "differs_share"):
        out[f"mean_{key}"] = float(np.mean([r[key] for r in ok])) if ok else math.nan
    out["ratio"] = float(np.mean([(r["G"] + r["error"]) / r["G"] for r in ok])) if ok else math.nan
    out["s"] = float(b.sum() / e.sum()) if ok and e.sum() != 0 else math.nan
    out["s_ci"] = list(boot_ratio(b, e, rng)) if len(ok) > 1 and e.sum() != 0 else [math.nan, math.nan]
    if draws:
        adv, gap = np.array([x["adv"] for x in draws]), np.array([x["gap"] for x in draws])
        ratio = adv / gap
        idx = rng.integers(len(ratio), size=(N_BOOT, len(ratio)))

        def ci(x: np.ndarray) -> list[float]:          # the same resampled draws for every figure
            return [float(np.percentile(x[idx].mean(axis=1), q)) for q in (2.5, 97.5)]

        out.update(f=float(ratio.mean()), f_ci=ci(ratio), draws=len(draws), mean_gap_drawn=float(gap.mean()),
                   mean_adv_drawn=float(adv.mean()), mean_adv_drawn_ci=ci(adv))
        if "adv_random" in draws[0]:
            rnd = np.array([x["adv_random"] for x in draws])
            out.update(mean_adv_random=float(rnd.mean()), mean_adv_random_ci=ci(rnd),
                       adv_member_minus_random_ci=ci(adv - rnd))
    else:
        out.update(f=math.nan, f_ci=[math.nan, math.nan], draws=0)
    out["verdict"] = verdict(out)
    out["rows"], out["branches"] = rows, draws
    return out


def verdict(o: dict[str, Any]) -> str:
    """SPEC §6's criterion at one seed: supported, refuted or neither ("-" for a single network; a model
    whose values lie below the returns has no overestimate for the max to explain)."""
    if o["k"] < 2:
        return "-"
    if not o["mean_error"] > 0:
        return "no overestimate to explain (e <= 0)"
    lo, hi = o["s_ci"]
    if hi < 0.5 or (o["draws"] and o["f_ci"][0] > 0.5):
        return "refuted"
    if o["mean_error"] > 0 and lo > 0.5 and o["draws"] and o["f"] <= 0.5:
        return "supported"
    return "not settled"


def report(o: dict[str, Any]) -> str:
    lines = [f"{o['checkpoint']}: K={o['k']}, {o['episodes_used']} of {o['episodes']} episodes "
             f"(G < 1 left out: {o['G_low_left_out']}), ratio {o['ratio']:.3f}",
             f"  e = Q(s0,a0) - G: {o['mean_error']:+.2f} = A {o['mean_A']:+.2f} + B {o['mean_B']:+.2f} "
             f"+ T {o['mean_T']:+.2f}   (G {o['mean_G']:.2f}; a member's argmax differs from pi's on "
             f"{100 * o['mean_differs_share']:.1f}% of (decision, member))",
             f"  s = B / e = {o['s']:.3f} [{o['s_ci'][0]:.3f}, {o['s_ci'][1]:.3f}]"]
    if o["draws"]:
        lines.append(f"  f = real advantage / gap over {o['draws']} branches = {o['f']:.3f} "
                     f"[{o['f_ci'][0]:.3f}, {o['f_ci'][1]:.3f}] (mean gap {o['mean_gap_drawn']:.3f}, "
                     f"mean adv {o['mean_adv_drawn']:+.3f} [{o['mean_adv_drawn_ci'][0]:+.3f}, "
                     f"{o['mean_adv_drawn_ci'][1]:+.3f}])")
    if "mean_adv_random" in o:
        ci, diff = o["mean_adv_random_ci"], o["adv_member_minus_random_ci"]
        lines.append(f"  control, a random other legal action at the same t: mean adv {o['mean_adv_random']:+.3f} "
                     f"[{ci[0]:+.3f}, {ci[1]:+.3f}]; the member's minus it: [{diff[0]:+.3f}, {diff[1]:+.3f}]")
    lines.append(f"  verdict: {o['verdict']}")
    return "\n".join(lines)


def ratio_slope(rows: dict[int, dict]) -> tuple[float, int]:
    """Least-squares slope of the overestimation ratio per million transitions over LEVEL_FROM..LEVEL_TO
    (nominal points -> greedy history rows), and how many evaluations it rests on."""
    pts = [(t, to_float(r.get("overestimation_ratio"))) for t, r in rows.items() if LEVEL_FROM <= t <= LEVEL_TO]
    pts = [(t, v) for t, v in pts if math.isfinite(v)]
    if len(pts) < 3:
        return math.nan, len(pts)
    x, y = np.array([t for t, _ in pts]) / 1e6, np.array([v for _, v in pts])
    return float(np.polyfit(x, y, 1)[0]), len(pts)


def levels(runs: list[Path]) -> str:
    lines = [f"| run | evaluations at {LEVEL_FROM / 1e6:g}M-{LEVEL_TO / 1e6:g}M | slope of the ratio per 1M "
             f"| levels (<= {LEVEL_SLOPE_MAX}) |", "| --- | --- | --- | --- |"]
    for run in runs:
        slope, n = ratio_slope(points(run))
        lines.append(f"| {run.name} | {n} | {slope:+.3f} | "
                     f"{'-' if not math.isfinite(slope) else 'yes' if slope <= LEVEL_SLOPE_MAX else 'no'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--levels", type=Path, nargs="+", metavar="RUN", help="question 1: the runs' slopes, then exit")
    p.add_argument("--report", type=Path, metavar="JSON", help="summarise an --out file again and print it")
    p.add_argument("--checkpoint", type=Path)
    p.add_argument("--config", type=Path, help="the run's config.toml (default: the defaults)")
    p.add_argument("--episodes", type=int, default=len(TEST_SEEDS))
    p.add_argument("--no-branches", action="store_true", help="the decomposition only")
    p.add_argument("--random-control", action="store_true",
                   help="at each drawn t also branch on a random other legal action (not registered)")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    if args.levels:
        print(levels(args.levels))
        return 0
    if args.report:
        o = json.loads(args.report.read_text())
        print(report(summarise(o["rows"], o["branches"], o["k"], o["checkpoint"])))
        return 0
    if args.checkpoint is None:
        p.error("--checkpoint is required (or --levels, --report)")
    if not 1 <= args.episodes <= len(TEST_SEEDS):
        p.error(f"--episodes must be in 1..{len(TEST_SEEDS)}")
    if not args.checkpoint.is_file():
        p.error(f"--checkpoint {args.checkpoint}: no such file")
    cfg = load_config(args.config, [])

    def progress(i: int, row: dict) -> None:
        if i % 10 == 0:
            print(f"max_bias: {i}/{args.episodes} episodes", file=sys.stderr, flush=True)

    out = analyse(cfg, args.checkpoint, args.episodes, branches=not args.no_branches, progress=progress,
                  control=args.random_control)
    print(report(out))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
