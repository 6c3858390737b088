"""Evaluation's inputs and outputs: the run's config, the cached SUMO-driver returns, and the
CSV/JSON files written into the run directory (whose layout is common/run_dir.py's).
A checkpoint's acting weights are read by policy/acting_checkpoint.read_acting_checkpoint.
"""
from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import logging
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from rpf.common.atomic import atomic_write
from rpf.common.config import EnvConfig, RunConfig, load_config
from rpf.common.run_dir import RunDir, nominal_transitions

log = logging.getLogger(__name__)
CACHE_VERSION = 1
# The modules whose code decides the SUMO driver's returns: a change to any of them
# invalidates the cache (the digest covers their text).
_RETURN_SOURCES = ("highway/env.py", "highway/observation.py", "highway/scenario.py", "highway/sumo_net.py",
                   "evaluation/sumo_driver.py")


def resolve_config(run_dir: RunDir | None, config_path: str | None, overrides: list[str]) -> RunConfig:
    """--config if given, else RUN_DIR/config.toml if present, else defaults; then --set."""
    if config_path is None and run_dir is not None and run_dir.config.exists():
        config_path = str(run_dir.config)
    elif config_path is None:
        log.warning("no config.toml in %s and no --config: using the default config",
                    run_dir.root if run_dir else None)
    return load_config(config_path, overrides)


# ------------------------------------------------------------------ SUMO-driver cache
def _code_digest() -> str:
    h = hashlib.sha256()
    top = Path(__file__).resolve().parents[1]           # the folder holding the rooms
    for name in _RETURN_SOURCES:
        h.update((top / name).read_bytes())
    return h.hexdigest()


def sumo_cache_key(env_cfg: EnvConfig, seeds: Iterable[int]) -> str:
    blob = json.dumps({"version": CACHE_VERSION, "env": dataclasses.asdict(env_cfg),
                       "seeds": [int(s) for s in seeds], "code": _code_digest()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def sumo_driver_returns(env_cfg: EnvConfig, seeds: Iterable[int], cache_dir: Path,
                        progress: bool = False) -> dict[int, float]:
    """The SUMO driver's return on each seed, computed once and cached as JSON in `cache_dir`.
    Opens its own env: call it while no other HighwayEnv is open in this process."""
    from rpf.evaluation.sumo_driver import run_sumo_driver_episodes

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


def read_history(path: Path) -> list[dict[str, str]]:
    """Complete rows of history.csv (a row cut short by a crash is dropped).  Here, not in
    eval_watch, so that the launcher can read it without importing SUMO."""
    if not path.exists():
        return []
    return [r for r in read_csv(path) if r.get("checkpoint") and None not in r.values()]


def one_per_point(rows: Iterable[dict[str, str]], interval: int | None = None) -> dict[tuple[int, str], dict[str, str]]:
    """history.csv rows by (nominal evaluation point, policy), in point order: of two rows at one
    point (a checkpoint written at a stop or update-triggered beside the interval's) the one of
    fewer transitions, nearest the point.  The point is common/run_dir.nominal_transitions of the
    row's transitions with `interval` where given, else the row's nominal_transitions column."""
    kept: dict[tuple[int, str], dict[str, str]] = {}
    for r in sorted(rows, key=lambda r: to_float(r.get("transitions"))):
        t = to_float(r.get("transitions") if interval else (r.get("nominal_transitions") or r.get("transitions")))
        if math.isnan(t):
            continue
        point = nominal_transitions(int(t), interval) if interval else int(t)
        kept.setdefault((point, r.get("policy", "greedy")), r)
    return {k: kept[k] for k in sorted(kept)}


def to_float(value: Any) -> float:
    """A CSV cell as float: '' / 'nan' / unparsable -> NaN."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan
