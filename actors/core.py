"""The system's few interfaces, in one place (in the spirit of DeepMind Acme's `acme/core.py`).

    Actor           selects actions and observes what they did; pulls new weights on update()
    Adder           writes what an actor observed into replay (training actors only)
    VariableClient  brings the newest weights from the learner to an actor
    (the learner)   sees a stream of SampledBatch ([K, B, ...] per member): replay.client.BatchIterator

One episode loop (actors/environment_loop.py) drives any Actor: a training actor has an
adder and a variable client, an evaluating actor has neither.  These are Protocols: the
concrete classes live in their roles' rooms and only have to fit the shape.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from rpf.policy import Decision


class Adder(Protocol):
    """Receives every step of an episode; decides what is stored (the time-out rule) and sends it."""

    def add(self, obs: np.ndarray, action: int, reward: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool, weight_version: int, prior: np.ndarray | None = None) -> bool:
        """Take one step; True if it will be stored.  `prior`: [K, 2, 10] the fixed prior's
        p_k(s), p_k(s') (RPF; see wire/batches.py)."""
        ...

    def end_episode(self) -> None:
        """The episode is over: hand on what is buffered."""
        ...


class VariableClient(Protocol):
    def update(self, timeout: float = 0.0) -> bool:
        """Apply the newest weights if newer ones arrived; True if they changed."""
        ...


class Actor(Protocol):
    name: str

    def observe_first(self, obs: np.ndarray) -> None:
        """A new episode starts at `obs` (e.g. draw the episode's ensemble member)."""
        ...

    def select_action(self, obs: np.ndarray) -> Decision:
        ...

    def observe(self, obs: np.ndarray, decision: Decision, reward: float, next_obs: np.ndarray,
                terminated: bool, truncated: bool) -> None:
        """What the chosen action led to (a training actor hands it to its adder)."""
        ...

    def update(self) -> None:
        """Between steps: take new weights if any (a no-op for a fixed evaluated network)."""
        ...

