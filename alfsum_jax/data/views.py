"""Text views of an ALFRED trajectory, in documented textual forms.

Every model input and target is one of these strings:

``summary``
    The annotation's ``task_desc`` after :func:`normalize_text`.
``instructions``
    The annotation's ``high_descs``, each normalised, joined in order with a
    single space.
``pddl`` (high-level PDDL)
    The ``plan.high_pddl[*].discrete_action`` sequence with ``NoOp`` dropped,
    one step as ``Action arg1 arg2`` (args as stored: lower-cased object
    types), steps joined with ``", "``. Example::

        GotoLocation dresser, PickupObject alarmclock, GotoLocation desklamp,
        ToggleObject desklamp

``actions`` (the paper's "simplified" low-level actions)
    One step per ``plan.low_actions`` entry: the ``api_action.action`` name,
    followed for interactions by the lower-cased object type taken from
    ``api_action.objectId`` and, when present, the receptacle type from
    ``api_action.receptacleObjectId``. The type is the first ``|`` field of
    the id (``AlarmClock|-01.35|+01.24|-00.65`` -> ``alarmclock``), or for a
    slice the fifth field without its ``_N`` suffix
    (``Apple|...|AppleSliced_1`` -> ``applesliced``). Steps joined with
    ``", "``, e.g. ``LookDown, MoveAhead, RotateLeft, PickupObject
    alarmclock, PutObject alarmclock desk``.
``actions_compact``
    ``actions`` with runs of an identical step collapsed to ``Step xN``
    (``MoveAhead x3``): the same information in far fewer tokens (the low
    level plans are mostly navigation).

The dedup key of a trajectory is its high-level PDDL sequence as the tuple of
``(action, args)`` pairs with ``NoOp`` dropped; exact equality decides.

Frame per action: ALFRED's ``images`` list holds several frames per low-level
action (smooth rotations, filler frames). As ALFRED's own feature loader does,
the frame of low-level action ``i`` is the FIRST image whose ``low_idx == i``;
the frame sequence of a trajectory is those frames followed by the last image
(the frame after the final action, ALFRED's "stop" frame).
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
import re
from typing import Any

import numpy as np

_CONTROL = re.compile(
  r"[\x00-\x08\x0e-\x1b\x7f-\x84\x86-\x9f]"
)  # control characters that \s does not cover
_WHITESPACE = re.compile(r"\s+")
_SPACE_BEFORE_PUNCT = re.compile(r"\s+([.,;:!?])")
_REPEATED_END_PUNCT = re.compile(r"([.!?])[.!?\s]*$")


# Every character that a terminal may act on: C0 and C1 controls, DEL, and the bidirectional
# overrides and isolates (which can make a printed line read differently from its bytes).
_UNPRINTABLE = re.compile(r"[\x00-\x1f\x7f-\x9f\u200e\u200f\u202a-\u202e\u2066-\u2069]")
# The low-level steps that move the agent or its camera and touch no object.
NAVIGATION_STEPS = ("MoveAhead", "RotateLeft", "RotateRight", "LookDown", "LookUp")
_NAVIGATION = frozenset(NAVIGATION_STEPS)
_REPEAT = re.compile(r"x\d+")  # actions_compact's run length: ``MoveAhead x11``
SHOWN_CHARS = 200  # how much of an untrusted value an error message or a report shows


def _escape(ch: str) -> str:
  if _UNPRINTABLE.match(ch) or 0xD800 <= ord(ch) <= 0xDFFF:  # a lone surrogate cannot be printed
    return ch.encode("unicode_escape").decode("ascii") if ord(ch) < 0xD800 else f"\\u{ord(ch):04x}"
  return ch


def printable(text: str, limit: int = SHOWN_CHARS) -> str:
  """``text`` safe to print: control and bidi characters (and lone surrogates) as ``\\xNN`` /
  ``\\uNNNN`` escapes, at most ``limit`` characters, then how many were left out
  (``... [12,345 more characters]``)."""
  text = str(text)
  out, size, used = [], 0, 0
  for ch in text[: limit + 1]:
    shown = _escape(ch)
    if size + len(shown) > limit:
      break
    out.append(shown)
    size += len(shown)
    used += 1
  rest = len(text) - used
  return "".join(out) + (f"... [{rest:,} more characters]" if rest else "")


def shorten(value, limit: int = SHOWN_CHARS) -> str:
  """``repr(value)`` for a message, at most ``limit`` characters (an int by its digit count)."""
  if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 600:
    return f"an integer of about {int(value.bit_length() * 0.30103):,} digits"
  if isinstance(value, str) and len(value) > limit:
    return (
      printable(repr(value[:limit]), limit + 2) + f"... [{len(value) - limit:,} more characters]"
    )
  text = repr(value) if not isinstance(value, (list, dict)) or len(value) < 50 else None
  if text is None or len(text) > limit:
    return (
      f"a {type(value).__name__} of {len(value):,} items"
      if hasattr(value, "__len__")
      else type(value).__name__
    )
  return printable(text, limit)


def as_text(value) -> str:
  """A record field as str (shards hold bytes)."""
  return value.decode("utf-8") if isinstance(value, bytes) else str(value)


class FieldError(ValueError):
  """A trajectory field is missing or has the wrong type / value."""

  def __init__(self, field: str, reason: str):
    super().__init__(f"field {field!r}: {reason}")
    self.field = field
    self.reason = reason


def normalize_text(text: str) -> str:
  """Normalises an annotation string; case is kept.

  - control characters that are not whitespace are dropped (two train
    ``task_desc`` start with a backspace, ``"\\x08Put cold lettuce ..."``);
  - all runs of whitespace (tabs, newlines) become one space, ends stripped;
  - no space before ``. , ; : ! ?`` (``"the table ."`` -> ``"the table."``);
  - repeated sentence-final punctuation collapses to its first mark
    (``"lamp.."`` -> ``"lamp."``); a text without final punctuation keeps
    none (the reference is scored as the annotator wrote it).
  """
  text = _WHITESPACE.sub(" ", _CONTROL.sub("", text)).strip()
  text = _SPACE_BEFORE_PUNCT.sub(r"\1", text)
  return _REPEATED_END_PUNCT.sub(r"\1", text)


def _require(container: Any, key: str, kind: type | tuple[type, ...], field: str) -> Any:
  if not isinstance(container, dict):
    raise FieldError(
      field.rsplit(".", 1)[0] or field, f"expected an object, got {type(container).__name__}"
    )
  if key not in container:
    raise FieldError(field, "missing")
  value = container[key]
  if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
    names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
    raise FieldError(field, f"expected {names}, got {type(value).__name__}")
  return value


def pddl_steps(high_pddl: Any) -> tuple[tuple[str, tuple[str, ...]], ...]:
  """The ``(action, args)`` sequence of ``plan.high_pddl`` without NoOp."""
  if not isinstance(high_pddl, list):
    raise FieldError("plan.high_pddl", f"expected a list, got {type(high_pddl).__name__}")
  steps = []
  for i, entry in enumerate(high_pddl):
    where = f"plan.high_pddl[{i}].discrete_action"
    discrete = _require(entry, "discrete_action", dict, where)
    action = _require(discrete, "action", str, where + ".action")
    args = _require(discrete, "args", list, where + ".args")
    if not all(isinstance(a, str) for a in args):
      raise FieldError(where + ".args", "expected a list of strings")
    if action != "NoOp":
      steps.append((action, tuple(args)))
  if not steps:
    raise FieldError("plan.high_pddl", "no step other than NoOp")
  return tuple(steps)


def pddl_text(steps: Sequence[tuple[str, Sequence[str]]]) -> str:
  return ", ".join(" ".join((action, *args)) for action, args in steps)


def object_type(object_id: str) -> str:
  """``AlarmClock|x|y|z`` -> ``alarmclock``; ``Apple|x|y|z|AppleSliced_1`` -> ``applesliced``."""
  parts = object_id.split("|")
  name = parts[4].rsplit("_", 1)[0] if len(parts) > 4 else parts[0]
  return name.lower()


def action_steps(low_actions: Any) -> tuple[str, ...]:
  """The simplified low-level actions, one string per ``plan.low_actions`` entry."""
  if not isinstance(low_actions, list):
    raise FieldError("plan.low_actions", f"expected a list, got {type(low_actions).__name__}")
  if not low_actions:
    raise FieldError("plan.low_actions", "empty")
  steps = []
  for i, entry in enumerate(low_actions):
    where = f"plan.low_actions[{i}].api_action"
    api = _require(entry, "api_action", dict, where)
    words = [_require(api, "action", str, where + ".action")]
    for key in ("objectId", "receptacleObjectId"):
      if key in api:
        words.append(object_type(_require(api, key, str, f"{where}.{key}")))
    steps.append(" ".join(words))
  return tuple(steps)


def actions_text(steps: Sequence[str]) -> str:
  return ", ".join(steps)


def actions_compact_text(steps: Sequence[str]) -> str:
  runs: list[list] = []
  for step in steps:
    if runs and runs[-1][0] == step:
      runs[-1][1] += 1
    else:
      runs.append([step, 1])
  return ", ".join(step if n == 1 else f"{step} x{n}" for step, n in runs)


def frame_indices(images: Any, num_low_actions: int) -> tuple[int, ...]:
  """Index into ``images`` of the frame of each low-level action, then the stop frame.

  Returns ``num_low_actions + 1`` indices (see the module docstring).
  """
  if not isinstance(images, list) or not images:
    raise FieldError("images", "expected a non-empty list")
  first: dict[int, int] = {}
  for i, image in enumerate(images):
    low_idx = _require(image, "low_idx", int, f"images[{i}].low_idx")
    if not 0 <= low_idx < num_low_actions:
      raise FieldError(f"images[{i}].low_idx", f"{low_idx} out of range [0, {num_low_actions})")
    first.setdefault(low_idx, i)
  missing = [a for a in range(num_low_actions) if a not in first]
  if missing:
    raise FieldError("images", f"no frame for low-level action(s) {missing[:10]}")
  return tuple(first[a] for a in range(num_low_actions)) + (len(images) - 1,)


def bag(text: str, navigation: bool = False) -> collections.Counter:
  """The word multiset of a view's text (commas separate words, as in the PDDL view).

  Navigation steps and compact actions' run lengths (``x11``) are counted only with
  ``navigation``: what was done to which objects is what finds a like trajectory
  (:mod:`alfsum_jax.retrieval`).
  """
  words = text.replace(",", " ").split()
  if not navigation:
    words = [w for w in words if w not in _NAVIGATION and not _REPEAT.fullmatch(w)]
  return collections.Counter(words)


def overlap(a: collections.Counter, b: collections.Counter) -> float:
  """Jaccard overlap of two word multisets (0 when both are empty)."""
  inter = sum((a & b).values())
  return inter / max(sum((a | b).values()), 1)


# How a trajectory is found by its input (data.retrieval): ``words``, the Jaccard overlap of the
# word multisets (:func:`bag`); ``steps_idf``, the same words and every whole step
# (``PutObject potato microwave`` is one more key: which object went where), each key weighted
# by its inverse document frequency over the indexed trajectories (:class:`BagIndex`).
RETRIEVALS = ("words", "steps_idf")
STEP_MARK = "step:"  # a whole step's key, never a word of a view (words hold no colon)


def check_retrieval(retrieval: str) -> None:
  if retrieval not in RETRIEVALS:
    raise ValueError(f"retrieval: expected one of {RETRIEVALS}, got {retrieval!r}")


def retrieval_bag(
  text: str, retrieval: str = "words", navigation: bool = False
) -> collections.Counter:
  """The keys ``text`` is found by under ``retrieval`` (:data:`RETRIEVALS`): its :func:`bag`,
  with ``steps_idf`` also each of its comma-separated steps whole (navigation steps only with
  ``navigation``, as the words)."""
  check_retrieval(retrieval)
  keys = bag(text, navigation)
  if retrieval == "steps_idf":
    for step in text.split(","):
      words = step.split()
      if words and (navigation or words[0] not in _NAVIGATION):
        keys[STEP_MARK + "_".join(words)] += 1
  return keys


class BagIndex:
  """Multisets of keys as rows of counts: a query's :func:`overlap` with every row at once.

  ``overlaps(query)[i]`` equals ``overlap(query, bags[i])`` to the last bit (the same integer
  intersection and union, one division), so an order by it, ties included, is the loop's.
  ``weighted``: each key counts its inverse document frequency ``log(rows / rows holding it)``
  in the intersection and the union instead of 1 (a key no row holds: ``log(rows)``), so a
  rare object or step outweighs the ``GotoLocation`` of every plan.
  """

  def __init__(self, bags: Sequence[collections.Counter], weighted: bool = False):
    self.vocab = {w: i for i, w in enumerate(sorted({w for b in bags for w in b}))}
    self.counts = np.zeros((len(bags), max(len(self.vocab), 1)), np.int32)
    for row, b in enumerate(bags):
      for w, n in b.items():
        self.counts[row, self.vocab[w]] = n
    self.sizes = self.counts.sum(1)
    self.weights = None
    if weighted:
      rows = max(len(bags), 1)
      self.unseen = float(np.log(rows))
      self.weights = np.log(rows / np.maximum((self.counts > 0).sum(0), 1))
      self.sizes = self.counts @ self.weights

  @classmethod
  def of(cls, bags: Sequence[collections.Counter], retrieval: str) -> BagIndex:
    """The index ``retrieval`` (:data:`RETRIEVALS`) searches: ``steps_idf``'s keys weighted."""
    check_retrieval(retrieval)
    return cls(bags, weighted=retrieval == "steps_idf")

  def overlaps(self, query: collections.Counter) -> np.ndarray:
    """float64 ``[len(bags)]``: the (weighted) Jaccard overlap of ``query`` with each bag."""
    known = [(self.vocab[w], n) for w, n in query.items() if w in self.vocab]
    cols = np.asarray([c for c, _ in known], np.int64)
    needed = np.asarray([n for _, n in known], np.int32)
    if self.weights is None:
      inter = np.minimum(self.counts[:, cols], needed).sum(1)
      return inter / np.maximum(self.sizes + sum(query.values()) - inter, 1)
    w = self.weights[cols]
    inter = np.minimum(self.counts[:, cols], needed) @ w
    size = float(needed @ w) + self.unseen * sum(n for k, n in query.items() if k not in self.vocab)
    union = self.sizes + size - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)

  def ranked(
    self, query: collections.Counter, k: int, skip: np.ndarray | None = None
  ) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, overlaps)`` of the ``k`` best overlaps, best first, ties in row order; ``skip``:
    a bool per row, those never found (fewer than ``k`` rows when too few are left)."""
    score = self.overlaps(query)
    if skip is not None:
      score = np.where(skip, -1.0, score)
    order = np.argsort(-score, kind="stable")[:k]
    found = order[score[order] >= 0]
    return found, score[found]

  def nearest(
    self, query: collections.Counter, k: int, skip: np.ndarray | None = None
  ) -> np.ndarray:
    """The rows of :meth:`ranked`."""
    return self.ranked(query, k, skip)[0]
