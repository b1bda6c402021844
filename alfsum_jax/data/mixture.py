"""Multi-task: one model trained on several Table 1 text rows at once (issue 18).

A row is ``"<source view>:<target view>"`` (:data:`ROWS`: PDDL or compact actions to a
summary or to instructions). Every annotation gives one record per row, its input the
source view's text after a prefix that names what is asked for (T5's task prefixes; the
input view itself tells the model which record it reads)::

    prompt:   "what did you do GotoLocation countertop, PickupObject apple, ..."
    response: "Put an apple in the fridge."

The prefixes are words of ALFRED's own text (``what did you do`` ...), so a word
vocabulary built on train knows them (``experiment.build`` refuses a tokenizer that
would read a prefix as unknown words). Mixing: row ``k`` holds every annotation
``repeats[k]`` times per epoch, shuffled together by the pipeline. An eval scores one row
(``evals.<name>.row``): the records of that row alone, so references, dedup and the
paper's protocol are the plain row's.

Retrieved context (``context = K``, summary rows only): the input also holds what people
said of the K train trajectories most like it, after the word ``like``::

    prompt:   "what did you do GotoLocation countertop, PickupObject apple, ... like Put an
               apple in the fridge. Chill an apple. ..."

(:func:`retrieved_contexts`: the distinct annotations of the K nearest train trajectories by
the words of what was done to which objects, :func:`views.bag`). The model learns to keep
their phrasing and mend what differs (retrieve and edit). A train trajectory never finds
itself or one with the same plan: valid_seen, deduplicated, holds no plan of train, so train's
neighbours are as far as an eval's.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
import functools

import numpy as np

from alfsum_jax.data import shards, views

MIXTURE = "mixture"  # PipelineSpec.task of a multi-task run
SOURCE_VIEW, TARGET_VIEW = "prompt", "response"
ROWS = (
  "pddl:summary",
  "pddl:instructions",
  "actions_compact:summary",
  "actions_compact:instructions",
)
PREFIXES = {"summary": "what did you do", "instructions": "what did you do step by step"}
CONTEXT_MARK = "like"  # between a prompt's input and its retrieved context (no view holds it)
CONTEXT_TARGETS = ("summary",)  # the rows that may take retrieved context: short targets
_BASE = ("example_id", "task", "repeat_idx", "pddl_in_train")


def row_views(row: str) -> tuple[str, str]:
  """``"pddl:summary"`` -> ``("pddl", "summary")``."""
  if row not in ROWS:
    raise ValueError(f"multi-task row {row!r}: expected one of {ROWS}")
  source, _, target = row.partition(":")
  return source, target


def prompt(target_view: str, source_text: str, context: str = "") -> str:
  text = f"{PREFIXES[target_view]} {source_text}"
  return f"{text} {CONTEXT_MARK} {context}" if context else text


def unprompt(target_view: str, prompt_text: str) -> str:
  """The source text of a :func:`prompt`, without its context (raises if it lacks the row's
  prefix)."""
  head = f"{PREFIXES[target_view]} "
  if not prompt_text.startswith(head):
    raise ValueError(f"multi-task prompt {prompt_text[:60]!r}: expected it to start {head!r}")
  return prompt_text[len(head) :].split(f" {CONTEXT_MARK} ", 1)[0]


def check_rows(rows: Sequence[str], repeats: Sequence[int]) -> None:
  rows, repeats = tuple(rows), tuple(repeats)
  if not rows or len(set(rows)) != len(rows):
    raise ValueError(f"mixture_rows: expected distinct rows of {ROWS}, got {rows}")
  for row in rows:
    row_views(row)
  if len(repeats) != len(rows) or any(not isinstance(r, int) or r < 1 for r in repeats):
    raise ValueError(f"mixture_repeats: expected one integer >= 1 per row of {rows}, got {repeats}")


def check_context(rows: Sequence[str], context: int) -> None:
  if not isinstance(context, int) or isinstance(context, bool) or context < 0:
    raise ValueError(f"mixture_context: expected an integer >= 0 (0 = none), got {context!r}")
  if context:
    bad = [r for r in rows if row_views(r)[1] not in CONTEXT_TARGETS]
    if bad:
      raise ValueError(
        f"mixture_context {context}: retrieved context is for rows to {CONTEXT_TARGETS} (short "
        f"targets), got {bad}: set mixture_context=0 or leave those rows out"
      )


@functools.lru_cache(maxsize=8)
def retrieved_contexts(
  data_dir: str, split: str, source_view: str, target_view: str, k: int, retrieval: str = "words"
) -> dict[str, str]:
  """``{task: context}`` for every trajectory of ``split`` (:func:`nearest_contexts` among
  train's; on train itself, leaving out the trajectory and those of its plan). Computed once
  per process (an eval opens its records twice); the dict is shared: read it only."""
  train = _train(data_dir, source_view, target_view)
  if split == "train":
    queries = {t: v[:2] for t, v in train.items()}
    return nearest_contexts(train, queries, k, leave_out=True, retrieval=retrieval)
  found = shards.trajectories(data_dir, split, (source_view, "pddl"))
  queries = {t: sources for t, (sources, _) in found.items()}
  return nearest_contexts(train, queries, k, retrieval=retrieval)


def contexts_for(
  data_dir: str,
  source_view: str,
  target_view: str,
  texts: Sequence[str],
  k: int,
  retrieval: str = "words",
) -> list[str]:
  """The context of each of ``texts`` (``source_view`` texts from anywhere: a user's logs),
  as :func:`retrieved_contexts` gives an eval split's trajectories."""
  train = _train(data_dir, source_view, target_view)
  found = nearest_contexts(train, {i: (t, "") for i, t in enumerate(texts)}, k, retrieval=retrieval)
  return [found[i] for i in range(len(texts))]


def row_prompts(
  texts: Sequence[str], row: str, context: int = 0, data_dir: str = "", retrieval: str = "words"
) -> list[str]:
  """``texts`` (read in ``row``'s source view: a user's logs, a first model's outputs) as that
  row's prompts, as in training; with ``context``, the annotations of the ``context`` train
  trajectories of ``data_dir`` nearest to each text (by ``retrieval``) follow it
  (:func:`contexts_for`)."""
  source, target = row_views(row)
  extras = [""] * len(texts)
  if context and texts:
    try:
      extras = contexts_for(data_dir, source, target, texts, context, retrieval)
    except (FileNotFoundError, OSError, KeyError, ValueError) as e:
      raise ValueError(
        f"this run reads the annotations of its {context} nearest train trajectories after the "
        f"input (data.mixture_context={context}): it needs the train split of data_dir "
        f"{data_dir!r} ({e})"
      ) from e
  return [prompt(target, text, extra) for text, extra in zip(texts, extras)]


def _train(data_dir: str, source_view: str, target_view: str):
  """``{task: (source text, plan text, annotations)}`` of train (:func:`nearest_contexts`)."""
  found = shards.trajectories(data_dir, "train", (source_view, "pddl"), target_view)
  return {t: (source, plan, targets) for t, ((source, plan), targets) in found.items()}


def nearest_contexts(
  train: Mapping[str, tuple[str, str, Sequence[str]]],
  queries: Mapping[Hashable, tuple[str, str]],
  k: int,
  leave_out: bool = False,
  retrieval: str = "words",
) -> dict[Hashable, str]:
  """``{task: context}``: for each query ``(source text, plan)``, the distinct target texts of
  the ``k`` ``train`` trajectories ``(source text, plan, targets)`` whose source words
  (:func:`views.bag`) overlap its own most (:func:`views.overlap`; ties to the first in
  ``train``'s order), nearest first, joined by spaces, keyed as ``queries``. ``leave_out``: a
  query never finds a trajectory of its own plan (nor itself; none left: no context, ``""``).
  ``retrieval``: the keys and their weights (:data:`views.RETRIEVALS`; ``words``: as above)."""
  if k < 1:
    raise ValueError(f"retrieved context: k must be >= 1, got {k}")
  names = list(train)
  index = views.BagIndex.of([views.retrieval_bag(train[t][0], retrieval) for t in names], retrieval)
  plan_ids: dict[str, int] = {}
  plans = np.asarray([plan_ids.setdefault(train[t][1], len(plan_ids)) for t in names])
  contexts = {}
  for task, (source, plan) in queries.items():
    own_plan = plans == plan_ids.get(plan, -1) if leave_out else None
    query = views.retrieval_bag(source, retrieval)
    texts = (x for i in index.nearest(query, k, own_plan) for x in train[names[i]][2])
    contexts[task] = " ".join(dict.fromkeys(texts))
  return contexts


class MixtureSource:
  """Random access to the records of ``rows``, row after row, each ``repeats[k]`` times.

  A record is the annotation's ``example_id, task, repeat_idx, pddl_in_train``, plus
  ``prompt`` (prefix + source text [+ retrieved context]), ``response`` (the target text)
  and ``row``. ``context``: the train trajectories whose annotations follow the input
  (:func:`retrieved_contexts`; 0 = none), found by ``retrieval`` (:data:`views.RETRIEVALS`).
  """

  def __init__(
    self,
    data_dir: str,
    split: str,
    rows: Sequence[str],
    repeats: Sequence[int] | None = None,
    context: int = 0,
    retrieval: str = "words",
  ):
    rows = tuple(rows)
    repeats = tuple(repeats) if repeats else (1,) * len(rows)
    check_rows(rows, repeats)
    check_context(rows, context)
    self.rows, self.repeats = rows, repeats
    self._contexts = {
      row: retrieved_contexts(data_dir, split, *row_views(row), context, retrieval) for row in rows
    } if context else {}  # fmt: skip
    views = tuple(dict.fromkeys(v for row in rows for v in row_views(row)))
    records = shards.open_split(data_dir, split, _BASE + views)
    self._records = [records[i] for i in range(len(records))]
    self._spans = []  # (first index, row) per row, in order
    start = 0
    for row, repeat in zip(rows, repeats):
      self._spans.append((start, row))
      start += repeat * len(self._records)
    self._len = start

  def __len__(self) -> int:
    return self._len

  def __getitem__(self, index: int) -> dict:
    index = int(index)
    if not 0 <= index < self._len:
      raise IndexError(f"mixture record {index} of {self._len}")
    start, row = next((s, r) for s, r in reversed(self._spans) if s <= index)
    record = self._records[(index - start) % len(self._records)]
    source, target = row_views(row)
    text = record[source].decode("utf-8")
    context = self._contexts[row][views.as_text(record["task"])] if self._contexts else ""
    return {
      **{k: record[k] for k in _BASE},
      SOURCE_VIEW: prompt(target, text, context).encode("utf-8"),
      TARGET_VIEW: record[target],
      "row": row.encode(),
    }
