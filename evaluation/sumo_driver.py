"""The SUMO driver baseline (SPEC §2): SUMO's own Krauss + LC2013 drives the ego truck.

Same episodes (same seeds, same scenario generator), same vehicle type except the headway
tau = t_gap, and the same reward code: it is `HighwayEnv(ego_driver="sumo")`, whose step
ignores the action.  Its mean return on the test episodes normalises the agents' returns.

`python -m rpf.evaluation.sumo_driver [--episodes N]` runs it on the first N test episodes
(default all 100) and prints each return and the mean.
"""
from __future__ import annotations

import logging
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field

from rpf.actors import environment_loop
from rpf.actors.policy_actor import SumoDriverActor
from rpf.common.cli import EXIT_BAD_CONFIG, config_parser, parse_config
from rpf.common.config import EnvConfig
from rpf.common.logs import setup_logging
from rpf.common.shutdown import ShutdownFlag
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TEST_SEEDS

log = logging.getLogger(__name__)


@dataclass
class SumoDriverResult:
    """One episode: `ret` is the undiscounted return, `events` counts what happened:
    near_time_gap, near_emergency_brake, lane_changes, off_road (always 0 here)."""
    seed: int
    ret: float
    length: int
    collision: bool
    events: dict[str, int] = field(default_factory=dict)


def run_sumo_driver_on_env(env: HighwayEnv, seed: int) -> SumoDriverResult:
    """One episode on an env built with ego_driver='sumo', through the one episode loop."""
    if env.ego_driver != "sumo":
        raise ValueError(f"run_sumo_driver_on_env needs HighwayEnv(ego_driver='sumo'), got {env.ego_driver!r}")
    r = environment_loop.run_episode(env, SumoDriverActor(), seed=seed)
    return SumoDriverResult(seed=int(seed), ret=r.ret, length=r.length, collision=r.collision,
                            events={"near_time_gap": r.near_time_gap, "near_emergency_brake": r.near_emergency_brake,
                                    "lane_changes": r.lane_changes, "off_road": int(r.off_road)})


def run_sumo_driver_episode(seed: int, env_cfg: EnvConfig | None = None,
                            env: HighwayEnv | None = None) -> SumoDriverResult:
    """The SUMO driver on the episode of `seed`.  Pass `env` (ego_driver='sumo') to reuse one;
    otherwise one is opened and closed here (libsumo allows one per process)."""
    if env is not None:
        return run_sumo_driver_on_env(env, seed)
    own = HighwayEnv(env_cfg, ego_driver="sumo")
    try:
        return run_sumo_driver_on_env(own, seed)
    finally:
        own.close()


def run_sumo_driver_episodes(seeds: Iterable[int], env_cfg: EnvConfig | None = None,
                             progress: bool = False, stop: ShutdownFlag | None = None
                             ) -> list[SumoDriverResult]:
    """Many episodes on one env; `progress` shows a tqdm bar; `stop` ends early when set."""
    seeds = list(seeds)
    env = HighwayEnv(env_cfg, ego_driver="sumo")
    results: list[SumoDriverResult] = []
    try:
        it: Iterable[int] = seeds
        if progress:
            from tqdm import tqdm
            it = tqdm(seeds, desc="SUMO driver", unit="episode")
        for seed in it:
            if stop is not None and stop.requested:
                break
            results.append(run_sumo_driver_on_env(env, seed))
    finally:
        env.close()
    return results


def main(argv: list[str] | None = None) -> int:
    parser = config_parser("rpf-sumo-driver", "SUMO driver baseline on the test episodes")
    parser.add_argument("--episodes", type=int, default=len(TEST_SEEDS),
                        help=f"first N of the {len(TEST_SEEDS)} test episodes (default all)")
    args, cfg = parse_config(parser, argv)
    if cfg is None:
        return EXIT_BAD_CONFIG
    logger = setup_logging("sumo_driver", cfg.log_level)
    if not 1 <= args.episodes <= len(TEST_SEEDS):
        logger.error("--episodes must be in 1..%d, got %d", len(TEST_SEEDS), args.episodes)
        return 2
    stop = ShutdownFlag()
    try:
        results = run_sumo_driver_episodes(TEST_SEEDS[:args.episodes], cfg.env, progress=True, stop=stop)
    except Exception:
        logger.exception("SUMO driver run failed")
        return 1
    for r in results:
        print(f"seed {r.seed}: return {r.ret:.3f} length {r.length} collision {r.collision} {r.events}")
    if not results:
        logger.error("no episode completed")
        return 1
    mean = sum(r.ret for r in results) / len(results)
    n_col = sum(r.collision for r in results)
    print(f"mean return {mean:.4f} over {len(results)} episodes; collisions {n_col}")
    if stop.requested:
        logger.warning("interrupted by %s after %d episodes", stop.signal_name, len(results))
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
