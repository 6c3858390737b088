"""The `sumo` fallback (policy/fallbacks.py): a safe rule hands the step to the SUMO driver.

On real libsumo/TraCI: a step handed over is the SUMO driver's step (every step handed over is the
SUMO driver baseline's episode, to the metre); a lane change SUMO starts runs its course under the
agent's control afterwards; the episode loop records what SUMO did.  Pure logic: the rule's
Decision, lcb refusing it, and the budget counting every hand-over as a departure."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rpf.actors.environment_loop import run_episode
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import AgentConfig, EnvConfig
from rpf.highway.env import HighwayEnv, nearest_action
from rpf.highway.episode_seeds import TEST_SEEDS
from rpf.highway.scenario import EGO_ID
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.budget import RecordedDecision, departure_share
from rpf.policy.rules import SafeRule, choose_action
from rpf.policy.spaces import ACTIONS, SAFE_ACTION

CFG = EnvConfig()
REPO = Path(__file__).resolve().parents[1]
LEFT_0 = ACTIONS.index((0.0, 1))


def _uncertain_q() -> np.ndarray:
    q = np.full((4, 10), 10.0)
    q[:, 5] = [30.0, 10.0, 30.0, 10.0]          # greedy 5, with c_v far above 0.1
    return q


def test_an_alarm_hands_over_and_a_calm_state_does_not():
    rule = SafeRule("gate", 0.1, fallback="sumo")
    d = choose_action(_uncertain_q(), "safe", safe=rule, fallback_action=SAFE_ACTION)
    assert (d.action, d.fell_back, d.handover) == (SAFE_ACTION, True, True)
    calm = np.full((4, 10), 10.0)
    calm[:, 1] = 12.0
    d = choose_action(calm, "safe", safe=rule, fallback_action=SAFE_ACTION)
    assert (d.action, d.fell_back, d.handover) == (1, False, False)
    brake = choose_action(_uncertain_q(), "safe", safe=SafeRule("gate", 0.1), fallback_action=SAFE_ACTION)
    assert brake.fell_back and not brake.handover


def test_lcb_cannot_compare_with_an_action_known_after_the_step():
    with pytest.raises(ValueError, match="lcb .* sumo fallback"):
        SafeRule("lcb", 1.0, "std_d", fallback="sumo")


def test_every_hand_over_is_a_departure_even_where_greedy_is_a_safe():
    q = np.full((4, 10), 10.0)
    q[:, SAFE_ACTION] = [30.0, 10.0, 30.0, 10.0]          # greedy is a_safe itself, and uncertain
    u = np.full(10, 0.5)
    ep = [RecordedDecision(q, u, None, SAFE_ACTION)] * 4
    assert departure_share(SafeRule("gate", 0.1, fallback="sumo"), [ep]) == 1.0
    assert departure_share(SafeRule("gate", 0.1, fallback="brake"), [ep]) == 0.0


def test_nearest_action_describes_a_continuous_step():
    assert ACTIONS[nearest_action(0.4, 0)] == (0.0, 0)
    assert ACTIONS[nearest_action(-2.6, 0)] == (-4.0, 0)
    assert ACTIONS[nearest_action(-2.4, 0)] == (-1.0, 0)
    assert ACTIONS[nearest_action(0.8, 1)] == (1.0, 1)
    assert ACTIONS[nearest_action(-3.0, -1)] == (-1.0, -1)


def test_every_step_handed_over_is_the_sumo_driver_baseline():
    """The SUMO driver's ego (ego_driver='sumo') and the agent's ego handing every step over drive
    the same episodes: every vehicle at the same place and speed at every step, the same rewards."""
    sumo = HighwayEnv(CFG, ego_driver="sumo")
    agent = HighwayEnv(CFG)
    lane_changes = 0
    try:
        for seed in TEST_SEEDS[:4]:
            sumo.reset(seed=seed)
            agent.reset(seed=seed)
            done = False
            while not done:
                _, r1, term1, trunc1, i1 = sumo.step(SAFE_ACTION)
                _, r2, term2, trunc2, i2 = agent.step(SAFE_ACTION, sumo_drives=True)
                assert i2["sumo_drove"] and not i1["sumo_drove"]
                a, b = sumo.frame()["vehicles"], agent.frame()["vehicles"]
                assert [v["id"] for v in a] == [v["id"] for v in b]
                for va, vb in zip(a, b):
                    assert abs(va["x"] - vb["x"]) < 1e-6 and abs(va["y"] - vb["y"]) < 1e-6
                    assert abs(va["v"] - vb["v"]) < 1e-6
                assert r1 == pytest.approx(r2, abs=1e-9) and i1["near_collision"] == i2["near_collision"]
                assert (term1, trunc1, i1["lane_change_started"]) == (term2, trunc2, i2["lane_change_started"])
                lane_changes += i2["lane_change_started"]
                done = term1 or trunc1
    finally:
        agent.close()
        sumo.close()
    assert lane_changes >= 2           # the comparison covered SUMO's lane changes too


def test_a_lane_change_sumo_starts_runs_its_course_under_the_agents_control():
    env = HighwayEnv(CFG)
    n_lc = int(round(CFG.lc_duration / CFG.step_length))
    try:
        for seed in TEST_SEEDS:
            env.reset(seed=seed)
            done, started = False, None
            while not done and started is None:
                _, _, term, trunc, info = env.step(SAFE_ACTION, sumo_drives=True)
                done = term or trunc
                if info["lane_change_started"]:
                    started = info
            if started is None:
                continue
            assert ACTIONS[started["action"]][1] != 0 and started["reward_terms"]["lane_change"] == CFG.r_lc
            target = env.sumo.vehicle.getLaneIndex(EGO_ID) + ACTIONS[started["action"]][1]   # from its lane
            for _ in range(n_lc - 1):                   # the agent asks for a lane change each step
                _, _, term, trunc, info = env.step(LEFT_0)
                assert not info["lane_change_started"] and info["reward_terms"]["lane_change"] == 0.0
                assert not info["sumo_drove"] and info["action"] == LEFT_0
                if term or trunc:
                    break
            assert not info["lane_changing"]             # on the target lane's centre
            assert abs(env.sumo.vehicle.getLateralLanePosition(EGO_ID)) < 1e-6
            assert env.sumo.vehicle.getLaneIndex(EGO_ID) == target
            _, _, _, _, info = env.step(LEFT_0)          # and the agent's next command is taken
            assert info["lane_change_started"]
            return
    finally:
        env.close()
    pytest.fail("SUMO started no lane change in the test episodes")


@pytest.mark.slow
def test_the_episode_loop_records_what_the_sumo_driver_did():
    ck = read_acting_checkpoint(REPO / "results" / "models" / "rpf_seed0.pt")
    cfg = AgentConfig()
    rule = SafeRule("gate", 0.028, fallback="sumo")     # a low threshold: about 30 of 100 handed over
    actor = PolicyActor(ck.net, "safe", cfg, c_v_safe=0.058, legal_lanes=ck.legal_lanes, safe_rule=rule)
    env = HighwayEnv(CFG)
    try:
        res = run_episode(env, actor, seed=TEST_SEEDS[0], record_q=True)
    finally:
        env.close()
    handed = [s for s in res.steps if s.handover]
    assert handed and len(handed) < len(res.steps)
    assert all(s.fell_back for s in handed) and not any(s.handover for s in res.steps if not s.fell_back)
    # a recorded action is what SUMO did: its speed change matches the action table's nearest entry
    speeds = [s.ego_speed for s in res.steps]
    for i, s in enumerate(res.steps[:-1]):
        if s.handover:
            assert s.action == nearest_action(speeds[i + 1] - speeds[i], ACTIONS[s.action][1])
    with pytest.raises(ValueError, match="no adder"):
        PolicyActor(ck.net, "safe", cfg, c_v_safe=0.058, safe_rule=rule, adder=object())


def test_each_registration_runs_its_own_candidates():
    from rpf.evaluation.ood.benchmark import CANDIDATES, candidates_for
    assert [c[3] for c in candidates_for(13)] == ["sumo"] * 6
    assert {c[3] for c in candidates_for(10)} == {"brake"} and len(candidates_for(11)) == 9
    assert candidates_for(5) == CANDIDATES
    for kind, detector, hysteresis, fallback in CANDIDATES:       # every candidate is a valid rule
        SafeRule(kind, 1.0, detector, *(hysteresis or (None, 0)), fallback)
