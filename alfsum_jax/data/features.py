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
import zipfile

import numpy as np

from alfsum_jax.data import views

FEAT_FILE = "feat_conv.pt"
FEAT_SHAPE_CHW = (512, 7, 7)
# Limits far above real ALFRED (a trajectory has at most a few thousand images: ~100 KB of
# float32 per frame): beyond them a file is rejected before it is loaded or converted.
MAX_FILE_BYTES = 4 * 2**30
MAX_FRAMES = 20_000  # 2 GB as float32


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


def _check_zip_sizes(path: str) -> None:
  """A torch zip file may declare compressed entries: their sizes are checked before torch reads
  them (a few KB could otherwise ask for GBs). The legacy (non-zip) format is left to torch."""
  if not zipfile.is_zipfile(path):
    return
  try:
    with zipfile.ZipFile(path) as z:
      declared = sum(info.file_size for info in z.infolist())
  except (zipfile.BadZipFile, OSError, ValueError) as e:
    raise FeatureError(path, "file", f"damaged zip container ({e})") from None
  if declared > MAX_FILE_BYTES:
    raise FeatureError(
      path,
      "file",
      f"its entries unpack to {declared:,} bytes, more than the {MAX_FILE_BYTES:,} allowed",
    )


def check_tensor(obj, path: str, trajectory: tuple[int, int] | None = None) -> None:
  """Checks a loaded tensor before anything converts it: a plain dense CPU float tensor
  ``[N, 512, 7, 7]`` whose storage holds every element it claims (a stride-0 ``expand`` of one
  frame would otherwise be materialised into GBs), ``N`` one of ``expected_frames`` when given,
  and at most ``MAX_FRAMES``. Raises :class:`FeatureError` naming the field."""
  torch = _import_torch(path)
  if not isinstance(obj, torch.Tensor):
    raise FeatureError(path, "tensor", f"expected a torch.Tensor, got {type(obj).__name__}")
  if obj.is_sparse or obj.layout != torch.strided:
    raise FeatureError(path, "layout", f"expected a dense (strided) tensor, got {obj.layout}")
  if obj.is_nested or obj.is_quantized:
    kind = "nested" if obj.is_nested else "quantized"
    raise FeatureError(path, "layout", f"expected a plain dense tensor, got a {kind} one")
  if obj.device.type != "cpu":
    raise FeatureError(
      path, "device", f"expected a CPU tensor with its data, got device {obj.device.type!r}"
    )
  if not obj.is_floating_point():
    raise FeatureError(path, "dtype", f"expected a float tensor, got {obj.dtype}")
  shape = tuple(obj.shape)
  if len(shape) != 4 or shape[1:] != FEAT_SHAPE_CHW or shape[0] < 1:
    raise FeatureError(path, "shape", f"expected [num_frames>=1, 512, 7, 7], got {list(shape)}")
  if trajectory is not None:
    images, actions = trajectory
    if shape[0] not in (images, actions + 1):
      raise FeatureError(
        path,
        "num_frames",
        f"{shape[0]:,} feature frames, but the trajectory has {images} images and {actions} "
        f"low-level actions (expected {images} or {actions + 1})",
      )
  if shape[0] > MAX_FRAMES:
    raise FeatureError(
      path, "num_frames", f"{shape[0]:,} frames, more than the {MAX_FRAMES:,} allowed"
    )
  claimed = obj.numel() * obj.element_size()
  held = obj.untyped_storage().nbytes() - obj.storage_offset() * obj.element_size()
  if claimed > held:
    raise FeatureError(
      path,
      "storage",
      f"the tensor claims {claimed:,} bytes but its storage holds {max(held, 0):,} (strides "
      f"{list(obj.stride())}: a stride-0 or overlapping view, not one value per element)",
    )


def load_feat_conv(path: str, trajectory: tuple[int, int] | None = None) -> np.ndarray:
  """Reads a ``feat_conv.pt`` as float32 ``[N, 512, 7, 7]`` (NCHW, as ALFRED saves it).

  Everything is checked before any conversion (:func:`check_tensor`); ``trajectory``:
  ``(num_images, num_low_actions)`` of the trajectory the file belongs to.
  """
  torch = _import_torch(path)
  if not os.path.isfile(path):  # checked first: torch.load would block on a FIFO
    raise FeatureError(path, "file", "not a regular file" if os.path.exists(path) else "not found")
  size = os.path.getsize(path)
  if size > MAX_FILE_BYTES:
    raise FeatureError(path, "file", f"{size:,} bytes, more than the {MAX_FILE_BYTES:,} allowed")
  _check_zip_sizes(path)
  try:
    obj = torch.load(path, map_location="cpu", weights_only=True)
  except Exception as e:  # weights_only refusals are UnpicklingError; corrupt zips others
    raise FeatureError(
      path,
      "pickle",
      f"refused or unreadable by torch.load(weights_only=True): {type(e).__name__}: "
      f"{views.printable(str(e), 500)}",
    ) from e
  check_tensor(obj, path, trajectory)
  shape = tuple(obj.shape)
  if not bool(torch.isfinite(obj).all()):
    bad = int((~torch.isfinite(obj)).reshape(shape[0], -1).any(dim=1).sum())
    raise FeatureError(path, "values", f"non-finite values in {bad} of {shape[0]} frames")
  feats_NxCxHxW = obj.detach().to(torch.float32).numpy()
  if not np.isfinite(feats_NxCxHxW).all():  # float64 beyond the float32 range
    bad = int((~np.isfinite(feats_NxCxHxW)).reshape(shape[0], -1).any(axis=1).sum())
    raise FeatureError(
      path, "values", f"values beyond the float32 range in {bad} of {shape[0]} frames"
    )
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
