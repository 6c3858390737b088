"""The actor's episode loop on a real libsumo env: member per episode, storage rule, weights."""
from __future__ import annotations

import numpy as np

from rpf.actors.actor_worker import Actor, TransitionAccumulator
from rpf.common.config import RunConfig
from rpf.learner.agent import EnsembleAgent


def _actor(algo: str = "rpf", actor_id: int = 0) -> tuple[Actor, RunConfig]:
    cfg = RunConfig()
    cfg.agent.algo = algo
    actor = Actor(cfg, actor_id)
    actor.set_weights(3, EnsembleAgent(cfg.agent).acting_state())
    return actor, cfg


def test_episodes_store_all_but_a_timeouts_last_transition():
    actor, _ = _actor()
    try:
        flushed = []
        acc = TransitionAccumulator(37)
        kinds = set()
        members = set()
        for _ in range(12):
            s = actor.run_episode(acc, flushed.append, lambda: None)
            ended = s.collision or s.off_road
            kinds.add(ended)
            members.add(s.member)
            # a time-out (no collision, 100 steps) is treated as endless: its last step is not stored
            assert s.stored == (s.length if ended else s.length - 1)
            assert ended or s.length == 100
            assert s.weight_version == 3 and s.cv_mean is not None and s.cv_mean >= 0
        t = flushed + [acc.take()]
        assert all(len(x) <= 37 for x in t) and all(len(x) == 37 for x in flushed)
        batch = type(t[0]).concat(t).validate()
        assert len(batch) == sum(s_ for s_ in [len(x) for x in t])
        assert (batch.weight_version == 3).all()
        assert len(members) > 1        # a member drawn per episode
    finally:
        actor.env.close()


def test_terminated_flags_match_episode_ends_and_next_obs_chains():
    actor, _ = _actor(actor_id=1)
    try:
        acc = TransitionAccumulator(1000)
        ends = 0
        for _ in range(5):
            s = actor.run_episode(acc, lambda t: None, lambda: None)
            ends += int(s.collision or s.off_road)
        t = acc.take()
        assert int(t.terminated.sum()) == ends
        # within an episode s' of one transition is s of the next
        cont = ~t.terminated[:-1]
        same = np.all(t.next_obs[:-1] == t.obs[1:], axis=1)
        assert same[cont].mean() > 0.9
    finally:
        actor.env.close()


def test_dqn_actor_explores_with_epsilon_from_the_run_transition_count():
    actor, _ = _actor("dqn")
    try:
        acc = TransitionAccumulator(1000)
        actor.global_steps = 0                       # epsilon 1: uniformly random actions
        for _ in range(5):
            actor.run_episode(acc, lambda t: None, lambda: None)
        r = acc.take()
        greedy_r = np.array([np.argmax(actor.net.q_values(o)[0]) for o in r.obs])
        actor.global_steps = 10_000_000              # epsilon 0.05: nearly greedy
        for _ in range(3):
            s = actor.run_episode(acc, lambda t: None, lambda: None)
            assert s.cv_mean is None                 # c_v undefined for K = 1
        t = acc.take()
        greedy = np.array([np.argmax(actor.net.q_values(o)[0]) for o in t.obs])
        assert len(set(r.action.tolist())) >= 5 and (r.action == greedy_r).mean() < 0.4
        assert (t.action == greedy).mean() > 0.85
    finally:
        actor.env.close()


def test_weights_from_a_restarted_learner_replace_newer_versions():
    from rpf.actors.actor_worker import WeightsClient
    from rpf.common.wire import WeightsMsg

    def msg(version, origin):
        return WeightsMsg(version, "rpf", 1, {}, 0, origin)
    assert WeightsClient.is_newer(msg(0, 7), None, -1)           # the first weights
    assert WeightsClient.is_newer(msg(11, 7), 7, 10)
    assert not WeightsClient.is_newer(msg(10, 7), 7, 10)         # a re-broadcast
    assert not WeightsClient.is_newer(msg(9, 7), 7, 10)          # late, out of order
    assert WeightsClient.is_newer(msg(5, 8), 7, 10)              # resumed learner: counts from 5 again
