"""Chaos: a real `rpf-train` run during which every role is SIGKILLed again and again.

One run of the whole system (replay, learner, actors, evaluator under rpf-train's supervisor)
with `actor.audit_acked` on.  Once learning has started, the roles are killed in shuffled
rounds (an actor, the replay service, the learner, the evaluator), each at a random moment,
until each has been killed `--kills-per-role` times; after each kill the bench waits for the
supervisor's restart and for the run to move again (the recovery time).  Then the run goes
on to `--transitions` and must finish by itself.  Checked at the end:

- every transition an actor had acknowledged is in the restored buffer exactly once (the
  actors' audit records against the buffer's `source` column: wire/audit.py); lost and
  duplicated must be 0;
- weight versions applied by each actor never go backwards within one learner origin, and
  origins never go back;
- each learner kill lost at most one checkpoint interval of updates;
- training finished (rpf-train exit 0, learner at `--transitions`), and the newest checkpoint of
  the whole ensemble holds its end (a sharded run's last parts assembled);
- within `--timeout-s` for the whole run: a run that stops moving is stopped (SIGINT, then
  SIGKILL to its process group) and reported with each role's last log lines, not left to hang.
  (A 2-shard run once stood still for good at 24,970 of 25,000: replay/rate_limiter.py.)

`--shards N` (issue 27): N learner shards, each a role of its own (learner, learner-1, ...),
killed as often as the others; the weight order is checked per actor and shard, the updates
lost per kill per shard.

Prints a table and exits 1 if an invariant fails.  A short version runs in the test suite
(tests/test_chaos.py).

Usage: python bench/bench_chaos.py [--kills-per-role 5] [--transitions 150000] [--actors 2] [--shards 1] [--seed 0]
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rpf.common.config import load_config
from rpf.common.run_dir import RunDir
from rpf.deploy.launcher import read_status
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.replay.service import ReplayService
from rpf.wire.audit import read_acked, read_weights
from rpf.wire.transport import free_tcp_port

ROLES = ("actor", "replay", "learner", "eval")
MODULES = {"actor": "rpf.actors.actor_worker", "replay": "rpf.replay.service",
           "learner": "rpf.learner.learner_worker", "eval": "rpf.evaluation.main"}


def roles(shards: int) -> tuple[str, ...]:
    """The roles killed: learner shards i > 0 are 'learner-<i>' (wire/shards.py names)."""
    return ("actor", "replay", "learner", *(f"learner-{i}" for i in range(1, shards)), "eval")


def _shard_of(argv: list[str]) -> int:
    """The shard index rpf-train gave a learner (`--set learner.shard=i`; none for shard 0)."""
    for a in argv:
        if a.startswith("learner.shard="):
            return int(a.split("=", 1)[1])
    return 0
RECOVERY_TIMEOUT_S = 300.0


def pids_of(config: Path, role: str, actor_id: int | None = None) -> list[int]:
    """Processes of this run's `role` (by their command lines)."""
    module_role, shard = (role, 0) if not role.startswith("learner-") else ("learner", int(role.split("-")[1]))
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if MODULES[module_role] in argv and str(config) in argv:
            if module_role == "learner" and _shard_of(argv) != shard:
                continue
            if actor_id is None or argv[argv.index("--actor-id") + 1] == str(actor_id):
                found.append(int(d.name))
    return found


def stall_report(run_dir: RunDir, kill_roles: tuple[str, ...], config: Path, n_actors: int, lines: int = 6) -> str:
    """What each role was doing when the bench gave up on the run: its processes, its status file
    (learners), the last lines of its log.  Why: a run that stops moving is otherwise only a
    timeout; this names the role that stalled and what it last said."""
    out = []
    names = [r for r in kill_roles if r != "actor"] + [f"actor-{i}" for i in range(n_actors)]
    for name in names:
        role = "actor" if name.startswith("actor") else name
        actor_id = int(name.split("-")[1]) if name.startswith("actor") else None
        st = read_status(run_dir, name) if name.startswith("learner") else None
        fields = {k: st.get(k) for k in ("transitions", "updates", "replay_size", "batches_ready", "uptime_s")} \
            if st else {}
        out.append(f"--- {name}: pids {pids_of(config, role, actor_id)} {fields}")
        try:
            out += ["    " + line for line in run_dir.log(name).read_text(errors="replace").splitlines()[-lines:]]
        except FileNotFoundError:
            out.append("    (no log)")
    return "\n".join(out)


