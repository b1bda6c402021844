"""The paper's pipeline rows: frames -> generated PDDL/actions -> the T5 text model -> text.

``main --mode=pipeline`` with ``configs/pipeline.py``: ``pipeline.frames_workdir``
is a trained frames -> PDDL (or actions) run, ``pipeline.text_workdir`` a
trained PDDL (or actions) -> summary/instructions run (a step-wise one included),
each rebuilt from the ``config.json`` it saved. The first run may read text as well
(e.g. compact actions -> PDDL, then PDDL -> instructions step by step); a multi-task text run
is fed one of its rows (``eval_row``, else the first that reads what the first run writes), with
that row's prompt and the retrieved context it was trained with. Both stages
are scored in both protocols (the intermediate text against the gold PDDL/actions)
and their predictions written.
"""

from __future__ import annotations

import os

import jax
import ml_collections

from alfsum_jax import evaluation, experiment, metrics, predict
from alfsum_jax.data import mixture, pipeline


def _views(run_config: ml_collections.ConfigDict) -> tuple[str | None, str]:
  data = run_config.data
  return pipeline.run_views(data.get("task", "summary"), data.source_view, data.target_view)


def _text_row(config: ml_collections.ConfigDict, text_cfg, middle: str | None) -> str:
  """The row of a multi-task text run that the pipeline feeds: ``config.eval_row`` if set,
  else its first row that reads what the first stage writes (else its first row: refused
  then by the views check, naming what each side reads and writes)."""
  rows = tuple(text_cfg.data.mixture_rows)
  row = config.get("eval_row", "")
  if row:
    if row not in rows:
      raise ValueError(f"eval_row {row!r}: the text run's rows are {rows}")
    return row
  return next((r for r in rows if mixture.row_views(r)[0] == middle), rows[0])


def run(config: ml_collections.ConfigDict, workdir: str) -> dict:
  pcfg = config.pipeline
  frames_cfg = experiment.load_run_config(pcfg.frames_workdir)
  text_cfg = experiment.load_run_config(pcfg.text_workdir)
  split, dedup = config.eval_split, config.eval_dedup
  first, middle = _views(frames_cfg)
  reads, target = _views(text_cfg)  # a step-wise text run reads pddl plans
  row = None
  if text_cfg.data.get("task") == mixture.MIXTURE:  # one row of a multi-task text run
    row = _text_row(config, text_cfg, middle)
    reads, target = mixture.row_views(row)
  if reads != middle:  # checked on the saved configs, before either checkpoint is read
    raise ValueError(
      f"pipeline: the first model generates {middle!r} but the text model reads {reads!r} "
      f"({pcfg.frames_workdir} -> {pcfg.text_workdir})"
    )
  exp1, variables1, _ = experiment.load_for_inference(frames_cfg, pcfg.frames_workdir)
  exp2, variables2, _ = experiment.load_for_inference(text_cfg, pcfg.text_workdir)
  decode1 = exp1.decode_settings(**pcfg.get("frames_decode", {}))
  decode2 = exp2.decode_settings(**pcfg.get("text_decode", {}))
  stage1, rows1 = evaluation.Evaluator(exp1).evaluate(
    variables1, split, dedup=dedup, max_examples=config.evals.valid_seen.max_examples,
    decode=decode1,
  )  # fmt: skip
  generated = [r["prediction"] for r in rows1]
  if row:  # the row's prompt, and the retrieved context the text run was trained with
    context = text_cfg.data.get("mixture_context", 0)
    retrieval = text_cfg.data.get("retrieval", "words")
    generated = mixture.row_prompts(generated, row, context, text_cfg.data.data_dir, retrieval)
  outputs = predict.output_texts(exp2, variables2, generated, decode2)
  _, records = pipeline.eval_records(text_cfg.data.data_dir, split, dedup)
  by_id = {evaluation.text(r["example_id"]): r for r in records}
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
  final.update(decode_tag=decode2.tag, first_decode_tag=decode1.tag)
  if row:
    final.update(text_row=row)
  result = {"intermediate": stage1, "final": final, "split": split, "dedup": dedup}
  if jax.process_index() == 0:
    out_dir = os.path.join(workdir, "eval")
    name = f"pipeline_{split}{'_dedup' if dedup else ''}"
    if row:
      name += "_" + row.replace(":", "_to_")
    if decode1 != exp1.decode or decode2 != exp2.decode:  # not the runs' own: say which
      name += f"_{decode1.tag}_then_{decode2.tag}"
    evaluation.write_eval_outputs(out_dir, name + "_intermediate", stage1, rows1)
    evaluation.write_eval_outputs(out_dir, name, final, rows2)
    print(metrics.protocol_table(stage1, name=f"{first or 'frames'} -> {middle}"))
    print(metrics.protocol_table(final, name=f"generated {middle} -> {target}"))
  return result
