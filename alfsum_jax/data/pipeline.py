"""grain input pipeline: shards -> tokenized, length-bucketed, padded batches.

Train::

    source -> shuffle(seed) -> repeat -> tokenize
      -> batch(global batch, pad to the smallest bucket that fits all of it,
               keep this process's contiguous chunk of rows)

With ``length_grouping = k > 0`` the per-epoch order is instead: shuffle,
then within each window of ``k`` batches sort by padded shape (target bucket,
source bucket, lengths), cut into batches and shuffle the batches of the epoch
(:class:`LengthGroupedOrder`). A batch's rows then have similar lengths, so it
pads to a smaller bucket: ALFRED instructions (mean 83 words, 90th percentile
134) otherwise pad nearly every batch of 64 to the largest bucket.

The shuffle is per epoch (grain reseeds each epoch), the iterator state is
grain's (``get_state``/``set_state``) so a restored iterator continues
identically. Shapes are static under jit: every batch is padded to one of a
few bucket lengths (``source_buckets`` / ``target_buckets``), texts longer than
the largest bucket are truncated (keeping EOS) and counted: every batch carries
``source_truncated`` / ``target_truncated`` per row, :class:`TruncationCounter` sums them
over the batches a loop sees, and :func:`truncation_stats` counts a whole split up front
(:func:`truncation_warnings`: the splits where more than 1% is cut).

Eval: the split in file order (optionally the paper's dedup subset), padded
to full global batches whose extra rows have ``example_valid = False``, so no
example is ever dropped.

Multi-process: all processes see the same global batches; process ``p`` keeps
rows ``[p * B / P, (p + 1) * B / P)``, so training is identical for any
number of processes (a per-process batch is ``batch_size / process_count``).
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
from typing import Any

import grain
import numpy as np

from alfsum_jax.contract import EOS_ID
from alfsum_jax.data import frames, mixture, pretrain, qa_shards, shards, stepwise, views

# summary: the summary shards; summarize / qa / joint: data.qa_shards.TaskSource;
# span_corruption: data.pretrain (self-supervised pretraining, source and target view 'text');
# mixture: data.mixture (several Table 1 rows at once, views 'prompt' -> 'response');
# stepwise: data.stepwise (PDDL -> instructions one plan step at a time, the same views)
TASKS = qa_shards.TASKS + (pretrain.SPAN_CORRUPTION, mixture.MIXTURE, stepwise.STEPWISE)
PROMPTED = (mixture.MIXTURE, stepwise.STEPWISE)  # the tasks whose views are 'prompt' -> 'response'

# "none": a QA / joint task's prompt without a text context (models that read frames beside it)
SOURCE_VIEWS = (
  "pddl",
  "actions",
  "actions_compact",
  "summary",
  "instructions",
  qa_shards.NO_CONTEXT,
  pretrain.TEXT_VIEW,
  mixture.SOURCE_VIEW,
)
# "answer": the target of a QA / joint task's records (data.qa_shards.TaskSource)
TARGET_VIEWS = (
  "summary",
  "instructions",
  "pddl",
  "actions",
  "actions_compact",
  "answer",
  pretrain.TEXT_VIEW,
  mixture.TARGET_VIEW,
)


@dataclasses.dataclass(frozen=True)
class PipelineSpec:
  """What a model sees: which views, tokenizers and shapes."""

  source_view: str | None  # None: frames only
  target_view: str
  source_buckets: tuple[int, ...] = (32, 64, 128, 256)
  target_buckets: tuple[int, ...] = (16, 32, 64)
  batch_size: int = 32  # global batch; each process takes batch_size / process_count
  dedup_eval: bool = True  # evaluate on the paper's deduplicated validation subset
  frame_buckets: tuple[int, ...] = ()  # frame models: frame sequence lengths; () = no frames
  length_grouping: int = 0  # > 0: batches of similar lengths, sorted in windows of this many
  # Train batches made ahead by background threads (grain ReadOptions; 0 threads: synchronous).
  # grain's defaults (16 threads, 500 elements) would hold 500 whole batches and take the GIL
  # from compiling the first step; docs/PERFORMANCE.md has the measurements behind 1 and 4.
  read_threads: int = 1
  prefetch_batches: int = 4
  # summary: the summary shards as they are; summarize / qa / joint: prompted records of
  # data.qa_shards.TaskSource (source_view is then the context view, target_view 'answer');
  # with frames, source_view 'none' is the prompt alone (the frames are the context)
  task: str = "summary"
  qa_dir: str = ""  # where the QA shards are ('' = the data_dir)
  summary_repeat: int = 1  # joint: each summary record this many times per epoch
  # span_corruption (data.pretrain): the views whose distinct texts are the corpus, the share of
  # tokens dropped and the mean length of a dropped span
  pretrain_views: tuple[str, ...] = pretrain.PRETRAIN_VIEWS
  noise_density: float = 0.15
  mean_span: float = 3.0
  # mixture (data.mixture): the rows trained together and how many times each per epoch
  # (an eval reads one row: Evaluator.evaluate(row=...))
  mixture_rows: tuple[str, ...] = ()
  mixture_repeats: tuple[int, ...] = ()
  mixture_context: int = 0  # train trajectories whose annotations follow the input (0 = none)
  # how those trajectories, and MBR's retrieved references, are found (views.RETRIEVALS)
  retrieval: str = "words"
  # stepwise (data.stepwise): what a step's input holds (data.stepwise.CONTEXTS)
  step_context: str = "local"

  def __post_init__(self):
    if self.source_view is not None and self.source_view not in SOURCE_VIEWS:
      raise ValueError(
        f"source_view: expected one of {SOURCE_VIEWS} or None, got {self.source_view!r}"
      )
    if self.target_view not in TARGET_VIEWS:
      raise ValueError(f"target_view: expected one of {TARGET_VIEWS}, got {self.target_view!r}")
    for name in ("source_buckets", "target_buckets") + (
      ("frame_buckets",) if self.frame_buckets else ()
    ):
      buckets = getattr(self, name)
      if not buckets or list(buckets) != sorted(set(buckets)) or buckets[0] < 2:
        raise ValueError(f"{name}: expected increasing lengths >= 2, got {buckets}")
    if self.length_grouping < 0:
      raise ValueError(f"length_grouping: expected >= 0 (0 = off), got {self.length_grouping}")
    if self.task not in TASKS:
      raise ValueError(f"task: expected one of {TASKS}, got {self.task!r}")
    text = pretrain.TEXT_VIEW
    if (self.task == pretrain.SPAN_CORRUPTION) != (self.source_view == text == self.target_view):
      raise ValueError(
        f"task {pretrain.SPAN_CORRUPTION!r} and source_view = target_view = {text!r} go "
        f"together (a text is its own corrupted input and target), got task {self.task!r}, "
        f"views {self.source_view!r} -> {self.target_view!r}"
      )
    prompted = (mixture.SOURCE_VIEW, mixture.TARGET_VIEW)
    if (self.task in PROMPTED) != ((self.source_view, self.target_view) == prompted):
      raise ValueError(
        f"tasks {PROMPTED} and views {prompted[0]!r} -> {prompted[1]!r} go together, got "
        f"task {self.task!r}, views {self.source_view!r} -> {self.target_view!r}"
      )
    if self.task == mixture.MIXTURE:
      mixture.check_rows(self.mixture_rows, self.mixture_repeats)
      mixture.check_context(self.mixture_rows, self.mixture_context)
    views.check_retrieval(self.retrieval)
    if self.step_context not in stepwise.CONTEXTS:
      raise ValueError(
        f"step_context: expected one of {stepwise.CONTEXTS}, got {self.step_context!r}"
      )
    qa_task = self.task in qa_shards.TASKS[1:]
    if qa_task and self.source_view is None:
      raise ValueError(
        f"task {self.task!r}: the prompt is text, but source_view is None (frames only): a "
        "model that reads frames and text takes it, with source_view 'none' for the prompt "
        "alone (configs/frames.py:model=multimodal,task=qa)"
      )
    if qa_task and (
      self.target_view != "answer" or self.source_view not in qa_shards.CONTEXT_VIEWS
    ):
      raise ValueError(
        f"task {self.task!r}: expected target_view 'answer' and a source_view of "
        f"{qa_shards.CONTEXT_VIEWS}, got {self.target_view!r}, {self.source_view!r}"
      )
    if self.source_view == qa_shards.NO_CONTEXT and (not qa_task or not self.frame_buckets):
      raise ValueError(
        f"source_view {qa_shards.NO_CONTEXT!r} (a QA / joint prompt without a text context) "
        "needs frames and a task of "
        f"{qa_shards.TASKS[1:]}, got task {self.task!r}, frame_buckets {self.frame_buckets}: "
        "a text-only model would see no trajectory (give it a context view such as 'pddl')"
      )
    if not qa_task and self.target_view == "answer":
      raise ValueError("target_view 'answer' is the target of the summarize / qa / joint tasks")
    if self.read_threads < 0 or self.prefetch_batches < 0:
      raise ValueError(
        f"read_threads / prefetch_batches: expected >= 0, got {self.read_threads} / "
        f"{self.prefetch_batches}"
      )


def run_views(task: str, source_view: str | None, target_view: str) -> tuple[str | None, str]:
  """The trajectory views a run reads and writes: its spec's (or its config's ``data``), but a
  step-wise run's step inputs and step instructions are ``pddl`` -> ``instructions`` (what a
  user gives and gets)."""
  if task == stepwise.STEPWISE:
    return stepwise.SOURCE_VIEWS[0], "instructions"
  return source_view, target_view


def _bucket(length: int, buckets: Sequence[int]) -> int:
  for b in buckets:
    if length <= b:
      return b
  return buckets[-1]


def with_eos(ids: Sequence[int], max_len: int) -> tuple[list[int], bool]:
  ids = list(ids)
  truncated = len(ids) + 1 > max_len
  return ids[: max_len - 1] + [EOS_ID], truncated


class Tokenize(grain.transforms.Map):
  """Record -> token arrays (+ the record index, for looking references up)."""

  def __init__(self, spec: PipelineSpec, source_tok, target_tok):
    self.spec, self.source_tok, self.target_tok = spec, source_tok, target_tok

  def map(self, element: tuple[int, dict | None]) -> dict[str, Any]:
    index, record = element
    if record is None:  # eval padding that keeps every process's batch count equal
      eos = np.asarray([EOS_ID], np.int32)
      out = {"index": -1, "target": eos, "target_truncated": False}
      if self.spec.source_view is not None:
        out.update(source=eos, source_truncated=False)
      if self.spec.frame_buckets:
        out.update(task=b"", num_frames=1)
      return out
    out = {"index": index}
    if self.spec.frame_buckets:
      out.update(task=record["task"], num_frames=int(record["num_low_actions"]) + 1)
    if self.spec.source_view is not None:
      source, out["source_truncated"] = with_eos(
        self.source_tok.encode(views.as_text(record[self.spec.source_view])),
        self.spec.source_buckets[-1],
      )
      out["source"] = np.asarray(source, np.int32)
    if self.spec.task == pretrain.SPAN_CORRUPTION:  # pretrain.SpanCorrupt makes the target
      out.update(target=out["source"], target_truncated=False)
      return out
    target, out["target_truncated"] = with_eos(
      self.target_tok.encode(views.as_text(record[self.spec.target_view])),
      self.spec.target_buckets[-1],
    )
    out["target"] = np.asarray(target, np.int32)
    return out


def _pad_rows(rows: Sequence[np.ndarray], length: int) -> np.ndarray:
  out = np.zeros((len(rows), length), np.int32)
  for i, row in enumerate(rows):
    out[i, : len(row)] = row
  return out


class PadBatch:
  """Stacks tokenized examples into this process's part of a global batch.

  ``elements`` is the whole global batch: the bucket lengths are chosen from
  all of it, so every process pads to the same shapes (a requirement of
  ``jax.make_array_from_process_local_data``), then this process keeps its
  contiguous chunk of rows. The global batch, rows in order, is therefore the
  same whatever the number of processes.
  """

  def __init__(self, spec: PipelineSpec, process_index: int = 0, process_count: int = 1):
    self.spec = spec
    self.process_index, self.process_count = process_index, process_count

  def __call__(self, elements: Sequence[dict]) -> dict[str, np.ndarray]:
    t_len = _bucket(max(len(e["target"]) for e in elements), self.spec.target_buckets)
    s_len = (
      _bucket(max(len(e["source"]) for e in elements), self.spec.source_buckets)
      if self.spec.source_view is not None
      else 0
    )
    per = len(elements) // self.process_count
    mine = elements[self.process_index * per : (self.process_index + 1) * per]
    valid = np.asarray([e["index"] >= 0 for e in mine], bool)
    target = _pad_rows([e["target"] for e in mine], t_len)
    batch = {
      "decoder_target_tokens": target,
      "decoder_input_tokens": np.pad(target[:, :-1], ((0, 0), (1, 0))),  # shift right, start 0
      "decoder_loss_weights": ((target != 0) & valid[:, None]).astype(np.float32),
      "example_valid": valid,
      "example_index": np.asarray([e["index"] for e in mine], np.int32),
      "target_truncated": np.asarray([e["target_truncated"] for e in mine], bool),
    }
    if self.spec.source_view is not None:
      batch["encoder_input_tokens"] = _pad_rows([e["source"] for e in mine], s_len)
      batch["source_truncated"] = np.asarray([e["source_truncated"] for e in mine], bool)
    if self.spec.frame_buckets:  # frames.AddFrames loads them for these rows
      batch["frame_tasks"] = np.asarray([e["task"] for e in mine], object)
      batch["frame_length"] = np.int32(
        _bucket(max(e["num_frames"] for e in elements), self.spec.frame_buckets)
      )
    return batch


class _Indexed:
  """A random-access source that yields ``(index, record)``, optionally a subset."""

  def __init__(self, source, indices: Sequence[int] | None = None):
    self._source = source
    self._indices = None if indices is None else np.asarray(indices, np.int64)

  def __len__(self) -> int:
    return len(self._source) if self._indices is None else len(self._indices)

  def __getitem__(self, i: int):
    index = int(i if self._indices is None else self._indices[i])
    return (index, self._source[index]) if index >= 0 else (-1, None)


_FRAME_FIELDS = ("task", "num_low_actions")  # what Tokenize hands the frame batch maps


def _fields(spec: PipelineSpec) -> tuple[str, ...]:
  named = (spec.source_view, spec.target_view) if spec.source_view else (spec.target_view,)
  extra = _FRAME_FIELDS if spec.frame_buckets else ()
  return tuple(dict.fromkeys(named + ("pddl_in_train",) + extra))


def open_records(data_dir: str, split: str, spec: PipelineSpec, fields=None):
  """The random-access records of a split: the summary shards, or a task's QA records."""
  if spec.task == "summary":
    return shards.open_split(data_dir, split, fields)
  if spec.task == pretrain.SPAN_CORRUPTION:
    return pretrain.TextSource(data_dir, split, spec.pretrain_views)
  if spec.task == mixture.MIXTURE:
    repeats = spec.mixture_repeats if split == "train" else None
    return mixture.MixtureSource(
      data_dir,
      split,
      spec.mixture_rows,
      repeats,
      context=spec.mixture_context,
      retrieval=spec.retrieval,
    )
  if spec.task == stepwise.STEPWISE:
    return stepwise.StepSource(data_dir, split, train=split == "train", context=spec.step_context)
  repeat = spec.summary_repeat if split == "train" else 1
  extra = _FRAME_FIELDS if spec.frame_buckets else ()
  return qa_shards.TaskSource(
    data_dir, split, spec.task, spec.source_view, spec.qa_dir, repeat, extra
  )


