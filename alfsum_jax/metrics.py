"""Summary metrics under the paper's protocol (ROUGE + corpus BLEU), plus sacreBLEU.

Protocol (the one /work/shared/paper/NOTES.md numbers come from)
-----------------------------------------------------------------
ROUGE
    ``rouge_score.rouge_scorer.RougeScorer(['rouge1', 'rouge2', 'rougeL'],
    use_stemmer=True)``: lower-cased, non-alphanumerics dropped, Porter stemming
    of tokens longer than 3 characters. The paper's columns are ROUGE-1 *recall*,
    ROUGE-2 *recall* and ROUGE-L *F1*, each averaged over examples (the plain
    mean). With ``bootstrap=True`` the rouge_score ``BootstrapAggregator``
    low/mid/high (95% interval, 1000 resamples) are added; its resampling uses
    numpy's global RNG, so we seed it with ``seed`` and restore the previous
    global state afterwards, which makes the interval deterministic without
    disturbing the caller's RNG.

BLEU
    Corpus BLEU-4 computed exactly as tensorflow/nmt's ``compute_bleu``
    (re-implemented in :func:`compute_bleu`): clipped n-gram matches (the
    reference counts are the per-n-gram max over a prediction's references)
    and candidate n-gram counts are summed over the corpus, the modified
    precisions are combined with a uniform geometric mean (0 if any precision is
    0, unless ``smooth``, which is nmt's add-one on every order), and the
    brevity penalty uses ``ratio = translation_length / reference_length``
    where ``reference_length`` sums, per example, the *shortest* reference
    length (nmt's choice; sacreBLEU uses the closest one instead).
    BP = 1 if ratio > 1 else exp(1 - 1/ratio). Scores are in [0, 1].

    Tokens: NLTK Treebank words, case-sensitive. ``nltk.word_tokenize`` needs
    the punkt model, which is not downloadable here, so :func:`bleu_tokenize`
    splits sentences with an *untrained* ``PunktSentenceTokenizer`` (default
    parameters, no abbreviation list) and runs ``TreebankWordTokenizer`` on
    each sentence. The sentence split matters because the Treebank tokenizer
    only detaches the period at the very end of its input ("apple. Put" would
    otherwise stay "apple."), which is what word_tokenize avoids by splitting
    sentences first.

    BLEU-1 is reported two ways: ``bleu1_precision`` (the 1-gram modified
    precision of the BLEU-4 computation, no brevity penalty: the paper's
    "BLEU-1" column) and ``bleu1`` (BLEU with max order 1, i.e. that precision
    times the brevity penalty).

sacreBLEU
    ``sacrebleu.metrics.BLEU()`` defaults (13a tokenizer, mixed case, 'exp'
    smoothing, closest reference length), divided by 100, with its signature
    string, for comparability with other work. Not the paper's number.

Multiple references
    ``references`` may give several references per prediction.
    BLEU: all of them, as above (clipping against the max count, the shortest
    reference for the brevity penalty). ROUGE: rouge_score's ``score_multi``
    rule (``rouge_multi='best_f'``, the default): for each ROUGE type
    separately, the reference with the highest F-measure is chosen and its
    precision, recall and F1 are used, so e.g. ROUGE-1 recall is the recall
    against the reference that maximises ROUGE-1 F1 (not necessarily the
    maximum recall). ``rouge_multi='best_each'`` instead takes the max of each
    of precision / recall / F1 independently over the references (an upper
    bound, kept only for sensitivity checks).

    :func:`score_protocols` scores decoded rows per annotation against its
    own reference (``single/*``), and one prediction per trajectory (its
    *first* row's, in input order; for a deterministic model fed the same
    trajectory input they are all equal anyway) against every annotation of
    that trajectory (``multi/*``).

The "paper" protocol (the headline; ``paper/*``)
    The five columns to set beside the paper's Table 1: ROUGE-1/2 recall and
    ROUGE-L F1 from ``single/*`` (one reference per annotation, mean over
    annotations) and BLEU / BLEU-1 from ``multi/*`` (per trajectory, all of its
    annotations as references), as the authors' follow-up code scores them
    (../shared/paper/NOTES.md). ``multi/rouge*`` takes, per prediction, the
    best of several references: more generous than anything the paper
    describes, so it is shown only under its own name ("best-of-references
    ROUGE") and never beside the paper's ROUGE.
"""

