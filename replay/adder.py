"""The adder: what a training actor observes, turned into the columnar messages replay stores.

Part of the replay role's public client (actors import it; it knows nothing of SUMO or the
network).  It owns SPEC §2's storage rule: a time-out is not terminal, so the last transition
of an episode that ends by truncation without termination is not stored, and the agent
treats the episode as endless.  Transitions are buffered column by column and handed to
`send` (the actor's ReplayWriter hand-off) when `capacity` are buffered and at episode end.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from rpf.policy.spaces import OBS_DIM
from rpf.wire.batches import FIELD_DTYPES, Transitions


class TransitionAdder:
    """Columnar buffer of transitions not yet handed to replay, with the time-out rule."""

    def __init__(self, capacity: int, send: Callable[[Transitions], None]):
        if capacity < 1:
            raise ValueError(f"adder capacity must be >= 1, got {capacity}")
        self._cols = {f: np.zeros((capacity, OBS_DIM) if f in ("obs", "next_obs") else capacity, d)
                      for f, d in FIELD_DTYPES.items()}
        self._send = send
        self._prior: np.ndarray | None = None     # [capacity, K, 2, 10], made by the first add with one
        self.n = 0              # buffered now
        self.stored = 0         # accepted for storage since the start (buffered or sent)

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool, weight_version: int, prior: np.ndarray | None = None) -> bool:
        """One step of an episode; False (nothing stored) for a time-out's last step.  `prior`:
        [K, 2, 10] p_k(s), p_k(s') (RPF actors), given for every transition or for none."""
        if truncated and not terminated:
            return False
        i, c = self.n, self._cols
        if (prior is None) != (self._prior is None) and self.stored:
            raise ValueError("prior outputs given for some transitions and not others")
        if prior is not None:
            if self._prior is None or self._prior.shape[1:] != prior.shape:
                self._prior = np.zeros((c["action"].shape[0], *prior.shape), np.float32)
            self._prior[i] = prior
        c["obs"][i] = obs
        c["action"][i] = action
        c["reward"][i] = reward
        c["next_obs"][i] = next_obs
        c["terminated"][i] = terminated
        c["weight_version"][i] = weight_version
        self.n += 1
        self.stored += 1
        if self.n == c["action"].shape[0]:
            self._send(self.take())
        return True

    def end_episode(self) -> None:
        if self.n:
            self._send(self.take())

    def discard(self) -> int:
        """Drop what is buffered (an episode that failed); returns how many transitions."""
        n, self.n = self.n, 0
        self.stored -= n
        return n

    def take(self) -> Transitions:
        """What is buffered, as one Transitions (copied), and empty the buffer."""
        t = Transitions(**{f: a[:self.n].copy() for f, a in self._cols.items()},
                        prior=None if self._prior is None else self._prior[:self.n].copy())
        self.n = 0
        return t
