"""The paper's pipeline rows: frames -> generated PDDL/actions -> the T5 text model -> text.

``main --mode=pipeline`` with ``configs/pipeline.py``: ``pipeline.frames_workdir``
is a trained frames -> PDDL (or actions) run, ``pipeline.text_workdir`` a
trained PDDL (or actions) -> summary/instructions run, each rebuilt from the
``config.json`` it saved. Both stages are scored in both protocols (the
intermediate text against the gold PDDL/actions) and their predictions written.
"""

from __future__ import annotations

import os

import jax
import ml_collections

from alfsum_jax import evaluation, experiment, metrics, predict
from alfsum_jax.data import pipeline


def run(config: ml_collections.ConfigDict, workdir: str) -> dict:
  pcfg = config.pipeline
  frames_cfg = experiment.load_run_config(pcfg.frames_workdir)
  text_cfg = experiment.load_run_config(pcfg.text_workdir)
  split, dedup = config.eval_split, config.eval_dedup
  if text_cfg.data.source_view != frames_cfg.data.target_view:
    raise ValueError(
      f"pipeline: the frames model generates {frames_cfg.data.target_view!r} but the text "
      f"model reads {text_cfg.data.source_view!r}"
    )

  exp1, variables1, _ = experiment.load_for_inference(frames_cfg, pcfg.frames_workdir)
  stage1, rows1 = evaluation.Evaluator(exp1).evaluate(
    variables1, split, dedup=dedup, max_examples=config.evals.valid_seen.max_examples
  )
  exp2, variables2, _ = experiment.load_for_inference(text_cfg, pcfg.text_workdir)
  outputs = predict.predict_texts(exp2, variables2, [r["prediction"] for r in rows1])
  _, records = pipeline.eval_records(text_cfg.data.data_dir, split, dedup)
  by_id = {evaluation.text(r["example_id"]): r for r in records}
  target = text_cfg.data.target_view
  rows2 = [
    {
      "example_id": r["example_id"],
      "task": r["task"],
      "repeat_idx": r["repeat_idx"],
      "input": r["prediction"],
      "gold_input": r["reference"],
      "reference": evaluation.text(by_id[r["example_id"]][target]),
      "prediction": out,
    }
    for r, out in zip(rows1, outputs)
  ]
  final = metrics.score_protocols(rows2, evaluation.references_by_trajectory(records, target))
  result = {"intermediate": stage1, "final": final, "split": split, "dedup": dedup}
  if jax.process_index() == 0:
    out_dir = os.path.join(workdir, "eval")
    name = f"pipeline_{split}{'_dedup' if dedup else ''}"
    evaluation.write_eval_outputs(out_dir, name + "_intermediate", stage1, rows1)
    evaluation.write_eval_outputs(out_dir, name, final, rows2)
    middle = frames_cfg.data.target_view
    print(metrics.protocol_table(stage1, name=f"frames -> {middle}"))
    print(metrics.protocol_table(final, name=f"generated {middle} -> {target}"))
  return result