from __future__ import annotations

import collections
from collections.abc import Iterator, Mapping, Sequence
import contextlib
import math
from typing import Any, NamedTuple

from nltk.tokenize import PunktSentenceTokenizer, TreebankWordTokenizer
import numpy as np
from rouge_score import rouge_scorer, scoring, tokenizers
import sacrebleu

ROUGE_TYPES = ("rouge1", "rouge2", "rougeL")
PAPER_COLUMNS = (
  ("R-1 R", "rouge1_recall"),
  ("R-2 R", "rouge2_recall"),
  ("R-L F1", "rougeL_f1"),
  ("BLEU", "bleu"),
  ("BLEU-1", "bleu1_precision"),
)

_SENTENCE_SPLITTER = PunktSentenceTokenizer()
_WORD_TOKENIZER = TreebankWordTokenizer()


# --------------------------------------------------------------------------- BLEU


def bleu_tokenize(text: str) -> list[str]:
  """NLTK Treebank word tokens of ``text`` (case kept), sentence by sentence."""
  return [
    token
    for sentence in _SENTENCE_SPLITTER.tokenize(text)
    for token in _WORD_TOKENIZER.tokenize(sentence)
  ]


def ngram_counts(tokens: Sequence[str], max_order: int) -> collections.Counter:
  """Counts of every n-gram (as a tuple) of order 1..max_order in ``tokens``."""
  counts = collections.Counter()
  for order in range(1, max_order + 1):
    for start in range(len(tokens) - order + 1):
      counts[tuple(tokens[start : start + order])] += 1
  return counts


class BleuResult(NamedTuple):
  """Same fields, in the same order, as nmt's compute_bleu return tuple."""

  bleu: float
  precisions: list[float]
  brevity_penalty: float
  ratio: float
  translation_length: int
  reference_length: int


def compute_bleu(
  reference_corpus: Sequence[Sequence[Sequence[str]]],
  translation_corpus: Sequence[Sequence[str]],
  max_order: int = 4,
  smooth: bool = False,
) -> BleuResult:
  """Corpus BLEU over pre-tokenised text, following tensorflow/nmt's compute_bleu.

  Args:
    reference_corpus: per example, a list of references, each a token list.
    translation_corpus: per example, the predicted token list.
    max_order: highest n-gram order.
    smooth: nmt's add-one smoothing of every order's precision.

  The only departures from nmt are guards for degenerate corpora where nmt
  divides by zero: an all-empty translation corpus gets BP = 0 (BLEU 0), an
  all-empty reference corpus gets ratio = inf and BP = 1.
  """
  if len(reference_corpus) != len(translation_corpus):
    raise ValueError("reference and translation corpora differ in length")
  matches_by_order = [0] * max_order
  possible_by_order = [0] * max_order
  reference_length = 0
  translation_length = 0
  for references, translation in zip(reference_corpus, translation_corpus):
    if not references:
      raise ValueError("every translation needs at least one reference")
    reference_length += min(len(r) for r in references)
    translation_length += len(translation)
    max_ref_counts = collections.Counter()
    for reference in references:
      max_ref_counts |= ngram_counts(reference, max_order)
    clipped = ngram_counts(translation, max_order) & max_ref_counts
    for ngram, count in clipped.items():
      matches_by_order[len(ngram) - 1] += count
    for order in range(1, max_order + 1):
      possible_by_order[order - 1] += max(len(translation) - order + 1, 0)

  precisions = [
    _precision(matches, possible, smooth)
    for matches, possible in zip(matches_by_order, possible_by_order)
  ]
  if min(precisions) > 0:
    geo_mean = math.exp(sum(math.log(p) for p in precisions) / max_order)
  else:
    geo_mean = 0.0
  ratio, brevity_penalty = _brevity_penalty(translation_length, reference_length)
  return BleuResult(
    geo_mean * brevity_penalty,
    precisions,
    brevity_penalty,
    ratio,
    translation_length,
    reference_length,
  )


