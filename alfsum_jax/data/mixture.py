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
"""

from __future__ import annotations

from collections.abc import Sequence

from alfsum_jax.data import shards

MIXTURE = "mixture"  # PipelineSpec.task of a multi-task run
SOURCE_VIEW, TARGET_VIEW = "prompt", "response"
ROWS = (
  "pddl:summary",
  "pddl:instructions",
  "actions_compact:summary",
  "actions_compact:instructions",
)
PREFIXES = {"summary": "what did you do", "instructions": "what did you do step by step"}
_BASE = ("example_id", "task", "repeat_idx", "pddl_in_train")


def row_views(row: str) -> tuple[str, str]:
  """``"pddl:summary"`` -> ``("pddl", "summary")``."""
  if row not in ROWS:
    raise ValueError(f"multi-task row {row!r}: expected one of {ROWS}")
  source, _, target = row.partition(":")
  return source, target


def prompt(target_view: str, source_text: str) -> str:
  return f"{PREFIXES[target_view]} {source_text}"


def unprompt(target_view: str, prompt_text: str) -> str:
  """The source text of a :func:`prompt` (raises if it lacks the row's prefix)."""
  head = f"{PREFIXES[target_view]} "
  if not prompt_text.startswith(head):
    raise ValueError(f"multi-task prompt {prompt_text[:60]!r}: expected it to start {head!r}")
  return prompt_text[len(head) :]


def check_rows(rows: Sequence[str], repeats: Sequence[int]) -> None:
  rows, repeats = tuple(rows), tuple(repeats)
  if not rows or len(set(rows)) != len(rows):
    raise ValueError(f"mixture_rows: expected distinct rows of {ROWS}, got {rows}")
  for row in rows:
    row_views(row)
  if len(repeats) != len(rows) or any(not isinstance(r, int) or r < 1 for r in repeats):
    raise ValueError(f"mixture_repeats: expected one integer >= 1 per row of {rows}, got {repeats}")


class MixtureSource:
  """Random access to the records of ``rows``, row after row, each ``repeats[k]`` times.

  A record is the annotation's ``example_id, task, repeat_idx, pddl_in_train``, plus
  ``prompt`` (prefix + source text), ``response`` (the target text) and ``row``.
  """

  def __init__(
    self, data_dir: str, split: str, rows: Sequence[str], repeats: Sequence[int] | None = None
  ):
    rows = tuple(rows)
    repeats = tuple(repeats) if repeats else (1,) * len(rows)
    check_rows(rows, repeats)
    self.rows, self.repeats = rows, repeats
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
    return {
      **{k: record[k] for k in _BASE},
      SOURCE_VIEW: prompt(target, text).encode("utf-8"),
      TARGET_VIEW: record[target],
      "row": row.encode(),
    }
