"""HighwayEnv on real libsumo: Gymnasium API, determinism, observation layout, scenario
placement, bad input, SUMO failures."""
from __future__ import annotations

import sys

import gymnasium
import libsumo
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from rpf.common.config import EnvConfig
from rpf.highway import sumo_net
from rpf.highway.env import ENV_ID, HighwayEnv, SimulationError, build_observation
from rpf.highway.episode_seeds import TEST_SEEDS, TRAINING_SEED_LIMIT, check_training_seed
from rpf.highway.scenario import (
    EgoSpec,
    Scenario,
    ScenarioError,
    VehicleSpec,
    generate_training_scenario,
    validate_scenario,
)
from rpf.policy.spaces import EGO, MASK, N_SLOTS, OBS_DIM, VEHICLES

CFG = EnvConfig()
LANE0_Y = -8.0   # world y of forward lane 0's centre in the shipped network


@pytest.fixture
def env():
    e = HighwayEnv(CFG)
    yield e
    e.close()


def run(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out, rewards = [obs], []
    for a in actions:
        obs, r, term, trunc, _ = env.step(int(a))
        out.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.array(out), rewards


def test_check_env_passes(env):
    check_env(env, skip_render_check=True)
    assert env.observation_space == gymnasium.spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32)
    assert env.action_space == gymnasium.spaces.Discrete(10)


def test_registered_id_makes_the_env():
    e = gymnasium.make(ENV_ID)
    try:
        obs, info = e.reset(seed=3)
        assert obs.shape == (128,) and info["seed"] == 3
    finally:
        e.close()


def test_same_seed_same_episode_different_seeds_differ(env):
    actions = np.random.default_rng(0).integers(0, 10, 100)
    first = run(env, 7, actions)
    for s in (8, 9, 10):                      # other episodes in between must not matter
        run(env, s, actions)
    again = run(env, 7, actions)
    assert np.array_equal(first[0], again[0]) and first[1] == again[1]
    other = run(env, 8, actions)
    assert not np.array_equal(first[0][0], other[0][0])
    assert generate_training_scenario(7, CFG) == generate_training_scenario(7, CFG)


def test_reset_without_seed_draws_training_seeds(env):
    env.reset(seed=123)
    seeds = [env.reset()[1]["seed"] for _ in range(5)]
    assert all(0 <= s < TRAINING_SEED_LIMIT for s in seeds) and len(set(seeds)) == 5
    env.reset(seed=123)
    assert [env.reset()[1]["seed"] for _ in range(5)] == seeds


def test_observations_in_range_and_absent_slots_empty(env):
    rng = np.random.default_rng(1)
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        for _ in range(100):
            assert obs.dtype == np.float32 and obs.shape == (OBS_DIM,)
            assert np.all(obs >= -1.0) and np.all(obs <= 1.0)
            mask = obs[MASK]
            slots = obs[VEHICLES].reshape(N_SLOTS, 4)
            n = int(mask.sum())
            assert np.all(mask[:n] == 1.0) and np.all(mask[n:] == 0.0)
            assert np.all(slots[n:] == 0.0)
            # presence agrees with libsumo: vehicles within 200 m of the ego's front bumper
            x0 = libsumo.vehicle.getPosition("ego")[0]
            in_range = sum(abs(libsumo.vehicle.getPosition(v)[0] - x0) <= CFG.sensor_range
                           for v in libsumo.vehicle.getIDList() if v != "ego")
            assert n == min(in_range, N_SLOTS)
            assert np.all(np.diff(np.abs(slots[:n, 0])) >= 0)       # nearest first
            obs, _, term, trunc, _ = env.step(int(rng.integers(10)))
            if term or trunc:
                break


def test_lane_change_state_of_other_vehicles_matches_sumo(env):
    # a fast car behind a slow one overtakes (LC2013); its slot shows sgn(lateral motion)
    sc = Scenario(ego=EgoSpec(1, 400.0, 20.0), vehicles=(
        VehicleSpec(0, 480.0, 15.0, 15.0), VehicleSpec(0, 430.0, 25.0, 25.0)))
    env.reset(options={"scenario": sc})
    seen = []
    for _ in range(12):
        obs, *_ = env.step(0)
        lat_sumo = libsumo.vehicle.getLateralSpeed("v01")
        ours = env._lat[env._ids.index("v01")]
        if ours != 0.0:
            assert ours == np.sign(lat_sumo)
        if lat_sumo == 0.0:
            assert ours == 0.0
        slots = obs[VEHICLES].reshape(N_SLOTS, 4)
        dx = (libsumo.vehicle.getPosition("v01")[0] - libsumo.vehicle.getPosition("ego")[0]) / 200
        (slot,) = np.flatnonzero(np.isclose(slots[:, 0], dx, atol=1e-6) & (obs[MASK] == 1.0))
        seen.append(float(slots[slot, 3]))
    assert 1.0 in seen and seen.count(1.0) == 3     # one change to the left, 3 observations long


