"""Reliability II, the data side (issue #20): corruption never passes silently, one bad input never
costs a ``--on_error=skip`` run, nothing is cut or echoed without a count or a cap.

Every case uses real files made here: tar archives of synthetic trajectories
(``alfsum_jax.data.synthetic``) with flipped bits, bad headers or cut ends; split files that are a
directory, 100k-deep or hold a 5,000-digit integer; ``feat_conv.pt`` files written by ``torch.save``
(sparse, meta, stride-0 expanded, beyond float16); predict inputs. The command-line side (exit
codes, no traceback) is in tests/integration/test_preprocess_integrity.py.
"""

from __future__ import annotations

import dataclasses
import gzip
import io
import json
import lzma
import os
import pathlib
import shutil
import tarfile
import zipfile

import numpy as np
import pytest

from alfsum_jax import predict
from alfsum_jax.data import (
  alfred,
  features,
  frames,
  pipeline,
  preprocess,
  shards,
  synthetic,
  tokenizers,
  views,
)

SPLITS = ("train", "valid_seen")


# ============================================================================= archives


@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> tuple[str, str]:
  """8 train + 3 valid_seen synthetic trajectories (3 annotations each) and their split file."""
  out = tmp_path_factory.mktemp("integrity_synthetic")
  return synthetic.write_synthetic_alfred(
    str(out), num_train=8, num_valid_seen=3, num_valid_unseen=0, seed=5
  )


@pytest.fixture(scope="module")
def tar_bytes(small_root) -> bytes:
  """The small root as an uncompressed tar (json_2.1.0/<split>/<task>/<trial>/traj_data.json)."""
  buf = io.BytesIO()
  with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tar:
    tar.add(small_root[0], arcname="json_2.1.0")
  return buf.getvalue()


def _counts(results) -> dict:
  return {s: (len(r.examples), len(r.rejected)) for s, r in results.items()}


def _load(path, split_file):
  return alfred.load_alfred(str(path), split_file, SPLITS)


def _compress(kind: str, data: bytes) -> bytes:
  return {"gz": gzip.compress, "xz": lzma.compress, "tar": lambda d: d}[kind](data)


@pytest.mark.parametrize("kind", ["tar", "gz", "xz"])
def test_intact_archive_reads_every_entry(kind, small_root, tar_bytes, tmp_path):
  path = tmp_path / f"a.{kind}"
  path.write_bytes(_compress(kind, tar_bytes))
  results, _ = _load(path, small_root[1])
  assert _counts(results) == {"train": (24, 0), "valid_seen": (9, 0)}


def _member_offsets(tar_bytes: bytes) -> list[int]:
  with tarfile.open(fileobj=io.BytesIO(tar_bytes)) as tar:
    return [m.offset for m in tar.getmembers() if m.name.endswith(alfred.TRAJ_FILE)]


@pytest.mark.parametrize("kind", ["gz", "xz"])
@pytest.mark.parametrize("where", [0.3, 0.5, 0.7, -10])
def test_flipped_bit_in_compressed_archive_is_an_error(
  kind, where, small_root, tar_bytes, tmp_path
):
  """Before: a .tar.gz with a flipped bit was read with changed text, or cut short, and exit 0."""
  data = bytearray(_compress(kind, tar_bytes))
  at = int(len(data) * where) if where > 0 else len(data) + where  # -10: inside the trailer
  data[at] ^= 0x04
  path = tmp_path / f"flipped.{kind}"
  path.write_bytes(bytes(data))
  with pytest.raises(alfred.AlfredError) as info:
    _load(path, small_root[1])
  message = str(info.value)
  assert message.startswith(f"{path}: damaged archive at byte "), message
  name = {"gz": "gzip", "xz": "xz"}[kind]
  damage = (f"corrupt {name} data", "bad tar header", f"the compressed {name} data ends early")
  assert any(d in message for d in damage), message


def test_gzip_crc_is_checked_even_when_every_header_parses(small_root, tar_bytes, tmp_path):
  """A change inside a member's text: tar's headers are all intact, only the CRC can tell."""
  offset = _member_offsets(tar_bytes)[0] + 512  # the first trajectory's JSON
  data = gzip.compress(tar_bytes)
  # Recompress a changed tar, then put the old CRC back: the deflate data is valid, the CRC not.
  changed = bytearray(tar_bytes)
  changed[offset + 2] = ord("X") if changed[offset + 2] != ord("X") else ord("Y")
  bad = bytearray(gzip.compress(bytes(changed)))
  bad[-8:-4] = data[-8:-4]
  path = tmp_path / "crc.tar.gz"
  path.write_bytes(bytes(bad))
  assert tarfile.open(path, "r|gz").getmembers()  # Python's own stream reader accepts it
  with pytest.raises(alfred.AlfredError, match=r"corrupt gzip data \(.*incorrect data check"):
    _load(path, small_root[1])


