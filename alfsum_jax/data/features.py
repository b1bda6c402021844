"""ALFRED frame features: read ``feat_conv.pt``, keep one frame per low-level action.

ALFRED ships ResNet-18 conv5 features per trajectory as ``feat_conv.pt``: a
float tensor ``[num_frames, 512, 7, 7]`` (NCHW) written by ``torch.save``. The
models take one frame per low-level action plus the final (stop) frame, NHWC,
stored as float16 to halve shard size.

``torch`` is an optional extra (``pip install alfsum_jax[features]``); it is
imported only when a ``.pt`` file is read or written, and files are always
loaded with ``weights_only=True`` so a tampered pickle cannot run code.

Also here: :func:`write_synthetic_features`, a real-format ``feat_conv.pt``
for synthetic trajectories.
"""

from __future__ import annotations

import os

import numpy as np

FEAT_FILE = "feat_conv.pt"
FEAT_SHAPE_CHW = (512, 7, 7)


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
