"""HighwayEnv speed on this machine, one process, every comparison measured in this run.

Prints: env steps/s under a random policy with resets included (target >= 5,000/s), the same
over full 100-step episodes (SUMO-driver mode) and env.step alone, reset median ms
(target <= 5 ms), raw libsumo steps/s on the same episodes and the ratios, the state read
by per-value getters vs subscriptions (3 values per vehicle), the env's state read (2 values
per vehicle) by the public getters vs the compiled functions it calls (sumo_net.FastVehicleCalls),
reset by remove/re-add vs simulation.load, and the TraCI backend (the `sumo` program over a
socket, highway/sumo_traci.py) next to libsumo in the same run: env steps/s and reset, and the
same steps with the state read by per-value getters instead of subscriptions.  Bounded: about 45 s.

    python bench/bench_env.py [--seconds 4]
"""
from __future__ import annotations

import argparse
import time

import libsumo
import numpy as np

from rpf.common.config import EnvConfig
from rpf.highway.env import HighwayEnv
from rpf.highway.scenario import generate_training_scenario, insert_scenario
from rpf.highway.sumo_net import network_path, sumo_options

C = libsumo.constants


def env_random_policy(env: HighwayEnv, seconds: float) -> tuple[float, int, int]:
    rng = np.random.default_rng(0)
    steps = episodes = 0
    t0 = time.perf_counter()
    seed = 0
    while time.perf_counter() - t0 < seconds:
        env.reset(seed=seed)
        seed += 1
        episodes += 1
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(int(rng.integers(10)))
            steps += 1
            done = term or trunc
    return steps / (time.perf_counter() - t0), steps, episodes


def env_full_episodes(env: HighwayEnv, seconds: float) -> tuple[float, float, float]:
    """Steps/s over whole episodes (resets included), steps/episode, and env.step alone in µs."""
    steps, seed, in_step, t0 = 0, 0, 0.0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        env.reset(seed=seed)
        seed += 1
        done = False
        while not done:
            t = time.perf_counter()
            _, _, term, trunc, _ = env.step(0)
            in_step += time.perf_counter() - t
            steps += 1
            done = term or trunc
    return steps / (time.perf_counter() - t0), steps / seed, in_step / steps * 1e6


def reset_ms(env: HighwayEnv, n: int) -> np.ndarray:
    out = []
    for seed in range(n):
        t = time.perf_counter()
        env.reset(seed=seed)
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def raw_libsumo(env: HighwayEnv, seconds: float, read: str) -> float:
    """Same episodes, libsumo driven directly: simulationStep (+ the state read, if asked)."""
    ids = ["ego"] + [f"v{i:02d}" for i in range(25)]
    vars_ = [C.VAR_POSITION, C.VAR_SPEED, C.VAR_SPEED_LAT]
    steps, seed, busy = 0, 0, 0.0
    while busy < seconds:
        env.reset(seed=seed)
        seed += 1
        if read == "subscriptions":
            for v in ids:
                libsumo.vehicle.subscribe(v, vars_)
        t = time.perf_counter()
        for _ in range(100):
            libsumo.simulationStep()
            if read == "getters":
                for v in ids:
                    libsumo.vehicle.getPosition(v)
                    libsumo.vehicle.getSpeed(v)
                    libsumo.vehicle.getLateralSpeed(v)
            elif read == "subscriptions":
                libsumo.vehicle.getAllSubscriptionResults()
        busy += time.perf_counter() - t
        steps += 100
        if read == "subscriptions":
            for v in ids:
                libsumo.vehicle.unsubscribe(v)   # before removal, or libsumo raises next step
    return steps / busy


def state_read_us(env: HighwayEnv, n: int) -> tuple[float, float]:
    """The env's per-step read (position and speed of every vehicle) by the public
    libsumo.vehicle getters vs the FastVehicleCalls the env uses, alternated, in µs per read."""
    env.reset(seed=0)
    ids, fast, veh = env._ids, env._sim.fast, libsumo.vehicle
    pub = priv = 0.0
    for _ in range(n):
        t = time.perf_counter()
        list(map(veh.getPosition, ids))
        list(map(veh.getSpeed, ids))
        t1 = time.perf_counter()
        list(map(fast.get_position, ids))
        list(map(fast.get_speed, ids))
        pub, priv = pub + t1 - t, priv + time.perf_counter() - t1
    return pub / n * 1e6, priv / n * 1e6


def traci_getters(env: HighwayEnv, seconds: float) -> float:
    """TraCI steps/s when the state is read by per-value getters (2 per vehicle, each a round
    trip) instead of the subscriptions the env uses: same episodes, env placement."""
    conn, steps, seed, busy = env.sumo, 0, 0, 0.0
    while busy < seconds:
        env.reset(seed=seed)
        seed += 1
        ids = list(env._ids)
        t = time.perf_counter()
        for _ in range(50):
            conn.vehicle.setSpeed("ego", 25.0)
            conn.simulationStep()
            [conn.vehicle.getPosition(v) for v in ids]
            [conn.vehicle.getSpeed(v) for v in ids]
            conn.simulation.getArrivedNumber()
            conn.simulation.getCollidingVehiclesIDList()
        busy += time.perf_counter() - t
        steps += 50
    return steps / busy


