"""Whole-state snapshot files: written atomically, checksummed, refused whole if damaged.

Layout: MAGIC | u64 header length | header JSON (meta + array table) | raw arrays in table
order | SHA-256 of everything before it.  Writing goes to a temporary file in the same
folder, fsync, os.replace, fsync of the folder: a crash leaves the old snapshot or the new
one, never a mix.  Reading streams each array straight into the caller's destination while
hashing, and only returns after the digest matched, so the caller can build a fresh object
and discard it on error: a corrupt snapshot is never half loaded.
"""
from __future__ import annotations

import hashlib
import json
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rpf.common.atomic import atomic_write
from rpf.replay.buffer import ReplayBuffer

MAGIC = b"RPFSNAP1"
_MAX_HEADER = 16 * 1024 * 1024
_CHUNK = 8 * 1024 * 1024


class SnapshotError(RuntimeError):
    """The snapshot file is missing, truncated, corrupt or of another layout."""


def write_snapshot(path: str | Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> int:
    """Write atomically; returns the file size in bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    table = []
    for name, a in arrays.items():
        if not a.flags.c_contiguous:
            raise ValueError(f"snapshot array {name!r} is not C-contiguous")
        table.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "nbytes": a.nbytes})
    header = json.dumps({"meta": meta, "arrays": table}).encode()
    digest = hashlib.sha256()
    with atomic_write(path) as f:
        for chunk in (MAGIC, struct.pack("<Q", len(header)), header):
            f.write(chunk)
            digest.update(chunk)
        for a in arrays.values():
            view = memoryview(a.reshape(-1).view(np.uint8)) if a.size else memoryview(b"")
            for i in range(0, len(view), _CHUNK):
                part = view[i:i + _CHUNK]
                f.write(part)
                digest.update(part)
        f.write(digest.digest())
    return path.stat().st_size


def _read_exact(f: Any, n: int, what: str, digest: Any) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise SnapshotError(f"truncated while reading {what} ({len(data)} of {n} bytes)")
    digest.update(data)
    return data


def read_meta(path: str | Path) -> dict[str, Any]:
    """Only the header's meta (no checksum check: use read_snapshot to load)."""
    with open(path, "rb") as f:
        return _read_header(f, hashlib.sha256(), Path(path))["meta"]


def _read_header(f: Any, digest: Any, path: Path) -> dict[str, Any]:
    if _read_exact(f, len(MAGIC), "magic", digest) != MAGIC:
        raise SnapshotError(f"{path}: not a replay snapshot (bad magic)")
    (hlen,) = struct.unpack("<Q", _read_exact(f, 8, "header length", digest))
    if hlen > _MAX_HEADER:
        raise SnapshotError(f"{path}: header length {hlen} is implausible")
    try:
        header = json.loads(_read_exact(f, hlen, "header", digest))
    except (ValueError, UnicodeDecodeError) as e:
        raise SnapshotError(f"{path}: header is not valid JSON ({e})") from None
    if not isinstance(header, dict) or not isinstance(header.get("arrays"), list) or "meta" not in header:
        raise SnapshotError(f"{path}: header lacks 'meta' or 'arrays'")
    return header


def read_snapshot(path: str | Path,
                  dest: Callable[[str, np.dtype, tuple[int, ...]], np.ndarray] | None = None
                  ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(meta, arrays) after a verified checksum; raises SnapshotError otherwise.

    dest(name, dtype, shape) may return the (writable, contiguous) array to read into;
    it may raise ValueError to refuse an array, which becomes a SnapshotError.
    """
    path = Path(path)
    if not path.is_file():
        raise SnapshotError(f"{path}: no snapshot file")
    digest = hashlib.sha256()
    out: dict[str, np.ndarray] = {}
    with open(path, "rb") as f:
        header = _read_header(f, digest, path)
        for entry in header["arrays"]:
            try:
                name, dtype, shape = entry["name"], np.dtype(entry["dtype"]), tuple(entry["shape"])
                nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
                if nbytes != entry["nbytes"] or dtype.hasobject:
                    raise ValueError(f"table entry {entry} is inconsistent")
                target = dest(name, dtype, shape) if dest else np.empty(shape, dtype)
            except (KeyError, TypeError, ValueError) as e:
                raise SnapshotError(f"{path}: array table rejected: {e}") from None
            view = memoryview(target.reshape(-1).view(np.uint8)) if target.size else memoryview(bytearray())
            for i in range(0, nbytes, _CHUNK):
                part = view[i:i + _CHUNK]
                if f.readinto(part) != len(part):
                    raise SnapshotError(f"{path}: truncated in array {name!r}")
                digest.update(part)
            out[name] = target
        stored = f.read(32)
        if f.read(1):
            raise SnapshotError(f"{path}: trailing bytes after the checksum")
    if stored != digest.digest():
        raise SnapshotError(f"{path}: checksum mismatch (file corrupt); refusing to load")
    return header["meta"], out


# ---------------------------------------------------------------- the replay service's state
def save_replay_state(path: str | Path, buffer_meta: dict[str, Any], buffer_arrays: dict[str, np.ndarray],
                      limiter: dict[str, int], writers: dict[int, int], counters: dict[str, Any],
                      wal_next: int = 0) -> int:
    """Buffer rows and masks (ReplayBuffer.state_meta / state_arrays, or copies of them), RNG
    states, rate-limiter counts, per-writer stored seq, the service counters and the first
    write-ahead-log segment it does not contain (replay/wal.py), in one atomic file; returns
    its size."""
    meta = {"buffer": buffer_meta, "limiter": limiter, "wal_next": int(wal_next),
            "writers": {str(i): s for i, s in writers.items()}, "counters": counters}
    return write_snapshot(path, buffer_arrays, meta)


def load_replay_state(path: str | Path, capacity: int, k: int, p_add: float, with_prior: bool = False
                      ) -> tuple[ReplayBuffer, dict[str, int], dict[int, int], dict[str, Any], int]:
    """(buffer, limiter state, writers, counters, wal_next), all or nothing: SnapshotError if the file is
    damaged or was made for another capacity, K or p_add, or without the prior outputs a
    `with_prior` buffer needs (a snapshot of an older version: start with --no-restore)."""
    path = Path(path)
    meta = read_meta(path)
    try:
        bm = meta["buffer"]
        if (bm["capacity"], bm["k"], bm["p_add"]) != (capacity, k, p_add):
            raise SnapshotError(f"{path}: snapshot has capacity={bm['capacity']} K={bm['k']} "
                                f"p_add={bm['p_add']}, config capacity={capacity} K={k} p_add={p_add}; "
                                "start with --no-restore or the matching config")
        if bool(bm.get("with_prior", False)) != with_prior:
            raise SnapshotError(f"{path}: snapshot {'has' if bm.get('with_prior') else 'lacks'} the transitions' "
                                f"prior outputs, this run {'needs' if with_prior else 'has no prior'}; "
                                "start with --no-restore (an older snapshot lacks them)")
        buf = ReplayBuffer.empty_like_meta(bm)
        read_snapshot(path, buf.array_for)
        buf.finish_load()
        writers = {int(i): int(s) for i, s in meta["writers"].items()}
        return buf, dict(meta["limiter"]), writers, dict(meta["counters"]), int(meta.get("wal_next", 0))
    except (KeyError, TypeError, ValueError) as e:
        raise SnapshotError(f"{path}: snapshot content rejected: {e!r}") from None