def _precision(matches: int, possible: int, smooth: bool) -> float:
  if smooth:
    return (matches + 1.0) / (possible + 1.0)
  return matches / possible if possible > 0 else 0.0


def _brevity_penalty(translation_length: int, reference_length: int) -> tuple[float, float]:
  """(ratio, BP) as nmt, guarded against empty corpora."""
  if reference_length == 0:
    return math.inf, 1.0
  ratio = translation_length / reference_length
  if ratio > 1.0:
    return ratio, 1.0
  if ratio == 0.0:
    return ratio, 0.0
  return ratio, math.exp(1.0 - 1.0 / ratio)


def sacrebleu_corpus(
  predictions: Sequence[str], references: Sequence[Sequence[str]]
) -> tuple[float, str]:
  """sacreBLEU (13a, defaults) in [0, 1] and its signature string.

  A variable number of references per prediction is passed as reference
  streams padded with ``None`` (sacreBLEU ignores those).
  """
  num_streams = max(len(refs) for refs in references)
  streams = [
    [refs[j] if j < len(refs) else None for refs in references] for j in range(num_streams)
  ]
  metric = sacrebleu.metrics.BLEU()
  score = metric.corpus_score(list(predictions), streams)
  return score.score / 100.0, str(metric.get_signature())


# -------------------------------------------------------------------------- ROUGE

_ROUGE_SCORER = rouge_scorer.RougeScorer(list(ROUGE_TYPES), use_stemmer=True)


def rouge_multi_score(
  references: Sequence[str], prediction: str, rouge_multi: str = "best_f"
) -> dict[str, scoring.Score]:
  """ROUGE of one prediction against one or more references (see module doc)."""
  if rouge_multi == "best_f":
    if len(references) == 1:
      return _ROUGE_SCORER.score(references[0], prediction)
    return _ROUGE_SCORER.score_multi(list(references), prediction)
  if rouge_multi == "best_each":
    per_ref = [_ROUGE_SCORER.score(r, prediction) for r in references]
    return {
      rouge_type: scoring.Score(*np.max([s[rouge_type] for s in per_ref], axis=0))
      for rouge_type in ROUGE_TYPES
    }
  raise ValueError(f"unknown rouge_multi {rouge_multi!r}")


_ROUGE_FIELDS = (("precision", "precision"), ("recall", "recall"), ("fmeasure", "f1"))


def _rouge_means(per_example: list[dict[str, scoring.Score]]) -> dict[str, float]:
  out = {}
  for rouge_type in ROUGE_TYPES:
    for attr, suffix in _ROUGE_FIELDS:
      values = [getattr(s[rouge_type], attr) for s in per_example]
      out[f"{rouge_type}_{suffix}"] = float(np.mean(values)) if values else 0.0
  return out


@contextlib.contextmanager
def _seeded_numpy_global_rng(seed: int) -> Iterator[None]:
  """rouge_score bootstraps with np.random's global RNG: seed, then restore."""
  saved = np.random.get_state()
  np.random.seed(seed)
  try:
    yield
  finally:
    np.random.set_state(saved)