def load_reset_ms(env: HighwayEnv, cfg: EnvConfig, n: int) -> np.ndarray:
    """The alternative reset: simulation.load of the whole simulation, then insertion."""
    net = network_path("oneway", cfg.n_lanes, cfg.lane_width, cfg.road_length)
    opts = sumo_options(cfg, net, env._sim._types)
    out = []
    for seed in range(n):
        sc = generate_training_scenario(seed, cfg)
        t = time.perf_counter()
        libsumo.load(opts)
        libsumo.route.add("fwd", ["highway"])
        insert_scenario(libsumo, sc, cfg, "ego", ego_ours=True)
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="per measurement")
    args = parser.parse_args(argv)
    cfg = EnvConfig()
    env = HighwayEnv(cfg)
    try:
        env_random_policy(env, 0.5)   # warm-up
        sps, steps, eps = env_random_policy(env, args.seconds)
        res = reset_ms(env, 500)
        raw = raw_libsumo(env, args.seconds, "none")
        raw_get = raw_libsumo(env, args.seconds, "getters")
        raw_sub = raw_libsumo(env, args.seconds, "subscriptions")
        read_pub, read_fast = state_read_us(env, 20000)
        gen_ms = np.median([_timed(generate_training_scenario, s, cfg) for s in range(300)]) * 1e3
        load = load_reset_ms(env, cfg, 100)
        tra = HighwayEnv(cfg, backend="traci")    # a second env in this process: TraCI
        try:
            env_random_policy(tra, 0.5)
            traci_sps = env_random_policy(tra, args.seconds)[0]
            lib_sps = env_random_policy(env, args.seconds)[0]   # libsumo again, right after
            traci_res = reset_ms(tra, 100)
            traci_get = traci_getters(tra, args.seconds / 2)
        finally:
            tra.close()
    finally:
        env.close()
    sumo_env = HighwayEnv(cfg, ego_driver="sumo")   # libsumo: the first env of the process again
    tra_sumo = HighwayEnv(cfg, ego_driver="sumo", backend="traci")
    try:
        full_sps, full_len, step_us = env_full_episodes(sumo_env, args.seconds)
        tra_full_sps, _, tra_step_us = env_full_episodes(tra_sumo, args.seconds)
    finally:
        tra_sumo.close()
        sumo_env.close()
    print(f"env, random policy, resets included: {sps:8.0f} steps/s "
          f"({steps} steps, {eps} episodes, {steps / eps:.1f} steps/episode)  target >= 5000")
    print(f"env, SUMO-driver mode, resets included: {full_sps:8.0f} steps/s "
          f"({full_len:.1f} steps/episode); env.step alone {step_us:.1f} us")
    print(f"reset (generate + remove/re-add 26 vehicles + 1 SUMO step): median {np.median(res):.3f} ms, "
          f"p90 {np.percentile(res, 90):.3f} ms  target <= 5 ms")
    print(f"  of which generate_training_scenario: median {gen_ms:.3f} ms")
    print(f"  alternative reset by simulation.load: median {np.median(load):.3f} ms "
          f"(ratio load/remove-re-add {np.median(load) / np.median(res):.1f}x)")
    print(f"raw libsumo simulationStep, same episodes: {raw:8.0f} steps/s")
    print(f"raw libsumo step + state read by getters:       {raw_get:8.0f} steps/s")
    print(f"raw libsumo step + state read by subscriptions: {raw_sub:8.0f} steps/s "
          f"(getters/subscriptions {raw_get / raw_sub:.2f}x: the env uses getters)")
    print(f"env state read (26 x position + speed): public getters {read_pub:.1f} us, "
          f"{'compiled libsumo._libsumo' if env._sim.fast.private else 'public (fallback)'} "
          f"calls {read_fast:.1f} us (ratio {read_pub / read_fast:.2f}x)")
    print(f"TraCI backend, random policy, resets included: {traci_sps:8.0f} steps/s; libsumo right after: "
          f"{lib_sps:.0f} steps/s (libsumo/TraCI {lib_sps / traci_sps:.1f}x); TraCI reset median "
          f"{np.median(traci_res):.2f} ms")
    print(f"TraCI backend, SUMO-driver mode (100-step episodes), resets included: {tra_full_sps:8.0f} steps/s "
          f"(libsumo/TraCI {full_sps / tra_full_sps:.1f}x); env.step alone {tra_step_us:.0f} us")
    print(f"TraCI step with the state read by per-value getters instead of subscriptions: {traci_get:8.0f} steps/s")
    print(f"ratio env (random policy, with resets) / raw libsumo stepping: {sps / raw:.2f}")
    print(f"ratio env (SUMO-driver mode, with resets) / raw libsumo stepping: {full_sps / raw:.2f}")
    return 0


def _timed(fn, *args) -> float:
    t = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t


if __name__ == "__main__":
    raise SystemExit(main())