def stop_launcher(launcher: subprocess.Popen, grace_s: float = 120.0) -> int:
    """SIGINT (rpf-train's clean stop); after `grace_s` SIGKILL to its whole process group."""
    launcher.send_signal(signal.SIGINT)
    try:
        return launcher.wait(grace_s)
    except subprocess.TimeoutExpired:
        print(f"rpf-train did not stop within {grace_s:.0f} s of SIGINT: SIGKILL to its process group", flush=True)
        os.killpg(launcher.pid, signal.SIGKILL)
        return launcher.wait()


def learner_status(run_dir: RunDir) -> dict:
    return read_status(run_dir) or {}


def ready_pid(run_dir: RunDir, role: str) -> int | None:
    try:
        return int(json.loads(run_dir.ready_marker(role).read_text())["pid"])
    except (FileNotFoundError, json.JSONDecodeError, KeyError, ValueError):
        return None


def wait_for(pred, timeout: float, what: str, launcher: subprocess.Popen) -> float:
    t0 = time.monotonic()
    while not pred():
        if launcher.poll() is not None:
            raise RuntimeError(f"rpf-train exited ({launcher.returncode}) while waiting for {what}")
        if time.monotonic() - t0 > timeout:
            raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.1)
    return time.monotonic() - t0


def resumed_updates(log_path: Path, after_line: int) -> int | None:
    """The update count the newest learner resumed from (its log's 'resumed from' line)."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()[after_line:]
    except FileNotFoundError:
        return None
    for line in reversed(lines):
        if "resumed from" in line:
            return int(line.split("resumed from", 1)[1].split(":", 1)[1].split("updates")[0].strip())
    return None


def kill_one(role: str, rng: random.Random, run_dir: RunDir, config: Path, n_actors: int,
             launcher: subprocess.Popen, deadline: float) -> dict:
    """SIGKILL one process of `role`; wait until it is back and the run moves again."""
    actor_id = rng.randrange(n_actors) if role == "actor" else None
    pids = pids_of(config, role, actor_id)
    if not pids:
        raise RuntimeError(f"no {role} process to kill")
    learner = role.startswith("learner")
    before = learner_status(run_dir)
    mine = read_status(run_dir, role) if learner else {}
    log_lines = len(run_dir.log(role).read_text(errors="replace").splitlines()) if learner else 0
    os.kill(pids[0], signal.SIGKILL)
    t_kill = time.monotonic()

    def back() -> bool:
        now = pids_of(config, role, actor_id)
        if not now or now[0] == pids[0]:
            return False
        if (role == "replay" or learner) and ready_pid(run_dir, role) != now[0]:
            return False
        if role == "eval":
            return True
        return learner_status(run_dir).get("transitions", 0) > before.get("transitions", 0) + 100
    wait_for(back, min(RECOVERY_TIMEOUT_S, deadline - time.monotonic()), f"{role} to recover", launcher)
    out = {"role": role, "recovery_s": time.monotonic() - t_kill, "at": before.get("transitions", 0)}
    if learner:
        resumed = resumed_updates(run_dir.log(role), log_lines)
        out["updates_lost"] = None if resumed is None else max(0, (mine or {}).get("updates", 0) - resumed)
    return out


def buffer_sources(cfg_path: Path) -> np.ndarray:
    """(writer, seq << 16 | row) of every row of the buffer as a restart sees it (snapshot + log)."""
    cfg = load_config(cfg_path, ["replay.prefault=false"])
    svc = ReplayService(cfg, restore=True)
    return svc.buffer.source[:svc.buffer.size].copy()


def keys(acked: np.ndarray, stored: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One int64 per (writer, seq << 16 | row) pair: the writer as its index among all writers."""
    writers = np.unique(np.concatenate([acked[:, 0], stored[:, 0]]))
    if len(writers) >= 1 << 15 or max(acked[:, 1].max(initial=0), stored[:, 1].max(initial=0)) >= 1 << 47:
        raise RuntimeError("too many writers or messages to number")

    def key(pairs: np.ndarray) -> np.ndarray:
        return (np.searchsorted(writers, pairs[:, 0]).astype(np.int64) << 47) | pairs[:, 1]
    return key(acked), key(stored)


