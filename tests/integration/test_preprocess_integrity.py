"""``python -m alfsum_jax.data.preprocess`` on damaged and hostile inputs (issue #20, data side).

End to end through the command line, on synthetic trajectories (``alfsum_jax.data.synthetic``):
a damaged archive stops with exit 2 and one line naming the archive and the byte offset; a hostile
trajectory or feature file costs only its own entries under ``--on_error=skip`` (exit 0, the
manifest names each); a train split with nothing usable exits 2 with the manifest written; a
hostile split file exits 2 with the reason; nothing printed carries a terminal control sequence;
never a traceback. The in-process cases are in tests/unit/test_data_integrity.py.
"""

from __future__ import annotations

import gzip
import io
import json
import pathlib
import shutil
import subprocess
import sys
import tarfile

import pytest
import support

from alfsum_jax.data import alfred, features, synthetic


def _preprocess(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
  return subprocess.run(
    [sys.executable, "-m", "alfsum_jax.data.preprocess", *args, "--spm_vocab_size", "0"],
    cwd=support.REPO_ROOT,
    env=support.subprocess_env(),
    capture_output=True,
    text=True,
    timeout=timeout,
    check=False,
  )


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory) -> tuple[pathlib.Path, str]:
  out = tmp_path_factory.mktemp("preprocess_integrity")
  root, split_file = synthetic.write_synthetic_alfred(
    str(out), num_train=6, num_valid_seen=2, num_valid_unseen=0, seed=11
  )
  return pathlib.Path(root), split_file


def _copy(synthetic_root, tmp_path) -> tuple[pathlib.Path, str, list[pathlib.Path]]:
  root = tmp_path / "json_2.1.0"
  shutil.copytree(synthetic_root[0], root)
  split_file = str(tmp_path / "oct21.json")
  shutil.copy(synthetic_root[1], split_file)
  return root, split_file, sorted((root / "train").glob(f"*/*/{alfred.TRAJ_FILE}"))


def _no_traceback(proc: subprocess.CompletedProcess) -> None:
  assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr[-3000:]


