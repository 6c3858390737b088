"""Shared-memory delivery: the bespoke ring (replay/batch_slots.py) against Zenoh's own SHM.

Each measurement is a fresh pair of spawned processes on this host: a ReplayService (the
production class, buffer filled through its insert path, sampler thread and credit
protocol unchanged) and a learner pulling [K, 32] batches through the production
BatchIterator as fast as it can.  Only the delivery differs:

  zenoh-tcp  msgpack SampledBatchMsg over loopback TCP, Zenoh SHM off on the service's session
  zenoh      the production Transport config (Zenoh 1.10 defaults).  Those default to
             transport/shared_memory {enabled: true, mode: lazy, transport_optimization: {enabled:
             true, pool_size: 16 MiB, message_size_threshold: 3072}}: Zenoh itself copies each large
             plain-bytes put into its own SHM pool, so co-located peers already get an SHM hand-off
             (column "zshm"); the learner copies it out (to_bytes) as in zenoh-shm
  slots      the bespoke ring: gathered straight into the learner's segment, a SampledSlotMsg sent
  zenoh-shm  explicit zenoh.shm.ShmProvider: the encoded message copied into a ZShmMut and put as
             ZBytes; the learner receives a ZShm and copies it out (to_bytes) before decoding

Rounds are interleaved (the variant order rotates each round) because this host is shared and
noisy; ratios are medians of per-round ratios.  CPU columns are per delivered batch.

Result (2 shared cores, two runs of 5 rounds): slots kept.  zenoh-shm 0.71x / 0.66x of slots,
zenoh (defaults) 0.70x / 0.64x, zenoh-tcp 0.51x / 0.49x; CPU per batch service + learner about
760 us for slots, 1,150 us for either Zenoh SHM, 1,540 us over TCP.  Both send one Zenoh message
per batch under the same credits, so notification and credit costs are alike; the gap is the
payload: zenoh-python 1.10 gives ZShmMut/ZShm no buffer protocol (slice assignment of bytes in,
bytes() out), so nothing can be gathered into or read in place, and a batch is msgpack-encoded,
copied into SHM, copied out, decoded + validated and copied writable, where the slots gather
straight into the segment and copy out once.  An explicit ShmProvider gains nothing over the
transport_optimization Zenoh already applies by default.
Usage: python bench/bench_shm.py [--rounds 5] [--seconds 3] [--prefetch 8] [--variants slots zenoh-shm]
"""
from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import time
import weakref
from collections.abc import Callable, Iterator

import numpy as np

from rpf.wire.transport import Publisher, Subscription, Transport, free_tcp_port

VARIANTS = ("zenoh-tcp", "zenoh", "slots", "zenoh-shm")
FILL = 500_000                       # transitions in the service's buffer (ReplayConfig.capacity)
# the explicit provider's pool: ~24 batches, 3x the default credit window.  The allocator walks the
# whole pool, so a 64 MiB one made every copy land in cache-cold memory (45 us instead of 13 us here)
SHM_POOL = 8 << 20


