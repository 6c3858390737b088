"""The actor's variable client: the newest weights of every learner shard, acted on as one ensemble.

Unsharded (learner.shards = 1) a WeightsMsg holds the whole ensemble and is applied as it comes.
With N shards (wire/shards.py) each shard broadcasts its members on its own key (a latest-only
inbox per shard keeps each one's newest), and the client assembles the ensemble from the newest
part of every shard.  Each part's (learner epoch, version) is tracked on its own: a newer epoch
of a shard (a restarted or resumed shard) replaces that shard's part, an older one is refused.

The staleness bound: the actor acts on an assembled mix only when its parts' versions (each
shard's update count) lie within `actor.max_shard_lag` updates of each other.  Otherwise the
actor keeps the mix it has (whose parts were within the bound) until the lagging shard catches
up.  A shard that stops altogether also stops the run's inserts (replay's limiter counts a
transition as consumed when every shard has had its batch), so no mix grows old unnoticed.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rpf.actors.policy_actor import PolicyActor
from rpf.common.logs import RateLimitedLog
from rpf.policy.threshold import Threshold
from rpf.wire.keys import Keys
from rpf.wire.messages import WeightsMsg, WireError, decode
from rpf.wire.shards import Shard
from rpf.wire.transport import Transport

log = logging.getLogger("rpf.actor")


@dataclass
class Part:
    """The newest message of one shard."""
    origin: int
    version: int
    transitions: int
    weights: dict[str, np.ndarray]


class WeightsClient:
    """Newest WeightsMsg per shard (latest-only inboxes), applied on update()."""

    def __init__(self, transport: Transport, keys: Keys, actor: PolicyActor,
                 on_applied: Callable[[int, int, int], None] | None = None, shards: int = 1, k: int = 1,
                 max_shard_lag: int = 2000):
        self.shards = [Shard(i, shards, max(k, shards)) for i in range(shards)]   # k: the ensemble's K
        self._inboxes = [transport.inbox(keys.learner_weights_of(i), latest_only=True) for i in range(shards)]
        self._actor = actor
        self._on_applied = on_applied        # (origin, version, shard) of each part applied (the audit)
        self.max_shard_lag = int(max_shard_lag)
        self.origin: int | None = None      # unsharded: the learner process the current weights came from
        self.parts: list[Part | None] = [None] * shards
        self.acting_versions: list[int] = [-1] * shards   # each shard's version in the mix acted on
        self._acting: list[tuple[int, int] | None] = [None] * shards   # (origin, version) of each part acted on
        self.rejected = 0
        self.rejected_by_reason: dict[str, int] = {}
        self.stale = 0                       # valid but not newer than what the actor has
        self.held = 0                        # assembled mixes not applied: parts too far apart
        self.received = 0
        self.received_at: float | None = None   # monotonic time the acting weights arrived
        self._rlog = RateLimitedLog(log)

    @staticmethod
    def is_newer(msg: WeightsMsg, origin: int | None, version: int) -> bool:
        """Newer within one learner process; a newer learner epoch (a restarted or resumed
        learner, whose versions restart at its checkpoint's) replaces what we have."""
        return origin is None or msg.origin > origin or (msg.origin == origin and msg.version > version)

    def update(self, timeout: float = 0.0) -> bool:
        """Apply the newest weights if newer ones arrived; True if the acting weights changed."""
        changed = False
        for i, inbox in enumerate(self._inboxes):
            wait = timeout if i == 0 else 0.0
            raw = inbox.recv(wait) if (wait > 0 or len(inbox)) else None
            if raw is not None:
                changed = self.apply(raw) or changed
        return changed

    def apply(self, raw: bytes) -> bool:
        """One received weights message: applied if valid and newer (True), else counted by
        reason and dropped; the acting weights are then those of before (never a part, never NaN)."""
        try:
            msg = decode(raw, WeightsMsg, 64 * 1024 * 1024)
            if len(self.shards) == 1 and not msg.k_total:
                applied = self._apply_whole(msg)
            else:
                applied = self._apply_part(msg)
            if not applied:
                return False
            self._follow_threshold(msg)
        except (WireError, ValueError) as e:
            reason = e.reason if isinstance(e, WireError) else "weights"
            self.rejected += 1
            self.rejected_by_reason[reason] = self.rejected_by_reason.get(reason, 0) + 1
            log.warning("rejected a weights message: %s", e)
            return False
        self.received += 1
        self.received_at = time.monotonic()
        return True

    def _apply_whole(self, msg: WeightsMsg) -> bool:
        if self.origin is not None and msg.origin < self.origin:
            raise WireError("superseded", f"weights of learner epoch {msg.origin}, older than {self.origin}")
        if not self.is_newer(msg, self.origin, self._actor.version):
            self.stale += 1
            return False
        self._actor.set_weights(msg.version, msg.weights)
        if self.origin is not None and msg.origin != self.origin:
            log.info("weights from a new learner process (version %d)", msg.version)
        self.origin = msg.origin
        self.acting_versions = [msg.version]
        self._actor.global_steps = msg.transitions
        if self._on_applied is not None:
            self._on_applied(msg.origin, msg.version, 0)
        return True

    def _shard_of(self, msg: WeightsMsg) -> int:
        """The shard whose members the message holds, or WireError naming the mismatch."""
        k_total = self.shards[-1].k_total
        for sh in self.shards:
            if (msg.member0, msg.k, msg.ensemble_k) == (sh.lo, sh.k, k_total):
                return sh.index
        raise WireError("value_range", f"weights of members {msg.member0}..{msg.member0 + msg.k - 1} of "
                                       f"{msg.ensemble_k}: not a shard of this run's {len(self.shards)} "
                                       f"over K={k_total}")

    def _apply_part(self, msg: WeightsMsg) -> bool:
        i = self._shard_of(msg)
        have = self.parts[i]
        if have is not None and msg.origin < have.origin:
            raise WireError("superseded", f"weights of shard {i}'s learner epoch {msg.origin}, older than "
                                          f"{have.origin}")
        if have is not None and not self.is_newer(msg, have.origin, have.version):
            self.stale += 1
            return False
        if have is not None and msg.origin != have.origin:
            log.info("weights from a new process of learner shard %d (version %d)", i, msg.version)
        self.parts[i] = Part(msg.origin, msg.version, msg.transitions, msg.weights)
        if any(p is None for p in self.parts):
            return False                                          # not every shard heard from yet
        versions = [p.version for p in self.parts]               # type: ignore[union-attr]
        if max(versions) - min(versions) > self.max_shard_lag:
            self.held += 1
            self._rlog.warning("lag", "learner shards' weights %s updates apart (> actor.max_shard_lag = %d): "
                               "acting on the previous mix until they are within it", versions, self.max_shard_lag)
            return False
        parts = [p.weights for p in self.parts]                  # type: ignore[union-attr]
        names = parts[0].keys()
        if any(w.keys() != names for w in parts):
            raise WireError("weights", "learner shards' weights name different tensors")
        whole = {n: parts[0][n] if parts[0][n].ndim == 0 else np.concatenate([w[n] for w in parts]) for n in names}
        self._actor.set_weights(min(versions), whole)
        self._actor.global_steps = max(p.transitions for p in self.parts)   # type: ignore[union-attr]
        for j, p in enumerate(self.parts):
            if self._on_applied is not None and (p.origin, p.version) != self._acting[j]:   # type: ignore[union-attr]
                self._on_applied(p.origin, p.version, j)                                 # type: ignore[union-attr]
        self._acting = [(p.origin, p.version) for p in self.parts]                       # type: ignore[union-attr]
        self.acting_versions = versions
        return True

    def _follow_threshold(self, msg: WeightsMsg) -> None:
        current = self._actor.threshold
        if msg.c_v_safe > 0 and (current.value, current.source) != (msg.c_v_safe, msg.c_v_safe_source):
            # the run's threshold, which the learner follows (policy/threshold.RunThreshold)
            self._actor.set_threshold(Threshold(msg.c_v_safe, msg.c_v_safe_source, "the run's, from the learner"))
            log.info("counting c_v against c_v_safe %s", self._actor.threshold)

    def close(self) -> None:
        for inbox in self._inboxes:
            inbox.close()