def test_observation_values_for_a_constructed_scenario(env):
    sc = Scenario(ego=EgoSpec(lane=0, position=500.0, speed=20.0), vehicles=(
        VehicleSpec(lane=1, position=600.0, speed=30.0, desired_speed=30.0),
        VehicleSpec(lane=2, position=450.0, speed=10.0, desired_speed=10.0),
        VehicleSpec(lane=0, position=800.0, speed=20.0, desired_speed=20.0)))  # out of range
    obs, info = env.reset(options={"scenario": sc})
    assert info["seed"] is None and info["scenario"] == sc
    np.testing.assert_allclose(obs[EGO], [-1.0, 2 * 20 / 25 - 1, 0.0], atol=1e-6)
    slots = obs[VEHICLES].reshape(N_SLOTS, 4)
    np.testing.assert_allclose(slots[0], [-50 / 200, 6.4 / 6.4, -10 / 20, 0.0], atol=1e-6)
    np.testing.assert_allclose(slots[1], [100 / 200, 3.2 / 6.4, 10 / 20, 0.0], atol=1e-6)
    assert obs[MASK].tolist() == [1.0, 1.0] + [0.0] * (N_SLOTS - 2)


def test_build_observation_clips_and_keeps_only_nearest_slots():
    n = 40
    x = np.concatenate([[1000.0], 1000.0 + np.linspace(-190, 190, n)])
    y = np.zeros(n + 1)
    v = np.concatenate([[25.0], np.full(n, 60.0)])
    obs = build_observation(x, y, v, np.zeros(n + 1), CFG)
    slots = obs[VEHICLES].reshape(N_SLOTS, 4)
    assert obs[MASK].sum() == N_SLOTS
    assert np.max(np.abs(slots[:, 0])) < np.sort(np.abs(x[1:] - 1000.0))[N_SLOTS]
    assert np.all(slots[:, 2] == 1.0)   # (60-25)/20 clipped


def test_scenario_vehicles_placed_exactly(env):
    sc = Scenario(ego=EgoSpec(lane=2, position=321.5, speed=17.25), vehicles=(
        VehicleSpec(lane=0, position=400.25, speed=12.5, desired_speed=30.0),
        VehicleSpec(lane=2, position=500.0, speed=33.0, desired_speed=20.0),
        VehicleSpec(lane=1, position=100.0, speed=0.0, desired_speed=15.0, length=12.0)))
    env.reset(options={"scenario": sc})
    got = {v: (libsumo.vehicle.getPosition(v), libsumo.vehicle.getLaneIndex(v), libsumo.vehicle.getSpeed(v))
           for v in libsumo.vehicle.getIDList()}
    assert set(got) == {"ego", "v00", "v01", "v02"}
    for vid, spec in [("ego", sc.ego), *((f"v{i:02d}", s) for i, s in enumerate(sc.vehicles))]:
        (x, y), lane, speed = got[vid]
        assert x == pytest.approx(spec.position, abs=1e-9)
        assert lane == spec.lane and y == pytest.approx(LANE0_Y + 3.2 * spec.lane, abs=1e-9)
        assert speed == pytest.approx(spec.speed, abs=1e-9)
    assert libsumo.vehicle.getSpeedFactor("v01") * 100.0 == pytest.approx(20.0)   # lowered after insertion
    assert libsumo.vehicle.getAllowedSpeed("v00") == pytest.approx(30.0)
    assert libsumo.vehicle.getLength("v02") == pytest.approx(12.0)


