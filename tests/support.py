"""Helpers shared by the test tiers (not fixtures: those are in conftest.py)."""

from __future__ import annotations

import os
import pathlib

import numpy as np

from alfsum_jax import config_lib
from alfsum_jax.contract import EOS_ID, PAD_ID

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
FIRST_OBJECT_ID = 3  # ids of synthetic "object" tokens start after PAD=0, EOS=1, UNK=2


def subprocess_env(**extra: str) -> dict[str, str]:
  """This process's environment for a child Python: the checkout importable, offline, the
  session's XLA cache and test XLA flags (conftest.py sets them)."""
  env = dict(os.environ, HF_HUB_OFFLINE="1", **extra)
  env["PYTHONPATH"] = os.pathsep.join(
    p for p in (str(REPO_ROOT), str(REPO_ROOT / "tests"), os.environ.get("PYTHONPATH")) if p
  )
  return env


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
  position, plus noise). The target is ``[3 + o_1, ..., 3 + o_F, EOS]``, and
  ``encoder_input_tokens`` holds the same ids (without EOS) so text and
  multimodal models see a learnable source too. Padding frames are zeros with
  mask 0; padding tokens are 0.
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


def vocab_for_count(count_of_vocab, target: int) -> tuple[float, int, int]:
  """Solves ``count(V) = target`` for a count affine in V: (real V, nearest int V, its gap)."""
  base = count_of_vocab(1000)
  slope = count_of_vocab(1001) - base
  v_real = 1000 + (target - base) / slope
  v_int = int(round(v_real))
  return v_real, v_int, count_of_vocab(v_int) - target


def make_batches(
  num: int,
  rows: int = 16,
  src: int = 24,
  tgt: int = 12,
  vocab: int = 512,
  seed: int = 0,
  padding_rows: int = 2,
) -> list[dict[str, np.ndarray]]:
  """Model batches (alfsum_jax.contract's keys) of random lengths; the last rows are eval-style
  padding (``example_valid`` False, zero loss weight)."""
  rng = np.random.default_rng(seed)
  out = []
  for _ in range(num):
    enc = np.zeros((rows, src), np.int32)
    target = np.zeros((rows, tgt), np.int32)
    for r in range(rows):
      n_src, n_tgt = rng.integers(3, src + 1), rng.integers(2, tgt + 1)
      enc[r, : n_src - 1] = rng.integers(3, vocab, n_src - 1)
      enc[r, n_src - 1] = 1
      target[r, : n_tgt - 1] = rng.integers(3, vocab, n_tgt - 1)
      target[r, n_tgt - 1] = 1
    valid = np.ones(rows, bool)
    valid[rows - padding_rows :] = False
    out.append(
      {
        "encoder_input_tokens": enc,
        "decoder_input_tokens": np.pad(target[:, :-1], ((0, 0), (1, 0))),
        "decoder_target_tokens": target,
        "decoder_loss_weights": ((target != 0) & valid[:, None]).astype(np.float32),
        "example_valid": valid,
      }
    )
  return out


def optimizer_config(**overrides):
  """The base config's optimizer block with some fields replaced."""
  cfg = config_lib.base_config().optimizer
  cfg.update(overrides)
  return cfg


def legacy_t5_block(**fields) -> dict:
  """``model.t5`` as runs saved it before sizes had names: ``preset`` and 0 for "the preset's"."""
  block = dict(
    preset="tiny", d_model=0, d_kv=0, d_ff=0, num_layers=0, num_decoder_layers=0, num_heads=0,
    dropout_rate=0.1, feed_forward_proj="relu", tie_word_embeddings=True, dtype="float32",
    param_dtype="float32", scan_layers=False, remat=False,
  )  # fmt: skip
  return {**block, **fields}


def chromium(path: str | os.PathLike, fragment: str = "", screenshot: str | None = None) -> str:
  """The DOM of a local HTML file after its scripts ran, in headless Chromium (Debian's
  ``chromium``); with ``screenshot``, also a 1280x900 PNG of the page there. Skips without it."""
  import shutil
  import subprocess

  import pytest

  binary = shutil.which("chromium") or shutil.which("chromium-browser")
  if binary is None:
    pytest.skip("headless Chromium is not installed (apt-get install -y chromium)")
  url = pathlib.Path(path).resolve().as_uri() + (f"#{fragment}" if fragment else "")
  args = [binary, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
          "--disable-dev-shm-usage", "--window-size=1280,900"]  # fmt: skip
  args += [f"--screenshot={screenshot}", url] if screenshot else ["--dump-dom", url]
  proc = subprocess.run(args, capture_output=True, text=True, timeout=120, check=False)
  assert proc.returncode == 0, proc.stderr[-2000:]
  return proc.stdout
