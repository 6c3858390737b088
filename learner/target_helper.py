"""The target network's pass off the learner's critical path: a helper process computes the
target's head outputs on each batch's s' while the learner is still updating on earlier ones.

Why: the target pass is a fixed share of every update (bench/bench_learner.py prints it), yet
its inputs are known early: a batch's s' lies in its shared-memory slot as soon as replay
announces it (replay/batch_slots.py), and the target weights change only every
agent.target_update_period updates.  The learner keeps one core busy while the other has idle
time (bench/bench_system.py), so a second process can do that pass in parallel.

What is learned does not depend on the helper: the learner uses a slot's outputs only if they
were computed for this very batch (its batch_seq) with the current target weights (their
version); otherwise (helper behind, dead, or a target sync in between) it runs the pass itself.
The helper runs the same code (fast_pass.MemberPass) with the same process settings
(init_learner_process), so both give the same numbers (tests/test_target_helper.py).

One shared segment (TargetShare), made by the learner:
  header      magic, k, b, n_slots, n_params; the target version at byte 64 (a seqlock: odd
              while the learner copies new weights, even when they are complete); at byte 72
              the batch_seq the learner took last (a helper behind skips what is already taken)
  stamps      int64 [n_slots, 2] = (batch_seq, version) of each slot's outputs, seq written last
  weights     float32 [n_params], EnsembleAgent.target's flat layout
  outputs     float32 [n_slots, K, B, 11], the target's head outputs on the slot's s'
  legal       bool [n_slots, K, B, 10], the actions legal in the slot's s' (policy/legal_actions.py;
              with agent.legal_actions), written before the stamp like the outputs: the lookup
              was 6-10% of the learner's loop (py-spy, issue 38) and needs nothing but s'
The learner writes each slot announcement (slot, batch_seq) into a pipe the helper reads (replay
announces a batch once, so a batch's outputs are written at most once per target version).  A
slot's outputs are rewritten only for a later batch in that slot, which replay writes only
after the learner has taken the batch after the one in use (the batch slots' credit rule).
The ordering of plain stores that the seqlock and the stamps rely on is x86-64's (TSO): on
other CPUs the helper is not started.
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import platform
import signal
import struct
import threading
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING

import numpy as np
import torch

from rpf.common.config import AgentConfig
from rpf.learner import network as net
from rpf.learner.fast_pass import MemberPass, Weights
from rpf.learner.process import init_learner_process
from rpf.policy import spaces
from rpf.policy.legal_actions import legal
from rpf.replay.client import BatchSlots  # the slots a learner offers (replay/batch_slots.py)

if TYPE_CHECKING:
    from rpf.learner.agent import EnsembleAgent

log = logging.getLogger("rpf.learner")

_MAGIC = 0x5250465F54475420             # "RPF_TGT "
_HEADER = 128
_NOTE = struct.Struct("<qq")             # (slot, batch_seq)


def supported() -> bool:
    """The CPUs whose store order the protocol relies on."""
    return platform.machine().lower() in ("x86_64", "amd64")


def _aligned(n: int) -> int:
    return -(-n // 64) * 64


class TargetShare:
    """The shared segment: target weights under a seqlock, per-slot outputs and stamps."""

    def __init__(self, shm: shared_memory.SharedMemory, k: int, b: int, n_slots: int, n_params: int, owner: bool):
        self._shm, self.k, self.b, self.n_slots, self.owner = shm, k, b, n_slots, owner
        self.n_lanes: int | None = None          # set by the helper: compute the legal actions too
        self.name = shm.name
        buf = shm.buf
        self._version = np.ndarray((1,), np.int64, buf, 64)
        self._taken = np.ndarray((1,), np.int64, buf, 72)
        self.stamps = np.ndarray((n_slots, 2), np.int64, buf, _HEADER)
        off = _HEADER + _aligned(n_slots * 16)
        self.weights = np.ndarray((n_params,), np.float32, buf, off)
        off += _aligned(n_params * 4)
        self.outputs = np.ndarray((n_slots, k, b, spaces.N_HEAD), np.float32, buf, off)
        off += _aligned(n_slots * k * b * spaces.N_HEAD * 4)
        self.legal = np.ndarray((n_slots, k, b, spaces.N_ACTIONS), np.bool_, buf, off)

    @staticmethod
    def _size(k: int, b: int, n_slots: int, n_params: int) -> int:
        outputs = _aligned(n_slots * k * b * spaces.N_HEAD * 4)
        return _HEADER + _aligned(n_slots * 16) + _aligned(n_params * 4) + outputs + n_slots * k * b * spaces.N_ACTIONS

    @classmethod
    def create(cls, k: int, b: int, n_slots: int, n_params: int) -> TargetShare:
        shm = shared_memory.SharedMemory(create=True, size=cls._size(k, b, n_slots, n_params))
        np.ndarray((5,), np.int64, shm.buf, 0)[:] = (_MAGIC, k, b, n_slots, n_params)
        share = cls(shm, k, b, n_slots, n_params, owner=True)
        share.stamps[:] = -1
        share._version[0] = share._taken[0] = 0
        return share

    @classmethod
    def attach(cls, name: str, k: int, b: int, n_slots: int, n_params: int) -> TargetShare:
        """The helper's side (a child spawned by the learner: it shares the learner's resource
        tracker, which the creator's unlink keeps right).  ValueError if it is not that segment."""
        shm = shared_memory.SharedMemory(name=name)
        head = tuple(int(x) for x in np.ndarray((5,), np.int64, shm.buf, 0))
        if head != (_MAGIC, k, b, n_slots, n_params) or shm.size < cls._size(k, b, n_slots, n_params):
            shm.close()
            raise ValueError(f"segment {name!r} header {head} does not match K={k} B={b} slots={n_slots}")
        return cls(shm, k, b, n_slots, n_params, owner=False)

    @property
    def version(self) -> int:
        return int(self._version[0])

    def publish(self, flat: np.ndarray) -> int:
        """The learner's side: new target weights; returns the new (even) version."""
        v = self.version
        self._version[0] = v + 1                 # odd: being written
        self.weights[:] = flat
        self._version[0] = v + 2
        return v + 2

    def note_taken(self, batch_seq: int) -> None:
        """The learner took this batch: a helper behind need not compute it or earlier ones."""
        self._taken[0] = batch_seq

    def outputs_for(self, slot: int, batch_seq: int, version: int) -> np.ndarray | None:
        """The slot's outputs if computed for this batch with these weights, else None."""
        if self.stamps[slot, 0] != batch_seq or self.stamps[slot, 1] != version:
            return None
        return self.outputs[slot]

    def compute(self, slot: int, batch_seq: int, slot_views: dict[str, np.ndarray], mp, views) -> bool:
        """The helper's side: the target pass on the slot's s', kept only if neither the slot
        nor the weights changed meanwhile.  True when stored."""
        counters = slot_views["counters"]
        v0 = self.version
        if counters[0] != batch_seq or v0 % 2 or batch_seq <= self._taken[0]:
            return False
        out = mp.forward(views, torch.from_numpy(slot_views["next_obs"]))
        legal_next = None if self.n_lanes is None else legal(slot_views["next_obs"], self.n_lanes)
        if counters[0] != batch_seq or self.version != v0:
            return False
        self.stamps[slot, 0] = -1
        self.outputs[slot] = out.numpy()
        if legal_next is not None:
            self.legal[slot] = legal_next
        self.stamps[slot, 1] = v0
        self.stamps[slot, 0] = batch_seq
        return True

    def close(self) -> None:
        self._version = self._taken = self.stamps = self.weights = self.outputs = self.legal = None  # drop our views
        try:
            self._shm.close()
        except BufferError:        # a caller still holds an output view: the mapping goes with the process
            log.debug("target share %s: views still held, not unmapped", self.name)
        if self.owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass


def helper_main(share_name: str, slots_name: str, slots_token: str, k: int, b: int, n_slots: int,
                with_prior: bool, n_params: int, conn: Connection, n_lanes: int | None = None) -> None:
    """The helper process: target passes for every announced slot until the pipe closes (the
    learner closed it, or died).  Signals are the learner's to handle: it closes the pipe.
    One torch thread, as the 1-thread learner beside it (the same arithmetic, bit for bit)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    init_learner_process(AgentConfig(torch_threads=1))
    share = TargetShare.attach(share_name, k, b, n_slots, n_params)
    share.n_lanes = n_lanes
    slots = BatchSlots.attach(slots_name, slots_token, k, b, n_slots, with_prior, untrack=False)
    views = Weights(net.views(torch.from_numpy(share.weights), k))
    mp = MemberPass(k, b)
    while True:
        try:
            slot, seq = _NOTE.unpack(conn.recv_bytes())
        except (EOFError, OSError):
            break
        if 0 <= slot < n_slots:
            share.compute(slot, seq, slots.views(slot), mp, views)
    del views, mp
    slots.close()
    share.close()


class TargetHelper:
    """The learner's side: starts the helper, forwards slot announcements, hands out outputs.

    `outputs(slot, batch_seq)` first publishes the agent's target weights if they changed since
    (agent.target_version: a sync or a checkpoint load), so no stale output can be used."""

    def __init__(self, agent: EnsembleAgent, slots: BatchSlots):
        self.agent = agent
        n_params = agent.target.numel()
        self.share = TargetShare.create(agent.k, slots.b, slots.n_slots, n_params)
        self._published = -1
        self._version = 0
        self.sync()
        ctx = multiprocessing.get_context("spawn")          # never fork: Zenoh is open here
        recv, send = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=helper_main, name="rpf-learner-target", daemon=True,
                                args=(self.share.name, slots.name, slots.token, agent.k, slots.b, slots.n_slots,
                                      slots.with_prior, n_params, recv, agent.legal_lanes))
        self.proc.start()
        recv.close()
        os.set_blocking(send.fileno(), False)   # a stalled helper must never block the Zenoh thread
        self._conn: Connection | None = send
        self._lock = threading.Lock()
        self.given = self.computed = self.dropped = 0
        log.info("target helper pid %d computes the target pass (%d slots)", self.proc.pid, slots.n_slots)

    def sync(self) -> None:
        """Publish the agent's target weights if they changed (a sync or a checkpoint load);
        `outputs` calls it first, so the outputs of the old weights are never handed out."""
        if self.agent.target_version != self._published:
            self._version = self.share.publish(self.agent.target.numpy())
            self._published = self.agent.target_version

    def notify(self, slot: int, batch_seq: int) -> None:
        """A batch was announced in `slot` (called on the Zenoh thread)."""
        with self._lock:
            if self._conn is None:
                return
            try:
                self._conn.send_bytes(_NOTE.pack(slot, batch_seq))
            except BlockingIOError:
                self.dropped += 1                   # the learner computes that one itself
            except OSError as e:
                log.warning("target helper gone (%s, exit code %s): the learner computes the target pass itself",
                            e, self.proc.exitcode)
                self._conn = None

    def outputs(self, slot: int | None, batch_seq: int) -> torch.Tensor | None:
        """[K, B, 11] target outputs of the batch in `slot`, or None (compute them)."""
        self.sync()
        out = None
        if slot is not None:
            self.share.note_taken(batch_seq)
            out = self.share.outputs_for(slot, batch_seq, self._version)
        if out is None:
            self.computed += 1
            return None
        self.given += 1
        return torch.from_numpy(out)

    def legal_next(self, slot: int) -> np.ndarray | None:
        """The actions legal in s' of the batch whose outputs `outputs(slot, ...)` just gave (the
        same stamp covers both), or None when the agent offers every action."""
        return None if self.agent.legal_lanes is None else self.share.legal[slot]

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    def close(self, timeout: float = 5.0) -> None:
        """Close the pipe (the helper exits on it), wait, unmap; idempotent."""
        if self.share is None:
            return
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None
        self.proc.join(timeout)
        if self.proc.is_alive():
            log.warning("target helper pid %d did not exit in %.0f s: killed", self.proc.pid, timeout)
            self.proc.kill()
            self.proc.join(timeout)
        self.share.close()
        self.share = None