def test_training_scenario_follows_spec():
    for seed in (0, 1, 2, TEST_SEEDS[0]):
        sc = generate_training_scenario(seed, CFG)
        validate_scenario(sc, CFG)
        assert len(sc.vehicles) == 25 and sc.seed == seed and sc.network == "oneway"
        assert sc.ego.position == 500.0 and sc.ego.speed == 25.0 and 0 <= sc.ego.lane < 3
        spans = [(sc.ego.lane, sc.ego.position - 16.0, sc.ego.position)]
        for v in sc.vehicles:
            assert 4.8 <= v.position <= 1000.0 and 0.0 < v.speed <= v.desired_speed
            lo, hi = (15.0, 25.0) if v.position > sc.ego.position else (25.0, 35.0)
            assert lo <= v.desired_speed <= hi
            spans.append((v.lane, v.position - 4.8, v.position))
        for lane in range(3):
            s = sorted(sp[1:] for sp in spans if sp[0] == lane)
            assert all(r1 - f0 >= 30.0 for (_, f0), (r1, _) in zip(s, s[1:]))


def test_generated_episode_has_all_vehicles_on_the_road(env):
    for seed in range(20):
        env.reset(seed=seed)
        assert libsumo.vehicle.getIDCount() == 26


@pytest.mark.parametrize("sc, words", [
    (Scenario(ego=EgoSpec(3, 500.0, 20.0)), ["ego.lane", "3"]),
    (Scenario(ego=EgoSpec(1, 500.0, 26.0)), ["ego.speed", "26.0"]),
    (Scenario(ego=EgoSpec(1, 500.0, 20.0), vehicles=(VehicleSpec(1, 490.0, 20.0, 20.0),)), ["overlap"]),
    (Scenario(ego=EgoSpec(1, 500.0, 20.0), vehicles=(VehicleSpec(0, 600.0, -1.0, 20.0),)),
     ["vehicles[0].speed", "-1.0"]),
    (Scenario(ego=EgoSpec(1, 500.0, 20.0), vehicles=(VehicleSpec(0, 600.0, 10.0, 20.0, "oncoming"),)),
     ["twoway"]),
    (Scenario(ego=EgoSpec(1, 10.0, 20.0)), ["ego.position", "10.0"]),
    (Scenario(ego=EgoSpec(1, 500.0, 20.0), vehicles=(VehicleSpec(0, 600.0, 10.0, 20.0, "sideways"),)),
     ["sideways"]),
])
def test_bad_scenario_rejected_naming_the_value(env, sc, words):
    with pytest.raises(ScenarioError) as err:
        env.reset(options={"scenario": sc})
    assert all(w in str(err.value) for w in words), str(err.value)


@pytest.mark.parametrize("action", [10, -1, 1.5, "3", True, None])
def test_bad_action_rejected_naming_the_value(env, action):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action must be an int in 0..9"):
        env.step(action)
    env.step(np.int64(3))   # numpy ints are fine


def test_step_before_reset_and_after_end_raise(env):
    with pytest.raises(RuntimeError, match="before the first reset"):
        env.step(0)
    env.reset(options={"scenario": Scenario(ego=EgoSpec(2, 500.0, 25.0))})
    _, _, term, trunc, _ = env.step(4)             # off the road: terminal
    assert term and not trunc
    with pytest.raises(RuntimeError, match="after the episode ended at step 1"):
        env.step(0)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"scenaro": None})


def test_a_second_env_takes_traci_and_a_second_libsumo_is_refused(env):
    assert env.backend == "libsumo"
    with pytest.raises(sumo_net.SimulationBusyError, match="one per process.*backend='traci'"):
        HighwayEnv(CFG, backend="libsumo")
    other = HighwayEnv(CFG)          # backend "auto": libsumo is taken, so TraCI
    try:
        assert other.backend == "traci"
    finally:
        other.close()


def test_sumo_error_mid_episode_names_the_seed(env):
    env.reset(seed=42)
    env.step(0)
    libsumo.vehicle.remove("v03")        # the env's view of the simulation is now wrong
    with pytest.raises(SimulationError, match="seed=42 at step 2"):
        env.step(0)


def test_missing_libsumo_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "libsumo", None)
    with pytest.raises(sumo_net.SumoStartError, match="pip install eclipse-sumo libsumo"):
        sumo_net.import_libsumo()


def test_sumo_failing_to_start_says_how_to_install(monkeypatch, tmp_path):
    bad = tmp_path / "missing.net.xml"   # (a malformed net file would crash libsumo 1.28 itself:
    monkeypatch.setattr(sumo_net, "network_path", lambda *a: bad)   # network_path checks the XML)
    with pytest.raises(sumo_net.SumoStartError, match="pip install eclipse-sumo libsumo"):
        HighwayEnv(CFG)
    monkeypatch.undo()
    HighwayEnv(CFG).close()   # the failed start left nothing behind


