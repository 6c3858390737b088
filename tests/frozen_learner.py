"""A learner-side batch consumer for tests/test_replay_service.py's freeze test, run as its own
process: reads batches (shared memory, zero copy, as the learner does) and prints, once per
0.5 s, a JSON line {"got": batches read, "rejected": batches dropped as not the one announced}.
Each batch takes 5 ms, as an update would: on waking from a stop, the credit thread's overdue
credit goes out before the batches already announced are read (what a real learner does)."""
from __future__ import annotations

import json
import sys
import time

from rpf.common.config import load_config
from rpf.replay.client import BatchIterator
from rpf.wire.transport import Transport


def main() -> None:
    cfg = load_config(None, sys.argv[1:])
    t = Transport.for_role(cfg.transport, "learner")
    it = BatchIterator(t, cfg, zero_copy=True, start_updates=0)
    got, last = 0, time.monotonic()
    while True:
        if it.next(timeout=0.5) is not None:
            got += 1
            time.sleep(0.005)
        if time.monotonic() - last >= 0.5:
            print(json.dumps({"got": got, "rejected": it.rejected}), flush=True)
            last = time.monotonic()


if __name__ == "__main__":
    main()
