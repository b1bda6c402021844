"""Metrics a person can plot: TensorBoard events, ``metrics.jsonl`` and a PNG of the curves.

A process killed in the middle of a ``write()`` leaves a torn last line. The writer repairs
it before it appends (a complete record without its newline is kept, a fragment dropped, said
in one warning), so the next record starts on its own line; readers skip a line that is not a
JSON record, say how many, and go on.
"""

from __future__ import annotations

from collections.abc import Mapping
import json
import math
import os
import sys
import time
from typing import Any

import numpy as np


class MetricWriter:
  """Writes scalars to ``<workdir>/metrics.jsonl`` and TensorBoard event files (process 0 only)."""

  def __init__(self, workdir: str, enabled: bool = True):
    self.enabled = enabled
    self.path = os.path.join(workdir, "metrics.jsonl")
    self._tb = None
    self._events = None
    self._repaired: set[str] = set()
    if enabled:
      os.makedirs(workdir, exist_ok=True)
      from tensorboard.summary import Writer

      self._tb = Writer(os.path.join(workdir, "tensorboard"))

  def write_scalars(self, step: int, scalars: Mapping[str, float], prefix: str = "") -> None:
    if not self.enabled:
      return
    clean = {}
    for key, value in scalars.items():
      if isinstance(value, (int, float, np.floating, np.integer)) or (
        hasattr(value, "shape") and value.shape == ()
      ):
        value = float(value)
        clean[prefix + key] = value
        if math.isfinite(value):
          self._tb.add_scalar(prefix + key, value, step)
    self._append(self.path, [{"step": int(step), "time": time.time(), **clean}])
    self._tb.flush()

  def _append(self, path: str, records: list[dict]) -> None:
    """Appends records, one line each, in one write (a kill tears at most the last line)."""
    if path not in self._repaired:
      repair_torn_tail(path)
      self._repaired.add(path)
    with open(path, "a") as f:
      f.write("".join(json.dumps(r) + "\n" for r in records))

  def write_samples(self, step: int, name: str, rows: list[dict]) -> None:
    """Decoded examples: ``samples_<name>.jsonl`` and a TensorBoard text table."""
    if not self.enabled:
      return
    path = os.path.join(os.path.dirname(self.path), f"samples_{name}.jsonl")
    self._append(path, [{"step": int(step), **row} for row in rows])
    if rows:
      keys = [k for k in ("example_id", "input", "reference", "prediction") if k in rows[0]]
      self.write_text(step, f"samples/{name}", markdown_table(keys, rows))

  def write_text(self, step: int, tag: str, markdown: str) -> None:
    """A TensorBoard text summary (rendered as Markdown by the Text dashboard)."""
    if not self.enabled:
      return
    from tensorboard.compat.proto import summary_pb2
    from tensorboard.compat.proto.tensor_pb2 import TensorProto
    from tensorboard.compat.proto.tensor_shape_pb2 import TensorShapeProto
    from tensorboard.plugins.text import metadata

    value = summary_pb2.Summary.Value(
      tag=tag,
      metadata=metadata.create_summary_metadata(display_name=tag, description=""),
      tensor=TensorProto(
        dtype="DT_STRING", string_val=[markdown.encode()], tensor_shape=TensorShapeProto()
      ),
    )
    self._event(step, summary_pb2.Summary(value=[value]))

  def write_hparams(self, hparams: Mapping[str, Any]) -> None:
    """The run's settings for TensorBoard's HParams dashboard (scalars and strings only)."""
    if not self.enabled:
      return
    from tensorboard.plugins.hparams import summary_v2

    values = {
      k: v if isinstance(v, bool | int | float | str) else str(v)
      for k, v in hparams.items()
      if v is not None
    }
    self._event(0, summary_v2.hparams_pb(values))

  def _event(self, step: int, summary) -> None:
    from tensorboard.compat.proto import event_pb2
    from tensorboard.summary.writer.event_file_writer import EventFileWriter

    if self._events is None:  # beside the scalar writer's file; TensorBoard reads both
      self._events = EventFileWriter(os.path.join(os.path.dirname(self.path), "tensorboard"))
    self._events.add_event(event_pb2.Event(step=int(step), wall_time=time.time(), summary=summary))
    self._events.flush()

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()
    if self._events is not None:
      self._events.close()


