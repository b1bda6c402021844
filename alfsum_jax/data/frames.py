"""Frame features in the shards: one float16 NHWC frame per low-level action (+ stop frame).

Written by ``preprocess --features ROOT`` where ``ROOT/<split>/<task>/feat_conv.pt``
are ALFRED's ResNet-18 conv5 features. Layout under the preprocessing output::

    O/frames/<split>.array_record   record r: float16 bytes of [F, 7, 7, 512]
    O/frames/<split>.json           {"tasks": {task: [record, F]}, "rejected": [...]}

A trajectory whose file is missing, unreadable, or whose frame count agrees
with neither its ``images`` nor its low-level actions is listed in
``rejected`` with the reason; its examples are left out of the frame models'
data (the count is in the manifest), never silently.

In the pipeline, :class:`AddFrames` fills ``encoder_features`` /
``encoder_feature_mask`` for this process's rows, padded to the frame bucket
that the whole global batch agreed on (``frame_length``). A trajectory with
more frames than the largest bucket is subsampled uniformly (first and last
frame kept).
"""

from __future__ import annotations

import json
import os
from typing import Any

from array_record.python import array_record_module
import numpy as np
import tqdm

from alfsum_jax.data import features, views

FRAME_HWC = (7, 7, 512)


def _unexpected(error: BaseException) -> str:
  return f"unexpected {type(error).__name__}: {views.printable(str(error))}"


def frames_dir(out_dir: str) -> str:
  return os.path.join(out_dir, "frames")


def select_frames(feats_NxCxHxW: np.ndarray, example, path: str) -> np.ndarray:
  """One frame per low-level action plus the stop frame: float16 ``[A+1, 7, 7, 512]`` NHWC.

  ALFRED's convention: features with exactly ``num_low_actions + 1`` frames
  (filler frames already removed) are taken as they are; otherwise there is
  one feature frame per entry of ``traj_data['images']`` and action ``i`` keeps
  the first image whose ``low_idx == i`` (``example.frame_indices``).
  ``path`` names the file in errors.
  """
  num_frames, actions = feats_NxCxHxW.shape[0], example.num_low_actions
  if num_frames == actions + 1:
    keep = np.arange(num_frames)
  elif num_frames == example.num_images:
    keep = np.asarray(example.frame_indices)
  else:
    raise features.FeatureError(
      path,
      "num_frames",
      f"{num_frames} feature frames, but the trajectory has {example.num_images} "
      f"images and {actions} low-level actions (expected {example.num_images} or {actions + 1})",
    )
  with np.errstate(over="ignore"):
    frames16 = np.ascontiguousarray(np.transpose(feats_NxCxHxW[keep], (0, 2, 3, 1))).astype(
      np.float16
    )
  finite = np.isfinite(frames16).reshape(len(keep), -1).all(axis=1)
  if not finite.all():  # finite in float32 but beyond float16: would be stored as +-inf
    raise features.FeatureError(
      path,
      "values",
      f"{int((~finite).sum())} of {len(keep)} frames hold values beyond the float16 range "
      f"(|x| > {float(np.finfo(np.float16).max):g}) that frames are stored in",
    )
  return frames16


def write_frames(
  features_root: str,
  results: dict,
  out_dir: str,
  *,
  on_error: str = "skip",
  show_progress: bool = True,
) -> dict:
  """Writes the frames of every trajectory of ``results`` (split -> SplitResult); returns counts."""
  os.makedirs(frames_dir(out_dir), exist_ok=True)
  summary = {}
  for split, result in results.items():
    first_example = {}
    for e in result.examples:
      first_example.setdefault(e.task, e)
    path = os.path.join(frames_dir(out_dir), f"{split}.array_record")
    writer = array_record_module.ArrayRecordWriter(path, "group_size:1")
    tasks, rejected = {}, []
    for task, example in tqdm.tqdm(
      first_example.items(), desc=f"frames {split}", unit="traj", disable=not show_progress
    ):
      feat_path = os.path.join(features_root, split, task, features.FEAT_FILE)
      try:
        feats = features.load_feat_conv(feat_path, (example.num_images, example.num_low_actions))
        frames = select_frames(feats, example, feat_path)
      except features.FeatureError as e:
        if on_error == "fail":
          raise
        rejected.append({"path": e.path, "field": e.field, "reason": e.reason, "task": task})
        continue
      except Exception as e:  # one file never costs the run: isolated and reported
        if on_error == "fail":
          raise features.FeatureError(feat_path, "", _unexpected(e)) from e
        rejected.append({"path": feat_path, "field": "", "reason": _unexpected(e), "task": task})
        continue
      writer.write(frames.tobytes())
      tasks[task] = [len(tasks), int(frames.shape[0])]
    writer.close()
    with open(os.path.join(frames_dir(out_dir), f"{split}.json"), "w") as f:
      json.dump({"tasks": tasks, "rejected": rejected}, f)
    lost = sum(1 for e in result.examples if e.task not in tasks)
    summary[split] = {
      "trajectories": len(tasks),
      "rejected_count": len(rejected),
      "rejected": rejected,
      "examples_without_frames": lost,
    }
  return summary


class FrameStore:
  """Random access to one split's frames by task."""

  def __init__(self, data_dir: str, split: str):
    index_path = os.path.join(frames_dir(data_dir), f"{split}.json")
    try:
      with open(index_path) as f:
        self.tasks: dict[str, list[int]] = json.load(f)["tasks"]
    except FileNotFoundError:
      raise FileNotFoundError(
        f"{index_path} not found: preprocess with --features to add frame features"
      ) from None
    self._path = os.path.join(frames_dir(data_dir), f"{split}.array_record")
    self._reader = None

  def __contains__(self, task: str) -> bool:
    return task in self.tasks

  def get(self, task: str) -> np.ndarray:
    if self._reader is None:  # opened lazily: readers do not survive pickling to workers
      from array_record.python import array_record_data_source

      self._reader = array_record_data_source.ArrayRecordDataSource(self._path)
    record, num_frames = self.tasks[task]
    return np.frombuffer(self._reader[record], np.float16).reshape((num_frames,) + FRAME_HWC)


def fit_frames(frames_FxHxWxC: np.ndarray, length: int) -> np.ndarray:
  """Uniformly subsamples to at most ``length`` frames (first and last kept)."""
  if frames_FxHxWxC.shape[0] <= length:
    return frames_FxHxWxC
  keep = np.round(np.linspace(0, frames_FxHxWxC.shape[0] - 1, length)).astype(int)
  return frames_FxHxWxC[keep]


class AddFrames:
  """Batch transform: ``frame_tasks``/``frame_length`` -> ``encoder_features`` + mask."""

  def __init__(self, data_dir: str, split: str):
    self.store = FrameStore(data_dir, split)

  def __call__(self, batch: dict[str, Any]) -> dict[str, Any]:
    batch = dict(batch)
    tasks = batch.pop("frame_tasks")
    length = int(batch.pop("frame_length"))
    feats = np.zeros((len(tasks), length) + FRAME_HWC, np.float16)
    mask = np.zeros((len(tasks), length), bool)
    for i, task in enumerate(tasks):
      if task:
        frames = fit_frames(
          self.store.get(task.decode() if isinstance(task, bytes) else task), length
        )
        feats[i, : len(frames)] = frames
        mask[i, : len(frames)] = True
    batch["encoder_features"] = feats
    batch["encoder_feature_mask"] = mask
    return batch