@pytest.mark.parametrize("kind", ["tar", "gz", "xz"])
def test_bad_header_after_the_first_member_names_the_offset(kind, small_root, tar_bytes, tmp_path):
  """Before: stream mode stopped quietly at the bad header; the rest was 'not in the archive'."""
  offset = _member_offsets(tar_bytes)[3]
  data = bytearray(tar_bytes)
  data[offset + 5] ^= 0x01  # a name byte: the header checksum no longer matches
  path = tmp_path / f"header.{kind}"
  path.write_bytes(_compress(kind, bytes(data)))
  with pytest.raises(alfred.AlfredError) as info:
    _load(path, small_root[1])
  assert str(info.value) == (
    f"{path}: damaged archive at byte {offset:,} of the tar data: bad tar header (bad checksum)"
  )


@pytest.mark.parametrize("kind", ["tar", "gz", "xz"])
def test_truncated_archive_is_an_error(kind, small_root, tar_bytes, tmp_path):
  data = _compress(kind, tar_bytes)
  # Cut at a member boundary for the plain tar (every header parses; only the end marker is missing)
  cut = _member_offsets(tar_bytes)[5] if kind == "tar" else len(data) * 2 // 3
  path = tmp_path / f"cut.{kind}"
  path.write_bytes(data[:cut])
  with pytest.raises(alfred.AlfredError, match=r"damaged archive at byte .*truncated"):
    _load(path, small_root[1])


def test_data_after_the_end_marker_is_an_error(small_root, tar_bytes, tmp_path):
  path = tmp_path / "trailing.tar.gz"
  path.write_bytes(gzip.compress(tar_bytes + b"\x00" * 1024 + b"not a tar block" + b"\x00" * 497))
  with pytest.raises(alfred.AlfredError, match="data after the end-of-archive marker"):
    _load(path, small_root[1])


def test_concatenated_gzip_members_and_zero_padding_are_accepted(small_root, tar_bytes, tmp_path):
  half = len(tar_bytes) // 2
  path = tmp_path / "multi.tar.gz"
  path.write_bytes(gzip.compress(tar_bytes[:half]) + gzip.compress(tar_bytes[half:]) + bytes(64))
  results, _ = _load(path, small_root[1])
  assert _counts(results) == {"train": (24, 0), "valid_seen": (9, 0)}


def test_a_member_appended_twice_is_rejected_not_silently_replaced(small_root, tar_bytes, tmp_path):
  """``tar -r`` of a changed copy: the second member used to replace the first without a word."""
  with tarfile.open(fileobj=io.BytesIO(tar_bytes)) as tar:
    member = next(m for m in tar.getmembers() if m.name.endswith(alfred.TRAJ_FILE))
    original = tar.extractfile(member).read()
  path = tmp_path / "appended.tar"
  path.write_bytes(tar_bytes)
  with tarfile.open(path, "a") as tar:
    changed = original.replace(b'"task_desc": "', b'"task_desc": "CHANGED ', 1)
    info = tarfile.TarInfo(member.name)
    info.size = len(changed)
    tar.addfile(info, io.BytesIO(changed))
  results, _ = _load(path, small_root[1])
  task = "/".join(member.name.split("/")[2:4])
  rejected = [r for r in results["train"].rejected if r.task == task]
  assert len(rejected) == 3 and len(results["train"].rejected) == 3
  assert rejected[0].reason.startswith("more than one member for this file in the archive")
  assert not any("CHANGED" in e.summary for e in results["train"].examples)


