"""Metrics a person can plot: TensorBoard events, ``metrics.jsonl`` and a PNG of the curves."""

from __future__ import annotations

from collections.abc import Mapping
import json
import math
import os
import time

import numpy as np


class MetricWriter:
  """Writes scalars to ``<workdir>/metrics.jsonl`` and TensorBoard event files (process 0 only)."""

  def __init__(self, workdir: str, enabled: bool = True):
    self.enabled = enabled
    self.path = os.path.join(workdir, "metrics.jsonl")
    self._tb = None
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
    if not self.enabled:
      return
    path = os.path.join(os.path.dirname(self.path), f"samples_{name}.jsonl")
    with open(path, "a") as f:
      for row in rows:
        f.write(json.dumps({"step": int(step), **row}) + "\n")

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()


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
    "eval/valid_seen/single/rougeL_f1",
    "eval/valid_seen/single/bleu",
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