def _rouge_bootstrap(per_example: list[dict[str, scoring.Score]], seed: int) -> dict[str, float]:
  aggregator = scoring.BootstrapAggregator()
  for scores in per_example:
    aggregator.add_scores(scores)
  with _seeded_numpy_global_rng(seed):
    aggregate = aggregator.aggregate()
  out = {}
  for rouge_type in ROUGE_TYPES:
    for bound in ("low", "mid", "high"):
      score = getattr(aggregate[rouge_type], bound)
      for attr, suffix in _ROUGE_FIELDS:
        out[f"{rouge_type}_{suffix}_{bound}"] = float(getattr(score, attr))
  return out


# ------------------------------------------------------------------ entry points


def _as_reference_lists(references: Sequence[str] | Sequence[Sequence[str]]) -> list[list[str]]:
  """Accept one reference string per prediction or a list of them."""
  out = []
  for refs in references:
    refs = [refs] if isinstance(refs, str) else list(refs)
    if not refs:
      raise ValueError("every prediction needs at least one reference")
    out.append(refs)
  return out


def compute_metrics(
  predictions: Sequence[str],
  references: Sequence[str] | Sequence[Sequence[str]],
  *,
  bootstrap: bool = False,
  seed: int = 0,
  rouge_multi: str = "best_f",
  bleu_smooth: bool = False,
) -> dict[str, Any]:
  """All metrics of the protocol in the module docstring, as a flat dict.

  Fields: rouge{1,2,L}_{precision,recall,f1} (means over examples), bleu
  (nmt corpus BLEU-4), bleu1_precision, bleu1 (max order 1, with BP),
  bleu_brevity_penalty, bleu_ratio, bleu_precision_{1..4}, sacrebleu,
  sacrebleu_signature, num_examples, num_references (total reference
  strings); with ``bootstrap`` also rouge*_{low,mid,high}.
  """
  reference_lists = _as_reference_lists(references)
  if len(reference_lists) != len(predictions):
    raise ValueError(f"{len(predictions)} predictions but {len(reference_lists)} references")
  if not predictions:
    raise ValueError("no predictions to score")

  per_example = [
    rouge_multi_score(refs, pred, rouge_multi) for refs, pred in zip(reference_lists, predictions)
  ]
  metrics: dict[str, Any] = _rouge_means(per_example)
  if bootstrap:
    metrics.update(_rouge_bootstrap(per_example, seed))

  tokenized_refs = [[bleu_tokenize(r) for r in refs] for refs in reference_lists]
  tokenized_preds = [bleu_tokenize(p) for p in predictions]
  bleu4 = compute_bleu(tokenized_refs, tokenized_preds, max_order=4, smooth=bleu_smooth)
  bleu1 = compute_bleu(tokenized_refs, tokenized_preds, max_order=1, smooth=bleu_smooth)
  metrics.update(
    bleu=bleu4.bleu,
    bleu1_precision=bleu4.precisions[0],
    bleu1=bleu1.bleu,
    bleu_brevity_penalty=bleu4.brevity_penalty,
    bleu_ratio=bleu4.ratio,
    **{f"bleu_precision_{n + 1}": p for n, p in enumerate(bleu4.precisions)},
  )
  metrics["sacrebleu"], metrics["sacrebleu_signature"] = sacrebleu_corpus(
    predictions, reference_lists
  )
  metrics["num_examples"] = len(predictions)
  metrics["num_references"] = sum(len(refs) for refs in reference_lists)
  return metrics


def score_protocols(
  rows: Sequence[Mapping[str, str]], references: Mapping[str, Sequence[str]]
) -> dict[str, Any]:
  """Both protocols over decoded rows, as ``single/*`` and ``multi/*`` fields.

  ``rows``: one per annotation, with ``task`` (the trajectory), ``prediction``
  and ``reference``. ``references``: every annotation of each trajectory (also
  those of rows left out, e.g. by an example cap), for ``multi/*``.
  """
  if not rows:
    return {"num_examples": 0}
  single = compute_metrics([r["prediction"] for r in rows], [r["reference"] for r in rows])
  first: dict[str, str] = {}
  for r in rows:
    first.setdefault(r["task"], r["prediction"])
  missing = [t for t in first if not references.get(t)]
  if missing:
    raise ValueError(f"no references for trajectory {missing[0]!r} ({len(missing)} in all)")
  multi = compute_metrics(list(first.values()), [list(references[t]) for t in first])
  out = {f"paper/{k}": v for k, v in paper_protocol(single, multi).items()}
  out.update({f"single/{k}": v for k, v in single.items()})
  out.update({f"multi/{k}": v for k, v in multi.items()})
  out["num_examples"] = len(rows)
  out["num_trajectories"] = len(first)
  return out


