r"""QA shards next to the summary shards, and the task sources a pipeline trains on.

    python -m alfsum_jax.data.qa_shards --data_dir data/alfred \
        [--out DIR] [--alfred_root ../shared/alfred/json_2.1.0-train-valid_seen.tar.xz]

reads the summary shards of ``--data_dir`` (every split they hold), generates
the questions of every annotation (:mod:`alfsum_jax.data.qa`) and writes, under
``--out`` (default: ``--data_dir``)::

    O/alfred_qa/1.0.0/*.array_record-*   one record per question (TFDS builder, as alfred_text)
    O/qa_manifest.json                   per split: counts per type (all / dedup), the yes
                                         share, rejected episodes with reasons, skips

A record is ``qa_id, example_id, task, repeat_idx, type, question, answer,
pddl_in_train, source_index``; ``source_index`` is the annotation's record in
the summary split, so the model input is built from its views
(:func:`question_source`). The validation dedup is the summary shards' own: a
question keeps its annotation's ``pddl_in_train`` flag and the eval pipeline
drops flagged ones. ``--alfred_root`` (the json_2.1.0 folder or archive) adds
the scene's ``object_poses``, which ``was_there`` needs; without it that type is
skipped (and the manifest says so).

Task sources (:class:`TaskSource`) give the pipeline records whose
``source_view`` key holds the model input and whose ``answer`` key the target:

- ``qa``: ``"question: <question> context: <view>"`` -> the answer;
- ``summarize``: ``"summarize: <view>"`` -> the annotation's summary;
- ``joint``: both, the summary records first (a joint model picks its task by the prompt);
  ``summary_repeat`` > 1 repeats them (real train: 21k summaries beside 353k questions).

The view ``none`` (:data:`NO_CONTEXT`) is the prompt without a text context,
``"question: <question>"`` / ``"summarize:"``, for the models that read the
trajectory's frames beside the text (the frames are then the only context).
``fields`` names more summary-record fields that every record carries (the
frames models' ``num_low_actions``).
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
import datetime
import json
import os
import sys
import tarfile
import time

from absl import app, flags
import numpy as np
import tensorflow_datasets as tfds
from tensorflow_datasets.proto import tf_example_pb2

from alfsum_jax.data import alfred, qa, shards, tokenizers, views

BUILDER_NAME = "alfred_qa"
VERSION = "1.0.0"
MANIFEST = "qa_manifest.json"
TEXT_FIELDS = ("qa_id", "example_id", "task", "type", "question", "answer")
INT_FIELDS = ("repeat_idx", "pddl_in_train", "source_index")
TASKS = ("summary", "summarize", "qa", "joint")  # summary: the plain summary shards, no prompt
TEXT_CONTEXT_VIEWS = ("pddl", "actions", "actions_compact")
NO_CONTEXT = "none"  # the prompt alone: models that read frames get the trajectory from them
CONTEXT_VIEWS = TEXT_CONTEXT_VIEWS + (NO_CONTEXT,)
QUESTION_PREFIX, CONTEXT_PREFIX, SUMMARIZE_PREFIX = "question: ", " context: ", "summarize: "


def question_source(question: str, context: str | None) -> str:
  """The model input of a question about a trajectory's view text (None: the question alone)."""
  if context is None:
    return QUESTION_PREFIX + question.strip()
  return f"{QUESTION_PREFIX}{question.strip()}{CONTEXT_PREFIX}{context}"


def summarize_source(context: str | None) -> str:
  """The summarize prompt before a view text (None: the prompt alone)."""
  return SUMMARIZE_PREFIX.strip() if context is None else SUMMARIZE_PREFIX + context


# ----------------------------------------------------------------------------- reading episodes


_EPISODE_FIELDS = ("example_id", "task", "pddl", "actions", "pddl_in_train", "repeat_idx")


def read_records(data_dir: str, split: str) -> list[dict]:
  """The summary split's records with the fields questions need (text as str), in order."""
  raw = shards.open_split(data_dir, split).data_source
  out = []
  for i in range(len(raw)):
    feature = tf_example_pb2.Example.FromString(raw[i]).features.feature
    record = {
      k: feature[k].bytes_list.value[0].decode("utf-8")
      for k in _EPISODE_FIELDS
      if k not in ("pddl_in_train", "repeat_idx")
    }
    record["pddl_in_train"] = bool(feature["pddl_in_train"].int64_list.value[0])
    record["repeat_idx"] = int(feature["repeat_idx"].int64_list.value[0])
    record["high_descs"] = [v.decode("utf-8") for v in feature["high_descs"].bytes_list.value]
    out.append(record)
  return out


