"""Metrics a person can plot: TensorBoard events, ``metrics.jsonl`` and a PNG of the curves."""

from __future__ import annotations

from collections.abc import Mapping
import json
import math
import os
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
    with open(self.path, "a") as f:
      f.write(json.dumps({"step": int(step), "time": time.time(), **clean}) + "\n")
    self._tb.flush()

  def write_samples(self, step: int, name: str, rows: list[dict]) -> None:
    """Decoded examples: ``samples_<name>.jsonl`` and a TensorBoard text table."""
    if not self.enabled:
      return
    path = os.path.join(os.path.dirname(self.path), f"samples_{name}.jsonl")
    with open(path, "a") as f:
      for row in rows:
        f.write(json.dumps({"step": int(step), **row}) + "\n")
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


def read_metrics(workdir: str) -> list[dict]:
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line) for line in f if line.strip()]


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
  series = {k: [(r["step"], r[k]) for r in rows if k in r and math.isfinite(r[k])] for k in keys}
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
