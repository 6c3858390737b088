"""The replay service's write-ahead log: every stored insert message, appended before it is
acknowledged, so a crash loses nothing an actor was told is stored.

Why a log and not more frequent snapshots: a snapshot of a full buffer is ~1 GB; a stored
message is ~190 KB (100 transitions), appended once.  Recovery is the snapshot, then the log's
messages stored again in order by the same code: the buffer's mask RNG is restored with the
snapshot, so the replayed messages get the very bits they had (numpy's Generator draws a
[m, K] block as the same stream whether it is drawn whole or in parts).

Layout: segments `wal_<n>.log` in one folder, records of `RWAL`, payload length (u32), CRC-32
of the payload (u32), payload (the message as received).  A snapshot rotates to a new segment
while it holds the service's locks and records that number: it contains every record of the
older segments, which are deleted once it is on disk; a restart replays only the segments
from that number on.  A record cut short or failing its CRC at the end of the newest segment
is a write torn by the crash: the segment is truncated there.  Damage anywhere else is an
error (skipping a record would lose or reorder data).

`fsync` (replay.wal_fsync, default on): the segment is fsynced before each group of acks, so
acknowledged data survives a machine crash too; off, it survives a crash of the process.
"""
from __future__ import annotations

import logging
import os
import re
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger(__name__)

_MAGIC = b"RWAL"
_HEAD = struct.Struct("<4sII")
_NAME = re.compile(r"wal_(\d{8})\.log")
MAX_RECORD = 1 << 30


class WALError(RuntimeError):
    """A log that cannot be replayed safely; the message names the file and offset."""


def segments(directory: Path) -> list[tuple[int, Path]]:
    """(number, path) of every segment, oldest first."""
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _NAME.fullmatch(p.name))]
    return sorted(found)


def _path(directory: Path, n: int) -> Path:
    return directory / f"wal_{n:08d}.log"


def read_records(directory: str | Path, from_segment: int = 0) -> Iterator[bytes]:
    """Payloads of the segments numbered >= from_segment, in order (a torn tail of the newest
    is truncated, with a warning)."""
    directory = Path(directory)
    found = [(n, p) for n, p in segments(directory) if n >= from_segment]
    for i, (_, path) in enumerate(found):
        last = i == len(found) - 1
        with open(path, "rb") as f:
            data = f.read()
        pos = 0
        while pos < len(data):
            bad = None
            if len(data) - pos < _HEAD.size:
                bad = "a record header cut short"
            else:
                magic, length, crc = _HEAD.unpack_from(data, pos)
                end = pos + _HEAD.size + length
                if magic != _MAGIC or length > MAX_RECORD:
                    bad = "no record header"
                elif end > len(data):
                    bad = "a record cut short"
                elif zlib.crc32(data[pos + _HEAD.size:end]) != crc:
                    bad = "a record failing its CRC"
            if bad is not None:
                if not last:
                    raise WALError(f"{path}: {bad} at byte {pos} of an older segment; refusing to replay")
                log.warning("%s: %s at byte %d (a write torn by a crash): truncated there", path, bad, pos)
                with open(path, "r+b") as f:
                    f.truncate(pos)
                return
            yield data[pos + _HEAD.size:end]
            pos = end


class WriteAheadLog:
    """Appends to the newest segment; `sync` before acknowledging, `rotate` at a snapshot."""

    def __init__(self, directory: str | Path, fsync: bool = True):
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        existing = segments(self.dir)
        self.segment = existing[-1][0] + 1 if existing else 0     # never append after a possibly torn tail
        self._file = open(_path(self.dir, self.segment), "ab")
        self._dirty = False
        self.bytes_written = 0

    def append(self, payload: bytes) -> None:
        self._file.write(_HEAD.pack(_MAGIC, len(payload), zlib.crc32(payload)))
        self._file.write(payload)
        self._dirty = True
        self.bytes_written += _HEAD.size + len(payload)

    def sync(self) -> None:
        """Everything appended reaches the OS (and the disk, with fsync) before this returns."""
        if self._dirty:
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
            self._dirty = False

    def rotate(self) -> int:
        """Start the next segment; returns its number: older segments hold everything before."""
        self.sync()
        self._file.close()
        self.segment += 1
        self._file = open(_path(self.dir, self.segment), "ab")
        if self.fsync:
            _fsync_dir(self.dir)
        return self.segment

    def drop_before(self, segment: int) -> None:
        """Delete the segments a durable snapshot covers."""
        for n, path in segments(self.dir):
            if n < segment:
                path.unlink(missing_ok=True)

    def clear(self) -> None:
        """Delete every older segment (a fresh start without the buffer they belong to)."""
        self.drop_before(self.segment)

    def close(self) -> None:
        self.sync()
        self._file.close()


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
