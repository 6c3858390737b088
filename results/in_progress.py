"""Commit a long run's curves while it is still going (the guide: results as they arrive).

    .venv/bin/python results/in_progress.py runs/rpf_seed0 [...] [--resumable] [--figures DIR]
    .venv/bin/python results/in_progress.py --restore results/runs/rpf_seed0 runs/rpf_seed0

Per run: eval/history.csv, config.toml and a training curve (episodes.csv per 50,000
transitions) go to results/runs/<run name>/ (the shipped models change only with
make_results.py); prints the evaluation table RESULTS.md quotes (one row per nominal evaluation
point; a stop-and-resume adds an extra row at the stop's transition count).

--figures DIR draws the curves over training of the runs given, side by side (the learning curves,
c_v of the chosen action, value calibration: evaluation/figures.py, as make_results.py draws them
for finished runs).

--resumable also keeps the run's newest checkpoint (and its c_v_safe calibration), episodes.csv and
the launcher's log (logs/train.log) there, ~2 MB, so that a session on another machine can go on
with the run: --restore copies them into a run directory, and `rpf-train --resume` (or
rpf-reproduce) continues from the checkpoint, its log going on where it was (wall_time.py sums the
starts of every machine).  A run's load.log (results/load_log.py) is kept beside history.csv with
or without --resumable, and --restore puts it back too.
What does not travel is the replay buffer (a full one is ~1 GB): the resumed run starts with an
empty replay, which refills to replay.learning_starts before the learner trains again.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from rpf.common.config import load_config
from rpf.common.run_dir import RunDir
from rpf.evaluation.figures import curves_over_training
from rpf.evaluation.outputs import one_per_point, read_history, write_csv
from rpf.learner.episode_log import training_curve
from rpf.policy.threshold import calibration_path

RESULTS = Path(__file__).resolve().parent
LAUNCHER_LOG = "train"          # logs/train.log: the launcher's, read by wall_time.py


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories (with --restore: FROM TO)")
    p.add_argument("--every", type=int, default=250_000, help="table rows every this many nominal transitions")
    p.add_argument("--resumable", action="store_true", help="keep the newest checkpoint and episodes.csv too")
    p.add_argument("--restore", action="store_true", help="copy a kept run (FROM) into a run directory (TO)")
    p.add_argument("--out", type=Path, default=RESULTS / "runs", help="where the runs go (default: results/runs)")
    p.add_argument("--figures", type=Path, help="draw the curves over training of these runs into DIR")
    args = p.parse_args(argv)
    if args.restore:
        return restore(Path(args.runs[0]), Path(args.runs[1]))
    for run in map(Path, args.runs):
        layout = RunDir(run)
        if not layout.eval_history.is_file():
            print(f"{run}: no eval/history.csv", file=sys.stderr)
            return 1
        out = args.out / run.name
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(layout.eval_history, out / "history.csv")
        shutil.copy(layout.config, out / "config.toml")
        write_csv(out / "training_curve.csv", training_curve(layout.episodes_csv, 50_000))
        if layout.load_log.is_file():
            shutil.copy(layout.load_log, out / layout.load_log.name)
        if args.resumable:
            keep_resumable(layout, out)
        rows = [r for r in read_history(layout.eval_history) if r["policy"] == "greedy"]
        by_nominal = {n: r for (n, _), r in one_per_point(rows).items()}       # the earlier of a point
        print(f"\n{run.name}: {len(rows)} evaluations, newest at {int(rows[-1]['transitions']):,} transitions")
        print("| transitions | collision-free | normalised return | c_v mean | c_v p99 |")
        print("| --- | --- | --- | --- | --- |")
        for n, r in sorted(by_nominal.items()):
            if n % args.every == 0 or n == max(by_nominal):
                print(f"| {n:,} | {float(r['collision_free_share']):.2f} | {float(r['normalised_return']):.3f} "
                      f"| {float(r['cv_mean']):.3f} | {float(r['cv_p99']):.3f} |")
    if args.figures:
        runs = list(map(Path, args.runs))
        for path in curves_over_training(runs, args.figures, load_config(RunDir(runs[0]).config)):
            print(f"figure {path}")
    return 0



def keep_resumable(layout: RunDir, out: Path) -> None:
    """The newest checkpoint (and calibration), episodes.csv and the launcher's log into out/resume/,
    replacing older ones."""
    ckpt = layout.latest_checkpoint()
    if ckpt is None:
        return
    keep = out / "resume"
    keep.mkdir(exist_ok=True)
    for old in keep.glob("ckpt_*"):
        old.unlink()
    shutil.copy(ckpt, keep / ckpt.name)
    if calibration_path(ckpt).is_file():
        shutil.copy(calibration_path(ckpt), keep / calibration_path(ckpt).name)
    shutil.copy(layout.episodes_csv, keep / "episodes.csv")
    shutil.copy(layout.config, keep / "config.toml")
    if layout.log(LAUNCHER_LOG).is_file():
        shutil.copy(layout.log(LAUNCHER_LOG), keep / f"{LAUNCHER_LOG}.log")
    print(f"{layout.root.name}: resumable from {ckpt.name} in {keep}")


def restore(kept: Path, run: Path) -> int:
    """A kept run (kept/history.csv, kept/resume/) back into the run directory `run`."""
    src = kept / "resume"
    ckpts = sorted(src.glob("ckpt_*.pt"))
    if not ckpts:
        print(f"{src}: no checkpoint kept (in_progress.py --resumable keeps one)", file=sys.stderr)
        return 1
    layout = RunDir(run)
    if layout.latest_checkpoint() is not None:
        print(f"{run} holds a run already: not overwritten", file=sys.stderr)
        return 1
    layout.checkpoints.mkdir(parents=True, exist_ok=True)
    layout.eval_history.parent.mkdir(parents=True, exist_ok=True)
    for f in src.glob("ckpt_*"):
        shutil.copy(f, layout.checkpoints / f.name)
    shutil.copy(src / "config.toml", layout.config)
    shutil.copy(src / "episodes.csv", layout.episodes_csv)
    shutil.copy(kept / "history.csv", layout.eval_history)
    if (src / f"{LAUNCHER_LOG}.log").is_file():
        layout.logs.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / f"{LAUNCHER_LOG}.log", layout.log(LAUNCHER_LOG))
    if (kept / layout.load_log.name).is_file():
        shutil.copy(kept / layout.load_log.name, layout.load_log)
    print(f"{run}: restored from {ckpts[-1].name}; continue with rpf-train --resume --run-dir {run}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