def _with_frames(
  data_dir: str, split: str, spec: PipelineSpec, source, indices: list[int]
) -> list[int]:
  """Frame models: only the examples whose trajectory has frames (the rest are in the manifest)."""
  if not spec.frame_buckets:
    return indices
  store = frames.FrameStore(data_dir, split)
  return [i for i in indices if source[i]["task"].decode() in store]


def _in_memory(source) -> list[dict]:
  """Every record of a :class:`shards.FieldSource`, read once, in order.

  A split's few scalar fields are small (ALFRED train: ~21k records, tens of
  MB), while a random ArrayRecord read + ``tf.train.Example`` parse per example
  was the larger part of the pipeline's time; after this one pass (a few
  seconds for train) every epoch reads from memory. Same records, same order.
  """
  return [source[i] for i in range(len(source))]


class LengthGroupedOrder:
  """The infinite training order with length-grouped batches, by random access.

  Epoch ``e`` (its own ``numpy`` generator seeded by ``(seed, e)``) holds every
  example once, plus, when the count is not a multiple of ``batch_size``, the
  first few of its own order again to fill the last batch, so no example is
  ever left out of an epoch. Position ``i`` -> record index is a pure function
  of ``(seed, i)``: grain's iterator state (the position) restores it exactly,
  and every process computes the same global batches.
  """

  def __init__(self, keys: np.ndarray, batch_size: int, window_batches: int, seed: int):
    self.keys = np.asarray(keys)  # [n, k] sort keys per example, most significant last
    self.n = int(self.keys.shape[0])
    if self.n == 0:
      raise ValueError("length grouping: the split has no examples")
    self.batch_size, self.window = batch_size, batch_size * window_batches
    self.epoch_len = -(-self.n // batch_size) * batch_size
    self.seed = seed
    self._cache: dict[int, np.ndarray] = {}

  def epoch(self, e: int) -> np.ndarray:
    if e not in self._cache:
      rng = np.random.default_rng([self.seed, e])
      perm = rng.permutation(self.n)
      perm = np.concatenate([perm, perm[: self.epoch_len - self.n]])
      for start in range(0, self.epoch_len, self.window):
        w = perm[start : start + self.window]
        # lexsort is stable, so equal keys keep the random order
        perm[start : start + self.window] = w[np.lexsort(self.keys[w].T)]
      batches = perm.reshape(-1, self.batch_size)
      order = batches[rng.permutation(len(batches))].reshape(-1)
      if len(self._cache) > 2:
        self._cache.pop(min(self._cache))
      self._cache[e] = order
    return self._cache[e]

  def __len__(self) -> int:  # grain needs a length: a practically unbounded number of epochs
    return self.epoch_len * 1_000_000

  def __getitem__(self, i: int) -> int:
    e, j = divmod(int(i), self.epoch_len)
    return int(self.epoch(e)[j])


class _Ordered:
  """``(index, record)`` in the order of a :class:`LengthGroupedOrder`."""

  def __init__(self, source, indices: Sequence[int], order: LengthGroupedOrder):
    self._source, self._indices, self._order = source, np.asarray(indices, np.int64), order

  def __len__(self) -> int:
    return len(self._order)

  def __getitem__(self, i: int):
    index = int(self._indices[self._order[i]])
    return index, self._source[index]


def length_keys(
  spec: PipelineSpec, tokenize: Tokenize, source, indices: Sequence[int]
) -> np.ndarray:
  """Sort keys per example: (source length, target length, source bucket, target bucket)."""
  rows = []
  for index in indices:
    t = tokenize.map((index, source[index]))
    s_len = len(t["source"]) if "source" in t else (t["num_frames"] if "num_frames" in t else 0)
    s_buckets = (
      spec.source_buckets if spec.source_view is not None else (spec.frame_buckets or (2,))
    )
    rows.append(
      (
        s_len,
        len(t["target"]),
        _bucket(s_len, s_buckets),
        _bucket(len(t["target"]), spec.target_buckets),
      )
    )
  return np.asarray(rows, np.int64).reshape(-1, 4)


def per_process_batch(global_batch: int, process_count: int) -> int:
  if global_batch % process_count:
    raise ValueError(f"batch_size {global_batch} is not divisible by process_count {process_count}")
  return global_batch // process_count


def train_dataset(
  data_dir: str,
  spec: PipelineSpec,
  source_tok,
  target_tok,
  *,
  seed: int,
  split: str = "train",
  process_index: int = 0,
  process_count: int = 1,
  batch_maps: Sequence[Any] = (),
) -> grain.IterDataset:
  """Infinite, shuffled training batches (this process's rows) as a grain IterDataset.

  Every process walks the same globally shuffled order and takes its chunk of
  each global batch (see :class:`PadBatch`), so the global batches do not
  depend on the number of processes. ``batch_maps`` run on this process's
  batch (e.g. loading frame features only for its own rows).
  """
  per_process_batch(spec.batch_size, process_count)
  source = open_records(data_dir, split, spec, _fields(spec))
  source = _in_memory(source) if spec.task == "summary" else source  # a TaskSource is in memory
  indices = _with_frames(data_dir, split, spec, source, list(range(len(source))))
  tokenize = Tokenize(spec, source_tok, target_tok)
  if spec.length_grouping:
    order = LengthGroupedOrder(
      length_keys(spec, tokenize, source, indices), spec.batch_size, spec.length_grouping, seed
    )
    ds = grain.MapDataset.source(_Ordered(source, indices, order)).map(tokenize)
  else:
    ds = grain.MapDataset.source(_Indexed(source, indices if spec.frame_buckets else None))
    ds = ds.shuffle(seed=seed).repeat().map(tokenize)
  if spec.task == pretrain.SPAN_CORRUPTION:  # new spans at every position of the order
    corrupt = pretrain.SpanCorrupt(spec.noise_density, spec.mean_span, spec.target_buckets[-1])
    ds = ds.random_map(corrupt, seed=seed)
  ds = ds.batch(
    spec.batch_size, drop_remainder=True, batch_fn=PadBatch(spec, process_index, process_count)
  )
  for m in batch_maps:
    ds = ds.map(m)
  threads = spec.read_threads if spec.prefetch_batches else 0
  return ds.to_iter_dataset(
    grain.ReadOptions(num_threads=threads, prefetch_buffer_size=spec.prefetch_batches)
  )


def eval_indices(source, dedup: bool) -> list[int]:
  """Record indices of an eval split, in record order (dedup: drop PDDL seen in train)."""
  if not dedup:
    return list(range(len(source)))
  return [i for i in range(len(source)) if not bool(source[i]["pddl_in_train"])]


def eval_dataset(
  data_dir: str,
  spec: PipelineSpec,
  source_tok,
  target_tok,
  *,
  split: str,
  dedup: bool | None = None,
  max_examples: int = 0,
  process_index: int = 0,
  process_count: int = 1,
  batch_maps: Sequence[Any] = (),
) -> grain.MapDataset:
  """Every example of ``split`` once, in full batches (``example_valid`` marks real rows).

  The index list is padded with empty rows to a whole number of global
  batches, so every process runs the same number of batches.
  """
  per_process_batch(spec.batch_size, process_count)
  source = open_records(data_dir, split, spec, _fields(spec))
  dedup = spec.dedup_eval if dedup is None else dedup
  indices = _with_frames(
    data_dir, split, spec, source, eval_indices(source, dedup and split != "train")
  )
  indices = indices[: max_examples or None]
  indices += [-1] * (-len(indices) % spec.batch_size)
  ds = grain.MapDataset.source(_Indexed(source, indices)).map(
    Tokenize(spec, source_tok, target_tok)
  )
  ds = ds.batch(
    spec.batch_size, drop_remainder=False, batch_fn=PadBatch(spec, process_index, process_count)
  )
  for m in batch_maps:
    ds = ds.map(m)
  return ds


def eval_records(
  data_dir: str, split: str, dedup: bool, spec: PipelineSpec | None = None
) -> tuple[list[int], list[dict]]:
  """The indices and decoded records of an eval subset (references, ids), all of it."""
  source = open_records(data_dir, split, spec) if spec else shards.open_split(data_dir, split)
  indices = eval_indices(source, dedup and split != "train")
  return indices, [source[i] for i in indices]


# ----------------------------------------------------------------------------- truncation counts

TRUNCATION_WARN_FRACTION = (
  0.01  # warn when more than 1% of a split is longer than the largest bucket
)


@dataclasses.dataclass
class TruncationStats:
  """How many examples of a split are longer than the largest bucket, per side.

  ``source_truncated`` / ``target_truncated``: texts cut to ``max_source`` / ``max_target``
  tokens (EOS included); ``frames_subsampled``: frame sequences longer than the largest frame
  bucket (uniformly subsampled, see ``frames.fit_frames``).
  """

  split: str
  examples: int = 0
  source_truncated: int = 0
  target_truncated: int = 0
  frames_subsampled: int = 0
  max_source: int = 0
  max_target: int = 0
  max_frames: int = 0

  def to_json(self) -> dict:
    return dataclasses.asdict(self)

  def warnings(self, fraction: float = TRUNCATION_WARN_FRACTION) -> list[str]:
    """One line per side where more than ``fraction`` of the split is cut."""
    out = []
    for side, count, limit, what in (
      ("source", self.source_truncated, self.max_source, "tokens"),
      ("target", self.target_truncated, self.max_target, "tokens"),
      ("frames", self.frames_subsampled, self.max_frames, "frames"),
    ):
      if self.examples and count > fraction * self.examples:
        verb = "subsampled to" if side == "frames" else "truncated to"
        out.append(
          f"warning: {self.split}: {count} of {self.examples} examples "
          f"({100 * count / self.examples:.1f}%) have a {side} longer than the largest bucket, "
          f"{verb} {limit} {what}"
        )
    return out


class TruncationCounter:
  """Sums the truncation flags of the batches a loop sees (real rows only, ``example_valid``).

  ``update(batch)`` before ``contract.model_inputs`` drops the flags; ``stats`` is then the
  count over every batch seen (a train loop: examples seen, with repeats). Text only: batches
  carry no per-row frame flag (``frames_subsampled`` comes from :func:`truncation_stats`).
  """

  def __init__(self, split: str, spec: PipelineSpec):
    self.stats = TruncationStats(
      split,
      max_source=spec.source_buckets[-1] if spec.source_view is not None else 0,
      max_target=spec.target_buckets[-1],
      max_frames=spec.frame_buckets[-1] if spec.frame_buckets else 0,
    )

  def update(self, batch: dict) -> None:
    valid = np.asarray(batch["example_valid"], bool)
    self.stats.examples += int(valid.sum())
    for key in ("source_truncated", "target_truncated"):
      if key in batch:
        flags = np.asarray(batch[key], bool)
        setattr(self.stats, key, getattr(self.stats, key) + int((flags & valid).sum()))


def truncation_stats(
  data_dir: str,
  spec: PipelineSpec,
  source_tok,
  target_tok,
  *,
  split: str,
  dedup: bool | None = None,
) -> TruncationStats:
  """Counts the examples of ``split`` (eval: the subset :func:`eval_dataset` reads) that are cut.

  Tokenizes the split once (the train split of ALFRED: a few seconds); for the lead's call at
  the start of train / eval, with :meth:`TruncationStats.warnings` printed.
  """
  records = open_records(data_dir, split, spec, _fields(spec))
  source = _in_memory(records) if spec.task == "summary" else records
  dedup = spec.dedup_eval if dedup is None else dedup
  indices = _with_frames(
    data_dir, split, spec, source, eval_indices(source, dedup and split != "train")
  )  # the rows eval_dataset reads (train: every row)
  tokenize = Tokenize(spec, source_tok, target_tok)
  stats = TruncationCounter(split, spec).stats
  for index in indices:
    t = tokenize.map((index, source[index]))
    stats.examples += 1
    stats.target_truncated += int(t["target_truncated"])
    stats.source_truncated += int(t.get("source_truncated", False))
    if spec.frame_buckets:
      stats.frames_subsampled += int(t["num_frames"] > spec.frame_buckets[-1])
  return stats