# The paper's five columns: which protocol each one is taken from.
PAPER_PROTOCOL_SOURCE = {
  "rouge1_recall": "single",
  "rouge2_recall": "single",
  "rougeL_f1": "single",
  "bleu": "multi",
  "bleu1_precision": "multi",
}


def paper_protocol(single: Mapping[str, Any], multi: Mapping[str, Any]) -> dict[str, float]:
  """The paper's columns: ROUGE from the single-reference scores, BLEU from the multi-reference."""
  sources = {"single": single, "multi": multi}
  return {k: float(sources[src][k]) for k, src in PAPER_PROTOCOL_SOURCE.items()}


def protocol_columns(result: Mapping[str, Any], protocol: str) -> dict[str, Any]:
  """The ``protocol/*`` fields of a result without the prefix."""
  prefix = protocol + "/"
  return {k[len(prefix) :]: v for k, v in result.items() if k.startswith(prefix)}


def protocol_table(result: Mapping[str, Any], name: str = "") -> str:
  """A :func:`score_protocols` result as a table: the "paper" protocol first."""
  return paper_table(
    protocol_columns(result, "single"),
    protocol_columns(result, "multi"),
    name=name,
  )


def paper_columns(metrics: dict[str, Any]) -> dict[str, float]:
  """The paper's five columns (R-1 R, R-2 R, R-L F1, BLEU, BLEU-1 = unigram precision)."""
  return {name: float(metrics[key]) for name, key in PAPER_COLUMNS}


PAPER_ROW = "paper protocol (ROUGE per annotation, BLEU vs all of a trajectory's)"
SINGLE_ROW = "single reference (every column per annotation)"
BEST_OF_ROW = "best-of-references ROUGE, multi-ref BLEU (not the paper's protocol)"


def paper_table(
  metrics_single: dict[str, Any] | None = None,
  metrics_multi: dict[str, Any] | None = None,
  *,
  name: str = "",
  digits: int = 3,
) -> str:
  """Markdown table of the paper's columns, one row per protocol.

  With both dicts the first row is the "paper" protocol (the one to compare
  with the paper), then single reference, then the multi-reference scores with
  best-of-references ROUGE (more generous than the paper's; for reference
  only). With one dict, that dict's row alone.
  """
  rows = []
  if metrics_single is not None and metrics_multi is not None:
    rows.append((PAPER_ROW, paper_protocol(metrics_single, metrics_multi)))
  if metrics_single is not None:
    rows.append((SINGLE_ROW, metrics_single))
  if metrics_multi is not None:
    rows.append((BEST_OF_ROW, metrics_multi))
  if not rows:
    raise ValueError("give at least one metrics dict")
  header = ["model", "protocol"] + [col for col, _ in PAPER_COLUMNS]
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  for label, metrics in rows:
    cells = [name, label] + [f"{v:.{digits}f}" for v in paper_columns(metrics).values()]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


# ---------------------------------------------------------------------------- MBR

_ROUGE_TOKENIZER = tokenizers.DefaultTokenizer(use_stemmer=True)


def _lcs_length(a: Sequence[str], b: Sequence[str]) -> int:
  previous = [0] * (len(b) + 1)
  for x in a:
    current = [0]
    for j, y in enumerate(b):
      current.append(previous[j] + 1 if x == y else max(previous[j + 1], current[j]))
    previous = current
  return previous[-1]


