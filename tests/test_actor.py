"""The training actor in the one episode loop on a real libsumo env: member per episode, the
adder's storage rule, epsilon from the run's transitions, weights from a restarted learner."""
from __future__ import annotations

import numpy as np
import pytest

from rpf.actors.actor_worker import episode_stats, next_training_seed, training_actor
from rpf.actors.environment_loop import run_episode
from rpf.actors.weights_client import WeightsClient
from rpf.common.config import RunConfig
from rpf.highway.env import HighwayEnv
from rpf.learner.agent import EnsembleAgent
from rpf.policy.legal_actions import legal
from rpf.replay.adder import TransitionAdder
from rpf.wire.messages import WeightsMsg


def _actor(algo: str = "rpf", actor_id: int = 0, capacity: int = 1000):
    cfg = RunConfig()
    cfg.agent.algo = algo
    sent = []
    adder = TransitionAdder(capacity, sent.append)
    actor = training_actor(cfg, actor_id, adder)
    actor.set_weights(3, EnsembleAgent(cfg.agent).acting_state())
    return actor, adder, sent


def _episodes(env, actor, n):
    """n training episodes: (result, the episode's member, transitions the adder stored in it)."""
    out = []
    for _ in range(n):
        before = actor.adder.stored
        res = run_episode(env, actor, seed=next_training_seed(actor))
        out.append((res, actor.member, actor.adder.stored - before))
    return out


def test_episodes_store_all_but_a_timeouts_last_transition():
    actor, adder, sent = _actor(capacity=37)
    env_cfg = RunConfig().env
    env_cfg.max_steps = 6          # short episodes: an untrained agent both crashes and times out
    env = HighwayEnv(env_cfg)
    try:
        ends, timeouts, members = 0, 0, set()
        for res, member, stored in _episodes(env, actor, 20):
            ended = res.collision or res.off_road
            ends += ended
            timeouts += not ended
            members.add(member)
            # a time-out (no collision, max_steps steps) is treated as endless: its last step is not stored
            assert stored == (res.length if ended else res.length - 1)
            assert ended or res.length == env_cfg.max_steps
            msg = episode_stats(0, 0, member, res, actor.version, actor.env_steps, 0.02)
            assert msg.weight_version == 3 and msg.cv_median is not None and msg.cv_median >= 0
            assert 0 <= msg.cv_above_safe <= 1 and msg.cv_nonfinite >= 0
        # both halves of the rule ran
        assert ends > 0 and timeouts > 0
        assert adder.n == 0                                  # every episode end hands on what is buffered
        assert all(len(x) <= 37 for x in sent)
        batch = type(sent[0]).concat(sent).validate()
        assert len(batch) == adder.stored
        assert (batch.weight_version == 3).all()
        assert len(members) > 1                              # a member drawn per episode
    finally:
        env.close()


def test_terminated_flags_match_episode_ends_and_next_obs_chains():
    actor, _, sent = _actor(actor_id=1)
    env = HighwayEnv(RunConfig().env)
    try:
        ends = sum(int(res.collision or res.off_road) for res, _, _ in _episodes(env, actor, 5))
        t = type(sent[0]).concat(sent)
        assert int(t.terminated.sum()) == ends
        # within an episode s' of one transition is s of the next
        cont = ~t.terminated[:-1]
        same = np.all(t.next_obs[:-1] == t.obs[1:], axis=1)
        assert same[cont].mean() > 0.9
    finally:
        env.close()


def test_dqn_actor_explores_with_epsilon_from_the_run_transition_count():
    actor, _, sent = _actor("dqn")
    env = HighwayEnv(RunConfig().env)
    try:
        actor.global_steps = 0                       # epsilon 1: uniformly random actions
        _episodes(env, actor, 5)
        r = type(sent[0]).concat(sent)
        sent.clear()
        # greedy among the legal actions (agent.legal_actions, the default: policy/legal_actions.py)
        def greedy_of(o):
            return int(np.argmax(np.where(legal(o, 3), actor.net.q_values(o)[0], -np.inf)))
        greedy_r = np.array([greedy_of(o) for o in r.obs])
        actor.global_steps = 10_000_000              # epsilon 0.05: nearly greedy
        for res, member, _ in _episodes(env, actor, 3):
            assert res.cv_summary(0.02) == (None, None, 0) and member == 0   # c_v undefined for K = 1
        t = type(sent[0]).concat(sent)
        greedy = np.array([greedy_of(o) for o in t.obs])
        assert len(set(r.action.tolist())) >= 5 and (r.action == greedy_r).mean() < 0.4
        assert (t.action == greedy).mean() > 0.85
    finally:
        env.close()


def test_adder_applies_the_time_out_rule_and_flushes_at_capacity():
    sent = []
    adder = TransitionAdder(2, sent.append)
    obs = np.zeros(128, np.float32)
    assert adder.add(obs, 1, 0.5, obs, False, False, 7)
    assert not adder.add(obs, 2, 0.5, obs, False, True, 7)      # a time-out's last step
    assert adder.add(obs, 3, -10.0, obs, True, True, 7)        # terminal at the limit is stored
    assert len(sent) == 1 and sent[0].action.tolist() == [1, 3] and sent[0].terminated.tolist() == [False, True]
    adder.end_episode()
    assert len(sent) == 1                                      # nothing buffered, nothing sent
    assert adder.add(obs, 4, 0.0, obs, False, False, 8)
    adder.end_episode()
    assert len(sent) == 2 and sent[1].weight_version.tolist() == [8]


