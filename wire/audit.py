"""The acknowledged-transition audit: what the chaos test counts end to end.

Why: "no acknowledged transition is lost or stored twice" is a claim about the whole system
(actor, wire, replay's log and snapshots, restarts of each), so it is checked from outside:
with `actor.audit_acked`, each actor process appends one record (writer id, seq, rows) per
message the replay service acknowledged as stored to `RUN_DIR/audit/acked-<actor id>-<pid>.bin`,
and each weights version it applied to `RUN_DIR/audit/weights-actor-<id>.txt` ("origin
version").  bench/bench_chaos.py compares the records with the `source` column of a restored
buffer (replay/buffer.py: each row's writer, seq and row), so every acknowledged row must be
there exactly once, and checks that versions never go backwards within one learner origin.
Content digests would not do: identical transitions are common (cruising with nobody in range).
Off by default: it costs disk space.

Appends are one small write() per acknowledgement, which SIGKILL does not tear; readers
still ignore a partial tail (an acknowledged message would then go unrecorded, which can
hide a loss but never invent one).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

RECORD = np.dtype([("writer", "<i8"), ("seq", "<i8"), ("rows", "<i8")])
ROW_BITS = 16        # replay's source column: (writer, seq << 16 | row); a message has < 65,536 rows


class AckAudit:
    """One actor process's audit files (see the module docstring)."""

    def __init__(self, directory: str | Path, actor_id: int):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND
        self._acked = os.open(self.dir / f"acked-{actor_id}-{os.getpid()}.bin", flags, 0o644)
        self._weights = os.open(self.dir / f"weights-actor-{actor_id}.txt", flags, 0o644)

    def stored(self, writer_id: int, messages: list[tuple[int, int]]) -> None:
        """Messages (seq, rows) of `writer_id` the service acknowledged as stored."""
        if messages:
            rec = np.array([(writer_id, seq, rows) for seq, rows in messages], RECORD)
            os.write(self._acked, rec.tobytes())

    def weights(self, origin: int, version: int, shard: int = 0) -> None:
        """One applied weights version (a learner shard's part: its index; 0 unsharded)."""
        os.write(self._weights, (f"{origin} {version}" + (f" {shard}" if shard else "") + "\n").encode())

    def close(self) -> None:
        os.close(self._acked)
        os.close(self._weights)


def read_acked(directory: str | Path) -> np.ndarray:
    """Every acknowledged row as a (writer, seq << 16 | row) pair, [N, 2] int64."""
    recs = []
    for p in sorted(Path(directory).glob("acked-*.bin")):
        raw = p.read_bytes()
        recs.append(np.frombuffer(raw[: len(raw) // RECORD.itemsize * RECORD.itemsize], RECORD))
    if not recs:
        return np.zeros((0, 2), np.int64)
    r = np.concatenate(recs)
    writers = np.repeat(r["writer"], r["rows"])
    first = np.repeat(np.cumsum(r["rows"]) - r["rows"], r["rows"])
    rows = np.arange(len(writers)) - first
    return np.stack([writers, (np.repeat(r["seq"], r["rows"]) << ROW_BITS) | rows], axis=1)


def read_weights(directory: str | Path) -> dict[str, list[tuple[int, int]]]:
    """(origin, version) in the order applied, per actor id file and learner shard (keys
    '<file>' for shard 0, '<file>#shard<i>' for the others); a torn last line is ignored."""
    out: dict[str, list[tuple[int, int]]] = {}
    for p in sorted(Path(directory).glob("weights-actor-*.txt")):
        out.setdefault(p.name, [])
        for line in p.read_text().splitlines():
            parts = line.split()
            if len(parts) in (2, 3) and all(x.isdigit() for x in parts):
                key = p.name if len(parts) == 2 or parts[2] == "0" else f"{p.name}#shard{parts[2]}"
                out.setdefault(key, []).append((int(parts[0]), int(parts[1])))
    return out
