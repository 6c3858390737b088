"""rpf-actor: one libsumo simulation acting with the newest broadcast weights.

Role wiring only (Sample Factory's worker vs algorithm split): `Actor` acts and builds
transitions with no knowledge of Zenoh; `ActorWorker` connects it to a ReplayWriter (the
adder), a WeightsClient (the variable client) and the episode-statistics publisher.

Per episode the actor draws one ensemble member uniformly and acts greedily on Q_k for the
whole episode (DQN: epsilon-greedy on its single network).  The last transition of a time-out
episode is not stored (SPEC §2), so the agent treats the episode as endless.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass

import numpy as np

from rpf.actors.highway_env import HighwayEnv
from rpf.common.batches import FIELD_DTYPES, Transitions
from rpf.common.config import ConfigError, RunConfig, add_config_args, load_config
from rpf.common.keys import Keys
from rpf.common.logs import setup_logging
from rpf.common.shutdown import ShutdownFlag
from rpf.common.spaces import OBS_DIM
from rpf.common.test_episodes import TRAINING_SEED_LIMIT
from rpf.common.transport import Transport
from rpf.common.wire import EpisodeStatsMsg, StatusMsg, WeightsMsg, WireError, decode, encode
from rpf.learner.policy import ActingNetwork, ensemble_stats, epsilon, epsilon_greedy, greedy_action
from rpf.replay.client import ReplayWriter

log = logging.getLogger(__name__)


@dataclass
class EpisodeSummary:
    """What one finished episode reports (becomes an EpisodeStatsMsg)."""
    episode: int
    seed: int
    member: int
    ret: float = 0.0
    length: int = 0
    collision: bool = False
    off_road: bool = False
    near_collisions: int = 0
    lane_changes: int = 0
    cv_sum: float = 0.0
    weight_version: int = 0
    stored: int = 0

    @property
    def cv_mean(self) -> float | None:
        if self.length == 0 or not np.isfinite(self.cv_sum):
            return None
        return self.cv_sum / self.length


class TransitionAccumulator:
    """Columnar buffer of transitions an actor has not yet handed to replay."""

    def __init__(self, capacity: int):
        self._cols = {f: np.zeros((capacity, OBS_DIM) if f in ("obs", "next_obs") else capacity, d)
                      for f, d in FIELD_DTYPES.items()}
        self.n = 0

    def add(self, obs, action, reward, next_obs, terminated, version) -> None:
        i = self.n
        c = self._cols
        c["obs"][i] = obs
        c["action"][i] = action
        c["reward"][i] = reward
        c["next_obs"][i] = next_obs
        c["terminated"][i] = terminated
        c["weight_version"][i] = version
        self.n += 1

    @property
    def full(self) -> bool:
        return self.n == self._cols["action"].shape[0]

    def take(self) -> Transitions:
        t = Transitions(**{f: a[:self.n].copy() for f, a in self._cols.items()})
        self.n = 0
        return t


class Actor:
    """Acts in one HighwayEnv with the weights it is given; yields transitions and summaries."""

    def __init__(self, cfg: RunConfig, actor_id: int, env: HighwayEnv | None = None):
        self.cfg = cfg
        self.actor_id = actor_id
        self.env = env or HighwayEnv(cfg.env)
        self.rng = np.random.default_rng([cfg.actor.seed, actor_id, cfg.agent.seed])
        self.net: ActingNetwork | None = None
        self.version = -1
        self.episodes = 0
        self.env_steps = 0
        self.global_steps = 0      # transitions of the whole run, for the DQN epsilon schedule

    def set_weights(self, version: int, weights: dict[str, np.ndarray]) -> None:
        if self.net is None:
            self.net = ActingNetwork(weights)
        else:
            self.net.load(weights)
        self.version = version

    def _seed(self) -> int:
        return int(self.rng.integers(TRAINING_SEED_LIMIT))

    def run_episode(self, out: TransitionAccumulator, flush, poll_weights) -> EpisodeSummary:
        """One episode; calls flush(transitions) when `out` is full, poll_weights() each step."""
        if self.net is None:
            raise RuntimeError("actor has no weights yet")
        seed = self._seed()
        k = self.net.k
        summary = EpisodeSummary(self.episodes, seed, int(self.rng.integers(k)))
        obs, _ = self.env.reset(seed=seed)
        dqn = self.cfg.agent.algo == "dqn"
        while True:
            poll_weights()
            q = self.net.q_values(obs)                       # [K, 10]
            if dqn:
                eps = epsilon(max(self.global_steps, self.env_steps), self.cfg.agent)
                action = epsilon_greedy(q[0], eps, self.rng)
            else:
                action = greedy_action(q[summary.member])
            if k > 1:
                summary.cv_sum += float(ensemble_stats(q)[2][action])
            else:
                summary.cv_sum = float("nan")
            next_obs, reward, terminated, truncated, info = self.env.step(action)
            self.env_steps += 1
            summary.length += 1
            summary.ret += float(reward)
            summary.collision |= bool(info["collision"])
            summary.off_road |= bool(info["off_road"])
            summary.near_collisions += int(bool(info["near_collision"]))
            summary.lane_changes += int(bool(info["lane_change_started"]))
            # A time-out's last transition is not stored: the episode is treated as endless.
            if terminated or not truncated:
                out.add(obs, action, reward, next_obs, terminated, self.version)
                summary.stored += 1
                if out.full:
                    flush(out.take())
            if terminated or truncated:
                break
            obs = next_obs
        summary.weight_version = self.version
        self.episodes += 1
        return summary


class WeightsClient:
    """The variable client: newest WeightsMsg only (a latest-only inbox), applied on poll()."""

    def __init__(self, transport: Transport, keys: Keys, actor: Actor):
        self._inbox = transport.inbox(keys.learner_weights, latest_only=True)
        self._actor = actor
        self.origin: int | None = None      # the learner process the current weights came from
        self.rejected = 0
        self.received = 0

    @staticmethod
    def is_newer(msg: WeightsMsg, origin: int | None, version: int) -> bool:
        """Newer within one learner process; anything from another (a restarted or resumed
        learner, whose versions restart at its checkpoint's) replaces what we have."""
        return msg.origin != origin or msg.version > version

    def poll(self, timeout: float = 0.0) -> bool:
        """Apply the newest weights if a newer version arrived; True if weights changed."""
        raw = self._inbox.recv(timeout) if (timeout > 0 or len(self._inbox)) else None
        if raw is None:
            return False
        try:
            msg = decode(raw, WeightsMsg, 64 * 1024 * 1024)
            if not self.is_newer(msg, self.origin, self._actor.version):
                return False
            self._actor.set_weights(msg.version, msg.weights)
            if msg.origin != self.origin and self.origin is not None:
                log.info("weights from a new learner process (version %d)", msg.version)
            self.origin = msg.origin
            self._actor.global_steps = msg.transitions
        except (WireError, ValueError) as e:
            self.rejected += 1
            log.warning("rejected a weights message: %s", e)
            return False
        self.received += 1
        return True

    def close(self) -> None:
        self._inbox.close()


class ActorWorker:
    """Wires an Actor to replay (ReplayWriter), the learner's weights and episode statistics."""

    def __init__(self, cfg: RunConfig, actor_id: int, shutdown: ShutdownFlag):
        self.cfg, self.shutdown = cfg, shutdown
        self.actor = Actor(cfg, actor_id)
        keys = Keys(cfg.transport.namespace)
        self.transport = Transport.for_role(cfg.transport, "actor")
        self.writer = ReplayWriter(self.transport, cfg, actor_id)
        self.weights = WeightsClient(self.transport, keys, self.actor)
        self._episodes_pub = self.transport.publisher(keys.learner_episodes)
        self._status = self.transport.queryable(keys.actor_status(actor_id), self._on_status)
        self.acc = TransitionAccumulator(cfg.actor.send_every)
        self.sent = 0
        self.started = time.monotonic()

    def _on_status(self, _req: bytes | None) -> bytes:
        return encode(StatusMsg(f"actor-{self.actor.actor_id}", self.counters()))

    def counters(self) -> dict:
        a = self.actor
        return {"episodes": a.episodes, "env_steps": a.env_steps, "sent": self.sent,
                "weight_version": a.version, "weights_received": self.weights.received,
                "weights_rejected": self.weights.rejected, "writer_blocked_s": self.writer.blocked_s,
                "writer_resends": self.writer.resends,
                "env_steps_per_s": a.env_steps / max(1e-9, time.monotonic() - self.started)}

    def _flush(self, t: Transitions) -> None:
        while not self.shutdown:
            try:
                self.writer.add(t, timeout=1.0)     # blocks while replay holds us back
                self.sent += len(t)
                return
            except TimeoutError:
                continue
        # Shutting down while held back: these transitions are dropped, say so.
        log.warning("shutdown while replay held back %d transitions; not sent", len(t))

    def wait_for_weights(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.weights.poll(0.5):
            if self.shutdown:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"no weights from the learner within {timeout_s:.0f} s "
                                   f"(is rpf-learner running on {self.cfg.transport.learner_listen}?)")
        log.info("acting with weights version %d", self.actor.version)

    def run(self, max_episodes: int | None = None) -> None:
        self.wait_for_weights(self.cfg.actor.weights_timeout_s)
        a = self.actor
        last_log = time.monotonic()
        while not self.shutdown and (max_episodes is None or a.episodes < max_episodes):
            s = a.run_episode(self.acc, self._flush, self.weights.poll)
            if self.acc.n:
                self._flush(self.acc.take())
            self._episodes_pub.put(encode(EpisodeStatsMsg(
                a.actor_id, s.episode, s.seed, s.member, s.ret, s.length, s.collision, s.off_road,
                s.near_collisions, s.lane_changes, s.cv_mean, s.weight_version, a.env_steps)))
            if time.monotonic() - last_log > 30:
                last_log = time.monotonic()
                c = self.counters()
                log.info("episodes %d, env steps %d (%.0f/s), weights v%d, held back %.1f s",
                         c["episodes"], c["env_steps"], c["env_steps_per_s"], c["weight_version"],
                         c["writer_blocked_s"])

    def close(self) -> None:
        if not self.writer.close(flush_timeout=2.0):
            log.warning("%d messages not acknowledged by replay at exit", self.writer.unstored)
        self.weights.close()
        self._status.close()
        self._episodes_pub.close()
        self.actor.env.close()
        self.transport.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="rpf-actor", description=__doc__.splitlines()[0])
    add_config_args(p)
    p.add_argument("--actor-id", type=int, default=0, help="this actor's id (distinct per actor)")
    p.add_argument("--episodes", type=int, default=None, help="stop after N episodes")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
    except ConfigError as e:
        print(f"rpf-actor: {e}", file=sys.stderr)
        return 2
    setup_logging(f"actor-{args.actor_id}", cfg.log_level)
    shutdown = ShutdownFlag()
    worker = ActorWorker(cfg, args.actor_id, shutdown)
    try:
        worker.run(args.episodes)
    except TimeoutError as e:
        log.error("%s", e)
        return 1
    finally:
        worker.close()
    log.info("stopped (%s): %d episodes, %d env steps", shutdown.signal_name or "done",
             worker.actor.episodes, worker.actor.env_steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