def read_scene_objects(alfred_root: str, splits: Sequence[str]) -> dict[tuple[str, str], frozenset]:
  """``(split, task) -> movable object types`` from every ``traj_data.json`` under the root.

  Streams a tar archive once (or walks a folder); a file whose ``object_poses`` is
  missing or malformed is left out (its episodes then skip ``was_there``).
  """
  out: dict[tuple[str, str], frozenset] = {}

  def add(split: str, task: str, raw: bytes) -> None:
    try:
      out[(split, task)] = qa.scene_object_types(json.loads(raw))
    except (ValueError, views.FieldError, AttributeError):
      pass

  if os.path.isdir(alfred_root):
    source = alfred.DirectorySource(alfred_root)
    for split in splits:
      folder = os.path.join(source.root, split)
      for dirpath, _, names in os.walk(folder):
        if alfred.TRAJ_FILE in names:
          with open(os.path.join(dirpath, alfred.TRAJ_FILE), "rb") as f:
            add(split, os.path.relpath(dirpath, folder).replace(os.sep, "/"), f.read())
    return out
  try:
    with tarfile.open(alfred_root, mode="r|*") as tar:
      for member in tar:
        parts = member.name.strip("/").split("/")
        if len(parts) < 4 or parts[-1] != alfred.TRAJ_FILE or parts[-4] not in splits:
          continue
        handle = tar.extractfile(member) if member.isfile() else None
        if handle is not None:
          add(parts[-4], f"{parts[-3]}/{parts[-2]}", handle.read())
  except (tarfile.TarError, OSError, EOFError) as e:
    raise alfred.AlfredError(alfred_root, "", f"cannot read the archive ({e})") from None
  return out


def episodes_of(records: Sequence[dict], scene_objects: dict | None, split: str):
  """``(episodes, rejected)``: one :class:`qa.Episode` per record, or a rejection."""
  episodes, rejected = [], []
  for index, record in enumerate(records):
    objects = None if scene_objects is None else scene_objects.get((split, record["task"]))
    try:
      episodes.append(qa.episode_from_example(record, index, objects))
    except views.FieldError as e:
      rejected.append({"example_id": record["example_id"], "field": e.field, "reason": e.reason})
  return episodes, rejected


# ----------------------------------------------------------------------------- writing


def _features() -> tfds.features.FeaturesDict:
  spec = {name: tfds.features.Text() for name in TEXT_FIELDS}
  spec.update({"repeat_idx": np.int32, "pddl_in_train": np.bool_, "source_index": np.int32})
  return tfds.features.FeaturesDict(spec)


QA_WORDS = "words_qa.json"  # <qa_dir>/tokenizers/: tokenizer spec words:qa (qa_dir = data_dir)


def qa_vocabulary(data_dir: str, train: Sequence[dict]) -> tokenizers.WordTokenizer:
  """The shared word vocabulary ``words:all`` with the words of train's questions, answers and
  prompts appended (by count), so that a word-level T5 can read questions and say "yes": the
  summary views' vocabulary lacks words such as "yes" and "question". The ids of ``words:all``
  are kept, so a summary model's vocabulary is a prefix of this one."""
  base_path = tokenizers.spec_file("words:all", data_dir)
  base = tokenizers.WordTokenizer.load(base_path).words if os.path.isfile(base_path) else []
  texts = [r["question"] for r in train] + [r["answer"] for r in train]
  texts += [QUESTION_PREFIX, CONTEXT_PREFIX, SUMMARIZE_PREFIX]
  counts = tokenizers.count_words(texts)
  known = set(base)
  added = sorted((w for w in counts if w not in known), key=lambda w: (-counts[w], w))
  if base:
    return tokenizers.WordTokenizer(base + added)
  return tokenizers.WordTokenizer.from_counts(counts)


def qa_records(questions: Sequence[qa.QA], records: Sequence[dict]) -> list[dict]:
  out, per_example = [], collections.Counter()
  for q in questions:
    n = per_example[q.example_id]
    per_example[q.example_id] += 1
    out.append(
      {
        "qa_id": f"{q.example_id}/q{n}",
        "example_id": q.example_id,
        "task": q.task,
        "type": q.type,
        "question": q.question,
        "answer": q.answer,
        "repeat_idx": records[q.source_index]["repeat_idx"],
        "pddl_in_train": q.pddl_in_train,
        "source_index": q.source_index,
      }
    )
  return out


class AlfredQa(tfds.core.GeneratorBasedBuilder):
  """Questions about ALFRED episodes, one record per question."""

  name = BUILDER_NAME
  VERSION = tfds.core.Version(VERSION)
  RELEASE_NOTES = {str(VERSION): "Questions from the high-level plan (alfsum_jax.data.qa)."}

  def __init__(self, *, records: dict[str, list[dict]] | None = None, **kwargs):
    self._records = records or {}
    super().__init__(**kwargs)

  def _info(self) -> tfds.core.DatasetInfo:
    return tfds.core.DatasetInfo(builder=self, description=__doc__, features=_features())

  def _split_generators(self, dl_manager):
    del dl_manager
    return {split: self._generate_examples(split) for split in self._records}

  def _generate_examples(self, split: str = ""):
    for record in self._records[split]:
      yield record["qa_id"], record


