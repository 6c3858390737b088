"""How a policy's standstill collisions happen: each instance of the OOD benchmark where a policy
collided, replayed with the world recorded, and read.

Why: the seed-1 RPF model's greedy policy collided in 25 of 200 standstill instances (the seed-0
model's in 0-1, DQN's in 1-5), and its safe policy in none.  The benchmark's table says how often,
not how: whether the ego drives into the stopped queue in its own lane, cuts into the slow row
beside it, or is hit from behind; whether it braked; what the safe policy did instead and when.

    python results/standstill_collisions.py --bench results/ood_bench/seed1_5m \\
        --checkpoint results/models/rpf_seed1.pt --config results/runs/grid5m/rpf_seed1/config.toml \\
        [--policy rpf_greedy] [--compare rpf_safe] [--other results/models/rpf_seed0.pt] [--out FILE]

Prints one line per colliding instance and a summary (the kinds counted); `--out` writes the
lines as CSV.  The instances are regenerated from the benchmark's seed and count (summary.json),
exactly as the benchmark ran them; each collision is checked to happen again (a replay that does
not collide is reported, never silently dropped).
"""
from __future__ import annotations

import argparse
import collections
import csv
import json
import sys
from pathlib import Path
from typing import Any

from rpf.actors.environment_loop import EpisodeResult, run_episode
from rpf.common.config import EnvConfig, load_config
from rpf.evaluation.ood.bench import Bench
from rpf.evaluation.ood.families import STOPPED
from rpf.evaluation.ood.suite import keep_lanes
from rpf.highway.env import HighwayEnv
from rpf.policy.spaces import ACTION_NAMES, SAFE_ACTION


def body(v: dict) -> tuple[float, float]:
    """A vehicle's extent along the road: x is its front bumper, behind it for forward traffic,
    ahead of it for oncoming (highway/trajectory.py's frames)."""
    return (v["x"] - v["length"], v["x"]) if v["direction"] > 0 else (v["x"], v["x"] + v["length"])


def collider(res: EpisodeResult, cfg: EnvConfig) -> dict[str, Any]:
    """The vehicle the ego met in the last frame: the one whose body is nearest the ego's, with
    where it was (the ego's lane or the next, ahead or behind by body centres) and what it was
    (the stopped queue, a 15 m/s slow car, background traffic)."""
    ego, *others = res.frames[-1]["vehicles"]
    ego_lo, ego_hi = body(ego)
    best, best_d, best_centre = None, float("inf"), 0.0
    for v in others:
        lo, hi = body(v)
        gap = max(lo - ego_hi, ego_lo - hi, 0.0)          # longitudinal gap between bodies, then lateral
        d = gap + max(abs(v["y"] - ego["y"]) - (v["width"] + ego["width"]) / 2, 0.0)
        if d < best_d:
            best, best_d, best_centre = v, d, (lo + hi) / 2
    if best is None:
        return {"what": "none", "where": "-", "gap_m": float("nan")}
    what = ("stopped queue" if best["desired"] < 10 * STOPPED else     # SUMO's speed factor: not exact
            "slow car (15 m/s)" if abs(best["desired"] - 15.0) < 1e-6 else "background")
    lane = "own lane" if abs(best["y"] - ego["y"]) < cfg.lane_width / 2 else "next lane"
    ahead = best_centre > (ego_lo + ego_hi) / 2
    return {"what": what, "where": f"{lane}, {'ahead' if ahead else 'behind'}", "gap_m": round(best_d, 2)}


def lane_of(frame: dict, cfg: EnvConfig) -> float:
    return frame["vehicles"][0]["y"] / cfg.lane_width


def describe(res: EpisodeResult, cfg: EnvConfig) -> dict[str, Any]:
    """The ego's last seconds: lane changes started, brakes, speed, lane at start and end."""
    starts = [s.t for s in res.steps if s.lane_change]
    last = res.steps[-5:]
    return {"steps": res.length, "lane_start": round(lane_of(res.frames[0], cfg), 2),
            "lane_end": round(lane_of(res.frames[-1], cfg), 2),
            "lane_changes": len(starts), "last_lc_start": starts[-1] if starts else None,
            "brakes_last5": sum(s.action == SAFE_ACTION for s in last),
            "speed_at_end": round(res.frames[-1]["vehicles"][0]["v"], 1),
            "actions_last5": " ".join(ACTION_NAMES[s.action] for s in last),
            "cv_max_last5": round(max((s.cv_chosen for s in last), default=float("nan")), 4),
            # how far the greedy choice was ahead of braking hard, by the ensemble mean
            "q_over_brake_last5": round(sum(s.q_mean[s.action] - s.q_mean[SAFE_ACTION] for s in last)
                                        / max(1, len(last)), 2)}


