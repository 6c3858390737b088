"""Learner speed, side by side in one run: ms per update for the K=10 RPF ensemble and the K=1
DQN at 1 and 2 threads, the prior outputs from the batch vs computed, compiled vs torch Adam,
where the time goes against the arithmetic limit, bf16 (speed and c_v accuracy), acting latency.

    python bench/bench_learner.py [--quick] [--loop [--before DIR]]

--loop also runs bench/bench_learner_loop.py: the learner *process's* CPU per update for m = 1, 2,
5 and 10 members, fitted as a + b*m (the fixed part of an update: loop, batch hand-over, credits,
the helper), and with --before DIR the same for the code in DIR, side by side in one run.
The torch path (learner.device, learner/device_update.py) is timed on the CPU beside the fast
path, and on the GPU too where torch sees one.

Variants are timed interleaved (round robin in blocks), so drifting machine load hits all
alike; medians are printed.  Each thread count runs after process.init_learner_process with
it, the setup of a learner process.  Bounded: about a minute (--quick: ~20 s).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from learner_bench_kit import make_batches, realistic_obs, with_prior

from rpf.common.config import AgentConfig
from rpf.learner import adam_step, kernels
from rpf.learner import network as net
from rpf.learner.agent import EnsembleAgent
from rpf.learner.process import init_learner_process
from rpf.policy import ActingNetwork, ensemble_stats, spaces
from rpf.policy.legal_actions import canonical_reference, legal
from rpf.wire.batches import SampledBatch
from rpf.wire.shards import Shard


def interleaved(fns: dict, rounds: int, per: int) -> dict[str, float]:
    """Median seconds per call of each fn, timed round robin in blocks of `per` calls."""
    for f in fns.values():
        for _ in range(3):
            f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for name, f in fns.items():
            for _ in range(per):
                t0 = time.perf_counter()
                f()
                times[name].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


class Cycle:
    """Calls fn on batches in turn (so no variant sees only one cached batch)."""

    def __init__(self, fn, batches):
        self.fn, self.batches, self.i = fn, batches, 0

    def __call__(self):
        self.i = (self.i + 1) % len(self.batches)
        return self.fn(self.batches[self.i])


def autograd_update(agent: EnsembleAgent, opt: torch.optim.Optimizer, autocast: bool):
    """The straightforward stacked update: forward_members + autograd, s' and prior under no_grad."""
    cfg, k = agent.cfg, agent.k

    def step(t):
        online = net.views(agent.online, k)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            with torch.no_grad():
                p_next = net.forward_members(agent.prior_params(), t["next_obs"]).float() * agent.beta
                p_s = net.forward_members(agent.prior_params(), t["obs"]).float() * agent.beta
                a_star = (net.forward_members(online, t["next_obs"]).float() + p_next).argmax(-1, keepdim=True)
                q_next = (net.forward_members(agent.target_params(), t["next_obs"]).float() + p_next).gather(-1, a_star)
                y = t["reward"] + cfg.gamma * (~t["terminated"]).float() * q_next.squeeze(-1)
            q = (net.forward_members(online, t["obs"]).float() + p_s).gather(-1, t["action"].unsqueeze(-1)).squeeze(-1)
            loss = torch.nn.functional.huber_loss(q, y, delta=cfg.huber_delta, reduction="none").mean(1).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return step