def qa_shard_dir(out_dir: str) -> str:
  return os.path.join(out_dir, BUILDER_NAME, VERSION)


def split_counts(questions: Sequence[qa.QA], rejected, skips: qa.Skips, episodes: int) -> dict:
  kept = [q for q in questions if not q.pddl_in_train]
  return {
    "episodes": episodes,
    **qa.counts(questions),
    "dedup": qa.counts(kept),
    "rejected_count": len(rejected),
    "rejected_reasons": dict(collections.Counter(r["reason"] for r in rejected)),
    "rejected": rejected,
    "skips": {f"{t}: {reason}": n for (t, reason), n in sorted(skips.items())},
  }


def build_qa(
  data_dir: str,
  out_dir: str | None = None,
  *,
  seed: int = 0,
  alfred_root: str | None = None,
  per_episode: dict[str, int] | None = None,
) -> dict:
  """Generates and writes every split of ``data_dir``'s summary shards; returns the manifest."""
  start = time.perf_counter()
  out_dir = out_dir or data_dir
  splits = [s for s in alfred.SPLITS if _has_split(data_dir, s)]
  if not splits:
    raise FileNotFoundError(f"{data_dir}: no summary split in {shards.shard_dir(data_dir)}")
  scene_objects = read_scene_objects(alfred_root, splits) if alfred_root else None
  written: dict[str, list[dict]] = {}
  manifest_splits = {}
  for split in splits:
    records = read_records(data_dir, split)
    episodes, bad = episodes_of(records, scene_objects, split)
    questions, rejected, skips = qa.generate_split(episodes, seed=seed, per_episode=per_episode)
    written[split] = qa_records(questions, records)
    manifest_splits[split] = split_counts(questions, bad + rejected, skips, len(records))
  os.makedirs(out_dir, exist_ok=True)
  builder = AlfredQa(records=written, data_dir=out_dir, file_format="array_record")
  builder.download_and_prepare(
    download_config=tfds.download.DownloadConfig(
      manual_dir=out_dir, compute_stats=tfds.download.ComputeStatsMode.SKIP
    )
  )
  vocab_info = {}
  if "train" in written:
    vocab = qa_vocabulary(data_dir, written["train"])
    vocab_path = os.path.join(tokenizers.tokenizer_dir(out_dir), QA_WORDS)
    vocab.save(vocab_path)
    vocab_info["words:qa"] = {"path": os.path.abspath(vocab_path), "vocab_size": vocab.vocab_size}
  manifest = {
    "format": f"{BUILDER_NAME}/{VERSION}",
    "tokenizers": vocab_info,
    "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    "summary_shards": os.path.abspath(shards.shard_dir(data_dir)),
    "seed": seed,
    "per_episode": {**qa.PER_EPISODE, **(per_episode or {})},
    "scene_objects": os.path.abspath(alfred_root) if alfred_root else None,
    "splits": manifest_splits,
    "timing_s": round(time.perf_counter() - start, 2),
  }
  with open(os.path.join(out_dir, MANIFEST), "w") as f:
    json.dump(manifest, f, indent=1)
  return manifest


def _has_split(data_dir: str, split: str) -> bool:
  try:
    shards.open_split(data_dir, split, ("example_id",))
  except KeyError:
    return False
  return True


# ----------------------------------------------------------------------------- reading


def open_qa_split(qa_dir: str, split: str) -> list[dict]:
  """Every QA record of a split (text as str), in record order."""
  path = qa_shard_dir(qa_dir)
  if not os.path.isdir(path):
    raise FileNotFoundError(
      f"{qa_dir}: no QA shards at {path}; run python -m alfsum_jax.data.qa_shards first"
    )
  builder = tfds.builder_from_directory(path)
  if split not in builder.info.splits:
    raise KeyError(f"{path}: split {split!r} has no questions (have {sorted(builder.info.splits)})")
  raw = builder.as_data_source(split=split).data_source
  out = []
  for i in range(len(raw)):
    feature = tf_example_pb2.Example.FromString(raw[i]).features.feature
    record = {k: feature[k].bytes_list.value[0].decode("utf-8") for k in TEXT_FIELDS}
    record.update({k: int(feature[k].int64_list.value[0]) for k in INT_FIELDS})
    out.append(record)
  return out


