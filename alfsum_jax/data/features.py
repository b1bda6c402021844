"""ALFRED frame features: read ``feat_conv.pt``, keep one frame per low-level action.

ALFRED ships ResNet-18 conv5 features per trajectory as ``feat_conv.pt``: a
float tensor ``[num_frames, 512, 7, 7]`` (NCHW) written by ``torch.save``. The
models take one frame per low-level action plus the final (stop) frame, NHWC,
stored as float16 to halve shard size.

``torch`` is an optional extra (``pip install alfsum_jax[features]``); it is
imported only when a ``.pt`` file is read or written, and files are always
loaded with ``weights_only=True`` so a tampered pickle cannot run code.

Also here: :func:`write_synthetic_features` (a real-format ``feat_conv.pt``
for tests) and :func:`make_learnable_batch`, synthetic frames whose target text
is a deterministic function of the features, for tests that check a model
learns.
"""

from __future__ import annotations

from collections.abc import Sequence
import os
from typing import Any

import numpy as np

from alfsum_jax.data import views
from alfsum_jax.models.interface import EOS_ID, PAD_ID

FEAT_FILE = "feat_conv.pt"
FEAT_SHAPE_CHW = (512, 7, 7)
# Ids of synthetic "object" tokens start after PAD=0, EOS=1, UNK=2.
FIRST_OBJECT_ID = 3


class FeatureError(ValueError):
  """A feature file is unreadable or does not match its trajectory."""

  def __init__(self, path: str, field: str, reason: str):
    super().__init__(f"{path}: {field}: {reason}")
    self.path = path
    self.field = field
    self.reason = reason


def _import_torch(path: str):
  try:
    import torch
  except ImportError as e:
    raise FeatureError(
      path, "torch", "reading .pt features needs torch (pip install 'alfsum_jax[features]')"
    ) from e
  return torch


def load_feat_conv(path: str) -> np.ndarray:
  """Reads a ``feat_conv.pt`` as float32 ``[N, 512, 7, 7]`` (NCHW, as ALFRED saves it)."""
  torch = _import_torch(path)
  if not os.path.isfile(path):  # checked first: torch.load would block on a FIFO
    raise FeatureError(path, "file", "not a regular file" if os.path.exists(path) else "not found")
  try:
    obj = torch.load(path, map_location="cpu", weights_only=True)
  except Exception as e:  # weights_only refusals are UnpicklingError; corrupt zips others
    raise FeatureError(
      path,
      "pickle",
      f"refused or unreadable by torch.load(weights_only=True): {type(e).__name__}: {e}",
    ) from e
  if not isinstance(obj, torch.Tensor):
    raise FeatureError(path, "tensor", f"expected a torch.Tensor, got {type(obj).__name__}")
  if not obj.is_floating_point():
    raise FeatureError(path, "dtype", f"expected a float tensor, got {obj.dtype}")
  shape = tuple(obj.shape)
  if len(shape) != 4 or shape[1:] != FEAT_SHAPE_CHW or shape[0] < 1:
    raise FeatureError(path, "shape", f"expected [num_frames>=1, 512, 7, 7], got {list(shape)}")
  feats_NxCxHxW = obj.detach().to(torch.float32).numpy()
  if not np.isfinite(feats_NxCxHxW).all():
    bad = int((~np.isfinite(feats_NxCxHxW)).reshape(shape[0], -1).any(axis=1).sum())
    raise FeatureError(path, "values", f"non-finite values in {bad} of {shape[0]} frames")
  return feats_NxCxHxW


def _action_frame_indices(images: Any, num_low_actions: int, path: str) -> tuple[int, ...]:
  try:
    return views.frame_indices(images, num_low_actions)
  except views.FieldError as e:
    raise FeatureError(path, e.field, e.reason) from e


