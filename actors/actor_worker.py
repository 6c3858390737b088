"""rpf-actor: one libsumo simulation acting with the newest broadcast weights.

Role wiring only (Sample Factory's worker vs algorithm split): the episode loop
(actors/environment_loop.py) drives a PolicyActor (actors/policy_actor.py); this module
connects it to a TransitionAdder feeding a ReplayWriter (replay's public client), a
WeightsClient (the variable client) and the episode-statistics publisher.

Per episode the actor draws a training seed and one ensemble member uniformly and acts
greedily on Q_k for the whole episode (DQN: epsilon-greedy on its single network).  The
adder does not store the last transition of a time-out episode (SPEC §2).
"""
from __future__ import annotations

import logging
import sys
import time

import numpy as np

from rpf.actors.actor_metrics import ActorMetrics
from rpf.actors.environment_loop import EpisodeResult, run_episode
from rpf.actors.policy_actor import PolicyActor
from rpf.actors.weights_client import WeightsClient
from rpf.common.cli import EXIT_BAD_CONFIG, config_parser, parse_config
from rpf.common.config import RunConfig, actor_entropy
from rpf.common.logs import setup_logging
from rpf.common.metrics import MetricsError, ProcessMetrics
from rpf.common.run_dir import RunDir
from rpf.common.shutdown import ShutdownFlag
from rpf.highway.env import HighwayEnv
from rpf.highway.episode_seeds import TRAINING_SEED_LIMIT, check_training_seed
from rpf.replay.adder import TransitionAdder
from rpf.replay.client import ReplayWriter
from rpf.wire.audit import AckAudit
from rpf.wire.batches import Transitions
from rpf.wire.keys import Keys
from rpf.wire.messages import EpisodeStatsMsg, StatusMsg, bind_run, encode
from rpf.wire.transport import Transport

log = logging.getLogger(__name__)


def training_actor(cfg: RunConfig, actor_id: int, adder: TransitionAdder | None = None) -> PolicyActor:
    """The training PolicyActor of actor `actor_id`: its own random stream (episode seeds,
    member draws, exploration), rule "member" for RPF and "epsilon" for DQN."""
    rng = np.random.default_rng(actor_entropy(cfg.seed, actor_id))
    rule = "epsilon" if cfg.agent.algo == "dqn" else "member"
    return PolicyActor(None, rule, cfg.agent, rng=rng, adder=adder, name=f"actor-{actor_id}",
                       legal_lanes=cfg.env.n_lanes if cfg.agent.legal_actions else None)


def next_training_seed(actor: PolicyActor) -> int:
    """A training episode's seed, from the actor's stream (never one of the test seeds)."""
    return check_training_seed(int(actor.rng.integers(TRAINING_SEED_LIMIT)))


def episode_stats(actor_id: int, episode: int, member: int, res: EpisodeResult, version: int,
                  env_steps: int, c_v_safe: float) -> EpisodeStatsMsg:
    median, above, nonfinite = res.cv_summary(c_v_safe)
    return EpisodeStatsMsg(actor_id, episode, res.seed, member, res.ret, res.length, res.collision, res.off_road,
                           res.near_collisions, res.lane_changes, median, above, nonfinite, version, env_steps,
                           None if above is None else c_v_safe, res.cv_p99())


MAX_CONSECUTIVE_FAILURES = 5


def episode_or_discard(env: HighwayEnv, actor: PolicyActor, adder: TransitionAdder, seed: int) -> EpisodeResult | None:
    """One training episode; None when the simulation failed in it (libsumo raised: a SUMO
    error, a crashed simulation).  The failure is logged with the episode's seed, so it can be
    replayed, and what the adder holds of the episode is dropped (a part already sent, at
    `actor.send_every` steps, stays: those are whole, valid transitions)."""
    try:
        return run_episode(env, actor, seed=seed)
    except Exception as e:          # noqa: BLE001 - whatever SUMO raises; a failing streak re-raises in run()
        dropped = adder.discard()
        log.error("simulation failed in the episode with seed %d (%s: %s); episode discarded (%d unsent "
                  "transitions dropped), going on", seed, type(e).__name__, e, dropped)
        return None