class TaskSource:
  """Random access to the records of a task (module docstring), composed on access.

  Each record has ``example_id, task, repeat_idx, type, question, pddl_in_train``,
  ``<view>`` (the model input; ``none``: the prompt alone), ``answer`` (the target)
  and the summary record's ``fields`` (e.g. ``num_low_actions``), text as bytes; summary
  records have type ``summary`` and question ``""``. ``joint`` holds every
  summary record ``summary_repeat`` times, then the questions. Questions are
  held as ``(type, question, answer, source_index)`` only; the rest is the
  summary record's (checked to be the question's annotation when loaded).
  """

  _BASE = ("example_id", "task", "repeat_idx", "pddl_in_train")

  def __init__(
    self,
    data_dir: str,
    split: str,
    task: str,
    view: str,
    qa_dir: str = "",
    summary_repeat: int = 1,
    fields: Sequence[str] = (),
  ):
    if task not in TASKS[1:]:
      raise ValueError(f"task: expected one of {TASKS[1:]}, got {task!r}")
    if view not in CONTEXT_VIEWS:
      raise ValueError(f"data.source_view: a QA context is one of {CONTEXT_VIEWS}, got {view!r}")
    if summary_repeat < 1:
      raise ValueError(f"summary_repeat: expected >= 1, got {summary_repeat}")
    self.view = view
    self._extra = tuple(f for f in fields if f not in self._BASE)
    context = () if view == NO_CONTEXT else (view,)
    summary = shards.open_split(
      data_dir, split, tuple(dict.fromkeys(self._BASE + context + ("summary",) + self._extra))
    )
    self._summary = [summary[i] for i in range(len(summary))]
    self._questions = [] if task == "summarize" else self._load_questions(qa_dir or data_dir, split)
    self._n_summary = len(self._summary) * summary_repeat if task != "qa" else 0

  def _load_questions(self, qa_dir: str, split: str) -> list[tuple]:
    out = []
    for q in open_qa_split(qa_dir, split):
      index = q["source_index"]
      if not 0 <= index < len(self._summary) or self._summary[index]["example_id"] != q[
        "example_id"
      ].encode("utf-8"):
        raise ValueError(
          f"{qa_shard_dir(qa_dir)}: QA record {q['qa_id']} points at summary record {index}, "
          "which is another annotation: the QA shards were built from other summary shards "
          "(rebuild them with python -m alfsum_jax.data.qa_shards)"
        )
      out.append((q["type"].encode(), q["question"], q["answer"].encode("utf-8"), index))
    return out

  def __len__(self) -> int:
    return self._n_summary + len(self._questions)

  def _base(self, s: dict) -> dict:
    return {k: s[k] for k in self._BASE + self._extra}

  def _context(self, s: dict) -> str | None:
    return None if self.view == NO_CONTEXT else s[self.view].decode("utf-8")

  def __getitem__(self, index: int) -> dict:
    index = int(index)
    if index < self._n_summary:
      s = self._summary[index % len(self._summary)]
      context = summarize_source(self._context(s))
      return {**self._base(s), "type": b"summary", "question": b"",
              self.view: context.encode("utf-8"), "answer": s["summary"]}  # fmt: skip
    kind, question, answer, source_index = self._questions[index - self._n_summary]
    s = self._summary[source_index]
    context = question_source(question, self._context(s))
    return {**self._base(s), "type": kind, "question": question.encode("utf-8"),
            self.view: context.encode("utf-8"), "answer": answer}  # fmt: skip


# ----------------------------------------------------------------------------- CLI


def _define_flags() -> None:
  flags.DEFINE_string("data_dir", None, "Preprocessed summary shards (data/alfred).", required=True)
  flags.DEFINE_string("out", None, "Output folder (default: --data_dir).")
  flags.DEFINE_string("alfred_root", None, "json_2.1.0 folder or archive: scene objects.")
  flags.DEFINE_integer("seed", 0, "Generation seed.")


def count_table(manifest: dict) -> str:
  splits = list(manifest["splits"])
  rows = ["| type | " + " | ".join(f"{s} | {s} dedup" for s in splits) + " |"]
  rows.append("|---|" + "---|---|" * len(splits))
  for t in (*qa.TYPES, "questions"):
    cells = [
      f"{c['by_type'].get(t, c['questions'])} | {c['dedup']['by_type'].get(t, c['dedup']['questions'])}"
      for c in manifest["splits"].values()
    ]
    rows.append(f"| {t} | " + " | ".join(cells) + " |")
  return "\n".join(rows)


def main(argv):
  del argv
  f = flags.FLAGS
  try:
    manifest = build_qa(f.data_dir, f.out, seed=f.seed, alfred_root=f.alfred_root)
  except (FileNotFoundError, alfred.AlfredError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(count_table(manifest))
  for split, c in manifest["splits"].items():
    print(f"{split}: yes share {c['yes_fraction']}, rejected {c['rejected_count']} "
          f"{c['rejected_reasons']}")  # fmt: skip
  print(f"wrote {f.out or f.data_dir} in {manifest['timing_s']:.1f} s")
  return 0


if __name__ == "__main__":
  _define_flags()
  app.run(main)
