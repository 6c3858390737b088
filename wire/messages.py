"""Every message on the wire, defined once: msgpack maps with columnar raw arrays.

A message is a msgpack map {"v": SCHEMA_VERSION, "t": <type>, "run": <run id>, <fields>...}
("run" absent when the run is unnamed).  An array is
the triple [dtype string, shape list, raw little-endian bytes], one per field (columnar),
so a batch of N transitions costs six arrays, not N dicts.  `decode` trusts nothing: size,
msgpack structure, version, type, every field's presence, type, dtype, shape and value
range are checked, and any failure raises `WireError` whose `reason` names the category
(services count rejections by it) and whose message names the bad value.

Run identity: every message carries the run id its process was bound to at entry
(`bind_run`, from `RunConfig.run_id`), and `decode` refuses another run's messages
(`wrong_run`), so two runs whose endpoints meet (a second `rpf-train` pointed at the first
one's ports, a stale container) can neither insert into nor act on each other.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, ClassVar

import msgpack
import numpy as np

from rpf.common.config import ALGOS
from rpf.policy.spaces import N_ACTIONS, OBS_DIM
from rpf.policy.threshold import SOURCES as THRESHOLD_SOURCES
from rpf.wire.batches import FIELD_DTYPES, PRIOR_DTYPE, BatchError, SampledBatch, Transitions
from rpf.wire.fields import (
    REASONS,
    WireError,
    get_field,
    get_float,
    get_int,
    get_plain_map,
    get_typed,
    pack_array,
    read_array,
    to_python,
)

__all__ = ["REASONS", "WireError", "SCHEMA_VERSION", "DEFAULT_MAX_BYTES", "encode", "decode", "Message",
           "MESSAGE_TYPES", "TransitionsMsg", "SampledBatchMsg", "WeightsMsg", "EpisodeStatsMsg",
           "StatusMsg", "InsertAckMsg", "SampleCreditMsg", "SampledSlotMsg", "ControlMsg", "bind_run", "bound_run"]

SCHEMA_VERSION = 3        # 2: WeightsMsg carries the run's c_v_safe, EpisodeStatsMsg the one it counted against;
#                           3: SampledSlotMsg announces a run of slots (count).
# Learner shards (issue 27) add SampleCreditMsg.shard/shards and WeightsMsg.member0/k_total, on the
# wire only when sharded: an unsharded run's messages are those of version 3 as before, so a run
# (and its write-ahead log) of before reads on, and a sharded message's fields are optional.
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
_run_id = ""          # this process's run (bind_run); "" for a process outside any named run


def bind_run(run_id: str) -> None:
    """Process-wide, at a role's entry: stamp and expect `run_id` on every message."""
    global _run_id
    if not isinstance(run_id, str):
        raise TypeError(f"run id must be a string, got {type(run_id).__name__}")
    _run_id = run_id


def bound_run() -> str:
    return _run_id


# ---------------------------------------------------------------- batches
def _pack_columns(obj: Any, names: tuple[str, ...]) -> dict:
    out = {n: pack_array(getattr(obj, n)) for n in names}
    if obj.prior is not None:                    # optional (RPF): absent, not an empty array, otherwise
        out["prior"] = pack_array(obj.prior)
    return out


def _columns(value: Any, name: str, lead: tuple[int | None, ...], extra: tuple[str, ...] = ()
             ) -> dict[str, np.ndarray]:
    if not isinstance(value, dict):
        raise WireError("malformed", f"field {name!r}: expected a map of arrays")
    names = tuple(FIELD_DTYPES) + extra
    unknown = set(value) - set(names) - {"prior"}
    if unknown:
        raise WireError("unknown_field", f"field {name!r}: unknown columns {sorted(unknown)}")
    first = read_array(get_field(value, "action"), "action", FIELD_DTYPES["action"], lead, finite=False)
    lead = tuple(first.shape)
    out = {"action": first}
    for n in names:
        if n != "action":
            tail = (OBS_DIM,) if n in ("obs", "next_obs") else ()
            out[n] = read_array(get_field(value, n), n, FIELD_DTYPES.get(n, np.dtype(np.int64)), lead + tail,
                            finite=False)
    if "prior" in value:
        # [N, K, 2, 10] in Transitions, [K, B, 2, 10] in a batch: K is checked by the receiver
        prior_lead = lead + (None,) if len(lead) == 1 else lead
        out["prior"] = read_array(value["prior"], "prior", PRIOR_DTYPE, prior_lead + (2, N_ACTIONS), finite=False)
    return out


