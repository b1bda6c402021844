"""Tests for alfsum_jax.data.features: reading feat_conv.pt and picking action frames."""

import os
import pickle

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from alfsum_jax.data import features
from alfsum_jax.data.features import FeatureError


def _save(tmp_path, obj, name="feat_conv.pt"):
  path = str(tmp_path / name)
  torch.save(obj, path)
  return path


def test_feat_conv_written_by_torch_reads_back_exactly(tmp_path):
  path = features.write_synthetic_features(str(tmp_path / "traj"), num_frames=4, seed=3)
  expected = torch.load(path, weights_only=True).numpy()
  got = features.load_feat_conv(path)
  assert got.dtype == np.float32 and got.shape == (4, 512, 7, 7)
  np.testing.assert_array_equal(got, expected)


def test_half_precision_file_is_widened_exactly(tmp_path):
  feats = torch.rand(2, 512, 7, 7).half()
  got = features.load_feat_conv(_save(tmp_path, feats))
  np.testing.assert_array_equal(got, feats.float().numpy())


@pytest.mark.parametrize(
  "obj, field",
  [
    ({"feat": torch.zeros(2, 512, 7, 7)}, "tensor"),
    (torch.zeros(512, 7, 7), "shape"),
    (torch.zeros(2, 7, 7, 512), "shape"),
    (torch.zeros(2, 512, 7, 7, dtype=torch.int64), "dtype"),
  ],
)
def test_wrong_content_names_path_and_field(tmp_path, obj, field):
  path = _save(tmp_path, obj)
  with pytest.raises(FeatureError) as info:
    features.load_feat_conv(path)
  assert info.value.field == field and info.value.path == path
  assert path in str(info.value)


def test_non_finite_values_are_rejected(tmp_path):
  feats = torch.zeros(3, 512, 7, 7)
  feats[1, 5, 2, 2] = float("nan")
  with pytest.raises(FeatureError, match="non-finite values in 1 of 3 frames"):
    features.load_feat_conv(_save(tmp_path, feats))


def test_missing_file(tmp_path):
  with pytest.raises(FeatureError, match="not found"):
    features.load_feat_conv(str(tmp_path / "nope.pt"))


class _Payload:
  """Unpickling this would run a shell command that creates ``marker``."""

  def __init__(self, marker):
    self.marker = marker

  def __reduce__(self):
    return (os.system, (f"touch {self.marker}",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("writer", ["torch_zip", "raw_pickle"])
def test_malicious_pickle_is_refused_without_side_effect(tmp_path, writer):
  marker = tmp_path / "pwned"
  path = str(tmp_path / "feat_conv.pt")
  if writer == "torch_zip":
    torch.save(_Payload(marker), path)
  else:
    with open(path, "wb") as f:
      pickle.dump(_Payload(marker), f)
  with pytest.raises(FeatureError) as info:
    features.load_feat_conv(path)
  assert info.value.field == "pickle"
  assert not marker.exists()
  # The payload is live: an unsafe load would have run it.
  if writer == "torch_zip":
    torch.load(path, weights_only=False)
  else:
    with open(path, "rb") as f:
      pickle.load(f)
  assert marker.exists()


def _images(low_idxs):
  return [{"low_idx": i, "image_name": f"{n:09d}.png"} for n, i in enumerate(low_idxs)]


def _numbered_frames(n):
  """Frame k is filled with the value k, so the selection is readable from values."""
  return np.arange(n, dtype=np.float32)[:, None, None, None] * np.ones((1, 512, 7, 7), np.float32)


def test_first_frame_of_each_action_plus_stop_frame():
  images = _images([0, 0, 1, 2, 2, 2, 3])  # filler frames after the first of each action
  out = features.select_action_frames(_numbered_frames(7), images, 4, "t/feat_conv.pt")
  assert out.shape == (5, 7, 7, 512) and out.dtype == np.float16
  np.testing.assert_array_equal(out[:, 0, 0, 0], [0, 2, 3, 6, 6])


def test_output_is_nhwc():
  feats = np.random.default_rng(0).normal(size=(3, 512, 7, 7)).astype(np.float32)
  out = features.select_action_frames(feats, _images([0, 1, 1]), 2, "p")
  np.testing.assert_array_equal(out[1, 3, 4, :], feats[1, :, 3, 4].astype(np.float16))


def test_quickstart_features_are_taken_as_is():
  # num_low_actions + 1 frames: no filler frames; the images list is not consulted.
  out = features.select_action_frames(_numbered_frames(4), _images([0, 0, 0, 1, 1, 2]), 3, "p")
  np.testing.assert_array_equal(out[:, 0, 0, 0], [0, 1, 2, 3])


def test_frame_count_mismatch_raises():
  expected = "6 feature frames, but the trajectory has 5 images"
  with pytest.raises(FeatureError, match=expected) as info:
    features.select_action_frames(_numbered_frames(6), _images([0, 1, 1, 2, 2]), 3, "t/x.pt")
  assert info.value.field == "num_frames" and info.value.path == "t/x.pt"


def test_action_without_frame_raises():
  with pytest.raises(FeatureError, match=r"no frame for low-level action\(s\) \[1\]"):
    features.select_action_frames(_numbered_frames(5), _images([0, 0, 2, 2, 2]), 3, "p")


def test_out_of_range_low_idx_raises():
  with pytest.raises(FeatureError, match="out of range"):
    features.select_action_frames(_numbered_frames(3), _images([0, 1, 5]), 3, "p")


def test_learnable_batch_target_is_function_of_features():
  batch = features.make_learnable_batch(6, num_objects=4, channels=16, height=2, width=2, seed=1)
  protos = features.object_prototypes(4, 16, seed=2)
  for n in range(6):
    length = int(batch["encoder_feature_mask"][n].sum())
    frames = batch["encoder_features"][n, :length].mean(axis=(1, 2))
    objects = np.argmax(frames @ protos.T, axis=1)
    np.testing.assert_array_equal(batch["decoder_target_tokens"][n, :length], 3 + objects)
    assert batch["decoder_target_tokens"][n, length] == 1
  np.testing.assert_array_equal(
    batch["decoder_input_tokens"][:, 1:], batch["decoder_target_tokens"][:, :-1]
  )
  assert (batch["decoder_input_tokens"][:, 0] == 0).all()