def _f1(overlap: int, candidate_len: int, reference_len: int) -> float:
  if overlap == 0:
    return 0.0
  precision, recall = overlap / candidate_len, overlap / reference_len
  return 2 * precision * recall / (precision + recall)


def _ngram_f1(a: Sequence[str], b: Sequence[str], n: int) -> float:
  grams_a = collections.Counter(tuple(a[i : i + n]) for i in range(len(a) - n + 1))
  grams_b = collections.Counter(tuple(b[i : i + n]) for i in range(len(b) - n + 1))
  overlap = sum((grams_a & grams_b).values())
  return _f1(overlap, sum(grams_a.values()), sum(grams_b.values()))


def rouge_f1_tokens(candidate: Sequence[str], reference: Sequence[str], kind: str) -> float:
  """ROUGE F1 (``rougeL``, ``rouge1``, ``rouge2``) of rouge-score-tokenized texts.

  The same values as ``RougeScorer([kind], use_stemmer=True)`` on the texts,
  computed once per token list so that MBR's N x N comparisons skip re-tokenizing.
  """
  if kind == "rougeL":
    if not candidate or not reference:
      return 0.0
    return _f1(_lcs_length(candidate, reference), len(candidate), len(reference))
  if kind in ("rouge1", "rouge2"):
    return _ngram_f1(candidate, reference, int(kind[-1]))
  raise ValueError(f"unknown ROUGE kind {kind!r}; expected rougeL, rouge1 or rouge2")


def mbr_choose(
  candidates: Sequence[str],
  num_samples: int,
  utility: str = "rougeL",
  weights: Sequence[float] | None = None,
  bonus: Sequence[float] | None = None,
  cache: dict | None = None,
) -> int:
  """Index of the candidate with the highest expected ``utility`` against the samples.

  ``candidates``: any leading candidates (e.g. the greedy or beam output), then
  the ``num_samples`` samples, which also serve as the pseudo-references of the
  model's distribution. A sample is not compared with itself (leave one out),
  so it gains nothing from being one; ties go to the earliest candidate.
  ``weights`` (one per sample, >= 0; default equal): a weighted expectation, the
  left-out sample's weight taken out of the normaliser. ``bonus`` (one per
  candidate; default none): added to each candidate's expected utility, e.g. the
  model's length-normalised log-probability of it (``decode.mbr_likelihood``). ``cache``: a
  dict kept across calls on the same texts (their tokens and utilities, computed once; the
  choice is the same with it or without).
  """
  if not 1 <= num_samples <= len(candidates):
    raise ValueError(f"{num_samples} samples among {len(candidates)} candidates")
  if bonus is not None and len(bonus) != len(candidates):
    raise ValueError(f"mbr bonus: expected {len(candidates)} values, got {len(bonus)}")
  if weights is None:
    weights = [1.0] * num_samples
  if len(weights) != num_samples or min(weights) < 0:
    raise ValueError(f"mbr weights: expected {num_samples} weights >= 0, got {list(weights)}")
  cache = {} if cache is None else cache
  tokens = []
  for c in candidates:
    if c not in cache:
      cache[c] = tuple(_ROUGE_TOKENIZER.tokenize(c))
    tokens.append(cache[c])
  first_sample = len(candidates) - num_samples
  best, best_score = 0, float("-inf")
  for i, cand in enumerate(tokens):
    total, mass = 0.0, 0.0
    for j in range(first_sample, len(candidates)):
      w = weights[j - first_sample]
      if j == i or not w:
        continue
      key = (utility, cand, tokens[j]) if cand <= tokens[j] else (utility, tokens[j], cand)
      if key not in cache:  # F1 is symmetric
        cache[key] = rouge_f1_tokens(cand, tokens[j], utility)
      total, mass = total + w * cache[key], mass + w
    score = total / mass if mass else 0.0
    if bonus is not None:
      score += float(bonus[i])
    if score > best_score:
      best, best_score = i, score
  return best
