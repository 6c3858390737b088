"""results/paired_eval.py's criterion on made-up episodes (pure logic)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "results"))
from paired_eval import compare  # noqa: E402


def _episodes(returns, collisions):
    return {s: {"return": float(r), "collision": int(c)} for s, (r, c) in enumerate(zip(returns, collisions))}


def test_the_same_runs_but_noise_pass_and_a_shift_or_more_collisions_fail():
    rng = np.random.default_rng(1)
    base = rng.normal(50, 10, 100)
    none = np.zeros(100, int)
    a = {1: _episodes(base, none)}
    assert compare(a, {1: _episodes(base + rng.normal(0, 1, 100), none)}, [1])["return_ok"]
    shifted = compare(a, {1: _episodes(base + 3 + rng.normal(0, 1, 100), none)}, [1])
    assert not shifted["return_ok"] and shifted["cf_ok"]                     # paired: a 3-point shift shows
    crashes = np.r_[np.ones(10, int), np.zeros(90, int)]
    r = compare(a, {1: _episodes(base, crashes)}, [1])
    assert r["cf"] == (1.0, 0.9) and not r["cf_ok"]                          # 0.10 > 1.96 sqrt(2 .95 .05 / 100)
    assert compare({1: _episodes(base, crashes)}, {1: _episodes(base, np.roll(crashes, 5))}, [1])["cf_ok"]


def test_the_committed_update_every_check_gives_the_verdicts_results_md_states():
    """RESULTS.md, "Fewer, larger updates": n = 2 within the evaluation's noise of n = 1, n = 4 not,
    from the committed episodes at 900k, 950k and 1M (the registered points)."""
    from paired_eval import episodes_at

    repo = Path(__file__).resolve().parents[1] / "results" / "runs"
    points = [900_000, 950_000, 1_000_000]
    n1 = episodes_at(repo / "update_every" / "rpf_seed0_n1", points, "greedy")
    got = {}
    for arm in ("n2", "n4"):
        r = compare(n1, episodes_at(repo / "update_every2" / f"rpf_seed0_{arm}", points, "greedy"), points)
        assert r["n"] == 300
        got[arm] = (r["diff"], *r["ci"], r["return_ok"], r["cf_ok"])
    # the figures as RESULTS.md prints them (2 decimals); the verdicts exactly
    assert got["n2"][:3] == pytest.approx((-0.82, -2.55, 0.87), abs=0.006) and got["n2"][3:] == (True, True)
    assert got["n4"][:3] == pytest.approx((-3.89, -5.75, -2.10), abs=0.006) and got["n4"][3:] == (False, True)