def first_difference(a: EpisodeResult, b: EpisodeResult) -> tuple[int | None, str]:
    """The first step where policy b chose otherwise than a, and why (a fallback or a switch)."""
    for sa, sb in zip(a.steps, b.steps, strict=False):
        if sa.action != sb.action:
            why = "fallback" if sb.fell_back else "switch"
            return sa.t, f"{ACTION_NAMES[sa.action]} -> {ACTION_NAMES[sb.action]} ({why}, c_v {sb.cv_chosen:.3f})"
    return None, "-"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bench", type=Path, required=True, help="an rpf-eval --ood-bench output folder")
    p.add_argument("--checkpoint", type=Path, required=True, help="the RPF model the bench ran")
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--family", default="standstill")
    p.add_argument("--policy", default="rpf_greedy")
    p.add_argument("--compare", default="rpf_safe", help="the policy replayed beside it (where it differs)")
    p.add_argument("--other", type=Path, help="another RPF model: its greedy policy on the same instances")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)

    meta = json.loads((args.bench / "summary.json").read_text())["meta"]
    cfg = load_config(args.config, ["run_dir=/nonexistent"])
    rows = list(csv.DictReader(open(args.bench / f"{args.family}.csv")))
    hit = [r["instance"] for r in rows if r["policy"] == args.policy and r["collision"] == "1"]
    bench = Bench(cfg, args.checkpoint, None, n=meta["instances"], seed=meta["seed"], c_v_safe=meta["c_v_safe"])
    cases = {c.name: (c, params) for c, params in bench.cases[args.family]}
    actors = bench.policies()
    other = Bench(cfg, args.other, None, n=meta["instances"], seed=meta["seed"]).policies() if args.other else None
    env = HighwayEnv(cfg.env)
    out: list[dict[str, Any]] = []
    try:
        for name in hit:
            case, params = cases[name]

            def play(actor, c=case):
                return run_episode(env, actor, scenario=c.scenario, max_steps=c.steps, record_q=True,
                                   record_frames=True, after_reset=lambda: keep_lanes(env.sumo, c.lane_changes_off))
            res = play(actors[args.policy][0])
            cmp = play(actors[args.compare][0])
            t, change = first_difference(res, cmp)
            row = {"instance": name, **params, "collided_again": res.collision, **collider(res, cfg.env),
                   **describe(res, cfg.env), f"{args.compare}_collision": cmp.collision,
                   f"{args.compare}_first_difference_t": t, f"{args.compare}_change": change}
            if other is not None:
                row["other_greedy_collision"] = play(other["rpf_greedy"][0]).collision
            out.append(row)
            print(", ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    finally:
        env.close()
    if not out:
        print(f"no {args.policy} collisions in {args.bench / (args.family + '.csv')}")
        return 0
    print(f"\n{len(out)} {args.policy} collisions of {args.family} ({args.bench}), replayed: "
          f"{sum(r['collided_again'] for r in out)} collide again")
    for key in ("what", "where", "ego_lane", "blockage", "lane_changes"):
        print(f"  by {key}: {dict(sorted(collections.Counter(r[key] for r in out).items(), key=str))}")
    print(f"  braking (-4/stay) in the last 5 decisions: "
          f"{dict(sorted(collections.Counter(r['brakes_last5'] for r in out).items()))}")
    print(f"  {args.compare} collides on them: {sum(r[f'{args.compare}_collision'] for r in out)}; its first "
          f"change: {dict(collections.Counter(r[f'{args.compare}_change'].split(' (')[0] for r in out))}")
    if other is not None:
        print(f"  the other model's greedy policy collides on them: {sum(r['other_greedy_collision'] for r in out)}")
    if args.out:
        with open(args.out, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(out[0]))
            w.writeheader()
            w.writerows(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
