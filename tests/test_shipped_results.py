"""The shipped models reproduce the shipped numbers (results/expected.json), on any x86-64 CPU.

Evaluation is deterministic, so a change to the env, the acting model or the evaluation code
that moves any number the results report fails here; regenerate results/ then (docs/benchmarks.md:
results/make_results.py) and say why in the change.  What is discrete is compared exactly, floats
to evaluation/fingerprint.REL_TOL: another CPU's kernels move c_v in the 8th-9th digit (an AMD EPYC
without AVX-512 did: OPENBLAS_CORETYPE=Haswell reproduces its numbers here), and such a drift is
no change of the results."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rpf.common.config import load_config
from rpf.evaluation.fingerprint import TIE_TOL, compare, decision_margins, divergences, fingerprint, unexplained
from rpf.evaluation.outputs import json_ready
from rpf.policy.acting_checkpoint import read_acting_checkpoint
from rpf.policy.threshold import calibration_path, file_sha256, read_calibration

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]
EXPECTED = REPO / "results" / "expected.json"


@pytest.fixture(scope="module")
def expected() -> dict:
    if not EXPECTED.exists():
        pytest.fail(f"{EXPECTED} is missing: results/ ships trained models and their fingerprint")
    return json.loads(EXPECTED.read_text())


def _config(expected: dict):
    return load_config(REPO / "results" / "runs" / Path(expected["models"]["rpf"]).stem / "config.toml",
                       ["run_dir=/nonexistent"])


def _models(expected: dict) -> tuple[Path, Path]:
    return tuple(REPO / expected["models"][a] for a in ("rpf", "dqn"))


def _check(got: dict, expected: dict, rpf: Path, dqn: Path, c_v_safe: float | None = None) -> None:
    """Fail with every difference and how close the nearest decisions were: a near-tie of Q or
    of c_v at the threshold flips on another CPU, and a changed action moves the floats too."""
    got = json.loads(json.dumps(json_ready(got)))
    diffs = compare(got, {k: v for k, v in expected.items() if k != "models"})
    if diffs:
        margins = decision_margins(rpf, dqn, _config(expected), c_v_safe)
        note = (f"\n{sum(d.endswith('(exact)') for d in diffs)} discrete difference(s); the closest decisions "
                f"of the test episodes, relative gaps (best vs runner-up mean Q; |c_v - c_v_safe| / c_v_safe): "
                f"{margins}. A gap below {TIE_TOL:g} means another CPU's rounding can flip that action; "
                f"a large one means the code changed what the agents do.")
        pytest.fail("the shipped numbers differ:\n" + "\n".join(diffs) + note)


def test_shipped_models_are_the_algorithms_they_claim(expected):
    rpf, dqn = (read_acting_checkpoint(p) for p in _models(expected))
    assert (rpf.algo, rpf.k, rpf.beta) == ("rpf", 10, 50.0)
    assert (dqn.algo, dqn.k, dqn.beta) == ("dqn", 1, 0.0)


def test_the_shipped_rpf_models_carry_their_calibrated_c_v_safe(expected):
    """results/RESULTS.md, claim 3: 2 x 0.0291 -> 0.058 (seed 0), 2 x 0.0305 -> 0.061 (seed 1), each
    for its file."""
    for name, want in (("rpf_seed0", 0.058), ("rpf_seed1", 0.061)):
        model = REPO / "results" / "models" / f"{name}.pt"
        cal = read_calibration(model)
        assert cal is not None, f"{calibration_path(model)} is missing or belongs to another file"
        assert (cal.c_v_safe, cal.n_episodes, cal.sha256) == (want, 100, file_sha256(model))
        assert read_acting_checkpoint(model).calibration == cal
    assert expected["c_v_safe"] == 0.058 and expected["c_v_safe_source"] == "calibrated"


def test_shipped_models_reproduce_the_shipped_numbers(expected):
    rpf, dqn = _models(expected)
    _check(fingerprint(rpf, dqn, _config(expected)), expected, rpf, dqn)


@pytest.mark.parametrize("kernels", ["OPENBLAS_CORETYPE=Haswell", "OPENBLAS_CORETYPE=Prescott "
                                     "NPY_DISABLE_CPU_FEATURES=AVX512F,AVX512CD,AVX512_SKX NUMBA_CPU_NAME=generic"])
def test_the_numbers_hold_with_other_cpu_kernels(expected, kernels):
    """The fingerprint computed on other SIMD paths (OpenBLAS's AVX2 kernels: the numbers of an AMD
    EPYC without AVX-512; SSE3 only, numpy without AVX-512, numba for a generic CPU) still
    passes: floats drift in the last digits, nothing discrete moves."""
    env = {**os.environ, **dict(kv.split("=", 1) for kv in kernels.split())}
    code = ("import json, sys\nfrom pathlib import Path\nfrom rpf.common.config import load_config\n"
            "from rpf.evaluation.outputs import json_ready\nfrom rpf.evaluation.fingerprint import fingerprint\n"
            "rpf, dqn, config = sys.argv[1:4]\n"
            "cfg = load_config(config, ['run_dir=/nonexistent'])\n"
            "print(json.dumps(json_ready(fingerprint(Path(rpf), Path(dqn), cfg))))\n")
    rpf, dqn = _models(expected)
    config = REPO / "results" / "runs" / rpf.stem / "config.toml"
    r = subprocess.run([sys.executable, "-c", code, str(rpf), str(dqn), str(config)], env=env, capture_output=True,
                       text=True, timeout=240, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    _check(json.loads(r.stdout.strip().splitlines()[-1]), expected, rpf, dqn)


def _moved_by_one_ulp(paths: tuple[Path, Path], out_dir: Path) -> tuple[Path, Path]:
    """Copies of the checkpoints with every weight moved by one ulp up or down (np.nextafter,
    random signs): the kind of change another CPU's rounding makes, on this CPU."""
    import torch

    rng = np.random.default_rng(0)
    moved = []
    for path in paths:
        data = torch.load(path, map_location="cpu", weights_only=True)
        for key in ("online", "prior"):
            t = data["agent"].get(key)
            if hasattr(t, "numpy"):
                a = t.numpy()
                towards = np.where(rng.random(a.shape) < 0.5, np.float32(-np.inf), np.float32(np.inf))
                data["agent"][key] = torch.from_numpy(np.nextafter(a, towards).astype(np.float32))
        out = out_dir / path.name
        torch.save(data, out)
        moved.append(out)
    return moved[0], moved[1]


