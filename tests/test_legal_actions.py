"""Legal actions (policy/legal_actions.py, agent.legal_actions): the equivalences read off the
observation are the env's own, the rules choose among legal actions only, and the learner's
target takes its argmax among the legal actions of s' exactly as the reference does."""
from __future__ import annotations

import numpy as np
import pytest

from eval_helpers import new_agent, save_run_checkpoint
from learner_helpers import make_batch
from rpf.actors.policy_actor import PolicyActor
from rpf.common.config import AgentConfig, EnvConfig
from rpf.highway.env import HighwayEnv
from rpf.policy import choose_action
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.legal_actions import canonical, legal
from rpf.policy.spaces import OBS_DIM, SAFE_ACTION


def _obs(lane: float, speed: float) -> np.ndarray:
    o = np.zeros(OBS_DIM, np.float32)
    o[0], o[1] = lane, speed
    return o


def test_the_three_equivalences_by_hand():
    assert canonical(_obs(0.0, 0.2), 3).tolist() == list(range(10))                 # nothing equivalent
    assert canonical(_obs(0.25, 0.2), 3).tolist() == [0, 1, 2, 3, 0, 1, 2, 0, 1, 2]  # mid-change: lateral ignored
    assert canonical(_obs(-1.0, 1.0), 3).tolist() == [0, 0, 2, 3, 4, 4, 6, 7, 7, 9]  # 25 m/s: +1 is 0
    assert canonical(_obs(1.0, -1.0), 3).tolist() == [0, 1, 0, 0, 4, 5, 4, 7, 8, 7]  # 0 m/s: -1, -4 are 0
    assert canonical(_obs(0.75, 1.0), 3).tolist() == [0, 0, 2, 3, 0, 0, 2, 0, 0, 2]  # both
    assert legal(_obs(0.5, 0.0), 3).tolist() == [True] * 4 + [False] * 6
    batch = np.stack([_obs(0.0, 0.0), _obs(0.5, 1.0)]).reshape(1, 2, OBS_DIM)
    assert legal(batch, 3).shape == (1, 2, 10) and legal(batch, 3).sum() == 10 + 3
    assert canonical(_obs(1 / 3, 0.0), 4).tolist() == list(range(10))               # 4 lanes: a centre at 1/3


def test_the_env_agrees_and_equivalent_actions_lead_to_the_same_state():
    """Along real episodes: mid-change as read off the observation is the env's own lane-change
    counter; and from the same state (the same seed and actions so far), an action and its
    canonical equivalent give the same observation and reward."""
    env, rng = HighwayEnv(EnvConfig()), np.random.default_rng(3)
    checked = 0
    try:
        for seed in (11, 12, 13):
            prefix: list[int] = []
            obs, _ = env.reset(seed=seed)
            for t in range(60):
                canon = canonical(obs, 3)
                assert (canon[4] == 0) == (env._lc_left > 0), (seed, t)          # 0-left is 0-stay: mid-change
                dup = [a for a in range(10) if canon[a] != a]
                a = int(rng.choice(dup)) if dup and rng.random() < 0.5 else int(rng.integers(10 if t % 9 == 0 else 4))
                if canon[a] != a:
                    results = []
                    for act in (a, int(canon[a])):
                        env.reset(seed=seed)
                        for p in prefix:
                            env.step(p)
                        results.append(env.step(act)[:2])
                    np.testing.assert_array_equal(results[0][0], results[1][0])
                    assert results[0][1] == results[1][1]
                    checked += 1
                    env.reset(seed=seed)
                    for p in prefix:
                        env.step(p)
                obs, _, term, trunc, _ = env.step(a)
                prefix.append(a)
                if term or trunc:
                    break
    finally:
        env.close()
    assert checked >= 5