def _validated(batch: Any) -> Any:
    """Values via the container's own validate(); only on failure, find the reason."""
    try:
        return batch.validate()
    except BatchError as e:
        if any(a is not None and a.dtype.kind == "f" and not np.isfinite(a).all() for a in vars(batch).values()):
            reason = "non_finite"
        elif batch.action.size and (batch.action.min() < 0 or batch.action.max() >= N_ACTIONS):
            reason = "action_range"
        else:
            reason = "value_range"
        raise WireError(reason, str(e)) from None


# ---------------------------------------------------------------- messages
class Message:
    """Base of every wire message: TYPE names it on the wire; fields are the dataclass's."""
    TYPE: ClassVar[str] = ""

    def _pack(self) -> dict:
        return {f.name: to_python(getattr(self, f.name)) for f in fields(self)}  # type: ignore[arg-type]

    @classmethod
    def _unpack(cls, d: dict) -> Message:
        raise TypeError(f"{cls.__name__} is not a concrete wire message")  # every subclass defines it


@dataclass
class TransitionsMsg(Message):
    """An actor's batch.  Each ReplayWriter numbers its messages seq = 1, 2, ...; base_seq is
    its oldest message not yet acknowledged as stored (all below it are stored), so the
    service can drop resent duplicates and detect gaps even after either side restarts."""
    TYPE: ClassVar[str] = "transitions"
    actor_id: int
    seq: int
    transitions: Transitions
    writer_id: int = 0
    base_seq: int = 1

    def _pack(self) -> dict:
        return {"actor_id": self.actor_id, "seq": self.seq, "writer_id": self.writer_id,
                "base_seq": self.base_seq,
                "transitions": _pack_columns(self.transitions, tuple(FIELD_DTYPES))}

    @classmethod
    def _unpack(cls, d: dict) -> TransitionsMsg:
        seq = get_int(d, "seq", 1)
        cols = _columns(get_field(d, "transitions"), "transitions", (None,))
        return cls(get_int(d, "actor_id"), seq, _validated(Transitions(**cols)),
                   get_int(d, "writer_id"), get_int(d, "base_seq", 1, seq))


@dataclass
class SampledBatchMsg(Message):
    """One [K, B] batch for a learner, with the service's counters when it was drawn and the
    service instance's id (a restarted service has another: its counters may restart)."""
    TYPE: ClassVar[str] = "sampled_batch"
    batch: SampledBatch
    batch_seq: int
    inserts: int
    samples: int
    size: int
    service_id: int = 0

    def _pack(self) -> dict:
        d = {n: getattr(self, n) for n in ("batch_seq", "inserts", "samples", "size", "service_id")}
        d["batch"] = _pack_columns(self.batch, tuple(FIELD_DTYPES) + ("index",))
        return d

    @classmethod
    def _unpack(cls, d: dict) -> SampledBatchMsg:
        cols = _columns(get_field(d, "batch"), "batch", (None, None), ("index",))
        return cls(_validated(SampledBatch(**cols)), get_int(d, "batch_seq"), get_int(d, "inserts"),
                   get_int(d, "samples"), get_int(d, "size"), get_int(d, "service_id") if "service_id" in d else 0)


