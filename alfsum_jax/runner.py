"""What each ``main`` mode does, as functions a notebook can call."""

from __future__ import annotations

import json
import os

import jax
import ml_collections

from alfsum_jax import evaluation, metrics, predict, sharding, train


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
    from alfsum_jax import pipeline_eval

    return pipeline_eval.run(config, workdir)
  raise ValueError(f"unknown mode {mode!r}")


def run_eval(
  config: ml_collections.ConfigDict,
  workdir: str,
  split: str | None = None,
  dedup: bool | None = None,
) -> dict:
  split = split or config.eval_split
  dedup = config.eval_dedup if dedup is None else dedup
  exp, variables, step = train.load_for_inference(config, workdir)
  evaluator = evaluation.Evaluator(
    exp, config, sharding.batch_sharding(exp.mesh), sharding.replicated(exp.mesh)
  )
  result, rows = evaluator.evaluate(variables, split, dedup=dedup)
  result["checkpoint_step"] = step
  name = f"{split}{'_dedup' if dedup else ''}"
  if jax.process_index() == 0:
    metrics_path, preds_path = evaluation.write_eval_outputs(
      os.path.join(workdir, "eval"), name, result, rows
    )
    print(metrics.paper_table(_cols(result, "single"), _cols(result, "multi"), name=name))
    print(f"wrote {metrics_path} and {preds_path}")
  return result


def run_predict(config: ml_collections.ConfigDict, workdir: str) -> dict:
  if not config.predict_input:
    raise ValueError(
      "set --config.predict_input to a traj_data.json, a text file or the text itself"
    )
  exp, variables, _ = train.load_for_inference(config, workdir)
  text = predict.source_text(config.predict_input, exp.spec.source_view)
  [output] = predict.predict_texts(
    exp,
    variables,
    [text],
    max_len=config.decode.max_len or 64,
    beam_size=config.decode.beam_size,
    length_penalty=config.decode.length_penalty,
    no_repeat_ngram=config.decode.get("no_repeat_ngram", 0),
  )
  print(f"input ({exp.spec.source_view}): {text}\n{exp.spec.target_view}: {output}")
  return {"input": text, exp.spec.target_view: output}


def _cols(result: dict, protocol: str) -> dict:
  prefix = protocol + "/"
  return {k[len(prefix) :]: v for k, v in result.items() if k.startswith(prefix)}


def print_tables(result: dict) -> None:
  for name, res in result.items():
    print(metrics.paper_table(_cols(res, "single"), _cols(res, "multi"), name=name))
    print(json.dumps({k: res[k] for k in ("loss", "accuracy", "num_examples") if k in res}))