def test_oncoming_vehicle_on_the_twoway_network(env):
    sc = Scenario(ego=EgoSpec(2, 500.0, 25.0), network="twoway",
                  vehicles=(VehicleSpec(0, 650.0, 20.0, 20.0, "oncoming"),))
    obs, _ = env.reset(options={"scenario": sc})
    assert libsumo.vehicle.getPosition("v00") == pytest.approx((650.0, 1.6))
    slot = obs[VEHICLES][:4]
    np.testing.assert_allclose(slot, [150 / 200, 3.2 / 6.4, -1.0, 0.0], atol=1e-6)
    obs, *_ = env.step(0)
    assert obs[VEHICLES][0] == pytest.approx((650 - 20 - 525) / 200)
    env.reset(seed=1)                      # back on the one-way network
    assert "oncoming" not in libsumo.edge.getIDList()


def test_training_seed_rule():
    assert TEST_SEEDS == tuple(range(1_000_000, 1_000_100))
    assert all(s >= TRAINING_SEED_LIMIT for s in TEST_SEEDS)
    with pytest.raises(ValueError, match="1000000"):
        check_training_seed(1_000_000)
    assert check_training_seed(999_999) == 999_999


def test_malformed_network_file_is_refused_before_libsumo_sees_it(tmp_path, monkeypatch):
    monkeypatch.setattr(sumo_net, "DATA_DIR", tmp_path)
    name = sumo_net.network_filename("oneway", CFG.n_lanes, CFG.lane_width, CFG.road_length)
    (tmp_path / name).write_text("<net>truncated")
    with pytest.raises(sumo_net.NetworkError, match="not a valid network file"):
        sumo_net.network_path("oneway", CFG.n_lanes, CFG.lane_width, CFG.road_length)


def test_shipped_networks_match_the_generator(tmp_path):
    for net in sumo_net.NETWORKS:
        name = sumo_net.network_filename(net, CFG.n_lanes, CFG.lane_width, CFG.road_length)
        shipped = sumo_net.DATA_DIR / name
        fresh = sumo_net.generate_network(tmp_path / name, net, CFG.n_lanes, CFG.lane_width, CFG.road_length)
        assert shipped.read_text() == fresh.read_text()


def test_sumo_runs_with_the_spec_options(env):
    env.reset(seed=0)
    opt = libsumo.simulation.getOption
    assert libsumo.simulation.getDeltaT() == 1.0
    assert opt("lanechange.duration") == "4.0" and opt("lanechange.overtake-right") == "true"
    assert opt("collision.action") == "warn" and opt("time-to-teleport") == "-1"
    assert opt("seed") == "0" and opt("no-warnings") == "true"
    for vid in ("v00", "ego"):
        assert libsumo.vehicle.getImperfection(vid) == 0.0
        assert float(libsumo.vehicle.getParameter(vid, "laneChangeModel.lcStrategic")) == -1.0
        assert float(libsumo.vehicle.getParameter(vid, "laneChangeModel.lcCooperative")) == 0.0
    assert libsumo.vehicle.getSpeedMode("ego") == 0 and libsumo.vehicle.getLaneChangeMode("ego") == 0
    assert libsumo.vehicle.getLength("ego") == 16.0 and libsumo.vehicle.getWidth("ego") == 2.55
    assert libsumo.vehicle.getLength("v00") == 4.8
    assert libsumo.lane.getWidth("highway_0") == 3.2 and libsumo.edge.getLaneNumber("highway") == 3
    assert libsumo.lane.getLength("highway_0") == CFG.road_length


def test_vehicle_leaving_the_road_is_dropped(env):
    sc = Scenario(ego=EgoSpec(0, 500.0, 25.0), network="twoway",
                  vehicles=(VehicleSpec(0, 30.0, 20.0, 20.0, "oncoming"),
                            VehicleSpec(0, 600.0, 25.0, 25.0, "oncoming")))
    obs, _ = env.reset(options={"scenario": sc})
    counts = []
    for _ in range(5):
        obs, _, term, _, _ = env.step(0)
        counts.append(libsumo.vehicle.getIDCount())
        assert not term
    assert counts[-1] == 2 and int(obs[MASK].sum()) == 1


