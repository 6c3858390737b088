"""Process-wide setup of a learner process, done once at its entry (Sample Factory's
`init_learner_process`).

Why here and not in `EnsembleAgent.__init__`: every setting below belongs to the whole
process, not to one agent: torch's intra-op thread count, glibc's allocator thresholds, the
CPU's denormal mode, numba's loaded kernels.  Set from a constructor they would leak into
whatever else runs in the process (tests, a benchmark comparing thread counts, a second agent
built for evaluation) and the last constructor called would win.  The process's `main`
(learner/learner_worker.py, bench/bench_learner.py) calls `init_learner_process` once, first,
so the process that owns these settings is the one that says so.
"""
from __future__ import annotations

import ctypes
import ctypes.util

import torch

from rpf.common.config import AgentConfig
from rpf.learner import fast_pass


def keep_freed_memory() -> bool:
    """Ask glibc to serve allocations up to 32 MB from its heap and not to return freed
    memory to the OS.  Why: by default every tensor over 128 KB is a fresh mmap, and the page
    faults on first touch cost ~1.5 us per 4 KB: measured, 40% of a K=10 update.  Process-wide,
    like torch.set_num_threads; a no-op returning False where glibc's mallopt is absent."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(mallopt(m_mmap_threshold, 32 * 1024 * 1024)) and bool(mallopt(m_trim_threshold, 1 << 30))


# torch.optim.Optimizer's methods that torch wraps with torch._disable_dynamo
_DYNAMO_WRAPPED = ("add_param_group", "state_dict", "load_state_dict", "zero_grad")


def skip_dynamo_import() -> int:
    """Keep torch.optim from importing torch._dynamo, a compiler this project never runs.

    Why: torch wraps Optimizer.add_param_group, state_dict, load_state_dict and zero_grad with
    torch._disable_dynamo, whose wrapper imports torch._dynamo on its first call and caches the
    "disabled" function as `__dynamo_disable` on the wrapped one.  So constructing the learner's
    torch.optim.Adam imported it: ~40% of a learner's start (bench/bench_learner_start.py), paid
    again by every restart after a kill, by the target helper, by every test's learner.  Marking
    each wrapped function as its own disabled version makes the wrapper call it directly: what
    disabling dynamo means where nothing is compiled (nothing in the learner is; torch.compile
    is never called).  Process-wide; harmless where a torch release wraps differently (nothing
    found to mark: the import just happens).  Returns how many methods it marked."""
    marked = 0
    for name in _DYNAMO_WRAPPED:
        inner = getattr(getattr(torch.optim.Optimizer, name, None), "__wrapped__", None)
        if inner is not None:
            if getattr(inner, "__dynamo_disable", None) is None:
                setattr(inner, "__dynamo_disable", inner)
            marked += 1
    return marked


def init_learner_process(cfg: AgentConfig) -> None:
    """Set up this process for learner updates: cfg.torch_threads intra-op threads, glibc
    keeping freed memory, denormals flushed to zero, torch._dynamo left unimported (skip_dynamo_import),
    every learner kernel loaded.

    Call once at the process entry, before building an EnsembleAgent; calling it again is
    harmless (the kernels are loaded once).  Raises ValueError if cfg.torch_threads < 1."""
    if cfg.torch_threads < 1:
        raise ValueError(f"agent.torch_threads must be >= 1, got {cfg.torch_threads}")
    torch.set_num_threads(cfg.torch_threads)
    keep_freed_memory()
    # Tiny values (Adam moments, near-zero activations) flush to 0 instead of taking the slow
    # denormal path; ~+10% updates/s in bench_system.
    torch.set_flush_denormal(True)
    skip_dynamo_import()
    # Compile (first time on a machine, ~5 s) or load from numba's disk cache, so the first
    # update is not the one that pays.
    fast_pass.warm_up()
