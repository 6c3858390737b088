"""What bench/bench_shm.py relies on about Zenoh's shared memory (eclipse-zenoh 1.10).

Two sessions over loopback TCP: an explicit ShmProvider put arrives byte-exact as a ZShm;
with Zenoh's defaults (what wire/transport.py opens) a large plain put also arrives as a
ZShm once the lazy SHM set-up is done (transport_optimization); with SHM off on the sending
side it never does.  If a Zenoh upgrade changes this, the bench's reading changes too.
"""
from __future__ import annotations

import importlib.util
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rpf.wire.transport import free_tcp_port, tcp_endpoint

_spec = importlib.util.spec_from_file_location(
    "bench_shm", Path(__file__).resolve().parents[1] / "bench" / "bench_shm.py")
bench_shm = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench_shm)

N = 6
SIZE = 337_166                       # one encoded [10, 32] SampledBatchMsg (odd on purpose)


def deliver(shm: bool, shm_publish: bool, warm_up: bool = False) -> tuple[list[bytes], list[bytes], int]:
    """N large payloads and one small one from a sender to a receiver session.  `warm_up`:
    first large puts until one arrives by SHM (Zenoh sets SHM up lazily, and on a loaded
    machine that took more than one put), not counted."""
    ep = tcp_endpoint(free_tcp_port())
    rng = np.random.default_rng(1)
    sent = [rng.bytes(SIZE) for _ in range(N)] + [b"small"]
    got: list[bytes] = []
    done = threading.Event()

    def on(raw: bytes) -> None:
        got.append(raw)
        if len(got) == len(sent):
            done.set()
    with bench_shm.bench_transport([ep], [], shm=shm, shm_publish=shm_publish) as tx, \
            bench_shm.bench_transport([], [ep]) as rx:
        assert rx.wait_for_peers(1, 10)
        sub = rx.subscribe("t/shm", on)
        pub = tx.publisher("t/shm")
        time.sleep(0.3)                              # subscription known to the sender
        if warm_up:
            deadline = time.monotonic() + 10
            while rx.shm_payloads == 0 and time.monotonic() < deadline:
                pub.put(rng.bytes(SIZE))
                time.sleep(0.05)
            time.sleep(0.2)                          # the warm-up's last ones have arrived
            got.clear()
            done.clear()
            rx.shm_payloads = 0
        for payload in sent:
            pub.put(payload)
            time.sleep(0.05)
        assert done.wait(10), f"{len(got)} of {len(sent)} payloads arrived"
        sub.close()
        pub.close()
        return sent, got, rx.shm_payloads


@pytest.mark.timeout(60)
def test_explicit_shm_provider_put_arrives_exact_as_zshm():
    sent, got, n_shm = deliver(shm=True, shm_publish=True)
    assert got == sent
    assert n_shm == N                                # every large one, not the small one


@pytest.mark.timeout(60)
def test_zenoh_defaults_already_hand_large_puts_over_by_shm():
    sent, got, n_shm = deliver(shm=True, shm_publish=False, warm_up=True)
    assert got == sent
    assert n_shm == N                                # once set up, every large one


@pytest.mark.timeout(60)
def test_shm_off_on_the_sender_means_plain_tcp():
    sent, got, n_shm = deliver(shm=False, shm_publish=False)
    assert got == sent
    assert n_shm == 0