def test_test_episodes_are_pinned():
    """Changing the generator (or its random stream) silently changes the 100 test episodes,
    which every evaluation and the SUMO driver baseline rely on.  This pins them."""
    import hashlib
    h = hashlib.sha256()
    for seed in TEST_SEEDS:
        sc = generate_training_scenario(seed, CFG)
        h.update(repr((sc.ego, [(v.lane, round(v.position, 6), round(v.speed, 6), round(v.desired_speed, 6))
                                for v in sc.vehicles])).encode())
    assert h.hexdigest()[:16] == PINNED_TEST_EPISODES


PINNED_TEST_EPISODES = "b60dd8e125ca20b3"


def test_ego_reaching_the_road_end_is_an_error_naming_the_seed(env):
    env.reset(options={"scenario": Scenario(ego=EgoSpec(1, 6950.0, 25.0), seed=77)})
    with pytest.raises(SimulationError, match="end of the road.*seed=77"):
        for _ in range(5):
            env.step(0)
    with pytest.raises(RuntimeError, match="after the episode ended at step"):
        env.step(0)


def test_other_geometry_is_generated_on_first_use(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    cfg = EnvConfig(road_length=6500.0, n_lanes=4)
    e = HighwayEnv(cfg)
    try:
        obs, _ = e.reset(seed=3)
        assert libsumo.lane.getLength("highway_0") == 6500.0 and libsumo.edge.getLaneNumber("highway") == 4
        assert libsumo.vehicle.getIDCount() == 26 and obs.shape == (OBS_DIM,)
    finally:
        e.close()
    assert list((tmp_path / "rpf-highway" / "networks").glob("highway_oneway_4x3.2m_6500m.net.xml"))


def test_no_car_has_to_brake_hard_in_the_first_step(env):
    worst = 0.0
    for seed in range(200):
        env.reset(seed=seed)
        before = [libsumo.vehicle.getSpeed(f"v{i:02d}") for i in range(25)]
        env.step(0)
        after = [libsumo.vehicle.getSpeed(f"v{i:02d}") for i in range(25)]
        worst = max(worst, max(b - a for b, a in zip(before, after)))
    assert worst <= CFG.a_emergency


def test_fast_vehicle_calls_give_what_the_public_api_gives(env):
    """sumo_net.FastVehicleCalls: the compiled libsumo functions, or the public wrappers."""
    from types import SimpleNamespace
    env.reset(seed=4)
    fast = env._sim.fast
    assert fast.private          # libsumo 1.28 has them; the fallback is checked below
    for vid in libsumo.vehicle.getIDList():
        assert fast.get_position(vid) == libsumo.vehicle.getPosition(vid)
        assert fast.get_speed(vid) == libsumo.vehicle.getSpeed(vid)
    with pytest.raises(libsumo.TraCIException, match="nosuchcar"):
        fast.get_speed("nosuchcar")
    public = SimpleNamespace(vehicle=libsumo.vehicle, simulation=libsumo.simulation)   # no _libsumo attribute
    fallback = sumo_net.FastVehicleCalls(public)
    assert not fallback.private and fallback.get_speed == libsumo.vehicle.getSpeed


def test_generated_vehicles_are_ordinary_specs():
    """The generator builds VehicleSpecs without __init__ (speed) and inlines
    safe_follow_speed: both must give exactly what the plain code gives."""
    import dataclasses

    from rpf.highway.scenario import INSERTION_SPEED_MARGIN, safe_follow_speed
    for seed in range(30):
        sc = generate_training_scenario(seed, CFG)
        for v in sc.vehicles:
            plain = VehicleSpec(v.lane, v.position, v.speed, v.desired_speed)
            assert v == plain and hash(v) == hash(plain) and repr(v) == repr(plain)
            assert dataclasses.asdict(v) == dataclasses.asdict(plain)
        with pytest.raises(dataclasses.FrozenInstanceError):
            sc.vehicles[0].speed = 1.0
        for lane in range(CFG.n_lanes):   # front to back: min(desired, margin * safe speed)
            rows = sorted([(v.position, CFG.car_length, v) for v in sc.vehicles if v.lane == lane]
                          + ([(sc.ego.position, CFG.ego_length, sc.ego)] if sc.ego.lane == lane else []),
                          key=lambda r: -r[0])
            for (x_lead, len_lead, lead), (x, _, car) in zip(rows, rows[1:]):
                if car is sc.ego:
                    continue
                v_safe = safe_follow_speed(x_lead - len_lead - x - CFG.min_gap, lead.speed,
                                           CFG.car_decel, CFG.car_tau, CFG.step_length)
                assert car.speed == min(car.desired_speed, INSERTION_SPEED_MARGIN * v_safe)