def test_damaged_bzip2_archive_is_named_as_damaged(small_root, tar_bytes, tmp_path):
  import bz2

  data = bytearray(bz2.compress(tar_bytes))
  data[len(data) // 2] ^= 0x10
  path = tmp_path / "a.tar.bz2"
  path.write_bytes(bytes(data))
  with pytest.raises(alfred.AlfredError, match=r"damaged archive .*corrupt bzip2 data"):
    _load(path, small_root[1])


# ============================================================================= split files


def _split_file_error(path) -> str:
  with pytest.raises(alfred.AlfredError) as info:
    alfred.read_split_file(str(path))
  return str(info.value)


def test_split_file_that_is_a_directory(tmp_path):
  (tmp_path / "oct21.json").mkdir()
  assert _split_file_error(tmp_path / "oct21.json") == (
    f"{tmp_path / 'oct21.json'}: split file is a directory, expected a JSON file"
  )


def test_split_file_nested_100k_deep(tmp_path):
  path = tmp_path / "deep.json"
  path.write_text("[" * 100_000 + "]" * 100_000)
  assert _split_file_error(path) == f"{path}: not a valid JSON split file (nested too deeply)"


def test_split_file_with_a_5000_digit_integer(tmp_path):
  path = tmp_path / "digits.json"
  path.write_text('{"train": [{"task": "a/b", "repeat_idx": ' + "7" * 5000 + "}]}")
  message = _split_file_error(path)
  assert message.startswith(f"{path}: not a valid JSON split file (") and "4300" in message
  assert len(message) < 400


def test_split_file_fifo_is_not_opened(tmp_path):
  path = tmp_path / "fifo.json"
  os.mkfifo(path)
  assert _split_file_error(path).endswith(
    "split file is not a regular file (FIFO, socket or device)"
  )


def test_split_file_huge_task_string_is_shortened_in_the_message(tmp_path):
  path = tmp_path / "task.json"
  path.write_text(json.dumps({"train": [{"task": 12345678, "repeat_idx": 0}]}))
  assert _split_file_error(path).endswith("expected '<task folder>/<trial>', got 12345678")
  path.write_text(json.dumps({"train": [{"task": ["x"] * 100_000, "repeat_idx": 0}]}))
  message = _split_file_error(path)
  assert message.endswith("got a list of 100,000 items") and len(message) < 300


def test_split_file_errors_through_preprocess_name_the_file(tmp_path, small_root):
  (tmp_path / "dir.json").mkdir()
  with pytest.raises(alfred.AlfredError, match="split file is a directory"):
    preprocess.preprocess(small_root[0], str(tmp_path / "dir.json"), str(tmp_path / "out"))
  assert not (tmp_path / "out").exists()


# ============================================================================= per-example isolation


def _copy_root(small_root, tmp_path) -> tuple[pathlib.Path, str, list[pathlib.Path]]:
  root = tmp_path / "root"
  shutil.copytree(small_root[0], root / "json_2.1.0")
  split_file = str(tmp_path / "oct21.json")
  shutil.copy(small_root[1], split_file)
  files = sorted((root / "json_2.1.0" / "train").glob(f"*/*/{alfred.TRAJ_FILE}"))
  return root, split_file, files


def _edit(path: pathlib.Path, fn) -> None:
  data = json.loads(path.read_text())
  fn(data)
  path.write_text(json.dumps(data))


def test_scene_num_beyond_int32_rejects_only_its_entries(small_root, tmp_path):
  """Before: scene_num = 2**31 failed in the TFDS encoder: traceback, no manifest."""
  root, split_file, files = _copy_root(small_root, tmp_path)
  _edit(files[0], lambda d: d["scene"].update(scene_num=2**31))
  _edit(files[1], lambda d: d["scene"].update(scene_num=-(2**31) - 1))
  _edit(files[2], lambda d: d["scene"].update(scene_num=2**31 - 1))  # the largest int32: kept
  out = tmp_path / "out"
  manifest = preprocess.preprocess(
    str(root), split_file, str(out), ("train",), spm_vocab_size=0, show_progress=False
  )
  train = manifest["splits"]["train"]
  assert manifest["status"] == "complete"
  assert (train["examples"], train["rejected_count"], train["entries"]) == (18, 6, 24)
  by_path = {}
  for r in train["rejected"]:
    by_path.setdefault(r["path"], set()).add((r["field"], r["reason"]))
  assert by_path == {
    str(files[0]): {
      ("scene.scene_num", "2147483648 is outside the int32 range the shards store it in")
    },
    str(files[1]): {
      ("scene.scene_num", "-2147483649 is outside the int32 range the shards store it in")
    },
  }
  source = shards.open_split(str(out), "train", ("scene",))
  assert 2**31 - 1 in {source[i]["scene"] for i in range(len(source))}


@pytest.mark.parametrize(
  "field, value, source_field",
  [
    ("scene", 2**31, "scene.scene_num"),
    ("repeat_idx", 2**31, "repeat_idx"),
    ("num_images", 2**40, "images"),
    ("num_low_actions", -(2**31) - 1, "plan.low_actions"),
    ("frame_indices", (0, 2**31), "images"),
  ],
)
def test_every_integer_field_is_range_checked_for_its_stored_dtype(
  small_root, field, value, source_field
):
  """shards.check_record: whatever reaches the writer out of range is named, not a writer crash."""
  results, _ = alfred.load_alfred(small_root[0], small_root[1], ("train",))
  example = results["train"].examples[0]
  shards.check_record(example)  # a real example passes
  bad = dataclasses.replace(example, **{field: value})
  with pytest.raises(shards.RecordError) as info:
    shards.check_record(bad)
  assert info.value.field == source_field
  assert "outside the int32 range" in info.value.reason and field in info.value.reason


def test_record_that_the_writer_cannot_encode_rejects_that_example(small_root, tmp_path):
  """check_records moves an unstorable example (here a lone surrogate that slipped past the
  parser) to ``rejected`` with its path, and the run writes everything else."""
  results, provenance = alfred.load_alfred(small_root[0], small_root[1], ("train",))
  train = results["train"]
  bad = train.examples[4]
  train.examples[4] = dataclasses.replace(bad, summary="a \ud800 b")
  manifest = preprocess.write_dataset(
    results, provenance, str(tmp_path / "out"), spm_vocab_size=0, show_progress=False
  )
  counts = manifest["splits"]["train"]
  assert (counts["examples"], counts["rejected_count"]) == (23, 1)
  [r] = counts["rejected"]
  assert (r["path"], r["task"], r["repeat_idx"]) == (
    train.paths[bad.task],
    bad.task,
    bad.repeat_idx,
  )
  assert (r["field"], r["reason"]) == (
    "turk_annotations.anns.task_desc",
    "summary is not encodable as UTF-8 (surrogates not allowed at character 2)",
  )


def test_unforeseen_exception_while_parsing_rejects_only_that_file(
  small_root, tmp_path, monkeypatch
):
  """Any exception in reading / validating one trajectory costs its entries, not the run."""
  root, split_file, files = _copy_root(small_root, tmp_path)
  _edit(files[3], lambda d: d.update(task_type="boom"))
  original_parse = alfred.parse_trajectory

  def parse(raw):
    if b'"task_type": "boom"' in raw:
      raise MemoryError("simulated: a trajectory that exhausts memory")
    return original_parse(raw)

  monkeypatch.setattr(alfred, "parse_trajectory", parse)
  results, _ = alfred.load_alfred(str(root), split_file, ("train",))
  train = results["train"]
  assert (len(train.examples), len(train.rejected)) == (21, 3)
  assert {(r.path, r.field) for r in train.rejected} == {(str(files[3]), "")}
  assert train.rejected[0].reason == (
    "unexpected MemoryError: simulated: a trajectory that exhausts memory"
  )
  with pytest.raises(alfred.AlfredError, match="unexpected MemoryError"):
    alfred.load_alfred(str(root), split_file, ("train",), on_error="fail")


def test_empty_train_split_writes_the_manifest_and_says_why(small_root, tmp_path):
  """Before: a SentencePiece internal error and no manifest, so every reason was lost."""
  root, split_file, files = _copy_root(small_root, tmp_path)
  for f in files:
    f.write_text("{")
  out = tmp_path / "out"
  for stale in ("alfred_text/1.0.0", "tokenizers", "frames"):  # an earlier run's outputs
    (out / stale).mkdir(parents=True)
  (out / "manifest.json").write_text('{"stale": true}')
  (out / "tokenizers" / "spm.model").write_bytes(b"old")
  with pytest.raises(preprocess.DatasetError) as info:
    preprocess.preprocess(
      str(root), split_file, str(out), SPLITS, spm_vocab_size=100, show_progress=False
    )
  assert str(info.value) == f"{out}: train has 0 usable examples (24 rejected, see manifest.json)"
  manifest = json.loads((out / "manifest.json").read_text())
  assert manifest["status"] == "failed" and "train has 0 usable examples" in manifest["error"]
  train = manifest["splits"]["train"]
  assert (train["examples"], train["rejected_count"], train["entries"]) == (0, 24, 24)
  assert {r["field"] for r in train["rejected"]} == {""}
  assert all(r["reason"].startswith("not valid JSON") for r in train["rejected"])
  assert manifest["splits"]["valid_seen"]["examples"] == 9
  assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]  # nothing stale beside it


def test_output_and_features_folders_are_checked_before_the_load(small_root, tmp_path):
  """A typo in --features rejected every frame one by one; an output that is a file failed after
  the whole load with a traceback. Both are named at once now, and nothing is created."""
  a_file = tmp_path / "a_file"
  a_file.write_text("x")
  cases = {
    str(a_file): f"{a_file}: the output folder is not a folder",
    str(
      a_file / "sub"
    ): f"{a_file / 'sub'}: the output folder is under {a_file}, which is not a folder",
  }
  for out, message in cases.items():
    with pytest.raises(preprocess.DatasetError) as info:
      preprocess.preprocess(small_root[0], small_root[1], out, show_progress=False)
    assert str(info.value) == message
  missing = tmp_path / "feats_typo"
  with pytest.raises(preprocess.DatasetError, match=r"feats_typo: --features folder not found"):
    preprocess.preprocess(
      small_root[0], small_root[1], str(tmp_path / "out"), features_root=str(missing)
    )
  assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_a_failure_after_loading_keeps_the_manifest(small_root, tmp_path, monkeypatch):
  """A later step that fails (here the tokenizer trainer) still leaves counts and reasons."""
  root, split_file, files = _copy_root(small_root, tmp_path)
  files[0].write_text("[]")

  def broken(*args, **kwargs):
    raise RuntimeError("Internal: src/trainer_interface.cc(429) simulated")

  monkeypatch.setattr(tokenizers, "train_sentencepiece", broken)
  out = tmp_path / "out"
  with pytest.raises(RuntimeError, match="simulated"):
    preprocess.preprocess(str(root), split_file, str(out), SPLITS, show_progress=False)
  manifest = json.loads((out / "manifest.json").read_text())
  assert manifest["status"] == "failed" and manifest["error"].startswith("RuntimeError: Internal")
  assert manifest["splits"]["train"]["rejected_count"] == 3
  # The shards were written before the failure: a reader is told, not handed a half dataset.
  with pytest.raises(shards.IncompleteDataset, match=r"its preprocessing failed \(RuntimeError"):
    shards.open_split(str(out), "train")


