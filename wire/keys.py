"""Every Zenoh key expression, defined once, under TransportConfig.namespace.

Who publishes / who listens:
  replay/insert              actors' ReplayWriter -> replay service      (TransitionsMsg)
  replay/ack/<writer_id>     replay service -> that writer               (InsertAckMsg)
  replay/credit              learner's BatchIterator -> replay service   (SampleCreditMsg)
  replay/batch/<learner_id>  replay service -> that learner              (SampledBatchMsg)
  replay/status              queryable on the replay service             (StatusMsg)
  learner/weights            learner (shard 0) -> actors                 (WeightsMsg)
  learner/weights/<i>        learner shard i > 0 -> actors               (WeightsMsg, its members)
  learner/episodes           actors -> learner shard 0                   (EpisodeStatsMsg)
  learner/status             queryable on the learner (shard 0)          (StatusMsg)
  learner/status/<i>         queryable on learner shard i > 0            (StatusMsg)
  actor/<actor_id>/status    queryable on each actor                     (StatusMsg)
  control                    anyone -> everyone                          (ControlMsg)
"""
from __future__ import annotations

import re
from dataclasses import dataclass

_SEGMENT = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


def _check(part: str, what: str) -> str:
    if not _SEGMENT.match(part):
        raise ValueError(f"{what} {part!r}: only [A-Za-z0-9_-] segments separated by '/'")
    return part


@dataclass(frozen=True)
class Keys:
    """Key expressions for one namespace (so parallel runs/tests never cross-talk)."""
    namespace: str = "rpf"

    def __post_init__(self) -> None:
        _check(self.namespace, "namespace")

    def _k(self, *parts: str) -> str:
        return "/".join((self.namespace, *parts))

    @property
    def replay_insert(self) -> str:
        return self._k("replay", "insert")

    def replay_ack(self, writer_id: int) -> str:
        return self._k("replay", "ack", str(int(writer_id)))

    @property
    def replay_credit(self) -> str:
        return self._k("replay", "credit")

    def replay_batch(self, learner_id: str) -> str:
        return self._k("replay", "batch", _check(learner_id, "learner_id"))

    @property
    def replay_status(self) -> str:
        return self._k("replay", "status")

    @property
    def learner_weights(self) -> str:
        return self._k("learner", "weights")

    def learner_weights_of(self, shard: int) -> str:
        """Shard `shard`'s weights: one key per shard, so that each actor's latest-only inbox keeps
        the newest message of every shard (one key would keep only the last shard's)."""
        return self.learner_weights if shard == 0 else self._k("learner", "weights", str(int(shard)))

    def learner_status_of(self, shard: int) -> str:
        return self.learner_status if shard == 0 else self._k("learner", "status", str(int(shard)))

    @property
    def learner_episodes(self) -> str:
        return self._k("learner", "episodes")

    @property
    def learner_status(self) -> str:
        return self._k("learner", "status")

    def actor_status(self, actor_id: int) -> str:
        return self._k("actor", str(int(actor_id)), "status")

    @property
    def control(self) -> str:
        return self._k("control")
