"""TensorBoard event files of a run: RUN/tb/, where RL users watch and compare runs.

Why here, and the only module that imports tensorboard: the learner (training curves) and the
evaluator (test curves) both write, and neither may load the other's room.  The `tensorboard`
package's own event writer is used (no torch, no TensorFlow: `EventFileWriter` queues events and
a thread of its own writes them, so a caller never waits on the disk).  Every process writes its
own file into the run's one directory, so `tensorboard --logdir runs` shows each run as one run.

Steps are transitions: the learner's curves at the run's transition count, the evaluator's at
the checkpoint's nominal evaluation point (common/run_dir.nominal_transitions).  TensorBoard
drops a tag's points at or above a step that goes back, and a SessionLog START event at step S
drops every point at or above S written before it.  So a resumed learner starts its file with a
START at the transitions it resumed from (what it trained after its checkpoint is trained again),
and the evaluator writes points in order of their step only (`InOrder`).
"""
from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

from rpf.common.atomic import atomic_write

log = logging.getLogger(__name__)


class RunBoard:
    """One process's event file in `log_dir`, named after `role` (TensorBoard reads them all)."""

    def __init__(self, log_dir: Path, role: str, purge_step: int | None = None):
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog
        from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
        from tensorboard.compat.proto.tensor_pb2 import TensorProto
        from tensorboard.compat.proto.tensor_shape_pb2 import TensorShapeProto
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._pb = (Event, SessionLog, Summary, SummaryMetadata, TensorProto, TensorShapeProto)
        Path(log_dir).mkdir(parents=True, exist_ok=True)
        # EventFileWriter names its file events.out.tfevents.<time>.<host>.<pid>.<n>; the suffix adds the role
        self._writer = EventFileWriter(str(log_dir), max_queue_size=100, flush_secs=10, filename_suffix=f".{role}")
        if purge_step is not None:
            self._writer.add_event(Event(step=int(purge_step), wall_time=time.time(),
                                         session_log=SessionLog(status=SessionLog.START)))

    def _add(self, step: int, values: list, wall_time: float | None) -> None:
        Event, _, Summary = self._pb[:3]
        if values:
            self._writer.add_event(Event(step=int(step), wall_time=time.time() if wall_time is None else wall_time,
                                         summary=Summary(value=values)))

    def scalars(self, step: int, values: dict[str, float | None], wall_time: float | None = None) -> None:
        """One point per tag; None and non-finite values are left out (no point rather than a NaN one)."""
        Summary = self._pb[2]
        self._add(step, [Summary.Value(tag=tag, simple_value=float(v)) for tag, v in values.items()
                         if v is not None and math.isfinite(v)], wall_time)

    def text(self, tag: str, text: str, step: int = 0) -> None:
        """Markdown text (TensorBoard's text plugin)."""
        _, _, Summary, SummaryMetadata, TensorProto, TensorShapeProto = self._pb
        meta = SummaryMetadata(plugin_data=SummaryMetadata.PluginData(plugin_name="text"))
        tensor = TensorProto(dtype=7, string_val=[text.encode()],          # 7: DT_STRING
                             tensor_shape=TensorShapeProto(dim=[TensorShapeProto.Dim(size=1)]))
        self._add(step, [Summary.Value(tag=tag, metadata=meta, tensor=tensor)], None)

    def image(self, tag: str, png: bytes, step: int) -> None:
        """A PNG (TensorBoard's image plugin); its size is read from the PNG header."""
        Summary = self._pb[2]
        if png[:8] != b"\x89PNG\r\n\x1a\n":
            raise ValueError(f"{tag}: not a PNG")
        width, height = int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")
        img = Summary.Image(height=height, width=width, colorspace=4, encoded_image_string=png)
        self._add(step, [Summary.Value(tag=tag, image=img)], None)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class InOrder:
    """The highest step a process has written to TensorBoard, kept in a small file so that a
    restarted process writes only later steps (an earlier step would make TensorBoard drop the
    later points, a repeated one would show twice)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            self.last = int(json.loads(self.path.read_text())["last_step"])
        except (FileNotFoundError, ValueError, KeyError, TypeError):
            self.last = -1

    def done(self, step: int) -> None:
        self.last = int(step)
        with atomic_write(self.path, "w", durable=False) as f:
            f.write(json.dumps({"last_step": self.last}))