@dataclass
class WeightsMsg(Message):
    """Learner -> actors: every parameter tensor of the K members (and priors), float32.
    `transitions` is the run's transition count when sent (drives the DQN epsilon schedule).
    `origin` is the learner process's epoch (its start time in ns): versions compare only within
    one origin, since a learner resumed from a checkpoint counts again from that checkpoint's
    version; a newer origin supersedes an older one (a second learner, or an old one still
    running, is then ignored by actors instead of their flipping between the two).
    `c_v_safe`, `c_v_safe_source`: the run's threshold (policy/threshold.py) that actors count their
    episodes' c_v against; 0 and "" where the sender has none (receivers then resolve their own).
    `member0`, `k_total`: a learner shard's (wire/shards.py) message holds members
    member0 .. member0 + k - 1 of the ensemble's k_total (0: k, an unsharded learner's)."""
    TYPE: ClassVar[str] = "weights"
    version: int
    algo: str
    k: int
    weights: dict[str, np.ndarray]
    transitions: int = 0
    origin: int = 0
    c_v_safe: float = 0.0
    c_v_safe_source: str = ""
    member0: int = 0
    k_total: int = 0

    @property
    def ensemble_k(self) -> int:
        return self.k_total or self.k

    def _pack(self) -> dict:
        return {"version": self.version, "algo": self.algo, "k": self.k, "transitions": self.transitions,
                "origin": self.origin, "c_v_safe": float(self.c_v_safe), "c_v_safe_source": self.c_v_safe_source,
                **({"member0": self.member0, "k_total": self.k_total} if self.k_total else {}),
                "weights": {n: pack_array(np.asarray(a, dtype=np.float32)) for n, a in self.weights.items()}}

    @classmethod
    def _unpack(cls, d: dict) -> WeightsMsg:
        algo = get_typed(d, "algo", str)
        if algo not in ALGOS:
            raise WireError("value_range", f"field 'algo': {algo!r} is not one of {ALGOS}")
        w = get_field(d, "weights")
        if not isinstance(w, dict) or not all(isinstance(n, str) for n in w):
            raise WireError("malformed", "field 'weights': expected a map name -> array")
        arrays = {n: read_array(a, f"weights.{n}", np.dtype(np.float32)) for n, a in w.items()}
        c_v_safe, source = get_float(d, "c_v_safe"), get_typed(d, "c_v_safe_source", str)
        if c_v_safe < 0 or (c_v_safe > 0) != (source in THRESHOLD_SOURCES) or (c_v_safe == 0 and source):
            raise WireError("value_range", f"fields 'c_v_safe', 'c_v_safe_source': {c_v_safe} from {source!r} is "
                                           f"neither a threshold from one of {THRESHOLD_SOURCES} nor none (0, '')")
        k = get_int(d, "k", 1, 1024)
        member0 = get_int(d, "member0", 0, 1023) if "member0" in d else 0
        k_total = get_int(d, "k_total", 1, 1024) if "k_total" in d else 0
        if k_total and member0 + k > k_total or not k_total and member0:
            raise WireError("value_range", f"fields 'member0', 'k', 'k_total': members {member0}..{member0 + k - 1} "
                                           f"are not a part of an ensemble of {k_total or k}")
        return cls(get_int(d, "version"), algo, k, arrays, get_int(d, "transitions"),
                   get_int(d, "origin"), c_v_safe, source, member0, k_total)


@dataclass
class EpisodeStatsMsg(Message):
    """Actor -> learner (key learner/episodes; episodes.csv): one finished training episode."""
    TYPE: ClassVar[str] = "episode_stats"
    actor_id: int
    episode: int
    seed: int
    member: int
    ret: float
    length: int
    collision: bool
    off_road: bool
    near_collisions: int
    lane_changes: int
    # c_v of the chosen actions over the episode's steps: median of the finite values (None
    # where undefined: K=1, or none finite), share of steps at or above c_v_safe (None for
    # K=1; a non-finite c_v counts as above), and how many were not finite (ensemble mean 0).
    # Why not the mean: c_v = std/|mean| explodes where a Q mean is near 0, and a mean of
    # such values says nothing about the ensemble's typical certainty.
    cv_median: float | None
    cv_above_safe: float | None
    cv_nonfinite: int
    weight_version: int
    env_steps: int
    c_v_safe: float | None = None     # the threshold cv_above_safe counts against (None for K=1)
    cv_p99: float | None = None       # 99th percentile of the finite c_v of the chosen actions (None for K=1)

    @classmethod
    def _unpack(cls, d: dict) -> EpisodeStatsMsg:
        median, above = get_float(d, "cv_median", optional=True), get_float(d, "cv_above_safe", optional=True)
        c_v_safe, p99 = get_float(d, "c_v_safe", optional=True), get_float(d, "cv_p99", optional=True)
        if c_v_safe is not None and not c_v_safe > 0:
            raise WireError("value_range", f"field 'c_v_safe': {c_v_safe} is not a positive threshold")
        if p99 is not None and p99 < 0:
            raise WireError("value_range", f"field 'cv_p99': {p99} < 0")
        if median is not None and median < 0:
            raise WireError("value_range", f"field 'cv_median': {median} < 0")
        if above is not None and not 0.0 <= above <= 1.0:
            raise WireError("value_range", f"field 'cv_above_safe': {above} outside [0, 1]")
        return cls(get_int(d, "actor_id"), get_int(d, "episode"), get_int(d, "seed"), get_int(d, "member", 0, 1023),
                   get_float(d, "ret"), get_int(d, "length"), get_typed(d, "collision", bool),
                   get_typed(d, "off_road", bool), get_int(d, "near_collisions"), get_int(d, "lane_changes"),
                   median, above, get_int(d, "cv_nonfinite"), get_int(d, "weight_version", -1), get_int(d, "env_steps"),
                   c_v_safe, p99)