def select_action_frames(
  feats_NxCxHxW: np.ndarray, images: Sequence[dict], num_low_actions: int, path: str
) -> np.ndarray:
  """One frame per low-level action plus the stop frame: float16 ``[A+1, 7, 7, 512]`` NHWC.

  ALFRED's convention: features with exactly ``num_low_actions + 1`` frames
  (the 'modeling quickstart' release, filler frames already removed) are taken
  as they are. Otherwise there is one feature frame per entry of
  ``traj_data['images']``, and action ``i`` keeps the FIRST image whose
  ``low_idx == i`` (later ones are filler: smooth rotations, etc.); the last
  frame is the stop frame. ``path`` only names the file in errors.
  """
  num_frames = feats_NxCxHxW.shape[0]
  if num_frames == num_low_actions + 1:
    keep = np.arange(num_frames)
  elif num_frames != len(images):
    raise FeatureError(
      path,
      "num_frames",
      f"{num_frames} feature frames, but the trajectory has {len(images)} images "
      f"and {num_low_actions} low-level actions (expected {len(images)} or "
      f"{num_low_actions + 1})",
    )
  else:
    keep = np.asarray(_action_frame_indices(list(images), num_low_actions, path))
  return np.transpose(feats_NxCxHxW[keep], (0, 2, 3, 1)).astype(np.float16)


def write_synthetic_features(
  traj_dir: str,
  num_frames: int,
  seed: int,
  *,
  shape_chw: tuple[int, int, int] = FEAT_SHAPE_CHW,
  filename: str = FEAT_FILE,
) -> str:
  """Writes a real-format ``feat_conv.pt`` (float32 ``[num_frames, 512, 7, 7]``); returns its path.

  Values are non-negative like post-ReLU ResNet activations.
  """
  path = os.path.join(traj_dir, filename)
  torch = _import_torch(path)
  os.makedirs(traj_dir, exist_ok=True)
  rng = np.random.default_rng(seed)
  feats = np.maximum(rng.normal(size=(num_frames, *shape_chw)), 0.0).astype(np.float32)
  torch.save(torch.from_numpy(feats), path)
  return path


def object_prototypes(num_objects: int, channels: int, seed: int) -> np.ndarray:
  """``[num_objects, channels]`` non-negative unit directions, one per synthetic object."""
  rng = np.random.default_rng(seed)
  protos = np.abs(rng.normal(size=(num_objects, channels)))
  return (protos / np.linalg.norm(protos, axis=1, keepdims=True)).astype(np.float32)


def make_learnable_batch(
  num_examples: int,
  *,
  num_objects: int = 5,
  min_frames: int = 2,
  max_frames: int = 5,
  channels: int = 512,
  height: int = 7,
  width: int = 7,
  noise: float = 0.05,
  scale: float = 3.0,
  seed: int = 0,
) -> dict[str, np.ndarray]:
  """A padded model batch whose target text is a function of the frame features.

  Each example has ``min_frames..max_frames`` frames; frame ``f`` shows one
  object ``o_f`` (its prototype direction times ``scale`` at every spatial
  position, plus noise). The target is the object ids ``[3 + o_1, ..., 3 + o_F,
  EOS]``, and ``encoder_input_tokens`` holds the same ids (without EOS) so
  text and multimodal models see a learnable source too. Padding frames are
  zeros with mask 0; padding tokens are 0.
  """
  rng = np.random.default_rng(seed)
  protos_KxC = object_prototypes(num_objects, channels, seed + 1)
  lengths = rng.integers(min_frames, max_frames + 1, size=num_examples)
  feats = np.zeros((num_examples, max_frames, height, width, channels), np.float32)
  mask = np.zeros((num_examples, max_frames), np.int32)
  source = np.zeros((num_examples, max_frames), np.int32)
  targets = np.zeros((num_examples, max_frames + 1), np.int32)
  for n, length in enumerate(lengths):
    objects = rng.integers(0, num_objects, size=length)
    frames = scale * protos_KxC[objects][:, None, None, :]
    frames = frames + noise * rng.normal(size=(length, height, width, channels))
    feats[n, :length] = np.maximum(frames, 0.0)
    mask[n, :length] = 1
    source[n, :length] = FIRST_OBJECT_ID + objects
    targets[n, :length] = FIRST_OBJECT_ID + objects
    targets[n, length] = EOS_ID
  inputs = np.concatenate([np.full((num_examples, 1), PAD_ID, np.int32), targets[:, :-1]], axis=1)
  return {
    "encoder_input_tokens": source,
    "encoder_features": feats,
    "encoder_feature_mask": mask,
    "decoder_input_tokens": inputs,
    "decoder_target_tokens": targets,
    "decoder_loss_weights": (targets != PAD_ID).astype(np.float32),
  }
