"""Evaluation's inputs and outputs: checkpoints, the run's config, the cached SUMO-driver
returns, and the CSV/JSON files written into the run directory.

Run directory layout (the training run writes the first two):
    RUN_DIR/config.toml                     resolved config (common/config.save_config)
    RUN_DIR/checkpoints/ckpt_<transitions:010d>.pt
    RUN_DIR/eval/sumo_driver_<digest>.json  SUMO driver's returns, keyed by EnvConfig + seeds + code
    RUN_DIR/eval/<ckpt stem>/<policy>/{summary.json, episodes.csv, steps.csv}
    RUN_DIR/eval/history.csv                one row per evaluated checkpoint (--watch)
    RUN_DIR/ood/<case>_<agent>.{json,csv}   out-of-distribution runs (actors/ood_scenarios.py)
    RUN_DIR/figures/*.png, *.gif            rpf-eval --figures
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from rpf.common.atomic import atomic_write
from rpf.common.config import AgentConfig, EnvConfig, RunConfig, load_config
from rpf.learner.checkpoint import CheckpointError, load_checkpoint, read_checkpoint

log = logging.getLogger(__name__)
CHECKPOINT_RE = re.compile(r"^ckpt_(\d+)\.pt$")
CACHE_VERSION = 1
# The modules whose code decides the SUMO driver's returns: a change to any of them
# invalidates the cache (the digest covers their text).
_RETURN_SOURCES = ("highway_env.py", "scenario.py", "sumo_net.py", "sumo_driver.py")


@dataclass
class LoadedCheckpoint:
    path: Path
    net: Any                       # learner/policy.ActingNetwork
    algo: str
    k: int
    transitions: int | None
    updates: int
    seed: int | None
    extra: dict[str, Any]


def transitions_from_name(path: Path) -> int | None:
    m = CHECKPOINT_RE.match(path.name)
    return int(m.group(1)) if m else None


def load_policy_checkpoint(path: str | Path) -> LoadedCheckpoint:
    """The acting ensemble of a learner checkpoint (algo and K from the checkpoint itself).
    CheckpointError names the file when it is missing, corrupt or does not fit."""
    from rpf.learner.agent import EnsembleAgent
    from rpf.learner.policy import ActingNetwork

    path = Path(path)
    data = read_checkpoint(path)
    state = data.get("agent")
    if not isinstance(state, dict) or state.get("algo") not in ("rpf", "dqn"):
        raise CheckpointError(f"checkpoint {path} has no agent state with algo 'rpf' or 'dqn'")
    k, beta = state.get("k"), state.get("beta")
    if not isinstance(k, int) or k < 1 or not isinstance(beta, (int, float)):
        raise CheckpointError(f"checkpoint {path}: bad ensemble size k={k!r} or beta={beta!r}")
    cfg = AgentConfig(algo=state["algo"], n_members=k, prior_scale=float(beta) if beta else 50.0,
                      prior_cache=False, torch_threads=1)
    agent = EnsembleAgent(cfg)
    extra = load_checkpoint(path, agent, restore_rng=False)
    net = ActingNetwork(agent.acting_state())
    transitions = extra.get("transitions", transitions_from_name(path))
    return LoadedCheckpoint(path=path, net=net, algo=cfg.algo, k=agent.k,
                            transitions=None if transitions is None else int(transitions),
                            updates=int(extra.get("updates", agent.updates)),
                            seed=extra.get("seed"), extra=dict(extra))


def run_dir_of_checkpoint(path: str | Path) -> Path | None:
    """RUN_DIR for RUN_DIR/checkpoints/ckpt_*.pt, else None."""
    p = Path(path).resolve()
    return p.parent.parent if p.parent.name == "checkpoints" else None


def resolve_config(run_dir: Path | None, config_path: str | None, overrides: list[str]) -> RunConfig:
    """--config if given, else RUN_DIR/config.toml if present, else defaults; then --set."""
    if config_path is None and run_dir is not None and (run_dir / "config.toml").exists():
        config_path = str(run_dir / "config.toml")
    elif config_path is None:
        log.warning("no config.toml in %s and no --config: using the default config", run_dir)
    return load_config(config_path, overrides)


def list_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(transitions, path) of RUN_DIR/checkpoints/ckpt_*.pt, oldest first."""
    d = run_dir / "checkpoints"
    if not d.is_dir():
        return []
    found = [(transitions_from_name(p), p) for p in d.iterdir()]
    return sorted((t, p) for t, p in found if t is not None)


# ------------------------------------------------------------------ SUMO-driver cache
def _code_digest() -> str:
    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    for name in _RETURN_SOURCES:
        h.update((here / name).read_bytes())
    return h.hexdigest()


def sumo_cache_key(env_cfg: EnvConfig, seeds: Iterable[int]) -> str:
    blob = json.dumps({"version": CACHE_VERSION, "env": dataclasses.asdict(env_cfg),
                       "seeds": [int(s) for s in seeds], "code": _code_digest()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def sumo_driver_returns(env_cfg: EnvConfig, seeds: Iterable[int], cache_dir: Path,
                        progress: bool = False) -> dict[int, float]:
    """The SUMO driver's return on each seed, computed once and cached as JSON in `cache_dir`.
    Opens its own env: call it while no other HighwayEnv is open in this process."""
    from rpf.actors.sumo_driver import run_sumo_driver_episodes

    seeds = [int(s) for s in seeds]
    path = Path(cache_dir) / f"sumo_driver_{sumo_cache_key(env_cfg, seeds)}.json"
    if path.exists():
        try:
            data = json.loads(path.read_text())
            returns = {int(k): float(v) for k, v in data["returns"].items()}
            if sorted(returns) == sorted(seeds):
                return returns
            log.warning("SUMO-driver cache %s holds other seeds; recomputing", path)
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            log.warning("SUMO-driver cache %s is unreadable (%s); recomputing", path, e)
    results = run_sumo_driver_episodes(seeds, env_cfg, progress=progress)
    if len(results) != len(seeds):
        raise RuntimeError(f"SUMO driver ran {len(results)} of {len(seeds)} episodes")
    returns = {r.seed: r.ret for r in results}
    write_json(path, {"env": dataclasses.asdict(env_cfg), "seeds": seeds,
                      "returns": {str(k): v for k, v in returns.items()},
                      "collisions": [r.seed for r in results if r.collision]})
    log.info("SUMO driver: mean return %.4f over %d episodes (cached in %s)",
             sum(returns.values()) / len(returns), len(returns), path)
    return returns


# ------------------------------------------------------------------------ writing
def json_ready(value: Any) -> Any:
    """JSON without NaN/inf tokens (not standard JSON): they become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if hasattr(value, "item") and callable(value.item):      # numpy scalars
        return json_ready(value.item())
    return value


def write_json(path: Path, data: Any) -> None:
    """Write-then-rename, so a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "w", durable=False) as f:
        f.write(json.dumps(json_ready(data), indent=1, allow_nan=False))


def write_csv(path: Path, rows: list[dict[str, Any]], columns: list[str] | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = columns or (list(rows[0]) if rows else [])
    with atomic_write(path, "w", durable=False, newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def to_float(value: Any) -> float:
    """A CSV cell as float: '' / 'nan' / unparsable -> NaN."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan
