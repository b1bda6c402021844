"""Reading feat_conv.pt (alfsum_jax.data.features) and picking action frames (data.frames)."""

import json
import os
import pickle
import types

import numpy as np
import pytest
import support

from alfsum_jax.contract import EOS_ID, PAD_ID
from alfsum_jax.data import alfred, features, frames, synthetic, views
from alfsum_jax.data.features import FeatureError
from alfsum_jax.data.views import FieldError

torch = pytest.importorskip("torch")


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


def _example(low_idxs, num_low_actions):
  """What ``select_frames`` reads of an example whose ``images`` have these ``low_idx``.

  ``frame_indices`` is computed by ``views.frame_indices``, as loading a trajectory does.
  """
  return types.SimpleNamespace(
    num_low_actions=num_low_actions,
    num_images=len(low_idxs),
    frame_indices=views.frame_indices(_images(low_idxs), num_low_actions),
  )


def _numbered_frames(n):
  """Frame k is filled with the value k, so the selection is readable from values."""
  return np.arange(n, dtype=np.float32)[:, None, None, None] * np.ones((1, 512, 7, 7), np.float32)


def test_first_frame_of_each_action_plus_stop_frame():
  example = _example([0, 0, 1, 2, 2, 2, 3], 4)  # filler frames after the first of each action
  out = frames.select_frames(_numbered_frames(7), example, "t/feat_conv.pt")
  assert out.shape == (5, 7, 7, 512) and out.dtype == np.float16
  np.testing.assert_array_equal(out[:, 0, 0, 0], [0, 2, 3, 6, 6])


def test_output_is_nhwc():
  feats = np.random.default_rng(0).normal(size=(3, 512, 7, 7)).astype(np.float32)
  out = frames.select_frames(feats, _example([0, 1, 1], 2), "p")
  np.testing.assert_array_equal(out[1, 3, 4, :], feats[1, :, 3, 4].astype(np.float16))
  assert out.flags["C_CONTIGUOUS"]


def test_quickstart_features_are_taken_as_is():
  # num_low_actions + 1 frames: no filler frames; the images are not consulted.
  out = frames.select_frames(_numbered_frames(4), _example([0, 0, 0, 1, 1, 2], 3), "p")
  np.testing.assert_array_equal(out[:, 0, 0, 0], [0, 1, 2, 3])


def test_frame_count_mismatch_raises():
  expected = "6 feature frames, but the trajectory has 5 images and 3 low-level actions"
  with pytest.raises(FeatureError, match=expected) as info:
    frames.select_frames(_numbered_frames(6), _example([0, 1, 1, 2, 2], 3), "t/x.pt")
  assert info.value.field == "num_frames" and info.value.path == "t/x.pt"
  assert "(expected 5 or 4)" in str(info.value)


def _synthetic_traj(low_idxs_of=None):
  """A synthetic ``traj_data`` dict; ``low_idxs_of(num_low_actions)`` replaces its images."""
  _, traj = synthetic.make_trajectory(0, seed=0)
  if low_idxs_of is not None:
    traj["images"] = _images(low_idxs_of(len(traj["plan"]["low_actions"])))
  return traj


def _parse(traj):
  return alfred.parse_trajectory(json.dumps(traj).encode())


def test_loaded_example_selects_the_first_image_of_each_action():
  traj = _synthetic_traj()
  example = alfred.make_example(_parse(traj), "train", "folder/trial", 0)
  actions, images = example.num_low_actions, traj["images"]
  assert actions == len(traj["plan"]["low_actions"]) and example.num_images == len(images)
  assert len(images) > actions + 1  # the synthetic images hold filler frames
  first = [next(n for n, im in enumerate(images) if im["low_idx"] == a) for a in range(actions)]
  out = frames.select_frames(_numbered_frames(len(images)), example, "p")
  np.testing.assert_array_equal(out[:, 0, 0, 0], first + [len(images) - 1])
  out = frames.select_frames(_numbered_frames(actions + 1), example, "p")
  np.testing.assert_array_equal(out[:, 0, 0, 0], np.arange(actions + 1))


# A trajectory whose images do not give every action a frame is rejected when it is loaded, so no
# example (and no frame selection) ever comes of it.
def test_action_without_frame_rejects_the_trajectory():
  traj = _synthetic_traj(lambda n: [0, 0] + list(range(2, n)) + [n - 1])
  with pytest.raises(FieldError, match=r"no frame for low-level action\(s\) \[1\]") as info:
    _parse(traj)
  assert info.value.field == "images"


def test_out_of_range_low_idx_rejects_the_trajectory():
  traj = _synthetic_traj(lambda n: list(range(n)) + [n])
  with pytest.raises(FieldError, match="out of range") as info:
    _parse(traj)
  assert info.value.field == f"images[{len(traj['images']) - 1}].low_idx"


def test_learnable_batch_target_is_function_of_features():
  """tests/support.py's batch (used by the model tests): its targets name the frames' objects."""
  batch = support.make_learnable_batch(6, num_objects=4, channels=16, height=2, width=2, seed=1)
  protos = support.object_prototypes(4, 16, seed=2)
  for n in range(6):
    length = int(batch["encoder_feature_mask"][n].sum())
    feats = batch["encoder_features"][n, :length].mean(axis=(1, 2))
    objects = np.argmax(feats @ protos.T, axis=1)
    np.testing.assert_array_equal(
      batch["decoder_target_tokens"][n, :length], support.FIRST_OBJECT_ID + objects
    )
    assert batch["decoder_target_tokens"][n, length] == EOS_ID
    np.testing.assert_array_equal(
      batch["encoder_input_tokens"][n, :length], support.FIRST_OBJECT_ID + objects
    )
    assert not batch["encoder_feature_mask"][n, length:].any()
    assert not batch["encoder_features"][n, length:].any()
  np.testing.assert_array_equal(
    batch["decoder_input_tokens"][:, 1:], batch["decoder_target_tokens"][:, :-1]
  )
  assert (batch["decoder_input_tokens"][:, 0] == PAD_ID).all()
  np.testing.assert_array_equal(
    batch["decoder_loss_weights"], (batch["decoder_target_tokens"] != PAD_ID).astype(np.float32)
  )
