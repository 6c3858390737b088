"""Whole-system throughput on this machine, and one actor alone.

1. Actor alone: rpf-replay with no rate limit, this script publishing initial weights as the
   learner would, one rpf-actor process: env steps/s including policy inference and sending.
2. Whole system: rpf-train (replay, learner, N actors; no evaluator) at the paper's replay
   ratio (one K=10 update per inserted transition), measured over a steady-state window after
   learning starts: transitions/s, updates/s, CPU share per role, projected 5M wall time.

The systems, RPF (K=10), the DQN baseline and RPF without the learner's target helper, run
in one bench run so their ratios are measured under the same machine load.  A system is an
algo with optional overrides: "rpf+learner.target_helper=false".  With "rpf" and
"rpf+learner.shards=2" in one run (issue 27): their ratio, and a projection to more cores from
the measured costs (the assumption is printed with it).

Usage: python bench/bench_system.py [--actor-seconds 30] [--system-seconds 120] [--actors 2]
       [--algos rpf,dqn,rpf+learner.target_helper=false]     (shards: --algos rpf,rpf+learner.shards=2)
       [--before DIR --algos before:rpf,rpf,before:rpf,rpf]  (the code in DIR beside this checkout's)
       [--algos rpf,sb3]     (Stable-Baselines3's DQN on the same env at the same replay ratio, the sb3 extra)

With --before DIR (a git worktree of an earlier commit with its own .venv), a system written
"before:<system>" runs that tree's rpf-train with its own Python: before and after in one run,
alternated so drifting load hits both alike (issue 38's "the whole system >= 1.5x").
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from system_bench_kit import endpoints, read_status

from rpf.common.config import load_config, save_config
from rpf.common.run_dir import RunDir
from rpf.deploy.deploy_rates import cpu_seconds
from rpf.deploy.wait_ready import NotReadyError, wait_ready
from rpf.learner.agent import EnsembleAgent
from rpf.wire.keys import Keys
from rpf.wire.messages import StatusMsg, WeightsMsg, decode, encode
from rpf.wire.transport import Transport


def actor_alone(seconds: float, tmp: Path) -> None:
    cfg = load_config(None, [a for a in endpoints("bencha")[1::2]] + [
        f"run_dir={tmp / 'actor'}", "replay.samples_per_insert=0", "replay.prefault=false",
        "replay.capacity=200000"])
    conf = tmp / "actor.toml"
    save_config(cfg, conf)
    py = sys.executable
    replay = subprocess.Popen([py, "-m", "rpf.replay.service", "--config", str(conf)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_ready(RunDir(cfg.run_dir).ready_marker("replay"), replay, timeout_s=120)
    except NotReadyError:
        replay.kill()
        raise
    learner = Transport.for_role(cfg.transport, "learner")
    keys = Keys(cfg.transport.namespace)
    weights = encode(WeightsMsg(1, "rpf", cfg.agent.k, EnsembleAgent(cfg.agent).acting_state()))
    pub = learner.publisher(keys.learner_weights)
    actor = subprocess.Popen([py, "-m", "rpf.actors.actor_worker", "--config", str(conf), "--actor-id", "0"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + 10
        first = None
        while time.monotonic() < t_end + seconds:
            pub.put(weights)
            time.sleep(0.5)
            replies = learner.get(keys.actor_status(0), timeout=1.0)
            if not replies:
                continue
            c = decode(replies[0], StatusMsg).counters
            now = time.monotonic()
            if first is None and c["env_steps"] > 0:
                first = (now, c["env_steps"], c["sent"], cpu_seconds(actor.pid))
                t_end = now
            last = (now, c["env_steps"], c["sent"], cpu_seconds(actor.pid))
        dt = last[0] - first[0]
        steps = last[1] - first[1]
        print(f"actor alone (K=10 member-greedy acting, columnar sends to rpf-replay, no rate limit): "
              f"{steps / dt:,.0f} env steps/s over {dt:.0f} s; {(last[2] - first[2]) / dt:,.0f} transitions/s "
              f"stored; actor CPU {100 * (last[3] - first[3]) / dt:.0f}% of a core  [target >= 3,000]")
    finally:
        for p in (actor, replay):
            p.terminate()
            p.wait(30)
        pub.close()
        learner.close()


def helpers(learner_pid: int | None, name: str = "learner") -> dict[str, int]:
    """A learner's spawned helper processes (the target helper), by /proc's child list."""
    out: dict[str, int] = {}
    if learner_pid is None:
        return out
    try:
        children = open(f"/proc/{learner_pid}/task/{learner_pid}/children").read().split()
        for pid in children:
            cmd = open(f"/proc/{pid}/cmdline", "rb").read()
            if b"spawn_main" in cmd:
                out[f"{name}-helper" + (f"-{len(out)}" if out else "")] = int(pid)
    except OSError:
        pass
    return out


def whole_system(seconds: float, n_actors: int, learning_starts: int, tmp: Path, extra: list[str],
                 tree: Path | None = None) -> dict:
    """One system's steady state; `tree`: run that checkout's code with its .venv (None: this one's)."""
    n = len(list(tmp.glob("system-*")))            # a system named twice (A/B/A) gets a run of its own
    run_dir = RunDir(tmp / (f"system-{n}-" + "-".join(x.replace("=", "_") for x in extra)))
    py = sys.executable if tree is None else str(tree / ".venv" / "bin" / "python")
    args = [py, "-m", "rpf.deploy.launcher", "--no-eval", "--actors", str(n_actors),
            "--run-dir", str(run_dir.root), *endpoints("benchs"), "--set", f"replay.learning_starts={learning_starts}",
            "--set", "learner.total_transitions=100000000", "--set", "learner.checkpoint_every=100000000"]
    for item in extra:
        args += ["--set", item]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tree)
    try:
        while read_status(run_dir).get("updates", 0) < 2000:
            if proc.poll() is not None:
                raise SystemExit(f"rpf-train exited with {proc.returncode}; see {run_dir.logs}")
            time.sleep(1)
        log = run_dir.log("train").read_text()
        pids = {name: int(pid) for name, pid in re.findall(r"started (\S+) \(pid (\d+)\)", log)}
        for name in [n for n in pids if n.startswith("learner")]:
            pids.update(helpers(pids[name], name))
        shard_names = [n for n in pids if re.fullmatch(r"learner(-\d+)?", n)]
        u0 = {n: read_status(run_dir, n).get("updates", 0) for n in shard_names}
        t0, s0 = time.monotonic(), read_status(run_dir)
        c0 = {n: cpu_seconds(p) for n, p in pids.items()}
        time.sleep(seconds)
        t1, s1 = time.monotonic(), read_status(run_dir)
        c1 = {n: cpu_seconds(p) for n, p in pids.items()}
        u1 = {n: read_status(run_dir, n).get("updates", 0) for n in shard_names}
    finally:
        proc.terminate()
        proc.wait(120)
    dt = t1 - t0
    tps = (s1["transitions"] - s0["transitions"]) / dt
    ups = (s1["updates"] - s0["updates"]) / dt
    resolved = load_config(run_dir.config).agent
    print(f"whole system{'' if tree is None else f' of {tree}'}, {n_actors} actors, {resolved.algo} K={resolved.k}, "
          f"overrides {extra or 'none'}, "
          f"paper ratio (1 update per inserted transition), "
          f"steady state over {dt:.0f} s:")
    print(f"  {tps:,.0f} transitions/s, {ups:,.0f} updates/s (ratio {ups / max(tps, 1e-9):.2f})")
    print(f"  projected 5M transitions: {5e6 / max(tps, 1e-9) / 3600:.1f} h (paper: 72 h RPF, 36 h DQN)")
    wait = s1["batch_wait_s"] - s0["batch_wait_s"]
    upd = s1["update_s"] - s0["update_s"]
    print(f"  learner time in update {100 * upd / dt:.0f}%, waiting for batches {100 * wait / dt:.1f}% of wall time "
          f"({1e3 * upd / max(1, s1['updates'] - s0['updates']):.2f} ms per update in the run)")
    cpu = {n: (c1[n] - c0[n]) / dt for n in pids}
    print("  CPU per role (% of one core): " + ", ".join(f"{n} {100 * c:.0f}%" for n, c in cpu.items())
          + f"; all {100 * sum(cpu.values()):.0f}% = {1e3 * sum(cpu.values()) / max(tps, 1e-9):.2f} ms of CPU "
          "per transition")
    print("  CPU per transition per role (ms): " + ", ".join(f"{n} {1e3 * c / max(tps, 1e-9):.3f}"
                                                          for n, c in cpu.items())
          + "  [replay goal <= 0.15, issue 27]")
    # each shard's CPU per update (its process and its helper): the cost of an update of K/N members
    per_update = {n: 1e3 * dt * sum(cpu[m] for m in cpu if m == n or m.startswith(n + "-helper"))
                  / max(1, u1[n] - u0[n]) for n in shard_names}
    k_shard = resolved.k // max(1, len(shard_names))
    if len(shard_names) > 1:
        print("  updates/s per shard: " + ", ".join(f"{n} {(u1[n] - u0[n]) / dt:,.0f}" for n in shard_names))
    print("  learner CPU per update (ms, process + target helper): "
          + ", ".join(f"{n} {v:.2f} (K={k_shard})" for n, v in per_update.items()))
    if "target_given_updates" in s1:
        given = s1["target_given_updates"] - s0.get("target_given_updates", 0)
        computed = s1["target_computed_updates"] - s0.get("target_computed_updates", 0)
        print(f"  target pass in the helper for {100 * given / max(1, given + computed):.1f}% of updates")
    other = {n: c for n, c in cpu.items() if not n.startswith("learner")}
    return {"algo": resolved.algo, "tps": tps, "wait": wait / dt, "k_shard": k_shard,
            "update_ms": sum(per_update.values()) / max(1, len(per_update)), "shards": len(shard_names),
            "other_ms": {n: 1e3 * c / max(tps, 1e-9) for n, c in other.items()}}