def test_a_last_ulp_change_of_every_weight_changes_only_ties(expected, tmp_path):
    """With every weight one ulp away the fingerprint still matches, except where an action
    changed whose decision was a tie at float32 precision (margin < TIE_TOL): the earlier
    build's RPF seed 0 had one (1.9e-7 apart) that the ulps flipped; this build's closest are
    4.0e-6 (RPF) and 1.5e-5 (DQN), which they do not flip here.  Any other difference (a float
    drift with no changed action, an action changed at a real margin, the OOD case) fails.  The
    calibration belongs to the original file, so the threshold is given."""
    models = _models(expected)
    moved = _moved_by_one_ulp(models, tmp_path)
    got = fingerprint(*moved, _config(expected), expected["c_v_safe"])
    got["c_v_safe_source"] = "calibrated"              # given here, calibrated in the shipped run
    cv = got["test_episodes"]["rpf_greedy"]["cv_mean"]
    assert cv != expected["test_episodes"]["rpf_greedy"]["cv_mean"], "the perturbation changed nothing"
    got = json.loads(json.dumps(json_ready(got)))
    diffs = compare(got, {k: v for k, v in expected.items() if k != "models"})
    if diffs:
        divs = divergences(models, moved, _config(expected), expected["c_v_safe"])
        left = unexplained(diffs, divs)
        assert not left, (f"differences no tie (margin < {TIE_TOL:g}) explains: {left}; "
                          f"the actions that changed: {divs}")


def test_a_tie_explains_only_its_agents_differences():
    diffs = [".test_episodes.rpf_greedy.mean_return: ...", ".test_episodes.dqn.mean_return: ...",
             ".ood[1].return: ..."]
    tie = {"agent": "rpf_greedy", "seed": 1, "step": 74, "margin": 2e-7}
    assert unexplained(diffs, [tie]) == diffs[1:]
    assert unexplained(diffs, [tie, {**tie, "margin": 10 * TIE_TOL}]) == diffs       # also a real change
    assert unexplained(diffs, []) == diffs


def test_compare_takes_floats_to_the_tolerance_and_the_rest_exactly():
    want = {"a": 1.0, "n": 3, "s": "x", "l": [0.5, None, True]}
    assert compare({"a": 1.0 + 1e-8, "n": 3, "s": "x", "l": [0.5 * (1 + 1e-7), None, True]}, want) == []
    diffs = compare({"a": 1.001, "n": 4, "s": "y", "l": [0.5, 0.0, False]}, want)
    assert len(diffs) == 5 and sum(d.endswith("(exact)") for d in diffs) == 4
    assert compare({"a": 1.0}, want)[0].startswith(".n: missing")