def bench_transport(listen: list[str], connect: list[str], shm: bool = True,
                    shm_publish: bool = False) -> Transport:
    """A Transport whose Zenoh session this bench configures; with the defaults it behaves
    like Transport(listen, connect), the production config.

    zenoh is imported here, not at module level, on purpose: this is a measurement of an
    alternative, not production code, and wire/transport.py has no knob for the SHM switch
    (`shm`: transport/shared_memory/enabled), no way to put a ZBytes(ZShmMut) (`shm_publish`),
    nor to tell whether a received payload was SHM (`shm_payloads` counts those)."""
    import zenoh
    import zenoh.shm as zshm

    align = zshm.AllocAlignment.ALIGN_8_BYTE

    class ShmPublisher(Publisher):
        """put(bytes): one copy into a fresh buffer of the provider, published as ZBytes (no
        buffer protocol on ZShmMut in zenoh-python 1.10: it takes bytes/bytearray slices only)."""

        def __init__(self, pub: zenoh.Publisher, key: str, provider: zshm.ShmProvider):
            super().__init__(pub, key)
            self._provider = provider

        def put(self, payload: bytes) -> None:
            if len(payload) < 3072:                  # small control messages: plain put
                self._pub.put(payload)
                return
            buf = self._provider.alloc(len(payload), zshm.BlockOn(zshm.GarbageCollect()))
            buf[0:len(payload)] = payload
            self._pub.put(zenoh.ZBytes(buf))

    class BenchTransport(Transport):
        def __init__(self) -> None:            # Transport.__init__ plus the SHM switch
            conf = zenoh.Config()
            conf.insert_json5("mode", '"peer"')
            conf.insert_json5("listen/endpoints", json.dumps(listen))
            conf.insert_json5("connect/endpoints", json.dumps(connect))
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("transport/link/tx/queue/congestion_control/block/wait_before_close", "5000000")
            conf.insert_json5("transport/shared_memory/enabled", json.dumps(shm))
            self.listen, self.connect = list(listen), list(connect)
            self._session = zenoh.open(conf)
            self._finalizer = weakref.finalize(self, self._session.close)
            self._provider = (zshm.ShmProvider.default_backend((SHM_POOL, align))
                              if shm_publish else None)
            self.shm_payloads = 0

        def publisher(self, key: str, block: bool = True) -> Publisher:
            cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            pub = self._session.declare_publisher(key, congestion_control=cc)
            return ShmPublisher(pub, key, self._provider) if self._provider else Publisher(pub, key)

        def subscribe(self, key: str, callback: Callable[[bytes], None]) -> Subscription:
            def on_sample(sample: zenoh.Sample) -> None:
                payload = sample.payload
                if payload.as_shm() is not None:
                    self.shm_payloads += 1
                callback(payload.to_bytes())          # what Transport.subscribe does
            return Subscription(self._session.declare_subscriber(key, on_sample), key)

    return BenchTransport()


def overrides(port: int, run_dir: str, prefetch: int, fill: int) -> list[str]:
    return [f"transport.replay_listen=tcp/127.0.0.1:{port}", f"transport.namespace=shm{port}",
            f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}", f"run_dir={run_dir}",
            f"replay.capacity={fill}", "replay.prefault=false", "replay.samples_per_insert=0",
            "replay.learning_starts=1000", "replay.snapshot_interval_s=0", f"replay.prefetch={prefetch}",
            "replay.wal=false"]                # delivery is measured here; the log's cost: bench_replay.py