@dataclass
class StatusMsg(Message):
    """Any process's counters and gauges (a plain, JSON-like dict)."""
    TYPE: ClassVar[str] = "status"
    role: str
    counters: dict[str, Any]

    @classmethod
    def _unpack(cls, d: dict) -> StatusMsg:
        return cls(get_typed(d, "role", str), get_plain_map(d, "counters"))


@dataclass
class InsertAckMsg(Message):
    """Service -> one writer: all seq <= received_seq are queued, all <= stored_seq stored.
    service_id changes when the service restarts; nack asks for a resend after received_seq."""
    TYPE: ClassVar[str] = "insert_ack"
    writer_id: int
    service_id: int
    received_seq: int
    stored_seq: int
    nack: bool = False

    @classmethod
    def _unpack(cls, d: dict) -> InsertAckMsg:
        return cls(get_int(d, "writer_id"), get_int(d, "service_id"), get_int(d, "received_seq"),
                   get_int(d, "stored_seq"), get_typed(d, "nack", bool))


@dataclass
class SampleCreditMsg(Message):
    """Learner -> service: 'I have consumed `received` batches; keep up to `window` in flight'.
    A co-located learner also offers shared-memory slots (replay/batch_slots.py).  `updates`:
    the learner's update count (-1: unknown), with which the service reconciles its rate
    limiter's sample count when a learner connects (a restarted learner resumed from a
    checkpoint lost the updates since; a restarted service lost its batches in flight).
    `epoch`: the learner process's (WeightsMsg.origin); the service serves the newest epoch of
    each shard only.  `shard` of `shards`: which members the learner owns (wire/shards.py);
    the service serves it batches of those members only."""
    TYPE: ClassVar[str] = "sample_credit"
    learner_id: str
    received: int
    window: int
    host: str = ""
    shm_name: str = ""
    shm_token: str = ""
    n_slots: int = 0
    updates: int = -1
    epoch: int = 0
    shard: int = 0
    shards: int = 1

    def _pack(self) -> dict:
        d = super()._pack()
        if self.shards == 1:                  # unsharded: the message of before
            del d["shard"], d["shards"]
        return d

    @classmethod
    def _unpack(cls, d: dict) -> SampleCreditMsg:
        lid = get_typed(d, "learner_id", str)
        if not 0 < len(lid) <= 64 or not lid.replace("_", "").replace("-", "").isalnum():
            raise WireError("value_range", f"field 'learner_id': {lid!r} must be 1-64 of [A-Za-z0-9_-]")
        strs = [get_typed(d, n, str) for n in ("host", "shm_name", "shm_token")]
        if any(len(x) > 256 for x in strs):
            raise WireError("value_range", "credit host/shm fields longer than 256 characters")
        updates = get_int(d, "updates", -1) if "updates" in d else -1
        shards = get_int(d, "shards", 1, 1024) if "shards" in d else 1
        shard = get_int(d, "shard", 0, shards - 1) if "shard" in d else 0
        return cls(lid, get_int(d, "received"), get_int(d, "window", 1, 1024), *strs, get_int(d, "n_slots", 0, 1025),
                   updates, get_int(d, "epoch") if "epoch" in d else 0, shard, shards)


