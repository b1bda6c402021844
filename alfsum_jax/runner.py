"""What each ``main`` mode does, as functions a notebook can call the same way."""

from __future__ import annotations

import json
import os

import jax
import ml_collections

from alfsum_jax import aot, evaluation, experiment, export, metrics, pipeline_eval, predict, train

MODES = ("train", "eval", "predict", "pipeline", "compile", "export")


def run(mode: str, config: ml_collections.ConfigDict, workdir: str) -> dict:
  if mode == "train":
    result = train.train_and_evaluate(config, workdir)
    if jax.process_index() == 0:
      print_tables(result)
    return result
  if mode == "eval":
    return run_eval(config, workdir)
  if mode == "predict":
    return run_predict(config, workdir)
  if mode == "pipeline":
    return pipeline_eval.run(config, workdir)
  if mode == "compile":
    return aot.run(config, workdir)
  if mode == "export":
    return export.run(config, workdir)
  raise ValueError(f"unknown mode {mode!r}")


def run_eval(
  config: ml_collections.ConfigDict,
  workdir: str,
  split: str | None = None,
  dedup: bool | None = None,
) -> dict:
  """Evaluates a run's latest checkpoint; writes ``workdir/eval/metrics_*`` and ``predictions_*``."""
  split = split or config.eval_split
  dedup = config.eval_dedup if dedup is None else dedup
  exp, variables, step = experiment.load_for_inference(config, workdir)
  result, rows = evaluation.Evaluator(exp).evaluate(variables, split, dedup=dedup)
  result["checkpoint_step"] = step
  name = f"{split}{'_dedup' if dedup else ''}"
  if jax.process_index() == 0:
    paths = evaluation.write_eval_outputs(os.path.join(workdir, "eval"), name, result, rows)
    print(metrics.protocol_table(result, name=name))
    print(f"wrote {paths[0]} and {paths[1]}")
  return result


def run_predict(config: ml_collections.ConfigDict, workdir: str) -> dict:
  """Summarizes ``config.predict_input`` with the run's decode settings; prints and returns it."""
  if not config.predict_input:
    raise ValueError(
      "set --config.predict_input to a traj_data.json, a text file or the text itself"
    )
  exp, variables, _ = experiment.load_for_inference(config, workdir)
  text = predict.source_text(config.predict_input, exp.spec.source_view)
  [tokens] = predict.predict_tokens(exp, variables, [text])
  output = exp.target_tok.decode(tokens)
  print(f"input ({exp.spec.source_view}): {text}\n{exp.spec.target_view}: {output}")
  return {"input": text, exp.spec.target_view: output, "num_tokens": len(tokens)}


def print_tables(result: dict) -> None:
  for name, res in result.items():
    print(metrics.protocol_table(res, name=name))
    print(json.dumps({k: res[k] for k in ("loss", "accuracy", "num_examples") if k in res}))
