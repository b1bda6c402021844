r"""SYNTHETIC ``feat_conv.pt`` files for synthetic trajectories, learnable from the frames.

Real ALFRED features are not reachable offline, so the frame models are
proven on files in the real format (float32 ``[A + 1, 512, 7, 7]``, ALFRED's
"modeling quickstart" frame count: one per low-level action plus the stop
frame, saved with ``torch.save``) whose content encodes the trajectory: the
frame of each action is a fixed random pattern of the action name plus one
of the object it touches, with noise. A model that reads the frames can
therefore recover the plan and, through it, the summary.

    python -m alfsum_jax.data.synthetic_features --alfred_root R --out F
"""

from __future__ import annotations

import hashlib
import json
import os

from absl import app, flags
import numpy as np

from alfsum_jax.data import alfred, features

SHAPE_CHW = features.FEAT_SHAPE_CHW


def _pattern(word: str) -> np.ndarray:
  seed = int.from_bytes(hashlib.sha256(word.encode()).digest()[:4], "little")
  rng = np.random.default_rng(seed)
  return np.maximum(rng.normal(size=SHAPE_CHW), 0.0).astype(np.float32)


def trajectory_features(traj: alfred.Trajectory, seed: int, noise: float = 0.3) -> np.ndarray:
  rng = np.random.default_rng(seed)
  frames = []
  for step in traj.action_steps + ("Stop",):
    words = step.split()
    frame = sum(_pattern(w) for w in words) / len(words)
    frames.append(np.maximum(frame + noise * rng.normal(size=SHAPE_CHW), 0.0))
  return np.stack(frames).astype(np.float32)


def write_feature_files(alfred_root: str, out_root: str, seed: int = 0) -> int:
  """One ``<out>/<split>/<task>/feat_conv.pt`` per trajectory under ``alfred_root``; returns the count."""
  import torch

  source = alfred.DirectorySource(alfred_root)
  count = 0
  for split in alfred.SPLITS:
    split_dir = os.path.join(source.root, split)
    if not os.path.isdir(split_dir):
      continue
    for folder in sorted(os.listdir(split_dir)):
      for trial in sorted(os.listdir(os.path.join(split_dir, folder))):
        task = f"{folder}/{trial}"
        with open(source.path(split, task), "rb") as f:
          traj = alfred.parse_trajectory(f.read())
        feats = trajectory_features(traj, seed + count)
        out_dir = os.path.join(out_root, split, task)
        os.makedirs(out_dir, exist_ok=True)
        torch.save(torch.from_numpy(feats), os.path.join(out_dir, features.FEAT_FILE))
        count += 1
  with open(os.path.join(out_root, "SYNTHETIC.json"), "w") as f:
    json.dump({"synthetic": True, "files": count, "frames": "one per low-level action + stop"}, f)
  return count


def _define_flags() -> None:
  """Flags exist only when run as a script, so importing this module never clashes."""
  flags.DEFINE_string("alfred_root", None, "Synthetic json_2.1.0 folder.", required=True)
  flags.DEFINE_string("out", None, "Output features root.", required=True)


def main(argv):
  del argv
  f = flags.FLAGS
  n = write_feature_files(f.alfred_root, f.out)
  print(f"wrote {n} SYNTHETIC feat_conv.pt files under {f.out}")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
