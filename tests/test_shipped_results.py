"""The shipped models reproduce the shipped numbers exactly (results/expected.json).

Evaluation is deterministic, so a change to the env, the acting model or the evaluation code
that moves any number the results report fails here; regenerate results/ then (README:
results/make_results.py) and say why in the change."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from rpf.common.checkpoint_file import read_acting_checkpoint
from rpf.common.config import load_config
from rpf.evaluation.outputs import json_ready
from rpf.evaluation.reproduce import fingerprint

REPO = Path(__file__).resolve().parents[1]
EXPECTED = REPO / "results" / "expected.json"


@pytest.fixture(scope="module")
def expected() -> dict:
    if not EXPECTED.exists():
        pytest.fail(f"{EXPECTED} is missing: results/ ships trained models and their fingerprint")
    return json.loads(EXPECTED.read_text())


def test_shipped_models_are_the_algorithms_they_claim(expected):
    rpf, dqn = (read_acting_checkpoint(REPO / expected["models"][a]) for a in ("rpf", "dqn"))
    assert (rpf.algo, rpf.k, rpf.beta) == ("rpf", 10, 50.0)
    assert (dqn.algo, dqn.k, dqn.beta) == ("dqn", 1, 0.0)


def test_shipped_models_reproduce_the_shipped_numbers_exactly(expected):
    rpf, dqn = (REPO / expected["models"][a] for a in ("rpf", "dqn"))
    cfg = load_config(REPO / "results" / "runs" / Path(expected["models"]["rpf"]).stem / "config.toml",
                      ["run_dir=/nonexistent"])
    got = json.loads(json.dumps(json_ready(fingerprint(rpf, dqn, cfg, expected["c_v_safe"]))))
    want = {k: v for k, v in expected.items() if k != "models"}
    assert got == want
