"""Every path under a run directory, in one place.

Why one module: the learner writes checkpoints and status, the replay service its snapshot,
the evaluator its results, the launcher the logs and the resolved config, and each reads
some of the others' files.  If each built its own paths (or its own checkpoint-name regex),
a rename in one would silently break another.  All of them ask `RunDir`.

    RUN_DIR/config.toml                          resolved config (what the run used)
    RUN_DIR/logs/<process>.log                   one log per process
    RUN_DIR/load.log                             the machine's load beside the run (results/load_log.py)
    RUN_DIR/checkpoints/ckpt_<transitions:010d>.pt    the whole ensemble (a sharded run's: assembled)
    RUN_DIR/checkpoints/shards/ckpt_<T>.shard<i>of<N>.pt   learner shard i's members (wire/shards.py)
    RUN_DIR/replay/snapshot.bin                  the replay service's snapshot
    RUN_DIR/episodes.csv                         every training episode (the learner writes it)
    RUN_DIR/status/<role>.json                   live counters (status/learner.json)
    RUN_DIR/status/<role>.ready                  written by a service once it serves (launcher's readiness check)
    RUN_DIR/status/c_v_safe.json                 the run's newest c_v_safe calibration (policy/threshold.py)
    RUN_DIR/checkpoints/<stem>.c_v_safe.json     a checkpoint's calibration, beside it
    RUN_DIR/eval/history.csv                     one row per evaluated checkpoint (rpf-eval --watch)
    RUN_DIR/eval/<checkpoint stem>/<policy>/     summary.json, episodes.csv, steps.csv
    RUN_DIR/eval/sumo_driver_<digest>.json       the SUMO driver's cached returns
    RUN_DIR/ood/<case>_<agent>.{json,csv}        out-of-distribution runs
    RUN_DIR/figures/*.png, *.gif                 rpf-eval --figures
    RUN_DIR/tb/events.out.tfevents.*             TensorBoard: the learner's and the evaluator's curves
"""
from __future__ import annotations

import re
from pathlib import Path

CHECKPOINT_RE = re.compile(r"^ckpt_(\d+)\.pt$")
SHARD_CHECKPOINT_RE = re.compile(r"^ckpt_(\d+)\.shard(\d+)of(\d+)\.pt$")


def checkpoint_name(transitions: int) -> str:
    """The file name of the checkpoint taken at `transitions` (zero-padded, so names sort)."""
    if transitions < 0:
        raise ValueError(f"transitions must be >= 0, got {transitions}")
    return f"ckpt_{int(transitions):010d}.pt"


def transitions_of_checkpoint(path: str | Path) -> int | None:
    """The transition count in a checkpoint's file name, or None if it is not one."""
    m = CHECKPOINT_RE.match(Path(path).name)
    return int(m.group(1)) if m else None


def nominal_transitions(transitions: int, interval: int) -> int:
    """The evaluation point a checkpoint belongs to: the multiple of the checkpoint/evaluation
    interval at or below its exact count (SPEC §5), so runs of different seeds, whose
    checkpoints fall a few transitions apart, line up point by point."""
    if interval <= 0:
        raise ValueError(f"the evaluation interval must be positive, got {interval}")
    return int(transitions) // int(interval) * int(interval)


class RunDir:
    """The layout of one run directory (paths only; nothing is created until asked)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"RunDir({str(self.root)!r})"

    @classmethod
    def of_checkpoint(cls, path: str | Path) -> RunDir | None:
        """The run a checkpoint belongs to (RUN_DIR/checkpoints/ckpt_*.pt), else None."""
        p = Path(path).resolve()
        return cls(p.parent.parent) if p.parent.name == "checkpoints" else None

    # --- the launcher's -------------------------------------------------------------
    @property
    def config(self) -> Path:
        return self.root / "config.toml"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    def log(self, process: str) -> Path:
        return self.logs / f"{process}.log"

    @property
    def load_log(self) -> Path:
        """The load average a minute beside the run (results/load_log.py; wall_time.py reads it)."""
        return self.root / "load.log"

    # --- the learner's --------------------------------------------------------------
    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    def checkpoint(self, transitions: int) -> Path:
        return self.checkpoints / checkpoint_name(transitions)

    def list_checkpoints(self) -> list[tuple[int, Path]]:
        """(transitions, path) of every checkpoint, oldest first."""
        if not self.checkpoints.is_dir():
            return []
        found = ((transitions_of_checkpoint(p), p) for p in self.checkpoints.iterdir())
        return sorted((t, p) for t, p in found if t is not None)

    def latest_checkpoint(self) -> Path | None:
        found = self.list_checkpoints()
        return found[-1][1] if found else None

    @property
    def shard_checkpoints(self) -> Path:
        """Learner shards' own checkpoints (each its members); the whole ensemble's, assembled from
        a complete set of one transition count, is an ordinary checkpoint in `checkpoints`."""
        return self.checkpoints / "shards"

    def shard_checkpoint(self, transitions: int, shard: int, shards: int) -> Path:
        return self.shard_checkpoints / checkpoint_name(transitions).replace(".pt", f".shard{shard}of{shards}.pt")

    def list_shard_checkpoints(self, shards: int) -> dict[int, dict[int, Path]]:
        """transitions -> {shard index: path} of the parts of an N-shard run, oldest first."""
        out: dict[int, dict[int, Path]] = {}
        if not self.shard_checkpoints.is_dir():
            return out
        for p in self.shard_checkpoints.iterdir():
            m = SHARD_CHECKPOINT_RE.match(p.name)
            if m and int(m.group(3)) == shards:
                out.setdefault(int(m.group(1)), {})[int(m.group(2))] = p
        return dict(sorted(out.items()))

    @property
    def episodes_csv(self) -> Path:
        return self.root / "episodes.csv"

    @property
    def status_dir(self) -> Path:
        return self.root / "status"

    def status(self, role: str) -> Path:
        return self.status_dir / f"{role}.json"

    @property
    def tb_dir(self) -> Path:
        """TensorBoard event files (common/tensorboard_log.py): `tensorboard --logdir runs`."""
        return self.root / "tb"

    @property
    def c_v_safe(self) -> Path:
        """The run's newest c_v_safe calibration (written by the evaluator, broadcast by the learner)."""
        return self.status_dir / "c_v_safe.json"

    def ready_marker(self, role: str) -> Path:
        return self.status_dir / f"{role}.ready"

    # --- the replay service's --------------------------------------------------------
    @property
    def snapshot(self) -> Path:
        return self.root / "replay" / "snapshot.bin"

    # --- the evaluator's --------------------------------------------------------------
    @property
    def eval_dir(self) -> Path:
        return self.root / "eval"

    @property
    def eval_history(self) -> Path:
        return self.eval_dir / "history.csv"

    @property
    def history(self) -> Path:
        """The evaluations to read: the live eval/history.csv, or where a run is kept under
        results/runs/ (history.csv beside config.toml, results/in_progress.py), that copy; so
        that the tables read a finished run's kept curves and a live run's alike."""
        kept = self.root / "history.csv"
        return kept if kept.is_file() and not self.eval_history.is_file() else self.eval_history

    @property
    def ood_dir(self) -> Path:
        return self.root / "ood"

    @property
    def figures_dir(self) -> Path:
        return self.root / "figures"
