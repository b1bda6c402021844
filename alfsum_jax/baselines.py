r"""Non-learned comparators: the nearest train plan's first annotation (the floor), or the
consensus of the K nearest plans' annotations.

    python -m alfsum_jax.baselines --data_dir data/alfred --source pddl --target summary
    python -m alfsum_jax.baselines ... --consensus_of 5
    python -m alfsum_jax.baselines ... --source actions_compact --navigation

For every evaluation example, the train trajectory whose ``source`` text (PDDL
or actions) is most similar (Jaccard overlap of the word multisets,
navigation steps left out unless ``--navigation``; ties to the first in
record order; :mod:`alfsum_jax.retrieval`) lends its first
annotation's ``target`` text as the prediction. With ``consensus_of = K`` the
prediction is instead the most central of the K nearest trajectories'
distinct annotations (the highest mean ROUGE-L F1 against the others): what
MBR decoding with retrieved references (``decode.retrieved``) does without a
model's candidates. Scored like the models (both protocols), so a model's
figures can be read against what retrieval alone achieves.
"""

from __future__ import annotations

from absl import app, flags

from alfsum_jax import evaluation, metrics, retrieval
from alfsum_jax.data import pipeline, views


def consensus(index: retrieval.TrainIndex, text: str, k: int) -> str:
  """The most central of the distinct annotations of the ``k`` trajectories nearest ``text``."""
  targets = index.targets(text, k)
  return targets[metrics.mbr_choose(targets, len(targets))]


def nearest_neighbour_rows(
  data_dir: str,
  source: str,
  target: str,
  split: str = "valid_seen",
  dedup: bool = True,
  consensus_of: int = 0,
  navigation: bool = False,
  retrieval_by: str = "words",
) -> tuple[list[dict], list[dict]]:
  index = retrieval.TrainIndex.open(
    data_dir, source, target, navigation=navigation, retrieval=retrieval_by
  )
  _, records = pipeline.eval_records(data_dir, split, dedup)
  chosen: dict[str, str] = {}  # per input: a trajectory's annotations share it
  rows = []
  for rec in records:
    query = evaluation.text(rec[source])
    if query not in chosen:
      chosen[query] = (
        consensus(index, query, consensus_of)
        if consensus_of
        else index.nearest(query, 1)[0].targets[0]
      )
    rows.append(
      {
        "example_id": evaluation.text(rec["example_id"]),
        "task": evaluation.text(rec["task"]),
        "repeat_idx": int(rec["repeat_idx"]),
        "input": query,
        "reference": evaluation.text(rec[target]),
        "prediction": chosen[query],
      }
    )
  return rows, records


def _define_flags() -> None:
  """Flags exist only when run as a script, so importing this module never clashes."""
  flags.DEFINE_string("data_dir", "data/alfred", "Preprocessed data.")
  flags.DEFINE_string("source", "pddl", "Source view.")
  flags.DEFINE_string("target", "summary", "Target view.")
  flags.DEFINE_string("split", "valid_seen", "Split to score.")
  flags.DEFINE_integer("consensus_of", 0, "K > 0: the consensus of the K nearest trajectories.")
  flags.DEFINE_bool(
    "navigation", False, "Count navigation steps (MoveAhead, ...) in the retrieval key too."
  )
  flags.DEFINE_enum(
    "retrieval", "words", list(views.RETRIEVALS),
    "How the nearest trajectory is found: words (Jaccard of the word multisets) or steps_idf "
    "(whole steps too, every key weighted by its inverse document frequency).",
  )  # fmt: skip


def main(argv):
  del argv
  f = flags.FLAGS
  rows, records = nearest_neighbour_rows(
    f.data_dir, f.source, f.target, f.split, consensus_of=f.consensus_of,
    navigation=f.navigation, retrieval_by=f.retrieval,
  )  # fmt: skip
  result = metrics.score_protocols(rows, evaluation.references_by_trajectory(records, f.target))
  what = f"consensus of {f.consensus_of} nearest" if f.consensus_of else "nearest"
  what += " (navigation counted)" if f.navigation else ""
  what += f" by {f.retrieval}" if f.retrieval != "words" else ""
  print(metrics.protocol_table(result, name=f"{what} train {f.source} -> {f.target}"))
  print(f"{result['num_examples']} examples, {result['num_trajectories']} trajectories")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