def test_flipped_bits_in_a_tar_gz_stop_the_run_naming_archive_and_offset(synthetic_root, tmp_path):
  buf = io.BytesIO()
  with tarfile.open(fileobj=buf, mode="w") as tar:
    tar.add(synthetic_root[0], arcname="json_2.1.0")
  data = bytearray(gzip.compress(buf.getvalue()))
  for at in (len(data) // 3, len(data) // 2):
    data[at] ^= 0x20
  archive = tmp_path / "json_2.1.0.tar.gz"
  archive.write_bytes(bytes(data))
  out = tmp_path / "out"
  proc = _preprocess(
    "--alfred_root", str(archive), "--split_file", synthetic_root[1], "--out", str(out)
  )
  assert proc.returncode == 2, proc.stderr[-3000:]
  [line] = [x for x in proc.stderr.splitlines() if x.startswith("error: ")]
  assert line.startswith(f"error: {archive}: damaged archive at byte "), line
  _no_traceback(proc)
  assert not (out / "manifest.json").exists()  # nothing was read that could be trusted


def test_hostile_trajectory_and_feature_file_cost_only_their_entries(synthetic_root, tmp_path):
  """scene_num = 2**31 (failed in the TFDS encoder) and a sparse feat_conv.pt (failed in the
  numpy conversion) each aborted the whole run, with no manifest; now exit 0 and both named."""
  torch = pytest.importorskip("torch")
  root, split_file, files = _copy(synthetic_root, tmp_path)
  trajectories = [alfred.parse_trajectory(f.read_bytes()) for f in files]
  data = json.loads(files[0].read_text())
  data["scene"]["scene_num"] = 2**31
  files[0].write_text(json.dumps(data))
  feats = tmp_path / "features"
  tasks = [f"{f.parent.parent.name}/{f.parent.name}" for f in files]
  for task, traj in zip(tasks, trajectories):
    (feats / "train" / task).mkdir(parents=True)
    t = torch.rand(len(traj.action_steps) + 1, 512, 7, 7)
    torch.save(
      t.to_sparse() if task == tasks[1] else t, str(feats / "train" / task / "feat_conv.pt")
    )
  out = tmp_path / "out"
  proc = _preprocess(
    *("--alfred_root", str(root), "--split_file", split_file, "--out", str(out)),
    *("--splits", "train", "--features", str(feats)),
  )
  assert proc.returncode == 0, proc.stderr[-3000:]
  _no_traceback(proc)
  manifest = json.loads((out / "manifest.json").read_text())
  assert manifest["status"] == "complete"
  train = manifest["splits"]["train"]
  assert (train["entries"], train["examples"], train["rejected_count"]) == (18, 15, 3)
  assert {(r["path"], r["field"]) for r in train["rejected"]} == {
    (str(files[0]), "scene.scene_num")
  }
  assert (
    f"rejected [train] {files[0]}: scene.scene_num: 2147483648 is outside the int32" in proc.stdout
  )
  frames = manifest["frames"]["train"]
  [bad] = frames["rejected"]
  assert (bad["task"], bad["field"]) == (tasks[1], "layout")
  assert bad["path"] == str(feats / "train" / tasks[1] / features.FEAT_FILE)
  assert frames["trajectories"] == len(tasks) - 2  # the scene_num file has no example to frame


def test_train_split_with_nothing_usable_exits_2_and_keeps_the_manifest(synthetic_root, tmp_path):
  """Before: a SentencePiece internal error, a traceback and no manifest."""
  root, split_file, files = _copy(synthetic_root, tmp_path)
  for f in files:
    f.write_bytes(b"\xff not json")
  out = tmp_path / "out"
  proc = subprocess.run(
    [
      sys.executable, "-m", "alfsum_jax.data.preprocess", "--alfred_root", str(root),
      "--split_file", split_file, "--out", str(out), "--spm_vocab_size", "50",
    ],
    cwd=support.REPO_ROOT, env=support.subprocess_env(), capture_output=True, text=True,
    timeout=300, check=False,
  )  # fmt: skip
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert (
    f"error: {out}: train has 0 usable examples (18 rejected, see manifest.json)" in proc.stderr
  )
  _no_traceback(proc)
  manifest = json.loads((out / "manifest.json").read_text())
  assert manifest["status"] == "failed"
  assert manifest["splits"]["train"]["rejected_count"] == 18
  assert {r["reason"].split(" (")[0] for r in manifest["splits"]["train"]["rejected"]} == {
    "not UTF-8"
  }


@pytest.mark.parametrize("case", ["directory", "deep", "digits"])
def test_hostile_split_file_exits_2_with_the_reason(case, synthetic_root, tmp_path):
  path = tmp_path / "oct21.json"
  if case == "directory":
    path.mkdir()
    reason = "split file is a directory, expected a JSON file"
  elif case == "deep":
    path.write_text("[" * 100_000 + "]" * 100_000)
    reason = "not a valid JSON split file (nested too deeply)"
  else:
    path.write_text('{"train": [{"task": "a/b", "repeat_idx": ' + "9" * 5000 + "}]}")
    reason = "not a valid JSON split file (Exceeds the limit (4300 digits)"
  proc = _preprocess(
    "--alfred_root", str(synthetic_root[0]), "--split_file", str(path), "--out", str(tmp_path / "o")
  )
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert f"error: {path}: {reason}" in proc.stderr, proc.stderr[-2000:]
  _no_traceback(proc)


def test_terminal_control_sequences_in_inputs_are_printed_escaped(synthetic_root, tmp_path):
  """A split-file task with an escape sequence is rejected (no such file) and printed inert."""
  root, split_file, _ = _copy(synthetic_root, tmp_path)
  entries = json.loads(pathlib.Path(split_file).read_text())
  entries["train"].append({"task": "evil\x1b[2J\x1b]0;pwned\x07/trial_\u202ex", "repeat_idx": 0})
  pathlib.Path(split_file).write_text(json.dumps(entries))
  proc = _preprocess(
    *("--alfred_root", str(root), "--split_file", split_file, "--out", str(tmp_path / "out")),
    *("--splits", "train"),
  )
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "evil\\x1b[2J\\x1b]0;pwned\\x07/trial_\\u202ex" in proc.stdout
  assert not any(c in proc.stdout for c in "\x1b\x07\u202e")
