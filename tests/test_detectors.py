"""The detectors side by side (policy/detectors.py) on hand-made Q and observations, their fit
stored beside a checkpoint, the threshold at a false-alarm budget, and `scores` on a real network
against a per-state loop."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rpf.common.config import AgentConfig, EnvConfig
from rpf.learner.agent import EnsembleAgent
from rpf.policy import ActingNetwork
from rpf.policy import detectors as det
from rpf.policy.legal_actions import canonical
from rpf.policy.spaces import EGO, MASK, N_SLOTS, OBS_DIM, SAFE_ACTION, VEHICLES

DV = VEHICLES.start + 2           # slot 0's relative speed feature


def offset_members(base: np.ndarray, c: list[float]) -> np.ndarray:
    """[..., K, A]: member k is base + c_k."""
    return base[..., None, :] + np.asarray(c, dtype=np.float64)[:, None]


def scene(n_cars: int, dv: float = 0.0, ego_speed: float = 0.2) -> np.ndarray:
    """One observation [128]: ego in the middle lane, `n_cars` cars ahead at relative speed dv."""
    obs = np.zeros(OBS_DIM)
    obs[EGO] = (0.0, ego_speed, 0.0)
    slots = obs[VEHICLES].reshape(N_SLOTS, 4)
    for i in range(n_cars):
        slots[i] = (0.1 * (i + 1), 0.0, dv, 0.0)
    obs[VEHICLES] = slots.reshape(-1)
    obs[MASK.start:MASK.start + n_cars] = 1.0
    return obs


def in_dist_obs() -> np.ndarray:
    """Held-out observations: dv in [-0.2, 0.2], ego speed in [0, 0.4], 1 to 3 cars."""
    return np.stack([scene(n, dv, s) for n in (1, 2, 3) for dv in (-0.2, 0.0, 0.2) for s in (0.0, 0.4)])


def fitted_on(q: np.ndarray, obs: np.ndarray, ensemble: str = "std_offset") -> det.Fitted:
    offsets, ranges = det.fit_offsets(q), det.fit_input_range(obs)
    return det.Fitted(offsets, ranges, det.fit_combined(q, obs, offsets=offsets, input_range=ranges, ensemble=ensemble))


BASE = np.array([3.0, 8.0, 1.0, 2.0, 0.0, 6.0, 2.0, 4.0, 5.0, 9.0])     # mean over actions 4.0, greedy 9


def test_members_that_differ_by_a_constant_only_have_std_but_no_offset_adv_or_disagreement():
    q = offset_members(BASE, [-3.0, -1.0, 1.0, 3.0])          # [4, 10]
    offsets = det.fit_offsets(np.stack([q, q + 2.0]))
    assert offsets.o == (-3.0, -1.0, 1.0, 3.0)
    fitted = det.Fitted(offsets, det.fit_input_range(in_dist_obs()),
                        det.CombinedScales("std_offset", 1.0, 1.0, 0.99, 1))
    s = det.scores(q[None], scene(1)[None], None, fitted)
    assert s["std"][0] == np.sqrt(5.0) and s["cv"][0] == np.sqrt(5.0) / 9.0
    assert s["std_offset"][0] == 0.0 and s["std_adv"][0] == 0.0 and s["disagreement"][0] == 0.0
    assert s["std_d"][0] == 0.0                          # Q_k(greedy) - Q_k(a_safe) is the same for every k
    assert set(s) == set(det.DETECTORS) and all(v.shape == (1,) for v in s.values())


def test_members_disagreeing_on_the_argmax():
    q = np.stack([BASE, BASE, BASE, BASE])
    q[:2, 1] = 9.5                                       # members 0 and 1 prefer action 1; the mean's best is 9
    assert det.score("disagreement", q) == 0.5
    votes = det.per_action("disagreement", q)
    assert votes[1] == 0.5 and votes[9] == 0.5 and votes[0] == 1.0
    np.testing.assert_allclose(det.per_action("std_d", q)[SAFE_ACTION], 0.0)
    # std_d of the greedy action 9: D_k = Q_k(9) - Q_k(3) = 7 for every member
    assert det.score("std_d", q) == 0.0
    assert det.per_action("std_d", q)[1] == 0.75       # D_k(1) = 7.5, 7.5, 6, 6


def test_legal_masks_are_honoured():
    q = offset_members(BASE, [0.0, 0.0, 0.0])
    q[0, 5] = 30.0                                       # member 0 loves action 5
    legal = np.ones(10, dtype=bool)
    legal[[5, 9]] = False                                # ... which is illegal, as is 9
    assert det.score("disagreement", q) > 0              # all legal: the mean's argmax is 5 or 9
    assert det.score("disagreement", q, legal=legal) == 0.0   # legal: every member prefers 1 (8.0)
    values = det.per_action("std", q, legal=legal)
    assert np.isnan(values[[5, 9]]).all() and not np.isnan(np.delete(values, [5, 9])).any()
    assert det.score("std", q, legal=legal) == 0.0       # the greedy is 1, where the members agree
    # std_adv centres over the legal actions: the illegal 30 moves no advantage
    assert det.score("std_adv", q, legal=legal) == 0.0 and det.score("std_adv", q) > 0.0
    with pytest.raises(ValueError, match="legal action in every state"):
        det.score("std", q, legal=np.zeros(10, dtype=bool))
    with pytest.raises(ValueError, match="bool mask"):
        det.score("std", q, legal=np.ones(10))


def test_std_d_uses_a_safes_legal_equivalent():
    q = offset_members(BASE, [0.0, 1.0])
    q[1, 0] += 2.0                                        # members differ on action 0 only
    canon = np.arange(10)
    canon[[2, 3]] = 0                                     # standing still: -1 and -4 are 0
    legal, safe = det.legal_and_safe(canon)
    assert safe == 0 and not legal[SAFE_ACTION]
    assert det.score("std_d", q, legal=legal, safe_action=safe) == 1.0      # D_k = Q_k(9) - Q_k(0): 6, 4
    with pytest.raises(ValueError, match="legal equivalent"):
        det.score("std_d", q, legal=legal)
    with pytest.raises(ValueError, match="safe_action"):
        det.score("std_d", q, safe_action=10)


def test_a_stopped_car_leaves_the_input_range_and_empty_slots_never_count():
    ranges = det.fit_input_range(in_dist_obs())
    i = det.RANGE_FEATURES.index("dv")
    assert (ranges.low[i], ranges.high[i]) == (-0.2, 0.2) and ranges.n_vehicles == 36
    assert ranges.low[det.RANGE_FEATURES.index("dx")] == pytest.approx(0.1)     # the empty slots' 0s are not seen
    fitted = det.Fitted(det.fit_offsets(np.zeros((1, 2, 10))), ranges, det.CombinedScales("std", 1.0, 0.5, 0.99, 1))
    q = np.zeros((2, 10))

    def input_range(obs):
        return float(det.score("input_range", q, obs, fitted=fitted))

    assert input_range(scene(2, dv=0.1)) == 0.0
    assert input_range(scene(2, dv=-0.9)) == pytest.approx(1.75)   # (-0.2 - -0.9) / 0.4
    empty = scene(2, dv=0.1)
    empty[VEHICLES.start + 4 * 5 + 2] = -1.0              # slot 5 is empty: its content never counts
    assert input_range(empty) == 0.0
    fast = scene(1, ego_speed=0.9)                        # the ego's speed (range [0, 0.4]) counts too
    assert input_range(fast) == pytest.approx(1.25)
    # combined = max(input_range / 0.5, std / 1.0): std is 0 here
    assert det.score("combined", q, scene(2, dv=-0.9), fitted=fitted) == pytest.approx(3.5)
    with pytest.raises(ValueError, match="observations"):
        det.score("input_range", q, fitted=fitted)
    with pytest.raises(ValueError, match="no present vehicle"):
        det.fit_input_range(scene(0)[None])


def test_combined_scales_are_each_parts_in_distribution_quantile():
    rng = np.random.default_rng(0)
    obs = in_dist_obs()
    q = rng.normal(10.0, 1.0, (len(obs), 5, 10))
    fitted = fitted_on(q, obs)
    c = fitted.combined
    ens = det.scores(q, obs, None, fitted)["std_offset"]
    assert c.ensemble_scale == det.threshold_at_budget(ens, 0.01)
    assert c.input_scale == det.MIN_INPUT_SCALE           # every fitting state is in range: p99 is 0
    s = det.scores(q, obs, None, fitted)
    np.testing.assert_array_equal(s["combined"], np.maximum(s["input_range"] / c.input_scale, ens / c.ensemble_scale))
    split = det.fit_detectors(q, obs, ensemble="cv")
    assert split.offsets.n_states == 9 and split.combined.n_states == 9 and split.combined.ensemble == "cv"
    with pytest.raises(ValueError, match="ensemble: must be one of"):
        fitted_on(q, obs, ensemble="input_range")


def test_fitted_json_round_trip_and_bad_fields_named(tmp_path):
    rng = np.random.default_rng(1)
    fitted = fitted_on(rng.normal(5.0, 1.0, (18, 3, 10)), in_dist_obs())
    assert det.Fitted.from_json(fitted.to_json()) == fitted
    data = json.loads(fitted.to_json())
    data["combined"]["ensemble_scale"] = float("inf")
    with pytest.raises(det.DetectorsError, match="here.json.*combined.ensemble_scale"):
        det.Fitted.from_json(data, "here.json")
    data = json.loads(fitted.to_json())
    data["offsets"]["o"] = [1.0, None, 2.0]
    with pytest.raises(det.DetectorsError, match="offsets.o"):
        det.Fitted.from_json(data)
    del data["input_range"]
    with pytest.raises(det.DetectorsError, match="input_range"):
        det.Fitted.from_json(data)
    with pytest.raises(det.DetectorsError, match="x.json: not a detectors fit.*JSONDecodeError"):
        det.Fitted.from_json("{", "x.json")
    with pytest.raises(ValueError, match="input_range.high"):
        det.InputRange((0.0,) * 7, (float("nan"),) * 7, 1, 1)


def test_the_file_beside_a_checkpoint_is_refused_for_another_checkpoint(tmp_path):
    ckpt = tmp_path / "ckpt_000100.pt"
    ckpt.write_bytes(b"weights one")
    assert det.read_detectors(ckpt) is None
    fitted = fitted_on(np.random.default_rng(2).normal(5.0, 1.0, (18, 3, 10)), in_dist_obs())
    path = det.write_detectors(ckpt, fitted)
    assert path == tmp_path / "ckpt_000100.detectors.json"
    assert json.loads(path.read_text())["checkpoint"] == "ckpt_000100.pt"
    assert det.read_detectors(ckpt) == fitted
    ckpt.write_bytes(b"weights two")                      # a checkpoint written anew since
    assert det.read_detectors(ckpt) is None
    path.write_text("{}")
    with pytest.raises(det.DetectorsError, match="ckpt_000100.detectors.json"):
        det.read_detectors(ckpt)


def test_threshold_at_budget_puts_at_most_the_budget_above_it():
    rng = np.random.default_rng(3)
    for n, budget in ((1000, 0.001), (999, 0.001), (10, 0.25), (3, 0.5), (100, 0.29)):
        s = rng.exponential(size=n)
        theta = det.threshold_at_budget(s, budget)
        assert (s > theta).sum() <= budget * n
        assert (s > np.nextafter(theta, -np.inf)).sum() > budget * n      # and no smaller theta does
    ties = np.array([0.0] * 95 + [1.0] * 5)
    assert det.threshold_at_budget(ties, 0.01) == 1.0 and det.threshold_at_budget(ties, 0.05) == 0.0
    assert det.threshold_at_budget(np.array([1.0, np.inf, np.inf]), 0.4) == np.inf
    assert det.threshold_at_budget(np.array([1.0, 2.0, np.inf]), 0.4) == 2.0
    for bad in (0.0, 1.0, -0.1, True, float("nan")):
        with pytest.raises(ValueError, match="budget"):
            det.threshold_at_budget(s, bad)
    with pytest.raises(ValueError, match="non-empty.*got 0 scores"):
        det.threshold_at_budget(np.array([]), 0.1)
    with pytest.raises(ValueError, match="1 NaN"):
        det.threshold_at_budget(np.array([1.0, np.nan]), 0.1)


def test_registry_names_every_detector_and_rules_read_any_actions_value():
    assert tuple(det.REGISTRY) == det.DETECTORS and len(set(det.DETECTORS)) == 8
    q = np.random.default_rng(4).normal(10.0, 1.0, (3, 10))
    fitted = fitted_on(np.random.default_rng(5).normal(10.0, 1.0, (18, 3, 10)), in_dist_obs())
    greedy = int(np.argmax(q.mean(0)))
    for name in det.DETECTORS:
        values = det.REGISTRY[name](q, scene(2), None, fitted)
        assert values.shape == (10,) and values[greedy] == det.score(name, q, scene(2), None, fitted)
    with pytest.raises(ValueError, match="detector must be one of"):
        det.score("entropy", q)
    with pytest.raises(ValueError, match="fit_offsets"):
        det.score("std_offset", q)


def test_scores_on_a_real_network_agree_with_a_per_state_loop():
    net = ActingNetwork(EnsembleAgent(AgentConfig(n_members=5), seed=0).acting_state())
    rng = np.random.default_rng(6)
    obs = rng.uniform(-1, 1, (64, OBS_DIM))
    obs[:, MASK] = rng.random((64, N_SLOTS)) < 0.5
    obs[:, EGO.start] = rng.choice([-1.0, 0.0, 1.0, 0.5], 64)          # lane centres and a lane change
    obs[::7, EGO.start + 1] = -1.0                                      # standing still: -1 and -4 are 0
    q = np.stack([net.q_values(o) for o in obs]).astype(np.float64)     # [64, 5, 10]
    legal, safe = det.legal_and_safe(canonical(obs, EnvConfig().n_lanes))
    fitted = det.fit_detectors(q[:32], obs[:32], legal[:32], safe_action=safe[:32])
    batch = det.scores(q[32:], obs[32:], legal[32:], fitted, safe_action=safe[32:])
    for i in range(32):
        j = 32 + i
        for name in det.DETECTORS:
            one = det.score(name, q[j], obs[j], legal[j], fitted, safe_action=int(safe[j]))
            assert one.shape == () and batch[name][i] == pytest.approx(float(one), rel=1e-12, abs=1e-12), name
    assert all(np.isfinite(v).all() and (v >= 0).all() for v in batch.values())
    assert (batch["std"] > 0).all() and (batch["std_offset"] > 0).all()