SB3_SCRIPT = """
import sys, time
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import BaseCallback
import rpf.highway.env  # noqa: F401  (registers rpf/Highway-v0)
import gymnasium as gym
seconds, learning_starts = float(sys.argv[1]), int(sys.argv[2])
torch.set_num_threads(1)              # as the learner: one core for the network
class Clock(BaseCallback):
    def _on_step(self):
        if self.num_timesteps == learning_starts + 1000:
            self.t0, self.n0 = time.perf_counter(), self.num_timesteps
        elif self.num_timesteps > learning_starts + 1000 and time.perf_counter() - self.t0 >= seconds:
            print((self.num_timesteps - self.n0) / (time.perf_counter() - self.t0), flush=True)
            return False
        return True
env = gym.make("rpf/Highway-v0")
model = DQN("MlpPolicy", env, learning_starts=learning_starts, train_freq=1, gradient_steps=1, batch_size=32,
            buffer_size=200_000, target_update_interval=20_000, verbose=0, device="cpu")
model.learn(total_timesteps=10**9, callback=Clock())
"""


def sb3_system(seconds: float, learning_starts: int) -> dict:
    """Stable-Baselines3's DQN on the project's Gymnasium env in one process at the paper's replay
    ratio (one update of a 32-batch per env step, MlpPolicy's 64-64 network, one torch thread):
    env steps/s over `seconds` after its learning starts."""
    out = subprocess.run([sys.executable, "-c", SB3_SCRIPT, str(seconds), str(learning_starts)],
                         capture_output=True, text=True, timeout=seconds + 900)
    if out.returncode != 0:
        raise SystemExit(f"the SB3 system failed:\n{out.stderr[-2000:]}")
    sps = float(out.stdout.split()[-1])
    print(f"Stable-Baselines3 DQN (one process, one env, train_freq=1, batch 32, one torch thread): "
          f"{sps:,.0f} steps/s over {seconds:.0f} s after learning starts")
    return {"algo": "sb3", "tps": sps}