class SingleQNet(torch.nn.Module):
    """One plain nn.Module network (CleanRL style) for the DQN reference."""

    def __init__(self):
        super().__init__()
        nn = torch.nn
        veh, hv, h = spaces.N_VEHICLE_FEATURES, spaces.HIDDEN_VEHICLE, spaces.HIDDEN
        self.veh = nn.Sequential(nn.Linear(veh, hv), nn.ReLU(), nn.Linear(hv, hv), nn.ReLU())
        self.mlp = nn.Sequential(nn.Linear(hv + spaces.N_EGO_FEATURES, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(),
                                 nn.Linear(h, spaces.N_HEAD))

    def forward(self, obs):
        vehicles = obs[:, spaces.VEHICLES].reshape(-1, spaces.N_SLOTS, spaces.N_VEHICLE_FEATURES)
        h = (self.veh(vehicles) * obs[:, spaces.MASK, None]).amax(1)
        o = self.mlp(torch.cat((h, obs[:, spaces.EGO]), 1))
        return o[:, :1] + o[:, 1:] - o[:, 1:].mean(1, keepdim=True)


def cleanrl_dqn_update(cfg: AgentConfig):
    q_net, target = SingleQNet(), SingleQNet()
    opt = torch.optim.Adam(q_net.parameters(), lr=cfg.lr)

    def step(t):
        with torch.no_grad():
            a_star = q_net(t["next_obs"]).argmax(1, keepdim=True)
            q_next = target(t["next_obs"]).gather(1, a_star).squeeze(1)
            y = t["reward"] + cfg.gamma * (~t["terminated"]).float() * q_next
        q = q_net(t["obs"]).gather(1, t["action"].unsqueeze(1)).squeeze(1)
        loss = torch.nn.functional.huber_loss(q, y, delta=cfg.huber_delta)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return step


def tensors(b: SampledBatch, member: int | None = None) -> dict[str, torch.Tensor]:
    t = {f: torch.from_numpy(getattr(b, f)) for f in ("obs", "action", "reward", "next_obs", "terminated")}
    return {f: v[member] for f, v in t.items()} if member is not None else t


def with_target(agent: EnsembleAgent, batches: list[SampledBatch]) -> list[tuple[SampledBatch, torch.Tensor]]:
    """Each batch with the target's head outputs on its s', as the target helper hands them to
    the learner in a run (learner/target_helper.py); the target weights stay fixed here."""
    target = agent._passes_for(batches[0].batch_size)["target"]   # noqa: SLF001
    return [(b, target.forward(agent._target_views, torch.from_numpy(b.next_obs)).clone())  # noqa: SLF001
            for b in batches]


def update_timings(threads: int, rng: np.random.Generator, rounds: int, per: int) -> dict[str, float]:
    init_learner_process(AgentConfig(torch_threads=threads))     # what a learner process with `threads` runs under
    rpf = EnsembleAgent(AgentConfig(torch_threads=threads))
    torch_adam = EnsembleAgent(AgentConfig(torch_threads=threads))
    torch_adam._compiled_adam = False                            # noqa: SLF001 - the reference Adam, for the ratio
    computes = EnsembleAgent(AgentConfig(torch_threads=threads))
    helped = EnsembleAgent(AgentConfig(torch_threads=threads))
    dqn = EnsembleAgent(AgentConfig(algo="dqn", torch_threads=threads))
    shard = EnsembleAgent(AgentConfig(torch_threads=threads), shard=Shard(0, 2, 10))   # learner.shards = 2
    ref = EnsembleAgent(AgentConfig(torch_threads=threads))
    ref_opt = torch.optim.Adam([ref.online], lr=ref.cfg.lr, fused=True)
    batches = make_batches(rng, 10, 32, 4)
    given = with_prior(rpf, batches)
    given_target = with_target(helped, given)
    dqn_batches = [dataclass_slice(b) for b in batches]
    shard_target = with_target(shard, [dataclass_slice(b, 5) for b in given])
    plain = autograd_update(ref, ref_opt, autocast=False)
    bf16 = autograd_update(ref, ref_opt, autocast=True)
    cleanrl = cleanrl_dqn_update(dqn.cfg)
    torch_path = EnsembleAgent(AgentConfig(torch_threads=threads), torch_path=True)
    variants = {}
    if torch.cuda.is_available():
        gpu = EnsembleAgent(AgentConfig(torch_threads=threads), device="cuda")

        def on_gpu(b):
            gpu.update(b)               # its stats come back to the host: each update ends synchronised
        variants[f"K=10 RPF, torch path on {torch.cuda.get_device_name()} (learner.device=cuda)"] = Cycle(on_gpu, given)
    return interleaved({
        **variants,
        TORCH_PATH: Cycle(torch_path.update, given),
        RUN: Cycle(rpf.update, given),
        HELPED: Cycle(lambda bt: helped.update(bt[0], target_outputs=bt[1]), given_target),
        SHARD: Cycle(lambda bt: shard.update(bt[0], target_outputs=bt[1]), shard_target),
        "K=10 RPF, fast path, prior outputs given, torch's fused Adam": Cycle(torch_adam.update, given),
        "K=10 RPF, fast path, prior computed in the pass": Cycle(computes.update, batches),
        "K=10 RPF, autograd stacked (reference), fp32": Cycle(lambda b: plain(tensors(b)), batches),
        "K=10 RPF, autograd stacked, bf16 autocast": Cycle(lambda b: bf16(tensors(b)), batches),
        "K=1 DQN, fast path (same code)": Cycle(dqn.update, dqn_batches),
        CLEANRL: Cycle(lambda b: cleanrl(tensors(b, 0)), dqn_batches),
    }, rounds, per)


RUN = "K=10 RPF, fast path, prior outputs from the batch"
HELPED = "K=10 RPF, prior from the batch, target pass in the helper (a run's learner)"
SHARD = "K=10 RPF over 2 shards: one shard's K=5 update, target pass in its helper (per learner core)"
CLEANRL = "K=1 DQN, CleanRL-style nn.Module + autograd"
TORCH_PATH = "K=10 RPF, torch path (learner.device's code) on the CPU, prior from the batch"


def dataclass_slice(b: SampledBatch, k: int = 1) -> SampledBatch:
    """The first k members' minibatches (their prior outputs too, if the batch has them)."""
    cols = {f: getattr(b, f)[:k] for f in ("obs", "action", "reward", "next_obs", "terminated",
                                           "weight_version", "index")}
    return SampledBatch(**cols, prior=None if b.prior is None or k == 1 else np.ascontiguousarray(b.prior[:k]))


def acting_timings(rng: np.random.Generator, rounds: int) -> dict[str, float]:
    agent = EnsembleAgent(AgentConfig())
    acting = ActingNetwork(agent.acting_state())
    states = realistic_obs(rng, 8)
    both = {n: torch.cat((agent.online_params()[n], agent.prior_params()[n])) for n in spaces.LAYER_SHAPES}
    t_states = [torch.from_numpy(s)[None] for s in states]

    def torch_forward(s):
        with torch.inference_mode():
            q = net.forward_shared(both, s)
            return q[:, :10] + agent.beta * q[:, 10:]
    next_obs = [realistic_obs(rng, 320).reshape(10, 32, -1) for _ in range(4)]      # an update's s' [K, B]
    return interleaved({
        "numpy ActingNetwork.q_values, one state, 10 members + prior": Cycle(acting.q_values, list(states)),
        "torch forward_shared (inference_mode), one state, 20 stacked": Cycle(torch_forward, t_states),
        "legal actions of an update's s' [10, 32], table lookup (legal)": Cycle(lambda o: legal(o, 3), next_obs),
        "the same, the rules in turn (canonical_reference)": Cycle(
            lambda o: canonical_reference(o, 3) == np.arange(10), next_obs),
    }, rounds, 100)


def bf16_kernels(rounds: int) -> dict[str, float]:
    """The fast path's matmuls at its shapes (the online pass: K=10 on 2 x 32 states, ~1,000
    ragged vehicle rows per member), fp32 vs bf16 (AMX); bf16 also pays converting its input."""
    k, rows, n = 10, 1000, 64
    out = {}
    for name, dt in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        h1_32 = torch.rand(k, rows, 32)
        h1, w2, b2 = h1_32.to(dt), torch.randn(k, 32, 32, dtype=dt), torch.randn(k, 1, 32, dtype=dt)
        h3, w4, b4 = torch.rand(k, n, 64, dtype=dt), torch.randn(k, 64, 64, dtype=dt), torch.randn(k, 1, 64, dtype=dt)
        h2, h4 = torch.empty(k, rows, 32, dtype=dt), torch.empty(k, n, 64, dtype=dt)
        # the lambdas run inside interleaved() in this iteration: binding the loop's tensors late is meant
        t = interleaved({"convert h1": lambda: h1_32.to(dt),  # noqa: B023
                         "layer 2 (vehicles)": lambda: torch.baddbmm(b2, h1, w2, out=h2),  # noqa: B023
                         "head layer 2": lambda: torch.baddbmm(b4, h3, w4, out=h4)}, rounds, 10)  # noqa: B023
        out.update({f"{k_} {name}": v for k_, v in t.items()})
    return out


def time_split(rng: np.random.Generator, n: int = 300) -> dict[str, float]:
    """Seconds per update in each part of a K=10 update as a run does it (prior outputs from
    the batch), by wrapping the parts with timers; the rest is glue (checks, tensor wrapping,
    counters)."""
    agent = EnsembleAgent(AgentConfig(torch_threads=1))
    run = Cycle(agent.update, with_prior(agent, make_batches(rng, 10, 32, 4)))
    for _ in range(30):
        run()
    spent: dict[str, float] = {}

    def timed(name, fn):
        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
        return wrapper

    passes = agent._passes_for(32)
    for role, mp in passes.items():
        mp.forward = timed(f"forward, {role} pass", mp.forward)
    passes["online"].backward = timed("backward (online pass, s only)", passes["online"].backward)
    patched = [(kernels, "double_dqn_loss", "Double-DQN loss kernel"), (adam_step, "adam_step", "Adam (compiled)")]
    originals = [getattr(mod, name) for mod, name, _ in patched]
    for mod, name, label in patched:
        setattr(mod, name, timed(label, getattr(mod, name)))
    try:
        t0 = time.perf_counter()
        for _ in range(n):
            run()
        total = time.perf_counter() - t0
    finally:
        for (mod, name, _), fn in zip(patched, originals):
            setattr(mod, name, fn)
    out = {name: v / n for name, v in spent.items()}
    out["glue"] = total / n - sum(out.values())
    out["total"] = total / n
    return out


def present_rows(obs: np.ndarray) -> int:
    return int((obs[..., spaces.MASK] != 0).sum())


def update_flops(b: SampledBatch) -> dict[str, float]:
    """Floating-point operations of one K=10 update on batch b, counted as 2 per multiply-add of
    the dense layers on the present vehicles: target on s', online on s' and s, and the backward
    on s (weight and input gradients of every layer; dense-equivalent: the fast path's compaction
    skips the rows that won no channel).  Split by layer shape: the vehicle layers and the head."""
    hv, hid, na = spaces.HIDDEN_VEHICLE, spaces.HIDDEN, spaces.N_HEAD
    veh_row = 2 * (spaces.N_VEHICLE_FEATURES * hv + hv * hv)              # layer 1 + layer 2 per vehicle row
    head_state = 2 * ((hv + spaces.N_EGO_FEATURES) * hid + hid * hid + hid * na)
    r_s, r_next, states = present_rows(b.obs), present_rows(b.next_obs), b.obs.shape[0] * b.obs.shape[1]
    forward_veh = veh_row * (2 * r_next + r_s)                        # target + online on s'; online on s
    forward_head = head_state * 3 * states
    backward_veh, backward_head = 2 * veh_row * r_s, 2 * head_state * states
    return {"vehicle layers": forward_veh + backward_veh, "head layers": forward_head + backward_head}


def matmul_rates(rounds: int) -> dict[str, float]:
    """This core's fp32 batched-matmul rate (FLOP/s, torch at 1 thread) at the update's shapes:
    [10, ~900, 32] x [10, 32, 32] (vehicle layer 2) and [10, 64, 64] x [10, 64, 64] (head)."""
    k = 10
    a_v, w_v, o_v = torch.rand(k, 900, 32), torch.rand(k, 32, 32), torch.empty(k, 900, 32)
    a_h, w_h, o_h = torch.rand(k, 64, 64), torch.rand(k, 64, 64), torch.empty(k, 64, 64)
    t = interleaved({"vehicle": lambda: torch.bmm(a_v, w_v, out=o_v),
                     "head": lambda: torch.bmm(a_h, w_h, out=o_h)}, rounds, 20)
    return {"vehicle layers": 2 * k * 900 * 32 * 32 / t["vehicle"], "head layers": 2 * k * 64 * 64 * 64 / t["head"]}


def bf16_accuracy(rng: np.random.Generator, n_updates: int) -> dict[str, float]:
    """Train the K=10 ensemble until c_v is near 0.01 on its data, then compare c_v of an fp32
    and a bf16-autocast forward on the same states."""
    agent = EnsembleAgent(AgentConfig(lr=1e-3))
    data = realistic_obs(rng, 4000)
    for _ in range(n_updates):
        idx = rng.integers(0, len(data), (10, 32))
        obs, a = data[idx], rng.integers(0, 10, (10, 32))
        agent.update(SampledBatch(obs=obs, action=a, reward=(60 + 10 * obs[..., 1] + 0.5 * a).astype(np.float32),
                                  next_obs=obs, terminated=np.ones((10, 32), bool),
                                  weight_version=np.zeros((10, 32), np.int64), index=idx))
    states = torch.from_numpy(data[:500])
    out = {}
    for name, on in (("fp32", False), ("bf16", True)):
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=on):
            q = (net.forward_shared(agent.online_params(), states).float()
                 + agent.beta * net.forward_shared(agent.prior_params(), states).float())
        out[name] = q.numpy().astype(np.float64)
    c32, c16 = ensemble_stats(out["fp32"])[2], ensemble_stats(out["bf16"])[2]
    return {"median c_v (fp32)": float(np.median(c32)), "mean |c_v bf16 - c_v fp32|": float(np.abs(c16 - c32).mean()),
            "max |c_v bf16 - c_v fp32|": float(np.abs(c16 - c32).max()),
            "max |Q bf16 - Q fp32| / |Q|": float((np.abs(out["bf16"] - out["fp32"]) / np.abs(out["fp32"])).max()),
            "share of (state, action) where c_v < 0.02 flips": float(((c16 < 0.02) != (c32 < 0.02)).mean()),
            "share of states where argmax mean Q changes": float(
                (out["bf16"].mean(1).argmax(-1) != out["fp32"].mean(1).argmax(-1)).mean())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer rounds (~20 s)")
    parser.add_argument("--loop", action="store_true", help="also the learner process: a + b*m (bench_learner_loop.py)")
    parser.add_argument("--before", help="with --loop: a worktree of the earlier code with its own .venv")
    args = parser.parse_args(argv)
    rounds, per = (4, 8) if args.quick else (10, 15)
    rng = np.random.default_rng(0)
    threads_before = torch.get_num_threads()
    res = {th: update_timings(th, rng, rounds, per) for th in (1, 2)}
    init_learner_process(AgentConfig(torch_threads=1))          # the rest: a 1-thread learner process
    print("\n## ms per update (median), batch 32 per member")
    print("| variant | 1 thread | 2 threads |\n| --- | --- | --- |")
    for name in res[1]:
        print(f"| {name} | {res[1][name] * 1e3:.2f} | {res[2][name] * 1e3:.2f} |")
    for th in (1, 2):
        r = res[th]
        run, computed = r[RUN], r["K=10 RPF, fast path, prior computed in the pass"]
        autograd = r["K=10 RPF, autograd stacked (reference), fp32"]
        print(f"\n{th} thread(s): K=10 / K=1 DQN same code = {run / r['K=1 DQN, fast path (same code)']:.2f}x; "
              f"K=10 / CleanRL-style DQN = {run / r[CLEANRL]:.2f}x; "
              f"K=10 fast / autograd reference = {computed / autograd:.2f}x; "
              f"bf16 autocast / fp32 (autograd) = {r['K=10 RPF, autograd stacked, bf16 autocast'] / autograd:.2f}x; "
              f"prior outputs from the batch save {(computed - run) * 1e3:.2f} ms ({(computed - run) / computed:.0%}); "
              f"the target helper saves the learner {(run - r[HELPED]) * 1e3:.2f} ms more "
              f"({(run - r[HELPED]) / run:.0%}); "
              f"compiled Adam / torch's fused Adam (whole update) = "
              f"{run / r['K=10 RPF, fast path, prior outputs given, torch' + chr(39) + 's fused Adam']:.2f}x")
    print("\n## acting latency, and the learner's legal-action masks (median)")
    for name, t in acting_timings(rng, rounds).items():
        print(f"| {name} | {t * 1e6:.1f} us |")
    print("\n## where a K=10 update's time goes (1 thread, as in a run), us per update")
    split = time_split(rng)
    for name, t in split.items():
        print(f"| {name} | {t * 1e6:.0f} |")
    flops = update_flops(with_prior(EnsembleAgent(AgentConfig()), make_batches(rng, 10, 32, 1))[0])
    rates = matmul_rates(rounds)
    bound = sum(flops[p] / rates[p] for p in flops)
    print("\n## the physical limit: the update's FLOPs over this core's fp32 matmul rate at its shapes (1 thread)")
    print("| part | MFLOP per update | matmul rate, GFLOP/s | seconds at that rate, us |\n| --- | --- | --- | --- |")
    for part in flops:
        print(f"| {part} | {flops[part] / 1e6:.1f} | {rates[part] / 1e9:.0f} "
              f"| {flops[part] / rates[part] * 1e6:.0f} |")
    print(f"update {split['total'] * 1e6:.0f} us = {split['total'] / bound:.1f}x the arithmetic bound of "
          f"{bound * 1e6:.0f} us "
          f"({bound / split['total']:.0%} of the limit); the remainder is the non-matmul kernels (layer 1, pool, "
          f"their backward, loss, Adam), dispatch and memory traffic between the passes")
    print("\n## bf16 (AMX) vs fp32, the fast path's matmuls (K=10, ~1,000 vehicle rows, 64 states), median us")
    kern = bf16_kernels(rounds)
    for op in ("convert h1", "layer 2 (vehicles)", "head layer 2"):
        print(f"| {op} | fp32 {kern[op + ' fp32'] * 1e6:.0f} | bf16 {kern[op + ' bf16'] * 1e6:.0f} |")
    print("\n## bf16 vs fp32 forward, c_v on trained ensemble (K=10, beta=50), 500 realistic states")
    acc = bf16_accuracy(rng, 400 if args.quick else 1000)
    for name, v in acc.items():
        print(f"| {name} | {v:.5f} |")
    for th in (1, 2):
        r = res[th]
        k10, helped, plain = r[RUN], r[HELPED], r[CLEANRL]
        print(f"\nverdict ({th} thread(s)): K=10 update on the learner's core {helped * 1e3:.2f} ms (target pass in "
              f"the helper) = {helped / plain:.2f}x a single-network DQN update (CleanRL style) [target <= 0.6x: "
              f"{'met' if helped <= 0.6 * plain else 'NOT met'}]; the whole update in one process {k10 * 1e3:.2f} ms "
              f"= {k10 / plain:.2f}x; {helped / r['K=1 DQN, fast path (same code)']:.2f}x the K=1 run of the same "
              f"fast path")
        print(f"verdict ({th} thread(s)), learner.shards = 2: the update on each learner's core "
              f"{r[SHARD] * 1e3:.2f} ms (K=5, target pass in the helper) = {r[SHARD] / plain:.2f}x a "
              f"single-network DQN update "
              f"[target <= 0.6x: {'met' if r[SHARD] <= 0.6 * plain else 'NOT met'}]")
    print(f"bf16: {'not used' if acc['max |c_v bf16 - c_v fp32|'] > 0.001 else 'accurate enough'} "
          f"(max c_v error {acc['max |c_v bf16 - c_v fp32|']:.4f} vs the 0.01 level)")
    for name in [n for n in res[1] if "torch path" in n]:
        print(f"{name}: {res[1][name] * 1e3:.2f} ms = {res[1][name] / res[1][RUN]:.2f}x the fast path (1 thread)")
    torch.set_num_threads(threads_before)
    if args.loop:
        print("\n## the learner process: CPU per update against members, a + b*m (bench_learner_loop.py)", flush=True)
        loop = [sys.executable, str(Path(__file__).with_name("bench_learner_loop.py"))]
        subprocess.run(loop + (["--before", args.before] if args.before else []), check=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
