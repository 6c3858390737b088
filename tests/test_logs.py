"""Logging: the role in every line, and no handler left writing to a closed stream."""
from __future__ import annotations

import io
import logging
import sys

from rpf.common.logs import setup_logging


def test_every_line_names_the_role(capsys):
    setup_logging("learner").getChild("x").warning("hello %d", 3)
    err = capsys.readouterr().err
    assert " learner WARNING rpf.learner.x: hello 3" in err


def test_a_replaced_and_closed_stderr_does_not_break_later_logging(monkeypatch):
    """What pytest's capture does between tests: sys.stderr replaced, the old one closed.  A
    handler bound at setup time then raised 'I/O operation on closed file' on every line."""
    first = io.StringIO()
    monkeypatch.setattr(sys, "stderr", first)
    setup_logging("eval")
    first.close()
    second = io.StringIO()
    monkeypatch.setattr(sys, "stderr", second)
    errors = []
    monkeypatch.setattr(logging.Handler, "handleError", lambda self, record: errors.append(record))
    logging.getLogger("rpf.eval").warning("after the swap")
    assert errors == [] and "after the swap" in second.getvalue()