class ActorWorker:
    """Wires a training PolicyActor to replay (adder -> ReplayWriter), the learner's weights
    and episode statistics, and runs the episode loop."""

    def __init__(self, cfg: RunConfig, actor_id: int, shutdown: ShutdownFlag, metrics: ProcessMetrics | None = None):
        self.cfg, self.shutdown, self.actor_id = cfg, shutdown, actor_id
        keys = Keys(cfg.transport.namespace)
        self.transport = Transport.for_role(cfg.transport, "actor", shards=cfg.learner.shards)
        self.audit = AckAudit(RunDir(cfg.run_dir).root / "audit", actor_id) if cfg.actor.audit_acked else None
        self.writer = ReplayWriter(self.transport, cfg, actor_id,
                                   on_stored=None if self.audit is None else self.audit.stored)
        self.adder = TransitionAdder(cfg.actor.send_every, self._send)
        self.actor = training_actor(cfg, actor_id, self.adder)
        self.weights = WeightsClient(self.transport, keys, self.actor,
                                     on_applied=None if self.audit is None else self.audit.weights,
                                     shards=cfg.learner.shards, k=cfg.agent.k, max_shard_lag=cfg.actor.max_shard_lag)
        self.actor.variable_client = self.weights
        self.env = HighwayEnv(cfg.env)
        self._episodes_pub = self.transport.publisher(keys.learner_episodes)
        self._status = self.transport.queryable(keys.actor_status(actor_id), self._on_status)
        self.episodes = 0
        self.simulation_failures = 0
        self.sent = 0
        self.started = time.monotonic()
        self.metrics = ActorMetrics(metrics or ProcessMetrics("actor", cfg.metrics), actor_id, cfg.agent.k,
                                    self.counters)

    def _on_status(self, _req: bytes | None) -> bytes:
        return encode(StatusMsg(f"actor-{self.actor_id}", self.counters()))

    def counters(self) -> dict:
        a = self.actor
        return {"episodes": self.episodes, "env_steps": a.env_steps, "sent": self.sent,
                "simulation_failures": self.simulation_failures,
                "weight_version": a.version, "weights_received": self.weights.received,
                "weights_rejected": self.weights.rejected, "weights_held": self.weights.held,
                "shard_versions": list(self.weights.acting_versions), "writer_blocked_s": self.writer.blocked_s,
                "writer_resends": self.writer.resends,
                "weights_age_s": None if self.weights.received_at is None else
                time.monotonic() - self.weights.received_at,
                "env_steps_per_s": a.env_steps / max(1e-9, time.monotonic() - self.started)}

    def _send(self, t: Transitions) -> None:
        """The adder's hand-off: blocks while replay holds us back (backpressure)."""
        while not self.shutdown:
            try:
                self.writer.add(t, timeout=1.0)
                self.sent += len(t)
                return
            except TimeoutError:
                continue
        # Shutting down while held back: these transitions are dropped, say so.
        log.warning("shutdown while replay held back %d transitions; not sent", len(t))

    def wait_for_weights(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.weights.update(0.5):
            if self.shutdown:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"no weights from the learner within {timeout_s:.0f} s "
                                   f"(is rpf-learner running on {self.cfg.transport.learner_listen}?)")
        log.info("acting with weights version %d", self.actor.version)

    def run(self, max_episodes: int | None = None) -> None:
        self.wait_for_weights(self.cfg.actor.weights_timeout_s)
        a = self.actor
        if a.global_steps > 0:          # joining a run under way (a restart, --resume): a stream of its own
            a.rng = np.random.default_rng(actor_entropy(self.cfg.seed, self.actor_id, a.global_steps))
            log.info("joined at %d run transitions: episode stream %s", a.global_steps,
                     actor_entropy(self.cfg.seed, self.actor_id, a.global_steps))
        last_log = time.monotonic()
        failures = 0
        while not self.shutdown and (max_episodes is None or self.episodes < max_episodes):
            res = episode_or_discard(self.env, a, self.adder, next_training_seed(a))
            if res is None:
                failures += 1
                self.simulation_failures += 1
                if failures >= MAX_CONSECUTIVE_FAILURES:
                    raise RuntimeError(f"SUMO failed in {failures} episodes in a row; giving up")
                self.env.close()
                self.env = HighwayEnv(self.cfg.env)             # a fresh simulation
                continue
            failures = 0
            self.metrics.on_episode(a.member, res, a.env_steps, a.threshold)
            self._episodes_pub.put(encode(episode_stats(self.actor_id, self.episodes, a.member, res, a.version,
                                                        a.env_steps, a.c_v_safe)))
            self.episodes += 1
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
        self.env.close()
        self.transport.close()
        if self.audit is not None:
            self.audit.close()


def main(argv: list[str] | None = None) -> int:
    p = config_parser("rpf-actor", __doc__.splitlines()[0])
    p.add_argument("--actor-id", type=int, default=0, help="this actor's id (distinct per actor)")
    p.add_argument("--episodes", type=int, default=None, help="stop after N episodes")
    args, cfg = parse_config(p, argv)
    if cfg is None:
        return EXIT_BAD_CONFIG
    setup_logging(f"actor-{args.actor_id}", cfg.log_level)
    bind_run(cfg.run_id)                # every message stamped with, and checked for, this run
    shutdown = ShutdownFlag()
    metrics = ProcessMetrics(f"actor-{args.actor_id}", cfg.metrics)
    try:
        metrics.serve()
    except MetricsError as e:
        log.error("cannot start: %s", e)
        return 1
    worker = ActorWorker(cfg, args.actor_id, shutdown, metrics)
    try:
        worker.run(args.episodes)
    except TimeoutError as e:
        log.error("%s", e)
        return 1
    finally:
        worker.close()
        metrics.close()
    log.info("stopped (%s): %d episodes, %d env steps", shutdown.signal_name or "done",
             worker.episodes, worker.actor.env_steps)
    return shutdown.exit_code()


if __name__ == "__main__":
    sys.exit(main())
