"""The learner checkpoint file format: reading one safely, without building a learner.

Why here and not in learner/: evaluation (an actor without an adder) loads a checkpoint's
acting weights (policy/acting_checkpoint.py), and acting code must not depend on the learner's
room (no EnsembleAgent, no optimiser, no compiled kernels).  The file format is torch's zip of
tensors and plain values, so reading needs torch: it is imported inside `read_checkpoint` only,
when a file is read.  learner/checkpoint.py writes the format defined here.
"""
from __future__ import annotations

import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

FORMAT = "rpf-highway-learner-checkpoint/1"


class CheckpointError(RuntimeError):
    """A checkpoint is unreadable, or does not fit what it is loaded into; says what differs."""


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The raw checkpoint dict, or CheckpointError if the file is missing, corrupt or foreign.
    Loaded with weights_only=True: tensors and plain values only, no code runs."""
    import torch  # the file format is torch's; only this function needs it

    path = Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {path} does not exist") from None
    except pickle.UnpicklingError as e:
        # torch's message suggests loading with weights_only=False, which would run the file's
        # code: never repeat it.  A refused GLOBAL names the code it would have called.
        found = re.search(r"GLOBAL ([\w.]+)", str(e))
        if found:
            raise CheckpointError(f"checkpoint {path} is refused: it asks to call {found.group(1)}, and a "
                                  f"checkpoint holds only tensors and plain values (nothing was run)") from None
        detail = [ln.strip() for ln in str(e).splitlines() if ln.strip()][-2:-1] or ["unreadable pickle"]
        raise CheckpointError(f"checkpoint {path} is corrupt or not a checkpoint ({detail[0][:120]})") from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, ValueError, OSError, KeyError, IndexError, TypeError,
            AttributeError, UnicodeDecodeError, MemoryError) as e:
        # The unpickler meets a file that is not a checkpoint in many ways (a text file makes it
        # look up a random memo key): every one is "not a checkpoint", named with the file.
        first = (str(e).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(f"checkpoint {path} is corrupt or not a checkpoint "
                              f"({type(e).__name__}: {first})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise CheckpointError(f"checkpoint {path}: format {got!r}, expected {FORMAT!r}")
    return data
