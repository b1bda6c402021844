"""ArrayRecord shards of the ALFRED text views, written through a TFDS builder.

The builder is only a writer: examples are loaded by :mod:`alfsum_jax.data.alfred`
first and handed to it. Readers never need this class: the written directory
is self-describing (``features.json``, ``dataset_info.json``) and is opened
with :func:`open_split` (``tfds.builder_from_directory``), which gives a
random-access ``tfds`` data source that ``grain.MapDataset.source`` takes.

Layout under the preprocessing output ``O``::

    O/manifest.json                  counts, rejected inputs, provenance
    O/alfred_text/1.0.0/*.array_record-*   one file set per split (group_size:1)
    O/tokenizers/                    the SentencePiece model and word vocabularies
    O/frames/                        frame features (added by the --features pass)
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import json
import os

import numpy as np
import tensorflow_datasets as tfds
from tensorflow_datasets.proto import tf_example_pb2

from alfsum_jax.data import alfred, views

BUILDER_NAME = "alfred_text"
VERSION = "1.0.0"

TEXT_FIELDS = (
  "example_id",
  "split",
  "task",
  "task_folder",
  "trial",
  "task_type",
  "summary",
  "instructions",
  "pddl",
  "actions",
  "actions_compact",
  "pddl_params",
)


def _features() -> tfds.features.FeaturesDict:
  spec = {name: tfds.features.Text() for name in TEXT_FIELDS}
  spec.update(
    {
      "repeat_idx": np.int32,
      "scene": np.int32,
      "num_images": np.int32,
      "num_low_actions": np.int32,
      "pddl_in_train": np.bool_,
      # Variable-length 1-D tensors, not Sequence(...) features: TFDS encodes a Sequence element by
      # element in Python (1.6M frame indices on ALFRED train); a Tensor is encoded as one array.
      # Decoded, both are the same 1-D arrays (int32; text as bytes).
      "high_descs": tfds.features.Tensor(shape=(None,), dtype=np.object_),
      "frame_indices": tfds.features.Tensor(shape=(None,), dtype=np.int32),
    }
  )
  return tfds.features.FeaturesDict(spec)


def example_record(example: alfred.Example) -> dict:
  record = {f.name: getattr(example, f.name) for f in dataclasses.fields(example)}
  record.update(
    example_id=example.example_id,
    task_folder=example.task_folder,
    trial=example.trial,
    pddl_params=json.dumps(example.pddl_params, sort_keys=True),
    high_descs=list(example.high_descs),
    frame_indices=list(example.frame_indices),
  )
  return record


# Where a record field comes from in traj_data.json / the split file (what a rejection names).
SOURCE_FIELDS = {
  "repeat_idx": "repeat_idx",
  "scene": "scene.scene_num",
  "num_images": "images",
  "num_low_actions": "plan.low_actions",
  "frame_indices": "images",
  "task_type": "task_type",
  "summary": "turk_annotations.anns.task_desc",
  "instructions": "turk_annotations.anns.high_descs",
  "high_descs": "turk_annotations.anns.high_descs",
  "pddl": "plan.high_pddl",
  "actions": "plan.low_actions",
  "actions_compact": "plan.low_actions",
  "pddl_params": "pddl_params",
  "example_id": "task",  # the split file's task (folder and trial)
  "task": "task",
  "task_folder": "task",
  "trial": "task",
}


class RecordError(ValueError):
  """One example cannot be stored: the record field, where it comes from, and why."""

  def __init__(self, field: str, reason: str):
    super().__init__(f"field {field!r}: {reason}")
    self.field, self.reason = field, reason


def check_record(example: alfred.Example, features: tfds.features.FeaturesDict | None = None):
  """Raises :class:`RecordError` unless ``example`` encodes exactly as the shards store it.

  Every integer field is range-checked for the dtype it is stored as (a value beyond int32 would
  otherwise fail inside TFDS's writer and stop the whole run), every text field must encode as
  UTF-8 (a lone surrogate in a split-file task name would fail the writer's serialization), then
  the record is encoded by the same TFDS features as the writer uses, so whatever else could
  fail there fails here, for this example alone.
  """
  features = features or _features()
  record = generator_record(example)
  for name, feature in features.items():
    dtype = np.dtype(feature.np_dtype)
    if dtype.kind not in "iu":
      continue
    values = np.asarray(record[name], dtype=object).reshape(-1)
    info = np.iinfo(dtype)
    for value in values:
      if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise RecordError(
          SOURCE_FIELDS.get(name, name), f"{name}: expected an integer, got {type(value).__name__}"
        )
      if not info.min <= int(value) <= info.max:
        raise RecordError(
          SOURCE_FIELDS.get(name, name),
          f"{name} = {views.shorten(int(value))} is outside the {dtype} range "
          f"[{info.min}, {info.max}] it is stored as",
        )
  for name in TEXT_FIELDS:  # serialized as UTF-8 (a lone surrogate from the split file would fail)
    try:
      record[name].encode("utf-8")
    except UnicodeEncodeError as e:
      raise RecordError(
        SOURCE_FIELDS.get(name, name),
        f"{name} is not encodable as UTF-8 ({e.reason} at character {e.start})",
      ) from None
  try:
    features.encode_example(record)
  except Exception:  # find the field, then report it
    for name, feature in features.items():
      try:
        feature.encode_example(record[name])
      except Exception as e:
        raise RecordError(
          SOURCE_FIELDS.get(name, name),
          f"{name} cannot be stored: {type(e).__name__}: {views.printable(str(e))}",
        ) from None
    raise


def generator_record(example: alfred.Example) -> dict:
  """The record as the builder hands it to TFDS (text lists as bytes, int lists as int32)."""
  record = example_record(example)
  record["high_descs"] = np.asarray([h.encode("utf-8") for h in record["high_descs"]], dtype=object)
  frame_indices = record["frame_indices"]
  if any(not -(2**31) <= i < 2**31 for i in frame_indices):
    record["frame_indices"] = frame_indices  # left as Python ints: check_record names the value
  else:
    record["frame_indices"] = np.asarray(frame_indices, np.int32)
  return record


class AlfredText(tfds.core.GeneratorBasedBuilder):
  """ALFRED text views, one record per split-file annotation."""

  VERSION = tfds.core.Version(VERSION)  # module VERSION string
  RELEASE_NOTES = {str(VERSION): "Text views of json_2.1.0 (summary, instructions, pddl, actions)."}

  def __init__(self, *, examples: dict[str, Sequence[alfred.Example]] | None = None, **kwargs):
    self._examples = examples or {}
    super().__init__(**kwargs)

  def _info(self) -> tfds.core.DatasetInfo:
    return tfds.core.DatasetInfo(
      builder=self,
      description=__doc__,
      features=_features(),
      homepage="https://askforalfred.com/",
      citation="Shridhar et al., ALFRED, CVPR 2020",
    )

  def _split_generators(self, dl_manager):
    del dl_manager
    return {split: self._generate_examples(split) for split in self._examples}

  def _generate_examples(self, split: str = ""):
    for example in self._examples[split]:
      yield example.example_id, generator_record(example)


def write_shards(examples: dict[str, Sequence[alfred.Example]], out_dir: str) -> str:
  """Writes every split as ArrayRecord; returns the builder's data directory."""
  builder = AlfredText(examples=examples, data_dir=out_dir, file_format="array_record")
  builder.download_and_prepare(
    download_config=tfds.download.DownloadConfig(
      manual_dir=out_dir, compute_stats=tfds.download.ComputeStatsMode.SKIP
    )
  )
  return builder.data_dir


def shard_dir(out_dir: str) -> str:
  return os.path.join(out_dir, BUILDER_NAME, VERSION)


SCALAR_INT_FIELDS = ("repeat_idx", "scene", "num_images", "num_low_actions", "pddl_in_train")
TEXT_LIST_FIELDS = ("high_descs",)  # a tuple of bytes per record


class FieldSource:
  """Random access to a few scalar (or ``TEXT_LIST_FIELDS``) fields of each record, without full
  decoding.

  Parsing the stored ``tf.train.Example`` and reading only the fields a
  pipeline needs is much faster than TFDS's decoding of whole records
  (docs/PERFORMANCE.md). Values are exactly TFDS's: text as bytes, ints as
  Python ints (bools as 0/1), a text list as a tuple of bytes.
  """

  def __init__(self, tfds_source, fields: tuple[str, ...]):
    known = TEXT_FIELDS + SCALAR_INT_FIELDS + TEXT_LIST_FIELDS
    unknown = [f for f in fields if f not in known]
    if unknown:
      raise KeyError(f"not scalar record fields: {unknown} (have {known})")
    self._raw = tfds_source.data_source
    self._parse = tf_example_pb2.Example.FromString
    kinds = {**dict.fromkeys(TEXT_FIELDS, "text"), **dict.fromkeys(TEXT_LIST_FIELDS, "list")}
    self._fields = tuple((f, kinds.get(f, "int")) for f in fields)

  def __len__(self) -> int:
    return len(self._raw)

  def __getitem__(self, index: int) -> dict:
    feature = self._parse(self._raw[index]).features.feature
    out = {}
    for name, kind in self._fields:
      if kind == "text":
        out[name] = feature[name].bytes_list.value[0]
      elif kind == "list":
        out[name] = tuple(feature[name].bytes_list.value)
      else:
        out[name] = feature[name].int64_list.value[0]
    return out


def open_split(out_dir: str, split: str, fields: tuple[str, ...] | None = None):
  """Random-access data source of one split.

  ``fields=None``: TFDS's own source, full records decoded to numpy/bytes.
  Otherwise a :class:`FieldSource` over just those scalar fields.
  """
  path = shard_dir(out_dir)
  if not os.path.isdir(path):
    raise FileNotFoundError(
      f"{out_dir}: no shards at {path}; run python -m alfsum_jax.data.preprocess first"
    )
  check_complete(out_dir)
  builder = tfds.builder_from_directory(path)
  if split not in builder.info.splits:
    raise KeyError(f"{path}: split {split!r} not preprocessed (have {sorted(builder.info.splits)})")
  source = builder.as_data_source(split=split)
  return source if fields is None else FieldSource(source, tuple(fields))


def trajectories(
  out_dir: str, split: str, source_views: tuple[str, ...], target_view: str | None = None
) -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
  """``{task: (its source_views' texts, its target_view texts by repeat_idx)}`` of a split, in
  record order (the sources of a trajectory's first record; no targets without target_view)."""
  fields = ("task", "repeat_idx", *source_views) + ((target_view,) if target_view else ())
  records = open_split(out_dir, split, tuple(dict.fromkeys(fields)))
  by_task: dict[str, tuple[tuple[str, ...], list[tuple[int, str]]]] = {}
  for i in range(len(records)):
    record = records[i]
    entry = by_task.setdefault(
      views.as_text(record["task"]), (tuple(views.as_text(record[v]) for v in source_views), [])
    )
    if target_view:
      entry[1].append((int(record["repeat_idx"]), views.as_text(record[target_view])))
  return {
    task: (sources, tuple(t for _, t in sorted(targets, key=lambda a: a[0])))
    for task, (sources, targets) in by_task.items()
  }


def read_manifest(out_dir: str) -> dict:
  path = os.path.join(out_dir, "manifest.json")
  try:
    with open(path) as f:
      return json.load(f)
  except FileNotFoundError:
    raise FileNotFoundError(
      f"{path} not found: run python -m alfsum_jax.data.preprocess first"
    ) from None


class IncompleteDataset(ValueError):
  """The preprocessing of a data folder stopped (its manifest says ``status: failed``)."""


def check_complete(out_dir: str) -> None:
  """Raises :class:`IncompleteDataset` when ``out_dir``'s manifest records a failed run: the
  shards beside it may lack what the run did not finish (a manifest written before the
  ``status`` field existed counts as complete)."""
  path = os.path.join(out_dir, "manifest.json")
  try:
    with open(path, "rb") as f:
      manifest = json.loads(f.read())
  except FileNotFoundError:
    return
  except (OSError, ValueError) as e:
    raise IncompleteDataset(f"{path}: unreadable manifest ({views.printable(str(e))})") from None
  if isinstance(manifest, dict) and manifest.get("status") == "failed":
    raise IncompleteDataset(
      f"{out_dir}: its preprocessing failed ({views.printable(str(manifest.get('error', '')), 500)}); "
      "rerun python -m alfsum_jax.data.preprocess"
    )