# ============================================================================= feature files


torch = pytest.importorskip("torch")


def _example(num_images: int, num_low_actions: int):
  images = [{"low_idx": min(i, num_low_actions - 1)} for i in range(num_images)]
  return alfred.Example(
    split="train",
    task="t/x",
    repeat_idx=0,
    task_type="pick",
    scene=1,
    summary="s",
    instructions="i",
    high_descs=("i",),
    pddl="p",
    actions="a",
    actions_compact="a",
    pddl_params={},
    frame_indices=views.frame_indices(images, num_low_actions),
    num_images=num_images,
    num_low_actions=num_low_actions,
  )


def _save(tmp_path, obj, name="feat_conv.pt") -> str:
  path = str(tmp_path / name)
  torch.save(obj, path)
  return path


def _feature_error(path, trajectory=None) -> features.FeatureError:
  with pytest.raises(features.FeatureError) as info:
    features.load_feat_conv(path, trajectory)
  return info.value


def test_sparse_tensor_is_rejected_before_conversion(tmp_path):
  path = _save(tmp_path, torch.zeros(3, 512, 7, 7).to_sparse())
  e = _feature_error(path)
  assert (e.path, e.field) == (path, "layout") and "sparse_coo" in e.reason


def test_meta_device_tensor_is_rejected(tmp_path):
  path = _save(tmp_path, torch.empty(3, 512, 7, 7, device="meta"))
  e = _feature_error(path)
  assert (e.field, e.reason) == ("device", "expected a CPU tensor with its data, got device 'meta'")


def test_stride_zero_expanded_tensor_is_not_materialised(tmp_path):
  """Before: a 100 KB file of one frame expanded to 100,000 frames asked for 10 GB."""
  tensor = torch.ones(1, 512, 7, 7).expand(100_000, 512, 7, 7)
  path = _save(tmp_path, tensor)
  assert os.path.getsize(path) < 200_000
  e = _feature_error(path)
  assert e.field == "num_frames" and "100,000 frames, more than the 20,000 allowed" in e.reason
  # Within the frame limit the storage check names it: 40 frames claimed, 1 stored.
  e = _feature_error(_save(tmp_path, torch.ones(1, 512, 7, 7).expand(40, 512, 7, 7), "e.pt"))
  assert e.field == "storage" and e.reason.startswith(
    f"the tensor claims {40 * 512 * 49 * 4:,} bytes but its storage holds {512 * 49 * 4:,}"
  )