def test_weights_from_a_restarted_learner_replace_newer_versions():
    def msg(version, origin):
        return WeightsMsg(version, "rpf", 1, {}, 0, origin)
    assert WeightsClient.is_newer(msg(0, 7), None, -1)           # the first weights
    assert WeightsClient.is_newer(msg(11, 7), 7, 10)
    assert not WeightsClient.is_newer(msg(10, 7), 7, 10)         # a re-broadcast
    assert not WeightsClient.is_newer(msg(9, 7), 7, 10)          # late, out of order
    assert WeightsClient.is_newer(msg(5, 8), 7, 10)              # resumed learner: counts from 5 again


def test_training_cv_is_summarised_by_median_share_above_threshold_and_nonfinite_count():
    from rpf.actors.environment_loop import EpisodeResult, StepRecord

    def result(cvs):
        r = EpisodeResult(seed=1, ret=0.0, length=len(cvs), collision=False, off_road=False, lane_changes=0,
                          near_time_gap=0, near_emergency_brake=0)
        r.steps = [StepRecord(t, 0, False, 25.0, cv, 0.0, 1.0, []) for t, cv in enumerate(cvs)]
        return r
    # one Q mean near 0 dominates a mean (21.2 was shown while the threshold is 0.02), not the median
    median, above, nonfinite = result([0.01, 0.012, 0.03, 95.0, float("inf")]).cv_summary(0.02)
    assert median == pytest.approx(0.021) and above == 0.6 and nonfinite == 1
    assert result([float("nan")] * 3).cv_summary(0.02) == (None, None, 0)           # K = 1
    assert result([float("inf")]).cv_summary(0.02) == (None, 1.0, 1)


def test_rpf_transitions_carry_the_priors_outputs_on_s_and_s_and_actions_are_unchanged():
    """The actor sends p_k(s), p_k(s') of every member (what the learner would compute from its
    own prior); reusing s''s Q for the next choice changes no action."""
    import torch

    from rpf.learner import network as net

    cfg = RunConfig()
    agent = EnsembleAgent(cfg.agent, seed=5)
    sent, plain = [], []
    actor = training_actor(cfg, 0, TransitionAdder(1000, sent.append))
    actor.set_weights(1, agent.acting_state())
    env = HighwayEnv(RunConfig().env)
    try:
        seeds = [next_training_seed(actor) for _ in range(3)]
        for s in seeds:
            run_episode(env, actor, seed=s)
    finally:
        env.close()
    t = type(sent[0]).concat(sent).validate()
    assert t.prior.shape == (len(t), 10, 2, 10)
    with torch.no_grad():
        want = [net.forward_shared(agent.prior_params(), torch.from_numpy(x)).numpy() for x in (t.obs, t.next_obs)]
    np.testing.assert_allclose(t.prior[:, :, 0], want[0], rtol=1e-4, atol=1e-4)
    live = ~t.terminated
    np.testing.assert_allclose(t.prior[live, :, 1], want[1][live], rtol=1e-4, atol=1e-4)
    assert (t.prior[t.terminated, :, 1] == 0).all()
    # the same episodes with Q computed afresh at every choice (no reuse) pick the same actions
    fresh = training_actor(cfg, 0, TransitionAdder(1000, plain.append))
    fresh.set_weights(1, agent.acting_state())
    observe = fresh.observe

    def observe_then_forget(*args):
        observe(*args)
        fresh._next = None                       # noqa: SLF001 - what select_action would reuse
    fresh.observe = observe_then_forget
    assert [next_training_seed(fresh) for _ in range(3)] == seeds
    env = HighwayEnv(RunConfig().env)
    try:
        for s in seeds:
            run_episode(env, fresh, seed=s)
    finally:
        env.close()
    np.testing.assert_array_equal(type(plain[0]).concat(plain).action, t.action)


def test_a_simulation_failing_mid_episode_discards_the_episode_and_the_actor_goes_on(caplog):
    """Issue 14: SUMO raising inside an episode (here: step 4 of one episode, on real libsumo)
    drops that episode's unsent transitions, logs its seed, and the next episode runs."""
    from rpf.actors.actor_worker import episode_or_discard

    class FailingOnce(HighwayEnv):
        calls = 0

        def step(self, action):
            FailingOnce.calls += 1
            if FailingOnce.calls == 4:
                raise RuntimeError("simulated SUMO failure")
            return super().step(action)

    actor, adder, sent = _actor()
    env = FailingOnce(RunConfig().env)
    try:
        with caplog.at_level("ERROR"):
            assert episode_or_discard(env, actor, adder, seed=12345) is None
        assert "seed 12345" in caplog.text and "simulated SUMO failure" in caplog.text
        assert adder.n == 0 and adder.stored == 0 and sent == []      # nothing of the failed episode sent
        res = episode_or_discard(env, actor, adder, seed=777)
        assert res is not None and res.length > 0
        assert len(type(sent[0]).concat(sent)) == adder.stored > 0
    finally:
        env.close()
