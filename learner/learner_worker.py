"""rpf-learner: pulls [K, 32] batches from replay, updates all K members, broadcasts weights.

Role wiring only: the algorithm is EnsembleAgent (learner/agent.py), which sees nothing but
batches.  Here: the BatchIterator from replay, the weights publisher, the episode-statistics
sink, checkpoints (every `learner.checkpoint_every` transitions and at shutdown, resumable
with --resume) and the status the launcher shows (run_dir/status/learner.json, and a
queryable over Zenoh).  Once it serves and replay answers it writes its readiness marker
run_dir/status/learner.ready (pid, endpoints; the contract: common/readiness.py), which the
launcher waits for before starting actors.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from rpf.common.atomic import atomic_write
from rpf.common.cli import EXIT_BAD_CONFIG, config_error, config_parser, parse_config
from rpf.common.config import ALGOS, AgentConfig, ConfigError, RunConfig, agent_seed, update_plan
from rpf.common.logs import RateLimitedLog, setup_logging
from rpf.common.metric_names import LEARNER, UPDATE_BUCKETS
from rpf.common.metrics import BulkHistogram, MetricsError, ProcessMetrics
from rpf.common.readiness import clear_ready, mark_ready
from rpf.common.role_lock import RoleLock, RoleLockError
from rpf.common.run_dir import RunDir, nominal_transitions
from rpf.common.shutdown import ShutdownFlag
from rpf.learner.agent import EnsembleAgent
from rpf.learner.checkpoint import CheckpointError, assemble_complete, load_checkpoint, save_checkpoint
from rpf.learner.device_update import check_device
from rpf.learner.episode_log import EpisodeLog
from rpf.learner.process import init_learner_process
from rpf.learner.target_helper import TargetHelper
from rpf.learner.target_helper import supported as target_helper_supported
from rpf.learner.training_board import TrainingBoard
from rpf.policy.rules import rule_label
from rpf.policy.threshold import RunThreshold
from rpf.replay.client import BatchIterator, replay_status
from rpf.wire.keys import Keys
from rpf.wire.messages import ControlMsg, StatusMsg, WeightsMsg, bind_run, encode
from rpf.wire.shards import Shard, parse_shard_spec, shard_of
from rpf.wire.transport import Transport

log = logging.getLogger(__name__)

REBROADCAST_S = 1.0          # late-joining actors get the current weights within this long
STATUS_EVERY_S = 1.0
# Rates over 10 s, not over one status interval: actors report their env steps once per episode
# (~100 steps), so over 1 s the env-step rate was mostly 0 and sometimes a burst.
RATE_WINDOW_S = 10.0


@dataclass
class LearnerCounters:
    """Every counter of the learner in one place (status file, queries, Prometheus)."""
    updates: int = 0
    transitions: int = 0           # inserted into replay, as the service last reported
    weight_version: int = 0
    broadcasts: int = 0
    checkpoints: int = 0
    last_checkpoint: int = 0       # transitions at the newest checkpoint
    last_checkpoint_updates: int = 0   # updates at the newest checkpoint (written or resumed from)
    checkpoint_failures: int = 0       # checkpoints that could not be written (disk full, read-only)
    update_s: float = 0.0          # time inside agent.update
    batch_wait_s: float = 0.0      # time waiting for a batch while learning
    loss: float | None = None
    q_mean: float | None = None
    batch_staleness: float | None = None   # learner version - acting version of sampled data
    member_loss: list[float] | None = None     # per member k, sampled with loss
    member_q_mean: list[float] | None = None
    last_checkpoint_time: float | None = None  # wall time of the newest checkpoint written or resumed from
    replay_size: int | None = None             # transitions replay held at the newest batch


def agent_config_of(cfg: RunConfig) -> AgentConfig:
    """The agent's config as the learner runs it: with learner.update_every = n the target syncs
    every agent.target_update_period / n updates, every as many transitions as with n = 1."""
    return replace(cfg.agent, target_update_period=update_plan(cfg).target_update_period)


class CheckpointSchedule:
    """When the learner writes a checkpoint: whenever the run's transitions cross a multiple of
    `every` (named by that multiple), and also after an interval's worth of updates without one
    (every * samples_per_insert + the limiter's slack).  Why the second: a learner that resumed
    has the updates since its checkpoint to redo while the rate limiter holds the actors back, so
    the transitions stand still; without it, a learner killed again before the next multiple loses
    those updates once more, and a kill's loss is no longer bounded by one interval.  With the
    limiter off (samples_per_insert <= 0) updates are not tied to transitions: transitions only."""

    def __init__(self, every: int, samples_per_insert: float, error_buffer: float, transitions: int, updates: int):
        self.every = every
        self.max_updates = every * samples_per_insert + error_buffer if samples_per_insert > 0 else math.inf
        self.attempted(transitions, updates)          # the next ones from where the learner starts

    def due(self, transitions: int, updates: int) -> bool:
        return transitions >= self.next_transitions or updates >= self.next_updates

    def milestone(self, transitions: int) -> int:
        """The multiple of `every` a checkpoint at `transitions` belongs to (a shard's part name)."""
        return nominal_transitions(transitions, self.every)

    def attempted(self, transitions: int, updates: int) -> None:
        """A checkpoint was written, or tried and failed (then the next is an interval on, not at once)."""
        self.next_transitions = nominal_transitions(transitions, self.every) + self.every
        self.next_updates = updates + self.max_updates


class RunTransitions:
    """The run's transition count from replay's insert counter, cumulative across restarts of
    either side.  Why not max(count, inserts): a replay restarted without a snapshot counts
    from 0 again (from its snapshot's count with one), and the run's count would freeze until
    the new counter passed the old one.  So each replay instance (service_id) counts on from
    where the run was when the learner first heard of it.  (Without a write-ahead log a crashed
    replay loses what it stored since its snapshot; those transitions stay counted, as the
    learner trained on them.  Messages it stored but had not acknowledged yet are resent to
    the new instance and counted again: at most one acknowledgement group.)"""

    def __init__(self):
        self.offset = 0
        self.service_id: int | None = None

    def count(self, inserts: int, current: int, service_id: int) -> int:
        """The count after replay instance `service_id` reported `inserts` (current: the
        learner's count so far, from its checkpoint at a start)."""
        if service_id != self.service_id:          # first contact, or a restarted replay
            self.offset, self.service_id = max(0, current - inserts), service_id
        return max(current, self.offset + inserts)


class LearnerWorker:
    def __init__(self, cfg: RunConfig, shutdown: ShutdownFlag, resume: bool, metrics: ProcessMetrics | None = None):
        self.cfg, self.shutdown = cfg, shutdown
        self.run_dir = RunDir(cfg.run_dir)
        self.shard = shard_of(cfg)          # its members (wire/shards.py); the whole ensemble unsharded
        for d in (self.run_dir.checkpoints, self.run_dir.status_dir) + (
                (self.run_dir.shard_checkpoints,) if self.shard.sharded else ()):
            d.mkdir(parents=True, exist_ok=True)
        self.plan = update_plan(cfg)        # learner.update_every: batch, target period, broadcasts per update
        self.agent = EnsembleAgent(agent_config_of(cfg), seed=agent_seed(cfg.seed), n_lanes=cfg.env.n_lanes,
                                   shard=self.shard, device=cfg.learner.device)
        self.c = LearnerCounters()
        if resume:
            self._resume()
        self.keys = Keys(cfg.transport.namespace)
        self.transport = Transport.for_role(cfg.transport, "learner", self.shard.index, self.shard.count)
        # shard 0 keeps the run's episodes.csv; the others only count what they broadcast
        lead = self.shard.index == 0
        self.episodes = EpisodeLog(self.run_dir.episodes_csv if lead else None)
        self.episodes.learner_version = self.c.weight_version
        self._subs = [self.transport.queryable(self.keys.learner_status_of(self.shard.index),
                                               lambda _r: encode(StatusMsg(self.shard.name, self.status())))]
        if lead:
            self._subs.append(self.transport.subscribe(self.keys.learner_episodes, self.episodes.on_message))
        self._weights_pub = self.transport.publisher(self.keys.learner_weights_of(self.shard.index))
        self._control_pub = self.transport.publisher(self.keys.control)
        # this learner process's epoch: actors and replay follow the newest (WeightsMsg.origin)
        self._origin = time.time_ns()
        # zero_copy: each batch is done with before the next; start_updates: replay's limiter
        # counts samples from this learner's updates on (lost updates are granted again)
        self.batches = BatchIterator(self.transport, cfg, zero_copy=True, start_updates=self.agent.updates,
                                     epoch=self._origin)
        self.target_helper = self._start_target_helper()
        self.c_v_safe = RunThreshold(cfg.agent, self.run_dir.c_v_safe)   # broadcast with the weights
        resumed = self.c.last_checkpoint_time is not None
        self.board = TrainingBoard(cfg, self.run_dir, self.c.transitions, resumed) if cfg.tensorboard.enabled else None
        self._run_transitions = RunTransitions()
        self._started = time.monotonic()
        self._rate = (time.monotonic(), self.c.updates, self.c.transitions, 0)  # (t, updates, transitions, env steps)
        self.rates = {"updates_per_s": 0.0, "transitions_per_s": 0.0, "env_steps_per_s": 0.0}
        self.ready = False                           # serving, and replay answered (marker written)
        self.final_checkpoint_failed = False
        self._rlog = RateLimitedLog(log)
        self.update_seconds = BulkHistogram(UPDATE_BUCKETS)
        self.update_seconds.touch()
        (metrics or ProcessMetrics("learner", cfg.metrics)).add(
            lambda: {**self.status(), "update_seconds": self.update_seconds}, LEARNER)

    def _start_target_helper(self) -> TargetHelper | None:
        if not self.cfg.learner.target_helper:
            return None
        if self.agent.device.type != "cpu":
            log.info("no target helper on %s: the target pass runs there with the rest of the update",
                     self.agent.device)
            return None
        if self.batches.slots is None or not target_helper_supported():
            log.info("no target helper: it needs shared-memory batches on x86-64; the learner runs the target pass")
            return None
        if self.cfg.agent.torch_threads != 1:
            # a multi-threaded learner already spreads over the cores; beside it the helper's threads
            # only contend (bench_system: 84 vs 598 transitions/s with agent.torch_threads=2 on 2 cores)
            log.info("no target helper with agent.torch_threads=%d: the learner runs the target pass",
                     self.cfg.agent.torch_threads)
            return None
        try:
            helper = TargetHelper(self.agent, self.batches.slots)
        except OSError as e:                    # no shared memory or no process to spare: run without it
            log.warning("no target helper (%s): the learner runs the target pass", e)
            return None
        self.batches.on_slot = helper.notify
        return helper

    def _resume_from(self) -> Path | None:
        """The newest checkpoint this learner can go on from: a shard's own part or a whole
        ensemble's (an unsharded run's, or an assembled one: resharding), the part when both are
        of the same transition count."""
        whole = self.run_dir.list_checkpoints()
        if not self.shard.sharded:
            return whole[-1][1] if whole else None
        own = [(t, parts[self.shard.index]) for t, parts in
               self.run_dir.list_shard_checkpoints(self.shard.count).items() if self.shard.index in parts]
        best = max([(t, 1, p) for t, p in own] + [(t, 0, p) for t, p in whole], default=None)
        return None if best is None else best[2]

    def _resume(self) -> None:
        path = self._resume_from()
        if path is None:
            log.info("--resume: no checkpoint in %s; starting fresh", self.run_dir.checkpoints)
            return
        extra = load_checkpoint(path, self.agent)
        for name in ("updates", "transitions", "weight_version", "checkpoints"):
            setattr(self.c, name, int(extra.get(name, 0)))
        self.c.last_checkpoint = self.c.transitions
        self.c.last_checkpoint_updates = self.c.updates
        self.c.last_checkpoint_time = path.stat().st_mtime
        log.info("resumed from %s: %d updates, %d transitions, weights v%d", path,
                 self.c.updates, self.c.transitions, self.c.weight_version)

    # --- the steps of the loop ------------------------------------------------------
    def broadcast(self) -> None:
        self.c.weight_version = self.c.updates       # monotonic, and continues on --resume
        threshold = self.c_v_safe.current()
        sh = self.shard
        msg = WeightsMsg(self.c.weight_version, self.cfg.agent.algo, self.agent.k, self.agent.acting_state(),
                         self.c.transitions, self._origin, threshold.value, threshold.source,
                         sh.lo if sh.sharded else 0, sh.k_total if sh.sharded else 0)
        self._weights_pub.put(encode(msg))
        self.episodes.learner_version = self.c.weight_version
        self.c.broadcasts += 1

    def checkpoint(self, milestone: int | None = None) -> Path | None:
        """Write one; None when it could not be written (a full or read-only disk: logged with the
        path; the newest good checkpoint stays as it was, and the next interval tries again).
        `milestone` (a shard's checkpoint at an interval): its name, the same in every shard, so
        that the parts of one transition count assemble into the whole ensemble's checkpoint."""
        sh = self.shard
        path = (self.run_dir.shard_checkpoint(self.c.transitions if milestone is None else milestone,
                                              sh.index, sh.count) if sh.sharded
                else self.run_dir.checkpoint(self.c.transitions))
        extra = {"transitions": self.c.transitions, "updates": self.c.updates, "algo": self.cfg.agent.algo,
                 "seed": self.cfg.seed, "weight_version": self.c.weight_version,
                 "checkpoints": self.c.checkpoints + 1, "episodes": self.episodes.episodes}
        try:
            save_checkpoint(path, self.agent, extra)
        except OSError as e:
            self.c.checkpoint_failures += 1
            log.error("checkpoint %s not written (%s); the newest good one stays (%s); training goes on",
                      path, e, self.run_dir.latest_checkpoint())
            return None
        self.c.checkpoints += 1
        self.c.last_checkpoint = self.c.transitions
        self.c.last_checkpoint_updates = self.c.updates
        self.c.last_checkpoint_time = time.time()
        # Ask replay for a snapshot at the same point: without a write-ahead log that bounds what a
        # crash loses (with one, replay ignores it: every acknowledged insert is logged already).
        self._control_pub.put(encode(ControlMsg("snapshot", "learner", {"transitions": self.c.transitions})))
        log.info("checkpoint %s (%d updates)", path, self.c.updates)
        if sh.sharded:
            assemble_complete(self.run_dir, sh.count)
        return path

    def status(self) -> dict:
        s = asdict(self.c)
        s.update(self.rates)
        threshold = self.c_v_safe.current()
        s.update(c_v_safe=threshold.value, c_v_safe_source=threshold.source, c_v_safe_detail=threshold.detail,
                 safe_rule=rule_label(None))
        s.update(self.episodes.summary())
        s.update(shard=self.shard.index, shards=self.shard.count, members=[self.shard.lo, self.shard.hi])
        w = self.batches.wait_stats()
        s.update(batches_ready=w["ready"], batch_wait_mean_ms=1e3 * w["wait_mean_s"],
                 wait_share=self.c.batch_wait_s / max(1e-9, self.c.batch_wait_s + self.c.update_s),
                 total_transitions=self.cfg.learner.total_transitions, algo=self.cfg.agent.algo,
                 update_every=self.cfg.learner.update_every, batch_size=self.plan.batch_size,
                 device=str(self.agent.device),
                 uptime_s=time.monotonic() - self._started, pid=os.getpid())
        if self.agent.has_prior:
            s.update(prior_given_updates=self.agent.prior_given, prior_computed_updates=self.agent.prior_computed)
        s.update(target_given_updates=self.agent.target_given, target_computed_updates=self.agent.target_computed,
                 target_helper_alive=self.target_helper is not None and self.target_helper.alive)
        return s

    def _write_status(self) -> None:
        t, u, n, e = self._rate
        now = time.monotonic()
        env_steps = self.episodes.summary()["actor_env_steps"]
        if now - t >= RATE_WINDOW_S:
            self.rates = {"updates_per_s": (self.c.updates - u) / (now - t),
                          "transitions_per_s": (self.c.transitions - n) / (now - t),
                          # actors report cumulative steps per episode: a restarted actor restarts its count
                          "env_steps_per_s": max(0, env_steps - e) / (now - t)}
            self._rate = (now, self.c.updates, self.c.transitions, env_steps)
        status = self.status()
        if self.board is not None:
            self.board.maybe_write(status)
        try:
            with atomic_write(self.run_dir.status(self.shard.name), "w", durable=False) as f:
                f.write(json.dumps(status))
            self.episodes.flush()
        except OSError as e:             # a full or read-only disk: the run's progress still counts
            self._rlog.warning("status", "status or episodes.csv not written: %s", e)

    def _poll_transitions(self) -> bool:
        """Before learning starts no batches come: ask replay how much it holds; True if it
        answered."""
        st = replay_status(self.transport, self.cfg, timeout=1.0)
        if st is not None:
            self.c.transitions = self._run_transitions.count(int(st["inserts"]), self.c.transitions,
                                                             int(st["service_id"]))
        return st is not None

    def _mark_ready(self) -> None:
        """Tell the launcher this learner serves: its subscribers, queryable and publishers
        are declared (in __init__) and replay has answered it, so actors started now find
        both services.  Not blocking on replay here: the loop keeps broadcasting meanwhile."""
        self.ready = True
        t = self.cfg.transport
        mark_ready(self.run_dir, self.shard.name, {"listen": self.transport.listen, "namespace": t.namespace,
                                                   "shard": self.shard.index, "shards": self.shard.count})
        log.info("ready: serving, replay answers")

    def run(self) -> None:
        cfg = self.cfg
        total = cfg.learner.total_transitions
        schedule = CheckpointSchedule(cfg.learner.checkpoint_every, self.plan.updates_per_insert,
                                      cfg.replay.error_buffer, self.c.transitions, self.c.updates)
        last_broadcast = last_status = 0.0
        since_broadcast = 0
        while not self.shutdown and self.c.transitions < total:
            t0 = time.perf_counter()
            batch = self.batches.next(timeout=0.2)
            t1 = time.perf_counter()
            if batch is not None:
                target = legal_next = None
                if self.target_helper is not None:
                    slot = self.batches.last_slot
                    target = self.target_helper.outputs(slot, self.batches.last.batch_seq)
                    if target is not None:
                        legal_next = self.target_helper.legal_next(slot)
                stats = self.agent.update(batch, target_outputs=target, legal_next=legal_next)
                t2 = time.perf_counter()
                self.c.updates = stats.updates
                self.c.update_s += t2 - t1
                self.update_seconds.observe(t2 - t1)
                if self.c.updates > 1:
                    self.c.batch_wait_s += t1 - t0
                last = self.batches.last
                self.c.transitions = self._run_transitions.count(last.inserts, self.c.transitions, last.service_id)
                self.c.replay_size = last.size
                since_broadcast += 1
                if since_broadcast >= self.plan.broadcast_every:
                    self.c.loss, self.c.q_mean = float(stats.loss.mean()), float(stats.q_mean.mean())
                    self.c.batch_staleness = float(self.c.weight_version - batch.weight_version.mean())
                    self.c.member_loss, self.c.member_q_mean = stats.loss.tolist(), stats.q_mean.tolist()
            now = time.monotonic()
            replay_answered = batch is not None
            if batch is None and now - last_status > STATUS_EVERY_S:
                replay_answered = self._poll_transitions()
            if replay_answered and not self.ready:
                self._mark_ready()
            if since_broadcast >= self.plan.broadcast_every or now - last_broadcast > REBROADCAST_S:
                self.broadcast()
                since_broadcast, last_broadcast = 0, now
            if schedule.due(self.c.transitions, self.c.updates):
                self.checkpoint(schedule.milestone(self.c.transitions))
                schedule.attempted(self.c.transitions, self.c.updates)
            if now - last_status > STATUS_EVERY_S:
                self._write_status()
                last_status = now

    def _final_milestone(self) -> int | None:
        """A shard that reached the run's end names its last checkpoint by total_transitions, as
        every other shard does, so the parts assemble.  Why not its own count: the shards' counts
        can differ by a few transitions (each counts on from where it was when a restarted replay
        first answered it: RunTransitions), and parts named 25,003 and 25,041 never make one
        ensemble.  (The real count is inside the checkpoint.)  Unsharded, or stopped early: None,
        the checkpoint named by its own count."""
        total = self.cfg.learner.total_transitions
        return total if self.shard.sharded and self.c.transitions >= total else None

    def unsaved(self) -> bool:
        """True if anything happened since the newest checkpoint (written or resumed from).
        Judged by the counters, not by a file's existence: after a resume the transition count
        can stay at the checkpoint's while updates go on, and the same name is then rewritten."""
        return (self.c.updates, self.c.transitions) != (self.c.last_checkpoint_updates, self.c.last_checkpoint) \
            and bool(self.c.updates or self.c.transitions)

    def close(self) -> None:
        """No longer ready; final checkpoint and status, then the transport."""
        clear_ready(self.run_dir, self.shard.name)
        if self.unsaved() and self.checkpoint(self._final_milestone()) is None:
            self.final_checkpoint_failed = True
        self._write_status()
        if self.board is not None:
            self.board.close(self.status())
        self.batches.on_slot = None
        if self.target_helper is not None:
            self.target_helper.close()
        self.batches.close()
        for s in self._subs:
            s.close()
        self.episodes.close()
        self._weights_pub.close()
        self._control_pub.close()
        self.transport.close()


def _shard_arg(text: str) -> tuple[int, int]:
    try:
        return parse_shard_spec(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def build_parser() -> argparse.ArgumentParser:
    p = config_parser("rpf-learner", __doc__.splitlines()[0])
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in run_dir")
    p.add_argument("--algo", choices=ALGOS, help="shorthand for --set agent.algo=...")
    p.add_argument("--shard", type=_shard_arg, metavar="I/N",
                   help="this process is learner shard I of N (shorthand for --set learner.shard=I "
                        "--set learner.shards=N; wire/shards.py)")
    p.add_argument("--assemble", action="store_true",
                   help="assemble the whole ensemble's checkpoints from the shards' parts in run_dir "
                        "(every complete set, e.g. after copying the parts of shards on other hosts), then exit")
    return p


def _overrides(args: argparse.Namespace) -> list[str]:
    out = [f"agent.algo={args.algo}"] if args.algo else []
    if args.shard:
        out += [f"learner.shard={args.shard[0]}", f"learner.shards={args.shard[1]}"]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, cfg = parse_config(parser, argv, _overrides)
    if cfg is None:
        return EXIT_BAD_CONFIG
    shard: Shard = shard_of(cfg)
    setup_logging(shard.name, cfg.log_level)
    if args.assemble:
        written = assemble_complete(RunDir(cfg.run_dir), shard.count)
        log.info("%d checkpoints assembled from %d shards in %s", len(written), shard.count, cfg.run_dir)
        return 0
    bind_run(cfg.run_id)                # every message stamped with, and checked for, this run
    shutdown = ShutdownFlag()
    if shard.sharded:
        log.info("learner %s", shard)
    try:
        lock = RoleLock(RunDir(cfg.run_dir), shard.name)          # one learner (per shard) per run directory
    except RoleLockError as e:
        log.error("cannot start: %s", e)
        return 1
    metrics = ProcessMetrics(shard.name, cfg.metrics)
    try:
        metrics.serve()
    except MetricsError as e:
        log.error("cannot start: %s", e)
        return 1
    try:
        init_learner_process(cfg.agent)       # process-wide: threads, allocator, denormals, kernels
        device = check_device(cfg.learner.device)   # a clear error when a GPU is asked for and absent
    except ValueError as e:
        return config_error(parser, ConfigError(str(e)))
    if device.type != "cpu":
        log.info("learner on %s (%s): the torch path of learner/device_update.py", device,
                 torch.cuda.get_device_name(device))
    try:
        worker = LearnerWorker(cfg, shutdown, args.resume, metrics)
    except CheckpointError as e:
        log.error("cannot resume: %s", e)
        return 2
    try:
        worker.run()
    finally:
        worker.close()
        metrics.close()
    done = worker.c.transitions >= cfg.learner.total_transitions
    log.info("%s after %d updates, %d transitions", "finished" if done else f"stopped ({shutdown.signal_name})",
             worker.c.updates, worker.c.transitions)
    lock.release()
    if worker.final_checkpoint_failed:
        log.error("the final checkpoint could not be written: exit 1 (the newest good one: %s)",
                  worker.run_dir.latest_checkpoint())
        return 1
    return 0 if done else shutdown.exit_code()      # only reaching total_transitions is "done"


if __name__ == "__main__":
    sys.exit(main())