def test_frame_count_is_checked_against_the_trajectory_before_conversion(tmp_path, monkeypatch):
  path = _save(tmp_path, torch.ones(1, 512, 7, 7).expand(9_000, 512, 7, 7))
  converted = []
  real_to = torch.Tensor.to
  monkeypatch.setattr(
    torch.Tensor, "to", lambda self, *a, **k: converted.append(a) or real_to(self, *a, **k)
  )
  e = _feature_error(path, trajectory=(12, 5))
  assert (e.field, e.reason) == (
    "num_frames",
    "9,000 feature frames, but the trajectory has 12 images and 5 low-level actions "
    "(expected 12 or 6)",
  )
  assert converted == []


def test_quantized_and_nested_tensors_are_rejected(tmp_path):
  q = torch.quantize_per_tensor(torch.zeros(2, 512, 7, 7), 0.1, 0, torch.quint8)
  assert _feature_error(_save(tmp_path, q, "q.pt")).field == "layout"
  n = torch.nested.nested_tensor([torch.zeros(512, 7, 7)])
  assert _feature_error(_save(tmp_path, n, "n.pt")).field == "layout"


def test_a_view_of_a_larger_storage_and_a_transpose_are_kept(tmp_path):
  base = torch.arange(6 * 512 * 49, dtype=torch.float32).reshape(6, 512, 7, 7) / 1e4
  view = base[1:4]  # saved with the whole storage: holds more than it claims
  got = features.load_feat_conv(_save(tmp_path, view, "view.pt"), trajectory=(3, 2))
  assert np.array_equal(got, view.numpy())
  transposed = base.permute(0, 1, 3, 2)
  got = features.load_feat_conv(_save(tmp_path, transposed, "t.pt"))
  assert np.array_equal(got, transposed.numpy())


def test_values_beyond_float16_are_rejected_not_stored_as_inf(tmp_path):
  """Before: f32 values beyond 65504 became +-inf frames, with only a numpy warning."""
  example = _example(num_images=6, num_low_actions=5)
  feats = np.ones((6, 512, 7, 7), np.float32)
  feats[2, 10, 3, 3] = 70_000.0
  feats[4, 0, 0, 0] = -1e6
  with pytest.raises(features.FeatureError) as info:
    frames.select_frames(feats, example, "f.pt")
  assert (info.value.field, info.value.reason) == (
    "values",
    "2 of 6 frames hold values beyond the float16 range (|x| > 65504) that frames are stored in",
  )
  feats[2, 10, 3, 3] = feats[4, 0, 0, 0] = 65_504.0  # the largest float16: kept exactly
  got = frames.select_frames(feats, example, "f.pt")
  assert np.isfinite(got).all() and got.max() == 65_504.0


def test_float64_beyond_float32_is_named(tmp_path):
  t = torch.ones(2, 512, 7, 7, dtype=torch.float64)
  t[1, 0, 0, 0] = 1e300
  e = _feature_error(_save(tmp_path, t))
  assert (e.field, e.reason) == ("values", "values beyond the float32 range in 1 of 2 frames")


def test_zip_entry_declaring_more_than_the_limit_is_refused_before_torch_reads_it(
  tmp_path, monkeypatch
):
  """A few KB of deflated zeros that declare more than features.MAX_FILE_BYTES (lowered here
  to 1 MiB so that the test writes only a tiny file)."""
  monkeypatch.setattr(features, "MAX_FILE_BYTES", 2**20)
  path = _save(tmp_path, torch.zeros(1, 512, 7, 7))
  with zipfile.ZipFile(path) as z:
    entries = [(i.filename, z.read(i.filename)) for i in z.infolist()]
  bomb = str(tmp_path / "bomb.pt")
  with zipfile.ZipFile(bomb, "w", compression=zipfile.ZIP_DEFLATED) as z:
    for name, data in entries:
      z.writestr(name, data)
    z.writestr(entries[0][0].split("/")[0] + "/data/99", bytes(2 * 2**20))
  assert os.path.getsize(bomb) < 2**20
  e = _feature_error(bomb)
  assert e.field == "file" and e.reason.startswith("its entries unpack to ")
  assert e.reason.endswith("bytes, more than the 1,048,576 allowed")


