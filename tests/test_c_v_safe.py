"""c_v_safe: which threshold applies, the paper's calibration rule, and the files that carry it."""
from __future__ import annotations

import os
from dataclasses import replace

import pytest

from rpf.common.config import AgentConfig, ConfigError, load_config
from rpf.policy.threshold import (
    PAPER_C_V_SAFE,
    Calibration,
    CalibrationError,
    RunThreshold,
    Threshold,
    calibrated_value,
    calibration_path,
    file_sha256,
    read_calibration,
    read_run_threshold,
    resolve,
    write_calibration,
    write_run_threshold,
)


def _cal(path, value=0.098, transitions=50_000) -> Calibration:
    return Calibration(value, value / 2, 100, path.name, transitions, file_sha256(path))


def test_the_paper_rule_is_twice_the_level_to_two_significant_digits():
    assert calibrated_value(0.01) == 0.02                    # the paper: settled 0.01 -> 0.02
    assert calibrated_value(0.049074) == 0.098               # the shipped seed-0 model
    assert calibrated_value(0.038680) == 0.077               # seed 1
    assert calibrated_value(1.234) == 2.5
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="calibrate"):
            calibrated_value(bad)


def test_which_threshold_applies():
    paper, set_in_config = AgentConfig(), AgentConfig(c_v_safe=0.05)
    cal = Calibration(0.098, 0.049, 100, "m.pt", 5, "x")
    assert resolve(paper) == Threshold(PAPER_C_V_SAFE, "paper", "the paper's 0.02: nothing calibrated")
    assert resolve(paper, None, cal).value == 0.098 and resolve(paper, None, cal).source == "calibrated"
    assert resolve(set_in_config, None, cal) == Threshold(0.05, "override", "agent.c_v_safe")   # the config wins
    assert resolve(set_in_config, 0.3, cal) == Threshold(0.3, "override", "--c-v-safe")         # then the flag
    assert resolve(paper, None, cal.threshold()) == cal.threshold()
    with pytest.raises(ValueError, match="--c-v-safe"):
        resolve(paper, -1.0)
    assert "calibrated" in str(resolve(paper, None, cal)) and "m.pt" in str(resolve(paper, None, cal))


def test_the_config_key_takes_zero_or_a_positive_number():
    assert load_config().agent.c_v_safe == 0.0
    assert load_config(None, ["agent.c_v_safe=0.1"]).agent.c_v_safe == 0.1
    with pytest.raises(ConfigError, match="agent.c_v_safe"):
        load_config(None, ["agent.c_v_safe=-0.1"])


def test_a_calibration_belongs_to_its_checkpoint_file(tmp_path):
    ckpt = tmp_path / "ckpt_0000050000.pt"
    ckpt.write_bytes(b"weights")
    assert read_calibration(ckpt) is None                    # none yet
    cal = _cal(ckpt)
    assert write_calibration(ckpt, cal) == calibration_path(ckpt) == tmp_path / "ckpt_0000050000.c_v_safe.json"
    assert read_calibration(ckpt) == cal
    ckpt.write_bytes(b"other weights")                       # the checkpoint written anew: the old file is stale
    assert read_calibration(ckpt) is None
    calibration_path(ckpt).write_text("{not json")
    with pytest.raises(CalibrationError, match="c_v_safe.json"):
        read_calibration(ckpt)
    calibration_path(ckpt).write_text('{"c_v_safe": -1, "cv_mean": 1, "n_episodes": 1, "checkpoint": "x", '
                                      '"sha256": "y"}')
    with pytest.raises(CalibrationError, match="positive"):
        read_calibration(ckpt)


def test_the_runs_threshold_follows_the_newest_calibration(tmp_path):
    ckpt = tmp_path / "ckpt.pt"
    ckpt.write_bytes(b"w")
    status = tmp_path / "status" / "c_v_safe.json"
    run = RunThreshold(AgentConfig(), status)
    assert run.current().source == "paper" and read_run_threshold(status) is None
    write_run_threshold(status, _cal(ckpt, 0.098))
    assert (run.current().value, run.current().source) == (0.098, "calibrated")
    write_run_threshold(status, replace(_cal(ckpt, 0.06), n_episodes=99))
    os.utime(status, ns=(1, 1))                              # a rewrite within the same clock tick is still seen
    assert run.current().value == 0.06
    status.write_text("damaged")
    os.utime(status, ns=(2, 2))
    assert run.current().value == 0.06                       # a damaged file keeps the last good one
    assert RunThreshold(AgentConfig(c_v_safe=0.2), status).current() == Threshold(0.2, "override", "agent.c_v_safe")