def weight_order_violations(seen: dict[str, list[tuple[int, int]]]) -> int:
    bad = 0
    for entries in seen.values():
        for (o1, v1), (o2, v2) in zip(entries, entries[1:], strict=False):
            bad += o2 < o1 or (o2 == o1 and v2 <= v1)
    return bad


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills-per-role", type=int, default=5)
    p.add_argument("--transitions", type=int, default=150_000)
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--shards", type=int, default=1, help="learner shards (learner.shards), each killed as a role")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gap-s", type=float, default=3.0, help="mean seconds between a recovery and the next kill")
    p.add_argument("--run-dir", help="keep the run here (default: a temporary directory)")
    p.add_argument("--timeout-s", type=float, default=3600.0,
                   help="the whole run's limit (kills, recoveries, finishing); then SIGINT and a report")
    args = p.parse_args(argv)
    rng = random.Random(args.seed)
    tmp = tempfile.TemporaryDirectory(prefix="chaos-") if args.run_dir is None else None
    root = Path(args.run_dir or tmp.name) / "run"
    run_dir = RunDir(root)
    port = free_tcp_port()
    checkpoint_every = max(2000, args.transitions // 30)
    sets = [f"run_dir={root}", f"learner.total_transitions={args.transitions}", "replay.learning_starts=2000",
            f"replay.capacity={2 * args.transitions + 50_000}", f"learner.checkpoint_every={checkpoint_every}",
            "replay.snapshot_interval_s=20", "replay.writer_resend_s=1.0", "eval.n_episodes=3",
            "eval.value_episodes=1", "eval.value_horizon=150",   # the evaluator is a role to kill here
            "actor.audit_acked=true", "metrics.base_port=0", f"seed={args.seed}",
            f"transport.replay_listen=tcp/127.0.0.1:{port}",
            f"transport.learner_listen=tcp/127.0.0.1:{free_tcp_port()}", f"transport.namespace=chaos{port}",
            f"learner.shards={args.shards}"]
    kill_roles = roles(args.shards)
    root.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "rpf.deploy.launcher", "--actors", str(args.actors)]
    for s in sets:
        cmd += ["--set", s]
    out = open(root / "chaos-launcher.out", "w")
    t_start = time.monotonic()
    # its own process group: a launcher that does not stop on SIGINT is killed with all its children
    launcher = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    config = run_dir.config
    kills: list[dict] = []
    failure = None
    try:
        deadline = t_start + args.timeout_s        # every wait below counts against it
        wait_for(lambda: learner_status(run_dir).get("updates", 0) > 500, min(600.0, args.timeout_s),
                 "learning to start", launcher)
        order: list[str] = []
        while len(order) < args.kills_per_role * len(kill_roles):
            order += rng.sample(kill_roles, len(kill_roles))
        for role in order:
            time.sleep(rng.uniform(0.2, 2 * args.gap_s))
            if learner_status(run_dir).get("transitions", 0) > 0.9 * args.transitions:
                failure = f"the run neared its end after {len(kills)} kills: give more --transitions"
                break
            kills.append(kill_one(role, rng, run_dir, config, args.actors, launcher, deadline))
            k = kills[-1]
            print(f"  killed {role:<9} at {k['at']:>7,} transitions, recovered in {k['recovery_s']:5.1f} s"
                  + (f", {k['updates_lost']} updates lost" if role.startswith("learner") else ""), flush=True)
        code = launcher.wait(timeout=max(1.0, deadline - time.monotonic()))
    except (RuntimeError, subprocess.TimeoutExpired) as e:
        failure = failure or (f"rpf-train did not finish within --timeout-s {args.timeout_s:.0f} s"
                              if isinstance(e, subprocess.TimeoutExpired) else str(e))
        report = stall_report(run_dir, kill_roles, config, args.actors)
        print(f"\n{failure}; the roles at that moment:\n{report}", flush=True)
        code = stop_launcher(launcher)
    finally:
        if launcher.poll() is None:          # an exception of our own (Ctrl-C): nothing left running
            stop_launcher(launcher)
        out.close()
    wall = time.monotonic() - t_start
    finished = code == 0 and re.search(r"learners? finished", (root / "chaos-launcher.out").read_text(errors="replace"))

    sources = buffer_sources(config)
    unknown = int((sources[:, 0] == 0).sum())            # rows without a source: must not exist here
    acked, stored = keys(read_acked(root / "audit"), sources)
    values, counts = np.unique(stored, return_counts=True)
    duplicates = int((counts - 1).sum())
    lost = int((~np.isin(acked, values)).sum())
    never_acked = int((~np.isin(values, acked)).sum())
    acked_twice = len(acked) - len(np.unique(acked))
    order_bad = weight_order_violations(read_weights(root / "audit"))
    interval_updates = checkpoint_every * 1.0 + 1000
    lost_updates = [k["updates_lost"] for k in kills if k["role"].startswith("learner")
                    and k.get("updates_lost") is not None]

    # the newest whole-ensemble checkpoint holds the run's end: with shards, their last parts share a
    # name (an interval's, or --transitions: LearnerWorker._final_milestone), so they assemble
    newest = run_dir.list_checkpoints()[-1:]
    final_at = read_acting_checkpoint(newest[0][1]).extra.get("transitions", 0) if newest else 0
    final_name = f"{newest[0][1].name} at {final_at} transitions" if newest else "none"
    final_ok = final_at >= args.transitions

    print(f"\nchaos: rpf-train, {args.actors} actors, K=10, {args.shards} learner shard(s), {args.transitions} "
          f"transitions, {len(kills)} SIGKILLs, wall {wall:.0f} s")
    print(f"{'role':<10}{'kills':>6}{'recovery median':>18}{'max':>8}")
    for role in kill_roles:
        rec = [k["recovery_s"] for k in kills if k["role"] == role]
        med = f"{statistics.median(rec):.1f} s" if rec else "-"
        print(f"{role:<10}{len(rec):>6}{med:>18}{(f'{max(rec):.1f} s' if rec else '-'):>8}")
    checks = {
        f"each role killed >= {args.kills_per_role} times": all(
            sum(k["role"] == r for k in kills) >= args.kills_per_role for r in kill_roles),
        f"acknowledged transitions lost: {lost} (of {len(acked)} acknowledged)": lost == 0,
        f"duplicates in the buffer: {duplicates} (of {len(stored)} stored)": duplicates == 0,
        f"acknowledged twice by the service: {acked_twice}": acked_twice == 0,
        f"buffer rows of unknown source: {unknown}": unknown == 0,
        f"weight versions going backwards within a learner origin: {order_bad}": order_bad == 0,
        f"updates lost per learner kill: {lost_updates} (at most one checkpoint interval, "
        f"{checkpoint_every} transitions + error buffer)": all(u <= interval_updates for u in lost_updates)
        and len(lost_updates) == sum(k["role"].startswith("learner") for k in kills),
        f"training finished by itself (rpf-train exit {code})": finished,
        f"the whole ensemble's final checkpoint: {final_name}": final_ok,
    }
    print(f"stored but never acknowledged (an actor killed before its ack arrived): {never_acked}")
    for text, ok in checks.items():
        print(f"  [{'ok' if ok else 'FAILED'}] {text}")
    if failure:
        print(f"  [FAILED] {failure}")
    if tmp is not None:
        tmp.cleanup()
    return 0 if all(checks.values()) and failure is None else 1


if __name__ == "__main__":
    sys.exit(main())