def test_hostile_feature_files_in_a_skip_run_cost_only_their_trajectory(small_root, tmp_path):
  """write_frames: every hostile file above rejected with its path and field; the others stored."""
  results, provenance = alfred.load_alfred(small_root[0], small_root[1], ("train",))
  train = results["train"]
  tasks = list(dict.fromkeys(e.task for e in train.examples))
  first = {e.task: e for e in reversed(train.examples)}
  feat_root = tmp_path / "feats"
  hostile = {
    tasks[0]: (lambda ex: torch.zeros(ex.num_images, 512, 7, 7).to_sparse(), "layout"),
    tasks[1]: (lambda ex: torch.empty(ex.num_images, 512, 7, 7, device="meta"), "device"),
    tasks[2]: (
      lambda ex: torch.ones(1, 512, 7, 7).expand(ex.num_low_actions + 1, 512, 7, 7),
      "storage",
    ),
    tasks[3]: (lambda ex: torch.full((ex.num_images, 512, 7, 7), 1e5), "values"),
    tasks[4]: (lambda ex: torch.ones(ex.num_images + 7, 512, 7, 7), "num_frames"),
  }
  for task in tasks:
    make = hostile.get(task, (lambda ex: torch.rand(ex.num_low_actions + 1, 512, 7, 7), None))[0]
    (feat_root / "train" / task).mkdir(parents=True)
    torch.save(make(first[task]), str(feat_root / "train" / task / features.FEAT_FILE))
  out = tmp_path / "out"
  manifest = preprocess.write_dataset(
    results, provenance, str(out), spm_vocab_size=0, features_root=str(feat_root),
    show_progress=False,
  )  # fmt: skip
  summary = manifest["frames"]["train"]
  got = {r["task"]: (r["path"], r["field"]) for r in summary["rejected"]}
  assert got == {
    t: (str(feat_root / "train" / t / features.FEAT_FILE), field)
    for t, (_, field) in hostile.items()
  }
  assert summary["trajectories"] == len(tasks) - len(hostile)
  assert summary["examples_without_frames"] == 3 * len(hostile)
  store = frames.FrameStore(str(out), "train")
  for task in tasks[len(hostile) :]:
    assert np.isfinite(store.get(task)).all()


# ============================================================================= truncation counts


SPEC = pipeline.PipelineSpec(
  source_view="actions", target_view="instructions", source_buckets=(8, 16), target_buckets=(8,),
  batch_size=8,
)  # fmt: skip


def _lengths(data_dir, split, view, tok, dedup):
  source = shards.open_split(data_dir, split, (view, "pddl_in_train"))
  rows = [source[i] for i in range(len(source))]
  rows = [r for r in rows if not (dedup and r["pddl_in_train"])]
  return [len(tok.encode(r[view].decode())) + 1 for r in rows]


def test_truncation_is_counted_per_split_and_side(synthetic_data):
  spm = tokenizers.load_tokenizer("spm", synthetic_data.data_dir)
  for split, dedup in (("train", False), ("valid_seen", True)):
    stats = pipeline.truncation_stats(synthetic_data.data_dir, SPEC, spm, spm, split=split)
    src = _lengths(synthetic_data.data_dir, split, "actions", spm, dedup)
    tgt = _lengths(synthetic_data.data_dir, split, "instructions", spm, dedup)
    assert stats.examples == len(src) > 0
    assert stats.source_truncated == sum(n > 16 for n in src) > 0
    assert stats.target_truncated == sum(n > 8 for n in tgt) > 0
    assert (stats.max_source, stats.max_target) == (16, 8)
    [source_line, target_line] = stats.warnings()
    assert source_line.startswith(f"warning: {split}: {stats.source_truncated} of {len(src)} ")
    assert "source longer than the largest bucket, truncated to 16 tokens" in source_line
    assert "target longer than the largest bucket, truncated to 8 tokens" in target_line


def test_no_warning_when_nothing_is_cut(synthetic_data):
  spm = tokenizers.load_tokenizer("spm", synthetic_data.data_dir)
  roomy = dataclasses.replace(SPEC, source_buckets=(4096,), target_buckets=(4096,))
  stats = pipeline.truncation_stats(synthetic_data.data_dir, roomy, spm, spm, split="train")
  assert (stats.source_truncated, stats.target_truncated, stats.warnings()) == (0, 0, [])
  assert stats.to_json()["examples"] == synthetic_data.manifest["splits"]["train"]["examples"]


def test_counter_sums_the_flags_the_batches_carry(synthetic_data):
  """The per-batch flags (dropped by model_inputs) add up to the whole-split count."""
  spm = tokenizers.load_tokenizer("spm", synthetic_data.data_dir)
  ds = pipeline.eval_dataset(synthetic_data.data_dir, SPEC, spm, spm, split="valid_seen")
  counter = pipeline.TruncationCounter("valid_seen", SPEC)
  for batch in ds:
    counter.update(batch)
  whole = pipeline.truncation_stats(synthetic_data.data_dir, SPEC, spm, spm, split="valid_seen")
  assert counter.stats == whole


# ============================================================================= predict inputs


