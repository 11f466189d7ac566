"""TensorBoard event files beside metrics.jsonl, written with tensorboardX (no TensorFlow).

`tensorboard --logdir RUN/tensorboard` shows the same scalars as the JSON lines, tagged
`train/<name>`. A resumed run hides the events past its checkpoint (`purge_step`), as
metrics.jsonl drops their lines.
"""

from __future__ import annotations

import math
import struct
import sys
from pathlib import Path
from typing import Any

EVENTS_DIR = "tensorboard"


class ScalarWriter:
    """Scalars of a metrics line into one event file under `logdir`."""

    def __init__(self, logdir: Path, purge_step: int | None = None):
        from tensorboardX import SummaryWriter

        self._writer = SummaryWriter(str(logdir), purge_step=purge_step, flush_secs=30)

    def write(self, values: dict[str, Any]) -> None:
        step = int(values["step"])
        for name, v in values.items():
            if name != "step" and isinstance(v, (int, float)) and math.isfinite(v):
                self._writer.add_scalar(f"train/{name}", float(v), step)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def open_writer(workdir: Path, start_step: int, enabled: bool) -> ScalarWriter | None:
    """The run's writer (`train.tensorboard`), or None; without tensorboardX, one warning
    and metrics.jsonl alone."""
    if not enabled:
        return None
    try:
        return ScalarWriter(Path(workdir) / EVENTS_DIR, purge_step=start_step + 1)
    except ImportError as e:
        print(f"tacmae: no TensorBoard events ({e}); metrics.jsonl only", file=sys.stderr)
        return None


def read_scalars(logdir: str | Path) -> list[tuple[str, int, float]]:
    """Every (tag, step, value) in the event files under `logdir`, in file order: the TFRecord
    framing (length, its crc, an Event proto, its crc) read with tensorboardX's protos."""
    from tensorboardX.proto.event_pb2 import Event

    out = []
    for path in sorted(Path(logdir).glob("events.out.tfevents.*")):
        raw, pos = path.read_bytes(), 0
        while pos + 12 <= len(raw):
            (n,) = struct.unpack("<Q", raw[pos : pos + 8])
            event = Event.FromString(raw[pos + 12 : pos + 12 + n])
            pos += 12 + n + 4
            out += [(v.tag, int(event.step), v.simple_value) for v in event.summary.value]
    return out
