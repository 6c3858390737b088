"""The project's only door to Zenoh: sessions, publishers, subscribers, queryables, get.

Everything else speaks bytes through this wrapper, so the stack's rules live in one place
(measured on this stack): peer mode with explicit listen/connect endpoints and multicast scouting
off; data publishers use congestion control BLOCK (DROP silently lost 34-57% of messages under load);
subscriber/queryable objects are kept referenced (Zenoh undeclares them when dropped);
callbacks run on Zenoh threads holding the GIL, so they are wrapped to log and survive
exceptions and should stay short.  Never fork a process after opening a Transport.
"""
from __future__ import annotations

import collections
import json
import logging
import os
import re
import socket
import threading
import time
import weakref
from collections.abc import Callable, Iterable

import zenoh

from rpf.common.config import TransportConfig

log = logging.getLogger(__name__)

ROLES = ("replay", "learner", "actor", "client")


PORT_RANGE_ENV = "RPF_PORT_RANGE"
_next_port: dict[tuple[int, int], int] = {}


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for tests: bind-then-release).

    With RPF_PORT_RANGE=LO-HI set (tests/conftest.py gives each pytest-xdist worker its own range,
    below the kernel's ephemeral ports), the next free port of that range, from a random start per
    process: the kernel hands a port just released by one process to the next that asks, so two
    workers choosing at once could otherwise get the same one."""
    spec = os.environ.get(PORT_RANGE_ENV)
    if not spec:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            return int(s.getsockname()[1])
    lo, hi = _port_range(spec)
    key = (lo, hi)
    port = _next_port.get(key, lo + int.from_bytes(os.urandom(2), "little") % (hi - lo))
    for _ in range(hi - lo):
        candidate, port = port, lo + (port + 1 - lo) % (hi - lo)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, candidate))
            except OSError:
                continue
        _next_port[key] = port
        return candidate
    raise OSError(f"{PORT_RANGE_ENV}={spec}: no free port in the range")


def _port_range(spec: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)-(\d+)", spec.strip())
    if not m or not 1024 <= int(m.group(1)) < int(m.group(2)) <= 65536:
        raise ValueError(f"{PORT_RANGE_ENV} must be LO-HI with 1024 <= LO < HI <= 65536, got {spec!r}")
    return int(m.group(1)), int(m.group(2))


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    return f"tcp/{host}:{int(port)}"


_PORT = re.compile(r"^(.*):(\d+)$")


def shard_endpoints(endpoints: Iterable[str], shard: int) -> list[str]:
    """Learner shard i's listen endpoints: transport.learner_listen with each port + i (port 0, an
    ephemeral one, stays 0).  Why explicit: peers do not forward for each other, so every actor
    must reach every shard; across hosts a shard's host is in transport.connect instead."""
    out = []
    for ep in endpoints:
        m = _PORT.match(ep)
        out.append(ep if shard == 0 or m is None or m.group(2) == "0" else f"{m.group(1)}:{int(m.group(2)) + shard}")
    return out


def role_endpoints(cfg: TransportConfig, role: str, shard: int = 0, shards: int = 1) -> tuple[list[str], list[str]]:
    """(listen, connect) for a role: services listen on theirs, everyone connects to them.
    `shard` of `shards`: learner shards (wire/shards.py), each listening on its own endpoints."""
    if role == "replay":
        return list(cfg.replay_listen), list(cfg.connect)
    if role == "learner":
        return shard_endpoints(cfg.learner_listen, shard), list(cfg.replay_listen) + list(cfg.connect)
    if role in ("actor", "client"):
        learners = [ep for i in range(shards) for ep in shard_endpoints(cfg.learner_listen, i)]
        return [], list(cfg.replay_listen) + learners + list(cfg.connect)
    raise ValueError(f"role {role!r}: expected one of {ROLES}")