def random_transitions(n: int, per_msg: int = 1000) -> Iterator:
    """n valid transitions in messages of per_msg, 8 distinct ones repeated (only where the
    batches are gathered from matters here, and making 500 MB of random numbers is slow)."""
    from rpf.wire.batches import Transitions
    rng = np.random.default_rng(0)
    m = per_msg
    distinct = [Transitions(obs=rng.uniform(-1, 1, (m, 128)).astype(np.float32), action=rng.integers(0, 10, m),
                            reward=rng.normal(size=m).astype(np.float32),
                            next_obs=rng.uniform(-1, 1, (m, 128)).astype(np.float32),
                            terminated=rng.random(m) < 0.01, weight_version=np.zeros(m, np.int64),
                            prior=rng.normal(size=(m, 10, 2, 10)).astype(np.float32))
                for _ in range(8)]
    return (distinct[i % 8] for i in range(n // m))


def service_main(variant: str, ov: list[str]) -> None:
    """The production ReplayService over a bench-configured session until stdin closes.

    Its own process tree like production's (subprocess, not a multiprocessing child: those
    share one resource tracker with the learner, which then mis-tracks the slots segment)."""
    from rpf.common.config import load_config
    from rpf.replay.service import ReplayService
    from rpf.wire.messages import TransitionsMsg, encode
    cfg = load_config(None, ov)
    service = ReplayService(cfg, restore=False)
    for seq, t in enumerate(random_transitions(cfg.replay.capacity), 1):        # the real insert path, no Zenoh
        service.handle_insert(encode(TransitionsMsg(0, seq, t, writer_id=1)))
        service.process_pending(1.0)
    t = bench_transport(list(cfg.transport.replay_listen), [], shm=variant != "zenoh-tcp",
                        shm_publish=variant == "zenoh-shm")
    try:
        service.start(t)
        print("ready", service.buffer.size, flush=True)
        sys.stdin.read()                               # until the bench closes our stdin
        service.stop(snapshot=False)
    finally:
        t.close()


def learner_main(variant: str, ov: list[str], seconds: float, out) -> None:
    """The production BatchIterator (Zenoh defaults on this side) for `seconds` after warm-up."""
    from rpf.common.config import load_config
    from rpf.replay.client import BatchIterator
    cfg = load_config(None, ov)
    listen = list(cfg.transport.learner_listen)
    with bench_transport(listen, list(cfg.transport.replay_listen)) as t:
        t.wait_for_peers(1, 20)
        it = BatchIterator(t, cfg, shared_memory=variant == "slots")
        for _ in range(50):                                  # warm-up (Zenoh's SHM is lazy)
            it.next(timeout=20)
        out.put("go")
        n0, w0, z0, c0, t0 = it.consumed, it.wait_s_total, t.shm_payloads, sum(os.times()[:2]), time.perf_counter()
        nbytes = 0
        while time.perf_counter() - t0 < seconds:
            b = it.next(timeout=10)                          # private, writable numpy arrays
            nbytes += sum(getattr(b, f).nbytes for f in ("obs", "action", "reward", "next_obs",
                                                          "terminated", "weight_version", "index"))
        wall = time.perf_counter() - t0
        out.put({"n": it.consumed - n0, "wall": wall, "cpu": sum(os.times()[:2]) - c0, "bytes": nbytes,
                 "wait": it.wait_s_total - w0, "zshm": t.shm_payloads - z0, "via": dict(it.via)})
        it.close()


def cpu_seconds(pid: int) -> float:
    """user + system CPU seconds of a process so far (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_pair(ctx, variant: str, seconds: float, prefetch: int, fill: int) -> dict:
    """One measurement: fresh service and learner processes, `seconds` of delivery."""
    with tempfile.TemporaryDirectory(prefix="bench_shm_") as run_dir:
        ov = overrides(free_tcp_port(), run_dir, prefetch, fill)
        out = ctx.Queue()
        svc = subprocess.Popen([sys.executable, __file__, "--serve", variant, json.dumps(ov)],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        lp = None
        try:
            if not svc.stdout.readline().startswith("ready"):
                raise RuntimeError(f"{variant}: the service did not start (exit code {svc.wait(30)})")
            lp = ctx.Process(target=learner_main, args=(variant, ov, seconds, out))
            lp.start()
            out.get(timeout=120)
            c0, t0 = cpu_seconds(svc.pid), time.perf_counter()
            res = out.get(timeout=seconds + 60)
            res["svc_cpu"] = (cpu_seconds(svc.pid) - c0) * res["wall"] / (time.perf_counter() - t0)
            lp.join(30)
        finally:
            svc.stdin.close()
            svc.wait(60)
            if lp is not None and lp.is_alive():
                lp.terminate()
    return res


def compare(rounds: int = 5, seconds: float = 3.0, prefetch: int = 8, fill: int = FILL,
            variants: tuple[str, ...] = VARIANTS) -> dict[str, list[dict]]:
    """Interleaved rounds of every variant; prints one table and returns the raw results."""
    ctx = mp.get_context("spawn")                 # never fork after opening a Zenoh session
    res: dict[str, list[dict]] = {v: [] for v in variants}
    for r in range(rounds):
        for v in variants[r % len(variants):] + variants[:r % len(variants)]:
            res[v].append(run_pair(ctx, v, seconds, prefetch, fill))
            x = res[v][-1]
            print(f"  round {r + 1} {v:<9} {x['n'] / x['wall']:8,.0f} batches/s", flush=True)
    base = "slots" if "slots" in variants else variants[0]
    print(f"\n[10,32] batch delivery, service process -> learner process, {rounds} interleaved rounds "
          f"x {seconds:g} s, prefetch {prefetch}, buffer {fill:,}, cpus {os.cpu_count()}")
    print(f"{'variant':<10} {'batches/s':>10} {'min..max':>13} {'vs ' + base:>9} {'MB/s':>6} "
          f"{'svc us/b':>9} {'lrn us/b':>9} {'lrn wait':>9} {'zshm':>6}  path")
    for v in variants:
        xs = res[v]
        rate = [x["n"] / x["wall"] for x in xs]
        ratio = statistics.median(a["n"] / a["wall"] / (b["n"] / b["wall"]) for a, b in zip(xs, res[base]))
        n = sum(x["n"] for x in xs)
        spread = f"{min(rate):,.0f}..{max(rate):,.0f}"
        print(f"{v:<10} {statistics.median(rate):>10,.0f} {spread:>13} "
              f"{ratio:>8.2f}x {statistics.median(x['bytes'] / x['wall'] / 1e6 for x in xs):>6,.0f} "
              f"{sum(x['svc_cpu'] for x in xs) / n * 1e6:>9,.0f} {sum(x['cpu'] for x in xs) / n * 1e6:>9,.0f} "
              f"{sum(x['wait'] for x in xs) / sum(x['wall'] for x in xs):>9.0%} "
              f"{sum(x['zshm'] for x in xs) / n:>6.0%}  {xs[-1]['via']}")
    print("svc/lrn us/b: CPU microseconds per delivered batch in the service / learner process; "
          "zshm: share of batch payloads the learner received as a Zenoh ZShm")
    return res


def breakdown(fill: int = FILL, reps: int = 300) -> None:
    """Where the per-batch CPU goes: each Python-side step of each path timed alone in this
    process (median us).  alloc/copy/read of zenoh.shm need no session; zenoh is imported
    here for the same reason as in bench_transport."""
    import zenoh
    import zenoh.shm as zshm

    from rpf.replay.batch_slots import BatchSlots
    from rpf.replay.buffer import ReplayBuffer
    from rpf.wire.batches import FIELD_DTYPES
    from rpf.wire.messages import SampledBatchMsg, SampledSlotMsg, decode, encode
    buf = ReplayBuffer(fill, 10)
    for t in random_transitions(fill):
        buf.add(t)
    idxs = itertools.cycle([buf.sample_indices(32) for _ in range(reps)])   # rows all over the buffer
    batch = buf.gather(next(idxs))
    raw = encode(SampledBatchMsg(batch, 1, 1, 1, 1))
    msg = decode(raw, SampledBatchMsg)
    provider = zshm.ShmProvider.default_backend((SHM_POOL, zshm.AllocAlignment.ALIGN_8_BYTE))

    def to_shm() -> zenoh.ZBytes:
        m = provider.alloc(len(raw), zshm.BlockOn(zshm.GarbageCollect()))
        m[0:len(raw)] = raw
        return zenoh.ZBytes(m)
    zb = to_shm()
    slots = BatchSlots.create(10, 32, 2)
    steps = (("sample indices", "all", lambda: buf.sample_indices(32)),
             ("gather into new arrays", "svc: zenoh*", lambda: buf.gather(next(idxs))),
             ("gather into a slot", "svc: slots", lambda: buf.gather(next(idxs), slots.views(0))),
             ("encode SampledBatchMsg", "svc: zenoh*", lambda: encode(SampledBatchMsg(batch, 1, 1, 1, 1))),
             ("alloc + copy into ZShmMut", "svc: zenoh-shm", to_shm),
             ("ZShm -> bytes (to_bytes)", "lrn: zenoh, zenoh-shm", zb.to_bytes),
             ("decode + validate", "lrn: zenoh*", lambda: decode(raw, SampledBatchMsg)),
             ("writable copies", "lrn: zenoh*",
              lambda: [np.array(getattr(msg.batch, f)) for f in (*FIELD_DTYPES, "index")]),
             ("SampledSlotMsg encode + decode", "both: slots",
              lambda: decode(encode(SampledSlotMsg(1, 0)), SampledSlotMsg)),
             ("slots.read (private copy)", "lrn: slots", lambda: slots.read(0)))
    print(f"\nper-batch steps alone, one process, median of {reps} (message {len(raw):,} bytes)")
    try:
        for name, where, fn in steps:
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
            print(f"  {name:<32} {statistics.median(times) * 1e6:>7,.1f} us   {where}")
    finally:
        slots.close()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=3.0, help="measured delivery per variant and round")
    ap.add_argument("--prefetch", type=int, default=8, help="batches in flight (ReplayConfig.prefetch)")
    ap.add_argument("--fill", type=int, default=FILL, help="transitions in the service's buffer")
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--serve", nargs=2, metavar=("VARIANT", "OVERRIDES_JSON"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve:
        service_main(args.serve[0], json.loads(args.serve[1]))
        return
    compare(args.rounds, args.seconds, args.prefetch, args.fill, tuple(args.variants))
    breakdown(args.fill)


if __name__ == "__main__":
    main()