@pytest.mark.parametrize("spec", ["traj_data.jsn", "my_trajectory", "notes.md", "~/nope/traj.json"])
def test_mistyped_paths_are_errors_not_text(spec):
  """Before: a mistyped path without a separator was summarised as if it were a plan."""
  with pytest.raises(FileNotFoundError, match="no such file or folder"):
    predict.collect_inputs(spec, "pddl")


def test_single_step_texts_are_still_typed_text():
  [step] = predict.collect_inputs("LookDown", "actions")
  assert (step.id, step.kind, step.rejected, step.text) == ("typed", "typed text", "", "LookDown")
  for word in ("PickupObject", "ToggleObjectOn", "RotateLeft", "GotoLocation"):
    [typed] = predict.collect_inputs(word, "actions" if word != "GotoLocation" else "pddl")
    assert (typed.id, typed.text) == ("typed", word)
  [plan] = predict.collect_inputs("GotoLocation desk", "pddl")
  assert (plan.kind, plan.rejected) == ("typed text", "")


def _only(path, view="pddl") -> predict.Input:
  [inp] = predict.collect_inputs(str(path), view)
  return inp


def test_empty_blank_undecodable_and_binary_files_are_rejected(tmp_path):
  (tmp_path / "empty.txt").write_bytes(b"")
  (tmp_path / "blank.jsonl").write_bytes(b"\n \n")
  (tmp_path / "latin1.jsonl").write_bytes('{"text": "GotoLocation caf\xe9"}\n'.encode("latin-1"))
  (tmp_path / "bin.log").write_bytes(b"GotoLocation desk\x00\x01\x02")
  (tmp_path / "bad.txt").write_bytes(b"\xff\xfe GotoLocation")
  (tmp_path / "empty.json").write_bytes(b"")
  assert _only(tmp_path / "empty.txt").rejected == "empty file"
  assert _only(tmp_path / "blank.jsonl").rejected == "blank file (whitespace only)"
  assert (
    _only(tmp_path / "latin1.jsonl").rejected == "not UTF-8 (invalid continuation byte at byte 26)"
  )
  assert _only(tmp_path / "bin.log").rejected == "a binary file (NUL byte at character 17)"
  assert _only(tmp_path / "bad.txt").rejected.startswith(
    "not UTF-8 text (invalid start byte at byte 0"
  )
  assert _only(tmp_path / "empty.json").rejected == "empty file"


def test_fifo_in_a_folder_is_rejected_without_blocking(tmp_path):
  os.mkfifo(tmp_path / "pipe.txt")
  (tmp_path / "ok.txt").write_text("GotoLocation desk")
  got = {pathlib.Path(i.id).name: i.rejected for i in predict.collect_inputs(str(tmp_path), "pddl")}
  assert got == {"ok.txt": "", "pipe.txt": "not a regular file (FIFO, socket or device)"}


def test_echo_is_capped_and_stripped_of_control_characters(tmp_path):
  hostile = "GotoLocation desk\x1b[2J\x1b]0;owned\x07 \u202eevil " + "PickupObject pen, " * 2000
  (tmp_path / "rows.jsonl").write_text(
    json.dumps({"id": "\x1b[31mred" + "x" * 5000, "text": hostile})
  )
  [inp] = predict.collect_inputs(str(tmp_path / "rows.jsonl"), "pddl")
  assert inp.text == hostile.strip()  # the model reads the whole text
  row = predict.echo_row(inp)
  assert row["input_chars"] == len(hostile.strip())
  for key in ("id", "input"):
    assert not any(ord(c) < 32 or 0x7F <= ord(c) <= 0x9F or c == "\u202e" for c in row[key])
    assert len(row[key]) <= predict.ECHO_CHARS + 40
  assert row["id"].startswith("\\x1b[31mred") and row["input"].endswith("more characters]")


def test_error_messages_about_a_typed_input_are_capped():
  spec = "/no/such/" + "a" * 100_000
  with pytest.raises(FileNotFoundError) as info:
    predict.collect_inputs(spec, "pddl")
  assert len(str(info.value)) < 400 and "99,809 more characters]" in str(info.value)


# ============================================================================= printable text


def test_printable_escapes_terminal_controls_and_caps():
  assert views.printable("a\x1b[31mb\u202ec\x00") == "a\\x1b[31mb\\u202ec\\x00"
  assert views.printable("x" * 10, 4) == "xxxx... [6 more characters]"
  assert views.printable("\ud800") == "\\ud800"
  assert views.shorten(10**5000) == "an integer of about 5,000 digits"
