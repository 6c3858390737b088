"""Files given as checkpoints that are not good ones: each refused with an error naming the
file, nothing in them executed, never the advice to load with weights_only=False."""
from __future__ import annotations

import os
import zipfile

import pytest
import torch

from eval_helpers import new_agent, save_run_checkpoint
from rpf.common.checkpoint_file import FORMAT, CheckpointError, read_checkpoint
from rpf.evaluation.main import main
from rpf.policy.acting_checkpoint import read_acting_checkpoint


class _RunsCode:
    """Unpickling this would run a shell command that leaves a marker file."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return save_run_checkpoint(tmp_path_factory.mktemp("run"), new_agent("rpf", seed=2), 50_000)


def _bad_files(tmp_path, good):
    raw = good.read_bytes()
    files = {"five-byte text": b"junk\n", "empty": b"", "truncated": raw[: len(raw) // 2],
             "random": os.urandom(4096)}
    flipped = bytearray(raw)
    for i in range(100, len(flipped), 997):
        flipped[i] ^= 0xFF
    files["bit-flipped"] = bytes(flipped)
    paths = {}
    for name, data in files.items():
        paths[name] = tmp_path / f"{name.replace(' ', '_')}.pt"
        paths[name].write_bytes(data)
    other = tmp_path / "other_format.pt"
    torch.save({"format": "rpf-highway-learner-checkpoint/0", "agent": {}}, other)
    paths["wrong format version"] = other
    evil = tmp_path / "code.pt"
    torch.save({"format": FORMAT, "agent": _RunsCode(tmp_path / "PWNED")}, evil)
    paths["pickle with code"] = evil
    return paths


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")     # torch, reading the random bytes
def test_bad_checkpoint_files_are_refused_by_name_and_nothing_runs(tmp_path, good):
    for name, path in _bad_files(tmp_path, good).items():
        for reader in (read_checkpoint, read_acting_checkpoint):
            try:
                reader(path)
            except CheckpointError as e:
                msg = str(e)
            else:
                if name == "bit-flipped" and reader is read_checkpoint:
                    continue          # a flip may hit only tensor bytes: read_acting_checkpoint still checks shapes
                pytest.fail(f"{name}: accepted by {reader.__name__}")
            assert str(path) in msg, (name, msg)
            assert "weights_only" not in msg and "Re-running" not in msg, (name, msg)
    assert not (tmp_path / "PWNED").exists()
    with pytest.raises(CheckpointError, match="refused: it asks to call posix.system"):
        read_checkpoint(tmp_path / "code.pt")


def test_rpf_eval_refuses_a_junk_checkpoint_with_exit_1(tmp_path, capsys):
    junk = tmp_path / "x.pt"
    junk.write_text("junk\n")
    assert main(["--checkpoint", str(junk), "--episodes", "1", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "corrupt or not a checkpoint" in err and "Traceback" not in err


def test_a_zip_that_is_not_torchs_is_refused(tmp_path):
    p = tmp_path / "z.pt"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("data.pkl", b"not a pickle")
    with pytest.raises(CheckpointError, match="corrupt or not a checkpoint"):
        read_checkpoint(p)