def projection(one: dict, two: dict, k: int = 10) -> None:
    """Transitions/s on C cores with N shards, from this run's costs.  Assumptions: an update of m
    members costs a + b*m ms of CPU (a line through the measured K=10 and K=5 updates); each
    shard is one serial stream of updates at the paper's ratio (one update per transition), so
    the run is at most 1000 / cost(K/N) transitions/s; the actors cost what they cost here per
    transition, replay's cost grows with N as measured from 1 to 2 shards (its per-batch part);
    everything else spreads over the C cores perfectly (no memory-bandwidth or Zenoh limit).
    transitions/s = min(1000 / cost(K/N), C * 1000 / (N * cost(K/N) + actors + replay(N)))."""
    b = (one["update_ms"] - two["update_ms"]) / max(1e-9, one["k_shard"] - two["k_shard"])
    a = one["update_ms"] - b * one["k_shard"]
    actors = sum(v for n, v in one["other_ms"].items() if n.startswith("actor"))
    r1, r2 = one["other_ms"].get("replay", 0.0), two["other_ms"].get("replay", 0.0)
    print(f"\nprojection (update of m members: {a:.2f} + {b:.3f} m ms of CPU; actors {actors:.2f} ms of CPU per "
          f"transition; replay {r1:.2f} ms + {r2 - r1:.2f} per shard beyond the first; each shard one serial "
          f"stream of updates; the rest spread over the cores perfectly), transitions/s:")
    counts = [n for n in (1, 2, 5, 10) if n <= k]
    print(f"{'cores':>6}" + "".join(f"{f'shards={n}':>12}" for n in counts))
    for cores in (2, 4, 8, 16, 32):
        row = []
        for n in counts:
            cost = a + b * k / n
            row.append(min(1000 / cost, cores * 1000 / (n * cost + actors + r1 + (r2 - r1) * (n - 1))))
        print(f"{cores:>6}" + "".join(f"{r:>12,.0f}" for r in row))