@dataclass
class SampledSlotMsg(Message):
    """Service -> co-located learner: batches batch_seq .. batch_seq + count - 1 are ready in
    shared-memory slots slot, slot + 1, ... (modulo the learner's slot count).  Why a run: at
    one batch per inserted transition, one Zenoh put per batch was a quarter of the service's
    CPU (issue 27); the sampler fills what the credit allows, then announces it once."""
    TYPE: ClassVar[str] = "sampled_slot"
    batch_seq: int
    slot: int
    count: int = 1

    @classmethod
    def _unpack(cls, d: dict) -> SampledSlotMsg:
        return cls(get_int(d, "batch_seq"), get_int(d, "slot", 0, 1024), get_int(d, "count", 1, 1024))

    def each(self, n_slots: int) -> list[SampledSlotMsg]:
        """The run as single-slot announcements."""
        return [SampledSlotMsg(self.batch_seq + i, (self.slot + i) % n_slots) for i in range(self.count)]


@dataclass
class ControlMsg(Message):
    """A command between processes (e.g. 'stop', 'evaluate'); args are plain values."""
    TYPE: ClassVar[str] = "control"
    command: str
    sender: str
    args: dict[str, Any]

    @classmethod
    def _unpack(cls, d: dict) -> ControlMsg:
        return cls(get_typed(d, "command", str), get_typed(d, "sender", str), get_plain_map(d, "args"))


MESSAGE_TYPES: dict[str, type[Message]] = {c.TYPE: c for c in (
    TransitionsMsg, SampledBatchMsg, WeightsMsg, EpisodeStatsMsg, StatusMsg, InsertAckMsg,
    SampleCreditMsg, SampledSlotMsg, ControlMsg)}


def encode(msg: Message) -> bytes:
    """Message -> msgpack bytes (arrays copied once, as raw little-endian buffers)."""
    if MESSAGE_TYPES.get(getattr(type(msg), "TYPE", "")) is not type(msg):
        raise TypeError(f"not a wire message: {type(msg).__name__}")
    head = {"v": SCHEMA_VERSION, "t": msg.TYPE, **({"run": _run_id} if _run_id else {})}   # absent: unnamed
    return msgpack.packb({**head, **msg._pack()}, use_bin_type=True)


def decode(raw: bytes, expect: type[Message] | tuple[type[Message], ...] | None = None,
           max_bytes: int = DEFAULT_MAX_BYTES, check_run: bool = True) -> Message:
    """msgpack bytes -> a validated Message, or WireError naming what is wrong.

    Arrays in the result are read-only views of `raw`'s decoded buffers (copy to write).
    `check_run=False` only for bytes this run wrote itself (the replay's write-ahead log).
    """
    if len(raw) > max_bytes:
        raise WireError("oversize", f"{len(raw)} bytes > limit {max_bytes}")
    try:
        d = msgpack.unpackb(raw, raw=False, strict_map_key=True, use_list=True)
    except (ValueError, TypeError, msgpack.UnpackException) as e:
        raise WireError("malformed", f"not valid msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(d, dict):
        raise WireError("malformed", f"top level is {type(d).__name__}, expected a map")
    version = get_field(d, "v")
    if version != SCHEMA_VERSION or type(version) is not int:
        raise WireError("version", f"schema version {version!r}, expected {SCHEMA_VERSION}")
    kind = get_field(d, "t")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise WireError("unknown_type", f"message type {kind!r}")
    if expect is not None and not issubclass(cls, expect):
        raise WireError("unexpected_type", f"got {kind!r}, expected {expect}")
    run = d.get("run", "")
    if check_run and run != _run_id:
        raise WireError("wrong_run", f"{kind} from run {run!r}, this process serves run {_run_id!r}")
    known = {f.name for f in fields(cls)} | {"v", "t", "run"}  # type: ignore[arg-type]
    unknown = set(d) - known
    if unknown:
        raise WireError("unknown_field", f"{kind}: unknown fields {sorted(unknown)}")
    return cls._unpack(d)
