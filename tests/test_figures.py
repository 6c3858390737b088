"""Figures from a short real run: real env transitions, real updates, real checkpoints,
the watch evaluator's history, an OOD run, then `rpf-eval --figures`."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from eval_helpers import collect_random_transitions, short_real_run
from rpf.common.config import EnvConfig, load_config
from rpf.common.shutdown import ShutdownFlag
from rpf.evaluation.evaluator import CheckpointEvaluator
from rpf.evaluation.figures import across_runs, collect_histories
from rpf.evaluation.main import main
from rpf.evaluation.ood.suite import run_ood_suite
from rpf.evaluation.outputs import read_history
from rpf.evaluation.watch import watch
from rpf.highway import render


def _evaluate_run(run_dir, cache):
    cfg = load_config(run_dir / "config.toml")
    ev = CheckpointEvaluator(cfg, cache)
    try:
        return watch(run_dir, ev, ShutdownFlag(install=False), poll_s=0.1, once=True)
    finally:
        ev.close()


@pytest.mark.slow
def test_figures_from_a_short_real_run(tmp_path):
    data = collect_random_transitions(n_episodes=8)
    assert len(data["action"]) >= 32
    opts = ["eval.n_episodes=3"]
    runs = {"rpf0": short_real_run(tmp_path / "rpf0", "rpf", data, 3, 100, seed=0, overrides=opts),
            "rpf1": short_real_run(tmp_path / "rpf1", "rpf", data, 2, 100, seed=1, overrides=opts),
            "dqn0": short_real_run(tmp_path / "dqn0", "dqn", data, 3, 100, seed=0, overrides=opts)}
    for name, ckpts in runs.items():
        assert _evaluate_run(tmp_path / name, tmp_path / "cache") == len(ckpts)
        rows = [r for r in read_history(tmp_path / name / "eval" / "history.csv") if r["policy"] == "greedy"]
        assert sorted(int(r["nominal_transitions"]) for r in rows) == [50_000 * (i + 1) for i in range(len(ckpts))]
        assert all(int(r["transitions"]) % 50_000 for r in rows)          # exact counts are not the multiples
    groups = collect_histories([tmp_path / n for n in runs])
    assert sorted(groups) == ["dqn", "rpf"] and len(groups["rpf"]) == 2
    points, _, band = across_runs(groups["rpf"], "normalised_return")
    assert points.tolist() == [50_000, 100_000, 150_000]
    assert band[0] > 0 and band[1] > 0 and band[2] == 0               # two seeds line up at 50k and 100k
    cfg = load_config(tmp_path / "rpf0" / "config.toml")
    run_ood_suite(cfg, runs["rpf0"][-1], runs["dqn0"][-1], tmp_path / "rpf0" / "ood", cases=["standstill"], steps=13)

    assert main(["--figures", *(str(tmp_path / n) for n in runs)]) == 0
    fig_dir = tmp_path / "rpf0" / "figures"
    pngs = ["learning_curves.png", "cv_evolution.png", "ood_standstill_cv_rpf_safe.png",
            "ood_standstill_cv_rpf_greedy.png", "ood_standstill_topdown.png", "test_episode.png"]
    for name in pngs:
        p = fig_dir / name
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        with Image.open(p) as im:
            assert im.size[0] > 300 and im.size[1] > 100, name
            lo, hi = im.convert("L").getextrema()
            assert hi - lo > 100, f"{name} looks blank"
    for name in ("ood_standstill_rpf_safe.gif", "ood_standstill_dqn.gif", "test_episode.gif"):
        p = fig_dir / name
        assert p.read_bytes()[:6] in (b"GIF89a", b"GIF87a"), name
        with Image.open(p) as im:
            assert im.n_frames > 1, name
    assert main(["--figures", str(tmp_path / "no_such_run")]) == 1


def test_across_runs_band_uses_the_runs_present_at_each_point():
    runs = [{1: {"x": "1.0"}, 2: {"x": "3.0"}}, {1: {"x": "3.0"}}]
    t, m, s = across_runs(runs, "x")
    assert t.tolist() == [1, 2] and m.tolist() == [2.0, 3.0] and s.tolist() == [1.0, 0.0]
    _, m, _ = across_runs([{1: {"x": "nan"}}], "x")
    assert np.isnan(m[0])


def test_vehicle_colours_follow_the_paper():
    cfg = EnvConfig()

    def colour(vid, v, desired):
        return render.vehicle_colour({"id": vid, "v": v, "desired": desired}, cfg)
    assert colour("ego", 25.0, 25.0) == render.EGO_COLOUR
    assert colour("v00", 0.0, 0.001) == render.STOPPED_COLOUR
    assert colour("v01", 55.0, 55.0) == render.SPEEDING_COLOUR
    assert colour("v02", 15.0, 15.0) == pytest.approx(render.SPEED_CMAP(0.0))       # yellow
    assert colour("v03", 35.0, 35.0) == pytest.approx(render.SPEED_CMAP(1.0))       # red
    assert colour("v04", -25.0, 25.0) == pytest.approx(render.SPEED_CMAP(0.5))      # oncoming: |v|