def test_the_rules_choose_legal_actions_only():
    rng = np.random.default_rng(0)
    q = rng.normal(50, 1, (5, 10))
    q[:, 5] += 10                                       # the best action overall: +1 left
    canon = canonical(_obs(0.5, 1.0), 3)                # mid-change at 25 m/s: legal {0, 2, 3}
    ok = {0, 2, 3}
    for rule in ("greedy", "member"):
        d = choose_action(q, rule, member=1, canon=canon)
        assert d.action in ok and d.action == max(ok, key=lambda a: (q[1] if rule == "member" else q.mean(0))[a])
    assert {choose_action(q, "epsilon", eps=1.0, rng=rng, canon=canon).action for _ in range(200)} == ok
    assert choose_action(q, "safe", c_v_safe=1.0, canon=canon).action in ok
    fallback = choose_action(q, "safe", c_v_safe=1e-9, canon=canonical(_obs(0.0, -1.0), 3))
    assert fallback.fell_back and fallback.action == 0 and SAFE_ACTION == 3     # at 0 m/s, -4 is 0
    assert choose_action(q, "greedy").action == 5                               # without: any action


def test_the_learner_update_with_legal_actions_equals_the_reference_step():
    from rpf.learner.agent import EnsembleAgent
    from rpf.learner.reference import reference_step

    agent = EnsembleAgent(AgentConfig(n_members=3, legal_actions=True), seed=1, n_lanes=3)
    agent.target.add_(0.01)
    batch = make_batch(agent.k, 16, seed=2)
    batch.next_obs[:, ::2, 0] = 0.5                      # half the s' mid-change: the mask matters
    batch.next_obs[:, 1::4, 1] = 1.0
    ref = reference_step(agent, batch)
    stats = agent.update(batch)
    assert np.isclose(stats.loss.sum(), ref.loss, rtol=1e-5)
    np.testing.assert_allclose(agent.online.detach().numpy(), ref.online.numpy(), atol=1e-6, rtol=0)
    plain = EnsembleAgent(AgentConfig(n_members=3, legal_actions=False), seed=1)
    plain.target.add_(0.01)
    assert not np.allclose(plain.update(batch).td_target, stats.td_target)


def test_a_checkpoint_remembers_its_legal_actions_and_evaluation_acts_so(tmp_path):
    agent = new_agent("rpf", seed=3, overrides={"legal_actions": True})
    ck = read_acting_checkpoint(save_run_checkpoint(tmp_path, agent, 50_000))
    assert ck.legal_lanes == 3
    actor = PolicyActor(ck.net, "greedy", legal_lanes=ck.legal_lanes)
    actor.observe_first(_obs(0.5, 0.0))
    assert actor.select_action(_obs(0.5, 0.0)).action in range(4)
    plain = new_agent("rpf", seed=3, overrides={"legal_actions": False})
    assert read_acting_checkpoint(save_run_checkpoint(tmp_path / "plain", plain, 50_000)).legal_lanes is None
    with pytest.raises(Exception, match="legal_lanes"):
        from rpf.learner.agent import EnsembleAgent
        from rpf.learner.checkpoint import load_checkpoint
        load_checkpoint(tmp_path / "checkpoints" / "ckpt_0000050000.pt",
                        EnsembleAgent(AgentConfig(legal_actions=False)))


def test_the_table_lookup_equals_the_rules_applied_in_turn():
    """canonical/legal look a state's row up by its three flags; canonical_reference applies the
    rules one after the other (its executable reference).  Every flag combination, on 3 and 4 lanes."""
    from rpf.policy.legal_actions import canonical_reference
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (4, 500, 128)).astype(np.float32)
    for n_lanes in (3, 4):
        centres = np.linspace(-1, 1, n_lanes).astype(np.float32)
        obs[..., 0] = np.where(rng.random((4, 500)) < 0.5, rng.choice(centres, (4, 500)), obs[..., 0])
        obs[..., 1] = np.where(rng.random((4, 500)) < 0.3, rng.choice([-1.0, 1.0], (4, 500)), obs[..., 1])
        ref = canonical_reference(obs, n_lanes)
        assert np.array_equal(canonical(obs, n_lanes), ref)
        assert np.array_equal(legal(obs, n_lanes), ref == np.arange(10))
        assert np.array_equal(canonical(obs[0, 0], n_lanes), ref[0, 0])          # one state