def security_settings(cfg: TransportConfig | None, listen: list[str], connect: list[str]) -> dict[str, object]:
    """Zenoh config entries for TLS and user/password authentication from cfg's tls_* and
    auth_* keys; ValueError naming the key when one is missing or its file unreadable."""
    if cfg is None:
        return {}
    out: dict[str, object] = {}

    def readable(key: str) -> str:
        path = getattr(cfg, key)
        if not path:
            raise ValueError(f"transport.{key} is needed here (tls/ endpoints or auth)")
        if not os.access(path, os.R_OK):
            raise ValueError(f"transport.{key}={path!r}: no readable file")
        return path

    if any(e.startswith("tls/") for e in listen + connect) or cfg.tls_root_ca:
        out["transport/link/tls/root_ca_certificate"] = readable("tls_root_ca")
    if any(e.startswith("tls/") for e in listen):
        out["transport/link/tls/listen_certificate"] = readable("tls_certificate")
        out["transport/link/tls/listen_private_key"] = readable("tls_private_key")
    if cfg.auth_user or cfg.auth_password_file or cfg.auth_dictionary_file:
        if not cfg.auth_user:
            raise ValueError("transport.auth_user is needed with transport.auth_password_file / auth_dictionary_file")
        with open(readable("auth_password_file")) as f:
            password = f.readline().strip()
        if not password:
            raise ValueError(f"transport.auth_password_file={cfg.auth_password_file!r}: empty first line")
        out["transport/auth/usrpwd/user"] = cfg.auth_user
        out["transport/auth/usrpwd/password"] = password
        out["transport/auth/usrpwd/dictionary_file"] = readable("auth_dictionary_file")
    return out


def _guarded(fn: Callable, what: str) -> Callable:
    """Zenoh prints and swallows callback exceptions; we log them with context instead."""
    def call(arg):  # noqa: ANN001 - zenoh passes Sample or Query
        try:
            fn(arg)
        except Exception:  # a callback must never take the Zenoh thread down
            log.exception("callback for %s failed", what)
    return call


class PublishError(RuntimeError):
    """A put on an undeclared publisher or a closed session (Zenoh's ZError, named here so
    that callers need not import zenoh)."""


class Publisher:
    """A declared publisher (BLOCK by default): `put(payload_bytes)`."""

    def __init__(self, pub: zenoh.Publisher, key: str):
        self._pub, self.key = pub, key

    def put(self, payload: bytes) -> None:
        try:
            self._pub.put(payload)
        except zenoh.ZError as e:
            raise PublishError(f"publishing on {self.key}: {e}") from e

    def close(self) -> None:
        self._pub.undeclare()


class Subscription:
    """Keeps a Zenoh subscriber or queryable alive until `close()` (or its Transport closes)."""

    def __init__(self, handle: zenoh.Subscriber | zenoh.Queryable, key: str):
        self._handle, self.key = handle, key

    def close(self) -> None:
        self._handle.undeclare()


