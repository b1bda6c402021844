r"""Scores of answers to questions about past actions: exact match and token F1 per type.

Answers are compared after SQuAD's normalisation (:func:`normalize_answer`:
lower case, punctuation and the articles a / an / the removed, whitespace
collapsed). ``exact_match`` is 1 when the normalised strings are equal;
``token_f1`` is the F1 of the normalised tokens as multisets (1 when both are
empty). Scores are means over questions, overall and per question type.

Two reference points (:func:`baselines`):

- **majority**: per type, the most common answer in train (ties: the
  alphabetically first), given to every question of that type;
- **oracle**: :func:`alfsum_jax.data.qa.answer_from_plan`, the rule-based
  reader of the plan that a model with PDDL input should approach.

    python -m alfsum_jax.qa_metrics --data_dir data/alfred [--qa_dir DIR] [--split valid_seen]

prints both per type on a split (dedup subset for validation splits, as eval uses).
"""

from __future__ import annotations

import collections
from collections.abc import Iterable, Sequence
import re
import string
import sys

from alfsum_jax.data import qa, qa_shards

_ARTICLES = re.compile(r"\b(a|an|the)\b")
_PUNCT = set(string.punctuation)


def normalize_answer(text: str) -> str:
  text = "".join(c for c in text.lower() if c not in _PUNCT)
  return " ".join(_ARTICLES.sub(" ", text).split())


def exact_match(prediction: str, reference: str) -> float:
  return float(normalize_answer(prediction) == normalize_answer(reference))


def token_f1(prediction: str, reference: str) -> float:
  pred, ref = normalize_answer(prediction).split(), normalize_answer(reference).split()
  if not pred or not ref:
    return float(pred == ref)
  common = sum((collections.Counter(pred) & collections.Counter(ref)).values())
  if not common:
    return 0.0
  precision, recall = common / len(pred), common / len(ref)
  return 2 * precision * recall / (precision + recall)


def score(rows: Iterable[dict], prefix: str = "qa/") -> dict[str, float]:
  """Means of EM and F1 over rows ``{type, reference, prediction}``: overall and per type.

  Keys: ``{prefix}em``, ``{prefix}f1``, ``{prefix}count`` and the same with
  ``/<type>`` appended. Summary rows (type ``summary``) are left out.
  """
  sums: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0, 0])
  for row in rows:
    kind = row["type"]
    if kind == "summary":
      continue
    em = exact_match(row["prediction"], row["reference"])
    f1 = token_f1(row["prediction"], row["reference"])
    for key in ("", f"/{kind}"):
      s = sums[key]
      s[0] += em
      s[1] += f1
      s[2] += 1
  out = {}
  for key in sorted(sums):
    em, f1, n = sums[key]
    out[f"{prefix}em{key}"] = em / n
    out[f"{prefix}f1{key}"] = f1 / n
    out[f"{prefix}count{key}"] = n
  return out


def majority_answers(rows: Iterable[dict]) -> dict[str, str]:
  """Per type, the most common answer (ties: alphabetically first) of rows ``{type, answer}``."""
  counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
  for row in rows:
    counts[row["type"]][row["answer"]] += 1
  return {t: min(c.items(), key=lambda kv: (-kv[1], kv[0]))[0] for t, c in counts.items()}


def baselines(
  train: Sequence[dict], rows: Sequence[dict], episodes: dict[str, qa.Episode]
) -> dict[str, dict]:
  """``{'majority': score, 'oracle': score}`` on QA records ``rows`` (majority from ``train``)."""
  majority = majority_answers(train)
  maj_rows, oracle_rows = [], []
  for r in rows:
    ref = {"type": r["type"], "reference": r["answer"]}
    maj_rows.append({**ref, "prediction": majority.get(r["type"], "")})
    ep = episodes[r["example_id"]]
    oracle_rows.append({**ref, "prediction": qa.answer_from_plan(ep, r["question"], r["type"])})
  return {"majority": score(maj_rows, ""), "oracle": score(oracle_rows, "")}


def type_table(result: dict, prefix: str = "qa/") -> str:
  """A model's exact match and F1 per question type (a :func:`score` result), in %."""
  lines = ["| type | n | EM | F1 |", "|---|---|---|---|"]
  for t in ("", *(f"/{t}" for t in qa.TYPES)):
    if f"{prefix}count{t}" in result:
      lines.append(
        f"| {t[1:] or 'all'} | {result[f'{prefix}count{t}']} | "
        f"{100 * result[f'{prefix}em{t}']:.1f} | {100 * result[f'{prefix}f1{t}']:.1f} |"
      )
  return "\n".join(lines)


def baseline_table(result: dict[str, dict]) -> str:
  kinds = [""] + [f"/{t}" for t in qa.TYPES if f"count/{t}" in result["oracle"]]
  lines = [
    "| type | n | majority EM | majority F1 | oracle EM | oracle F1 |",
    "|---|---|---|---|---|---|",
  ]
  for k in kinds:
    m, o = result["majority"], result["oracle"]
    lines.append(
      f"| {k[1:] or 'all'} | {o['count' + k]} | {100 * m['em' + k]:.1f} | {100 * m['f1' + k]:.1f} "
      f"| {100 * o['em' + k]:.1f} | {100 * o['f1' + k]:.1f} |"
    )
  return "\n".join(lines)


def split_baselines(data_dir: str, qa_dir: str, split: str, dedup: bool = True) -> dict:
  """:func:`baselines` on a written split (the episodes from the summary shards)."""
  train = qa_shards.open_qa_split(qa_dir, "train")
  rows = qa_shards.open_qa_split(qa_dir, split)
  if dedup and split != "train":
    rows = [r for r in rows if not r["pddl_in_train"]]
  records = qa_shards.read_records(data_dir, split)
  episodes = {}
  for i, rec in enumerate(records):
    try:
      episodes[rec["example_id"]] = qa.episode_from_example(rec, i)
    except ValueError:
      continue  # rejected by the generator: it has no question
  return baselines(train, rows, episodes)


def main(argv: Sequence[str]) -> int:
  import argparse

  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--data_dir", required=True)
  p.add_argument("--qa_dir", default="")
  p.add_argument("--split", default="valid_seen")
  p.add_argument("--no_dedup", action="store_true")
  a = p.parse_args(argv)
  result = split_baselines(a.data_dir, a.qa_dir or a.data_dir, a.split, not a.no_dedup)
  print(baseline_table(result))
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