def main() -> None:
    p = argparse.ArgumentParser(prog="bench_system", description=__doc__.splitlines()[0])
    p.add_argument("--actor-seconds", type=float, default=30)
    p.add_argument("--system-seconds", type=float, default=120)
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--learning-starts", type=int, default=5000)
    p.add_argument("--set", dest="extra", action="append", default=[], help="config override for the system run")
    p.add_argument("--skip-actor", action="store_true")
    p.add_argument("--algos", default="rpf,dqn,rpf+learner.target_helper=false",
                   help="the systems to run, one after the other: [before:]algo[+key=value...] (default: %(default)s)")
    p.add_argument("--before", type=Path, help="a worktree of the earlier code with its own .venv, for before: systems")
    a = p.parse_args()
    if any(s.startswith("before:") for s in a.algos.split(",")) and (
            a.before is None or not (a.before / ".venv" / "bin" / "python").exists()):
        p.error("a before: system needs --before DIR, a worktree with its own .venv (make setup there)")
    print(f"cpus: {os.cpu_count()}")
    with tempfile.TemporaryDirectory() as d:
        if not a.skip_actor:
            actor_alone(a.actor_seconds, Path(d))
        res: dict[str, dict] = {}
        for system in a.algos.split(","):
            before = system.startswith("before:")
            algo, *over = system.removeprefix("before:").split("+")
            if algo == "sb3":
                res[system] = sb3_system(a.system_seconds, a.learning_starts)
                continue
            r = whole_system(a.system_seconds, a.actors, a.learning_starts, Path(d),
                             [f"agent.algo={algo}", *over, *a.extra], a.before.resolve() if before else None)
            if system in res:                          # a system run twice: the mean of its runs
                res[system] = {k: (res[system][k] + v) / 2 if isinstance(v, float) else v for k, v in r.items()}
            else:
                res[system] = r
    if "rpf" in res:
        r = res["rpf"]
        print(f"\nverdict: RPF K=10 {r['tps']:,.0f} transitions/s [target >= 1,000: "
              f"{'met' if r['tps'] >= 1000 else 'NOT met'}]; learner waiting {100 * r['wait']:.1f}% "
              f"[target <= 5%: {'met' if r['wait'] <= 0.05 else 'NOT met'}]")
        if "dqn" in res:
            ratio = r["tps"] / max(res["dqn"]["tps"], 1e-9)
            print(f"RPF / DQN whole system, same bench run: {ratio:.2f}x [target >= 0.8x: "
                  f"{'met' if ratio >= 0.8 else 'NOT met'}]")
        if "sb3" in res:
            ratio = r["tps"] / max(res["sb3"]["tps"], 1e-9)
            print(f"RPF K=10 whole system / Stable-Baselines3 DQN, same bench run: {ratio:.2f}x [target >= 2x: "
                  f"{'met' if ratio >= 2 else 'NOT met'}]")
        if "before:rpf" in res:
            ratio = r["tps"] / max(res["before:rpf"]["tps"], 1e-9)
            print(f"RPF this checkout / RPF before ({a.before}), same bench run: {ratio:.2f}x [target >= 1.5x: "
                  f"{'met' if ratio >= 1.5 else 'NOT met'}]")
        for system, other in res.items():
            if system.startswith("rpf+"):
                print(f"RPF / RPF with {system[4:]}, same bench run: {r['tps'] / max(other['tps'], 1e-9):.2f}x")
        two = next((v for s_, v in res.items() if s_.startswith("rpf") and v.get("shards") == 2), None)
        if two is not None and r.get("shards") == 1:
            ratio = two["tps"] / max(r["tps"], 1e-9)
            print(f"RPF shards=2 / shards=1, same bench run: {ratio:.2f}x [target >= 1.25x: "
                  f"{'met' if ratio >= 1.25 else 'NOT met'}]")
            projection(r, two)


if __name__ == "__main__":
    main()
