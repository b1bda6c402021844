"""Self-supervised pretraining on ALFRED's own text: T5's span corruption (issue 18).

The corpus is every distinct text of the chosen views in a split (train: its plans, compact
actions, summaries and instructions), one record per text (:class:`TextSource`). Each text is
tokenized as a model input would be, then :func:`span_corrupt` drops spans of it:

    input:  the text with each dropped span replaced by a sentinel, then EOS
    target: each sentinel followed by the span it replaced, then EOS

as in T5 (Raffel et al. 2020, "span corruption": a share ``noise_density`` of the tokens
in spans of mean length ``mean_span``, the spans and the kept runs between them of
random lengths). A word vocabulary has no spare ids, so the sentinel is ``UNK_ID`` for
every span: the spans are marked in order (the n-th sentinel of the input is the n-th of
the target); ALFRED's train text has no unknown words, so UNK means "dropped" only. The
masks are drawn per element by grain's seeded ``random_map``: a pure function of the seed
and the element's position in the (infinite) training order, so every epoch draws new
spans and a restored iterator draws the same ones again.

The model is then exported with ``--mode=export`` (``save_pretrained``) and fine-tuned
with ``--config.init_from=<that folder>`` (configs/pretrain.py says how).
"""

from __future__ import annotations

from collections.abc import Sequence

import grain
import numpy as np

from alfsum_jax.contract import EOS_ID, UNK_ID
from alfsum_jax.data import shards

SPAN_CORRUPTION = "span_corruption"  # PipelineSpec.task of a pretraining run
TEXT_VIEW = "text"  # the one field of a TextSource record (source and target view)
PRETRAIN_VIEWS = ("pddl", "actions_compact", "summary", "instructions")


def check_views(views: Sequence[str]) -> None:
  """The views of a pretraining corpus: distinct names among :data:`PRETRAIN_VIEWS`."""
  views = tuple(views)
  if not views or len(set(views)) != len(views):
    raise ValueError(f"pretrain views: expected distinct view names, got {views}")
  unknown = [v for v in views if v not in PRETRAIN_VIEWS]
  if unknown:
    raise ValueError(f"pretrain views: {unknown} not among {PRETRAIN_VIEWS}")


class TextSource:
  """Random access to the distinct texts of ``views`` in a split, view by view, first seen first.

  Records are ``{"text": bytes, "view": bytes, "pddl_in_train": False}``. Empty texts are
  left out and counted in ``empty``; ``counts`` holds the texts kept per view.
  """

  def __init__(self, data_dir: str, split: str, views: Sequence[str] = PRETRAIN_VIEWS):
    views = tuple(views)
    check_views(views)
    records = shards.open_split(data_dir, split, views)
    self.views = views
    self.counts = {v: 0 for v in views}
    self.empty = {v: 0 for v in views}
    self._texts: list[tuple[bytes, bytes]] = []
    for view in views:
      seen: set[bytes] = set()
      for i in range(len(records)):
        text = records[i][view]
        text = text if isinstance(text, bytes) else str(text).encode("utf-8")
        if not text.strip():
          self.empty[view] += 1
        elif text not in seen:
          seen.add(text)
          self._texts.append((text, view.encode()))
      self.counts[view] = len(seen)

  def __len__(self) -> int:
    return len(self._texts)

  def __getitem__(self, i: int) -> dict:
    text, view = self._texts[i]
    return {TEXT_VIEW: text, "view": view, "pddl_in_train": False}


def _random_lengths(total: int, parts: int, rng: np.random.Generator) -> np.ndarray:
  """``parts`` positive integers summing to ``total``, uniformly among all such splits."""
  cuts = np.sort(rng.choice(np.arange(1, total), size=parts - 1, replace=False))
  return np.diff(np.concatenate([[0], cuts, [total]]))


def noise_spans(
  length: int, noise_density: float, mean_span: float, rng: np.random.Generator
) -> list[tuple[int, int]]:
  """The ``[start, end)`` spans to drop from ``length`` tokens (T5's random spans).

  ``round(length * noise_density)`` tokens (at least 1, at most ``length - 1``) in
  ``round(noise / mean_span)`` spans (at least 1), of random lengths, with at least one kept
  token between two spans. Unlike T5, whose first run is always kept (with one span, the
  span always ends the text), the kept tokens before the first span and after the last may
  be none: ALFRED's texts are short (a summary: ~10 words, one span), and the span falls
  anywhere in them. Nothing is dropped from fewer than 2 tokens.
  """
  if length < 2:
    return []
  num_noise = int(min(max(round(length * noise_density), 1), length - 1))
  num_spans = int(min(max(round(num_noise / mean_span), 1), num_noise, length - num_noise + 1))
  noise_lengths = _random_lengths(num_noise, num_spans, rng)
  # num_spans + 1 kept runs, the inner ones >= 1 and the outer two >= 0: split two more
  # tokens into positive parts, then take one back from each end
  kept_lengths = _random_lengths(length - num_noise + 2, num_spans + 1, rng)
  kept_lengths[0] -= 1
  kept_lengths[-1] -= 1
  spans, pos = [], 0
  for kept, noise in zip(kept_lengths, noise_lengths):
    pos += int(kept)
    spans.append((pos, pos + int(noise)))
    pos += int(noise)
  return spans


def span_corrupt(
  ids: Sequence[int],
  rng: np.random.Generator,
  noise_density: float = 0.15,
  mean_span: float = 3.0,
  sentinel: int = UNK_ID,
) -> tuple[np.ndarray, np.ndarray]:
  """(input, target) of span corruption for ``ids`` (a text's tokens without EOS), each ending
  with EOS. A text too short to corrupt (< 2 tokens) is its own target."""
  ids = np.asarray(ids, np.int32)
  spans = noise_spans(len(ids), noise_density, mean_span, rng)
  if not spans:
    eos = np.asarray([EOS_ID], np.int32)
    return np.concatenate([ids, eos]), np.concatenate([ids, eos])
  source, target, pos = [], [], 0
  for start, end in spans:
    source += [ids[pos:start], [sentinel]]
    target += [[sentinel], ids[start:end]]
    pos = end
  source += [ids[pos:], [EOS_ID]]
  target += [[EOS_ID]]
  return np.concatenate(source).astype(np.int32), np.concatenate(target).astype(np.int32)


class SpanCorrupt(grain.transforms.RandomMap):
  """A tokenized text element (``source`` = ``target`` = its tokens + EOS) -> span corruption."""

  def __init__(self, noise_density: float, mean_span: float, max_target: int):
    if not 0.0 < noise_density < 1.0:
      raise ValueError(f"pretrain noise_density: expected in (0, 1), got {noise_density}")
    if mean_span < 1.0:
      raise ValueError(f"pretrain mean_span: expected >= 1, got {mean_span}")
    self.noise_density, self.mean_span = noise_density, mean_span
    self.max_target = max_target

  def random_map(self, element: dict, rng: np.random.Generator) -> dict:
    ids = element["source"][:-1]  # the text's tokens (Tokenize ended them with EOS)
    source, target = span_corrupt(ids, rng, self.noise_density, self.mean_span)
    out = dict(element)
    # the corrupted input is never longer than the text (a span of n >= 1 tokens becomes one
    # sentinel); a target longer than its largest bucket (a long text with a high noise
    # density) is cut, keeping EOS, and counted
    out["source"] = source
    cut = len(target) > self.max_target
    out["target"] = np.concatenate([target[: self.max_target - 1], [EOS_ID]]) if cut else target
    out["target_truncated"] = cut
    return out