class Inbox(Subscription):
    """A subscription that queues payloads for `recv(timeout)`.

    latest_only=True keeps just the newest (e.g. weights); otherwise a FIFO of `capacity`
    whose full state blocks the Zenoh thread (back-pressure, like Zenoh's FifoChannel).
    """

    def __init__(self, transport: Transport, key: str, capacity: int, latest_only: bool):
        self._q: collections.deque[bytes] = collections.deque(maxlen=1 if latest_only else None)
        self._cap = 1 if latest_only else capacity
        self._cv = threading.Condition()
        self._closed = False
        self.dropped = 0
        super().__init__(transport._session.declare_subscriber(key, _guarded(self._on, key)), key)

    def _on(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self._cv:
            if self._q.maxlen == 1 and self._q:
                self.dropped += 1
            while self._q.maxlen is None and len(self._q) >= self._cap and not self._closed:
                self._cv.wait(0.1)
            self._q.append(data)
            self._cv.notify_all()

    def recv(self, timeout: float | None = None) -> bytes | None:
        """The oldest queued payload, waiting up to `timeout` s (None: forever); None if none."""
        with self._cv:
            if not self._cv.wait_for(lambda: self._q or self._closed, timeout):
                return None
            if not self._q:
                return None
            item = self._q.popleft()
            self._cv.notify_all()
            return item

    def __len__(self) -> int:
        return len(self._q)

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        super().close()


class Transport:
    """One Zenoh session opened from explicit endpoints; `close()` (or `with`) ends it."""

    def __init__(self, listen: Iterable[str] = (), connect: Iterable[str] = (),
                 multicast_scouting: bool = False, block_close_s: float = 5.0,
                 security: TransportConfig | None = None):
        """`security`: a TransportConfig whose tls_* / auth_* keys are used (checked first)."""
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
        conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close",
                          str(int(block_close_s * 1e6)))
        for key, value in security_settings(security, list(listen), list(connect)).items():
            conf.insert_json5(key, json.dumps(value))
        self.listen, self.connect = list(listen), list(connect)
        self._session = zenoh.open(conf)
        # close at interpreter exit too: Zenoh threads must not call into a finalising interpreter
        self._finalizer = weakref.finalize(self, self._session.close)

    @classmethod
    def for_role(cls, cfg: TransportConfig, role: str, shard: int = 0, shards: int = 1) -> Transport:
        listen, connect = role_endpoints(cfg, role, shard, shards)
        return cls(listen, connect, cfg.multicast_scouting, cfg.block_close_s, security=cfg)

    def publisher(self, key: str, block: bool = True) -> Publisher:
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        return Publisher(self._session.declare_publisher(key, congestion_control=cc), key)

    def put(self, key: str, payload: bytes) -> None:
        """One-off put with BLOCK (declare a publisher for repeated puts)."""
        self._session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def subscribe(self, key: str, callback: Callable[[bytes], None]) -> Subscription:
        """callback(payload_bytes) on a Zenoh thread (holds the GIL: keep it short)."""
        def on_sample(sample: zenoh.Sample) -> None:
            callback(sample.payload.to_bytes())
        return Subscription(self._session.declare_subscriber(key, _guarded(on_sample, key)), key)

    def inbox(self, key: str, capacity: int = 64, latest_only: bool = False) -> Inbox:
        if capacity < 1:
            raise ValueError(f"inbox capacity must be >= 1, got {capacity}")
        return Inbox(self, key, capacity, latest_only)

    def queryable(self, key: str, handler: Callable[[bytes | None], bytes]) -> Subscription:
        """handler(request payload or None) -> reply bytes; an exception becomes a reply error."""
        def on_query(query: zenoh.Query) -> None:
            try:
                req = query.payload.to_bytes() if query.payload is not None else None
                try:
                    reply = handler(req)
                except Exception as e:  # report to the caller instead of leaving it to time out
                    log.exception("queryable %s failed", key)
                    query.reply_err(f"{type(e).__name__}: {e}".encode())
                    return
                query.reply(query.key_expr, reply)
            finally:
                query.drop()        # final reply now, even if a logged traceback keeps `query`
        return Subscription(self._session.declare_queryable(key, _guarded(on_query, key)), key)

    def get(self, key: str, payload: bytes | None = None, timeout: float = 5.0) -> list[bytes]:
        """Query `key`; the payloads of all OK replies within `timeout` s (errors are logged)."""
        out = []
        for reply in self._session.get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                out.append(reply.ok.payload.to_bytes())
            else:
                log.warning("query %s: error reply %r", key, reply.err.payload.to_bytes()[:200])
        return out

    def peers(self) -> list[str]:
        return [str(z) for z in self._session.info.peers_zid()]

    def wait_for_peers(self, n: int = 1, timeout: float = 10.0) -> bool:
        """True once at least n peers are connected (poll; for start-up ordering)."""
        deadline = time.monotonic() + timeout
        while len(self.peers()) < n:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def close(self) -> None:
        self._finalizer()          # closes the session once; later calls do nothing

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
