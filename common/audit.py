"""The acknowledged-transition audit: what the chaos test counts end to end.

Why: "no acknowledged transition is lost or stored twice" is a claim about the whole system
(actor, wire, replay's log and snapshots, restarts of each), so it is checked from outside:
with `actor.audit_acked`, each actor appends an 8-byte digest of every transition the
replay service acknowledged as stored to `RUN_DIR/audit/acked-<actor id>-<pid>.bin`, and each
weights version it applied to `RUN_DIR/audit/weights-actor-<id>.txt` ("origin version").
bench/bench_chaos.py then compares the digests with a restored buffer's contents (each
acknowledged transition there exactly once) and checks that versions never go backwards
within one learner origin.  Off by default: it costs a hash per transition and disk space.

Appends are one small write() per acknowledgement, which SIGKILL does not tear; readers
still ignore a partial tail (an acknowledged transition would then go unrecorded, which can
hide a loss but never invent one).
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

DIGEST_BYTES = 8


def transition_digests(obs: np.ndarray, action: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
                       terminated: np.ndarray) -> np.ndarray:
    """uint64 [N]: a digest per transition of what identifies it (not its weight version or
    prior outputs), computed the same way from an actor's message and from buffer rows."""
    n = len(action)
    rows = np.hstack([np.ascontiguousarray(obs, np.float32).view(np.uint8).reshape(n, -1),
                      np.ascontiguousarray(next_obs, np.float32).view(np.uint8).reshape(n, -1),
                      np.ascontiguousarray(action, np.int64).view(np.uint8).reshape(n, -1),
                      np.ascontiguousarray(reward, np.float32).view(np.uint8).reshape(n, -1),
                      np.ascontiguousarray(terminated, np.bool_).view(np.uint8).reshape(n, -1)])
    out = np.empty(n, np.uint64)
    for i in range(n):
        out[i] = int.from_bytes(hashlib.blake2b(rows[i].tobytes(), digest_size=DIGEST_BYTES).digest(), "little")
    return out


class AckAudit:
    """One actor process's audit files (see the module docstring)."""

    def __init__(self, directory: str | Path, actor_id: int):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND
        self._acked = os.open(self.dir / f"acked-{actor_id}-{os.getpid()}.bin", flags, 0o644)
        self._weights = os.open(self.dir / f"weights-actor-{actor_id}.txt", flags, 0o644)

    def stored(self, batches: list) -> None:
        """Transitions the service acknowledged as stored (common.batches.Transitions)."""
        if batches:
            d = np.concatenate([transition_digests(t.obs, t.action, t.reward, t.next_obs, t.terminated)
                                for t in batches])
            os.write(self._acked, d.astype("<u8").tobytes())

    def weights(self, origin: int, version: int) -> None:
        os.write(self._weights, f"{origin} {version}\n".encode())

    def close(self) -> None:
        os.close(self._acked)
        os.close(self._weights)


def read_acked(directory: str | Path) -> dict[str, np.ndarray]:
    """Digests per actor process's file; a torn last record is ignored."""
    out = {}
    for p in sorted(Path(directory).glob("acked-*.bin")):
        raw = p.read_bytes()
        out[p.name] = np.frombuffer(raw[: len(raw) // DIGEST_BYTES * DIGEST_BYTES], "<u8")
    return out


def read_weights(directory: str | Path) -> dict[str, list[tuple[int, int]]]:
    """(origin, version) in the order applied, per actor id file; a torn last line is ignored."""
    out: dict[str, list[tuple[int, int]]] = {}
    for p in sorted(Path(directory).glob("weights-actor-*.txt")):
        seen = out.setdefault(p.name, [])
        for line in p.read_text().splitlines():
            parts = line.split()
            if len(parts) == 2 and all(x.isdigit() for x in parts):
                seen.append((int(parts[0]), int(parts[1])))
    return out
