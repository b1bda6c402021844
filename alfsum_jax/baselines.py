r"""A non-learned floor: the nearest train plan's first annotation.

    python -m alfsum_jax.baselines --data_dir data/alfred --source pddl --target summary

For every evaluation example, the train trajectory whose ``source`` text (PDDL
or actions) is most similar (Jaccard overlap of the word multisets; ties to
the first in record order) lends its first annotation's ``target`` text as
the prediction. Scored like the models (both protocols), so a model's figures
can be read against what retrieval alone achieves.
"""

from __future__ import annotations

from absl import app, flags

from alfsum_jax import evaluation, metrics, retrieval
from alfsum_jax.data import pipeline


def nearest_neighbour_rows(
  data_dir: str, source: str, target: str, split: str = "valid_seen", dedup: bool = True
) -> tuple[list[dict], list[dict]]:
  index = retrieval.TrainIndex.open(data_dir, source, target)
  _, records = pipeline.eval_records(data_dir, split, dedup)
  rows = []
  for rec in records:
    query = evaluation.text(rec[source])
    rows.append(
      {
        "example_id": evaluation.text(rec["example_id"]),
        "task": evaluation.text(rec["task"]),
        "repeat_idx": int(rec["repeat_idx"]),
        "input": query,
        "reference": evaluation.text(rec[target]),
        "prediction": index.nearest(query, 1)[0].targets[0],
      }
    )
  return rows, records


def _define_flags() -> None:
  """Flags exist only when run as a script, so importing this module never clashes."""
  flags.DEFINE_string("data_dir", "data/alfred", "Preprocessed data.")
  flags.DEFINE_string("source", "pddl", "Source view.")
  flags.DEFINE_string("target", "summary", "Target view.")
  flags.DEFINE_string("split", "valid_seen", "Split to score.")


def main(argv):
  del argv
  f = flags.FLAGS
  rows, records = nearest_neighbour_rows(f.data_dir, f.source, f.target, f.split)
  result = metrics.score_protocols(rows, evaluation.references_by_trajectory(records, f.target))
  print(metrics.protocol_table(result, name=f"nearest train {f.source} -> {f.target}"))
  print(f"{result['num_examples']} examples, {result['num_trajectories']} trajectories")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