def markdown_table(keys: list[str], rows: list[dict]) -> str:
  def cell(value) -> str:
    return str(value).replace("|", "\\|").replace("\n", " ")

  lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
  lines += ["| " + " | ".join(cell(r.get(k, "")) for k in keys) + " |" for r in rows]
  return "\n".join(lines)


def _warn(line: str) -> None:
  print(f"warning: {line}", file=sys.stderr, flush=True)


def repair_torn_tail(path: str) -> str:
  """Makes a JSONL file end with a newline: a last line without one is a write a kill cut
  short. Kept (newline added) if it is a whole record, else dropped; returns what was done."""
  try:
    with open(path, "r+b") as f:
      size = f.seek(0, os.SEEK_END)
      tail_start = size
      while tail_start > 0:  # the last line: back to the previous newline
        start = max(0, tail_start - 65536)
        f.seek(start)
        newline = f.read(tail_start - start).rfind(b"\n")
        if newline >= 0:
          tail_start = start + newline + 1
          break
        tail_start = start
      if tail_start == size:
        return ""
      f.seek(tail_start)
      tail = f.read()
      if _record(tail) is not None:
        f.seek(size)
        f.write(b"\n")
        done = "kept its last record, which had lost its newline"
      else:
        f.truncate(tail_start)
        done = f"dropped a torn last line ({len(tail)} bytes, a write cut short)"
  except FileNotFoundError:
    return ""
  _warn(f"{path}: {done}")
  return done


def _record(line: bytes | str) -> dict | None:
  """A JSONL line as a record, or None (not JSON, not an object, or no integer step)."""
  try:
    value = json.loads(line)
  except (ValueError, RecursionError):  # RecursionError: a hostile, deeply nested line
    return None
  ok = isinstance(value, dict) and isinstance(value.get("step"), int)
  return value if ok else None


def read_metrics(workdir: str) -> list[dict]:
  """The records of ``metrics.jsonl``; lines that are none (torn, garbage) are skipped, said
  once with their line numbers."""
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  rows, bad = [], []
  with open(path, "rb") as f:
    for number, line in enumerate(f, 1):
      row = _record(line) if line.strip() else {}
      if row:
        rows.append(row)
      elif row is None:
        bad.append(number)
  if bad:
    shown = ", ".join(map(str, bad[:5])) + (" ..." if len(bad) > 5 else "")
    _warn(f"{path}: skipped {len(bad)} line(s) that are no metric record (line {shown})")
  return rows


def _number(value) -> bool:
  return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def plot_curves(
  workdir: str,
  keys: tuple[str, ...] = (
    "train/loss",
    "eval/valid_seen/loss",
    "eval/valid_seen/paper/rougeL_f1",
    "eval/valid_seen/paper/bleu",
  ),
) -> str | None:
  """Learning curves as ``<workdir>/curves.png``; returns the path (None if nothing to plot)."""
  rows = read_metrics(workdir)
  series = {k: [(r["step"], r[k]) for r in rows if _number(r.get(k))] for k in keys}
  series = {k: v for k, v in series.items() if v}
  if not series:
    return None
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, len(series), figsize=(4.2 * len(series), 3.2), squeeze=False)
  for ax, (key, points) in zip(axes[0], series.items()):
    steps, values = zip(*points)
    ax.plot(steps, values, marker="." if len(points) < 50 else None)
    ax.set_title(key, fontsize=9)
    ax.set_xlabel("step")
    ax.grid(alpha=0.3)
  fig.tight_layout()
  path = os.path.join(workdir, "curves.png")
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path
