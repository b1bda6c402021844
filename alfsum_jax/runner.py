"""What each ``main`` mode does, as functions a notebook can call the same way."""

from __future__ import annotations

import json
import os

import jax
import ml_collections

from alfsum_jax import (
  aot,
  ask,
  error_analysis,
  evaluation,
  experiment,
  export,
  metrics,
  pipeline_eval,
  predict,
  qa_metrics,
  report,
  train,
)  # fmt: skip
from alfsum_jax.data import mixture, pipeline
from alfsum_jax.models import interface

MODES = ("train", "eval", "predict", "pipeline", "compile", "export")


def run(mode: str, config: ml_collections.ConfigDict, workdir: str) -> dict:
  if experiment.ensemble_dirs(config) and mode not in ("eval", "predict"):
    raise ValueError(
      f"config.ensemble ({config.ensemble}): an ensemble is decoded by --mode=eval and "
      f"--mode=predict only, not --mode={mode} (export or compile each member's run on its own)"
    )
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
  variables = experiment.load_ensemble(config, exp, variables, workdir)
  task = config.get("eval_task", "") or None  # a joint run: summarize or qa (configs/qa.py)
  row = config.get("eval_row", "") or None  # a multi-task run: the row (configs/multitask.py)
  keep_pools = bool(config.get("eval_save_pools", False))
  if keep_pools and not exp.decode.mbr_samples:
    raise ValueError(
      "config.eval_save_pools: MBR pools are what MBR decoding chooses from: set "
      "decode.mbr_samples > 0 (got 0)"
    )
  result, rows = evaluation.Evaluator(exp).evaluate(
    variables, split, dedup=dedup, task=task, row=row, keep_pools=keep_pools
  )
  pool_rows = []
  if keep_pools:
    rows, pool_rows = evaluation.split_pools(rows)
  result["checkpoint_step"] = step
  averaged = config.get("average_checkpoints", 0)
  result["average_checkpoints"] = max(averaged, 1)
  result["ensemble"] = [workdir, *experiment.ensemble_dirs(config)]
  name = f"{split}{'_dedup' if dedup else ''}{f'_{task}' if task else ''}"
  name += f"_{row.replace(':', '_to_')}" if row else ""
  name += context_tag(exp.spec, workdir)
  result["context_retrieval"] = exp.spec.retrieval if exp.spec.mixture_context else ""
  tag = exp.decode.tag + (f"_avg{averaged}" if averaged > 1 else "") + _ensemble_tag(variables)
  if jax.process_index() == 0:  # file names carry the decode settings: a beam eval keeps greedy's
    paths = evaluation.write_eval_outputs(
      os.path.join(workdir, "eval"), f"{name}_{tag}", result, rows
    )
    if pool_rows:
      pools = os.path.join(workdir, "eval", f"pools_{name}_{tag}.json")
      evaluation.write_mbr_pools(pools, exp.decode, split, dedup, pool_rows)
      print(f"wrote {pools} (python -m alfsum_jax.mbr_tune {pools} chooses again from it)")
    report = write_report(exp, result, rows, split, os.path.join(workdir, "eval"), name)
    print(metrics.protocol_table(result, name=name))
    if "qa/em" in result:
      print(qa_metrics.type_table(result))
    print(f"wrote {paths[0]}, {paths[1]} and {report}")
  return result


def context_tag(spec, workdir: str) -> str:
  """``_ctxby<retrieval>`` when an eval finds a context run's neighbours otherwise than the run
  was trained to (``--config.data.retrieval``), so its files never overwrite the run's own."""
  if not spec.mixture_context:
    return ""
  try:
    trained = experiment.load_run_config(workdir).get("data", {}).get("retrieval", "words")
  except (FileNotFoundError, experiment.ConfigError):
    return ""
  return f"_ctxby{spec.retrieval}" if spec.retrieval != trained else ""


def _ensemble_tag(variables) -> str:
  """``_ensN`` for an ensemble of N runs (file names tell it from its first member's own)."""
  count = len(interface.members(variables))
  return f"_ens{count}" if count > 1 else ""


def table1_row(exp: experiment.Experiment) -> tuple[str, str]:
  """The paper's Table 1 row an experiment is: (input, target), input ``images[+view]``."""
  spec = exp.spec
  source, target = pipeline.run_views(spec.task, spec.source_view, spec.target_view)
  source = source or ""
  if exp.family.reads_frames:
    source = "images" + (f"+{source}" if source and exp.source_tok is not None else "")
  return source, target


def write_report(exp, result: dict, rows: list[dict], split: str, out_dir: str, name: str) -> str:
  """``report_<name>_<decode>.html`` (:mod:`alfsum_jax.report`); summaries get error flags."""
  if exp.spec.target_view == "summary":
    ids = (r["example_id"] for r in rows)
    rows = report.flag_rows(
      rows, error_analysis.records_by_id(exp.config.data.data_dir, split, ids)
    )
  row_key = table1_row(exp)
  title = f"{exp.config.model.name}: {' -> '.join(row_key)} on {name}"
  page = report.render(result, rows, title=title, row_key=row_key, split=split)
  path = os.path.join(out_dir, f"report_{name}_{exp.decode.tag}.html")
  with open(path, "w", encoding="utf-8") as f:
    f.write(page)
  return path


def run_predict(config: ml_collections.ConfigDict, workdir: str) -> dict:
  """Summarises every input ``config.predict_input`` names, with the run's decode settings.

  One input (a file or typed text): printed and returned. Several (a folder, a
  glob, a ``.jsonl``): decoded in batches, written to ``config.predict_output``
  (default ``workdir/predict/predictions_<decode settings>.jsonl``, one row per
  input, rejected ones with their reason) and a per-kind report printed.
  """
  if not config.predict_input:
    raise ValueError(
      "set --config.predict_input to a traj_data.json, a text file, a .jsonl, a folder, "
      "a glob or the text itself"
    )
  exp, variables, _ = experiment.load_for_inference(config, workdir)
  variables = experiment.load_ensemble(config, exp, variables, workdir)
  source, target = pipeline.run_views(exp.spec.task, exp.spec.source_view, exp.spec.target_view)
  row = None
  if exp.spec.task == mixture.MIXTURE:  # one row of a multi-task run: its view and prompt
    row = config.get("eval_row", "") or exp.spec.mixture_rows[0]
    if row not in exp.spec.mixture_rows:
      raise ValueError(f"eval_row {row!r}: this run's rows are {exp.spec.mixture_rows}")
    source = mixture.row_views(row)[0]
  # a question (--config.question, or per row of a .jsonl) for QA / joint runs: alfsum_jax.ask
  inputs = ask.collect(config.predict_input, source, config.get("question", ""), exp.spec.task)
  if row:
    inputs = ask.row_prompts(
      inputs, row, exp.spec.mixture_context, config.data.data_dir, exp.spec.retrieval
    )
  progress = len(inputs) > exp.spec.batch_size and config.progress_bar
  rows, summary = predict.predict_inputs(exp, variables, inputs, progress=progress)
  if len(rows) == 1 and not config.get("predict_output", ""):
    [row] = rows
    if row.get("rejected"):
      raise ValueError(f"{row['id']}: {row['rejected']}")
    # a joint run asked no question summarises: say so rather than "answer"
    label = "summary" if target == "answer" and not config.get("question", "") else target
    print(f"input ({source}): {row['input']}\n{label}: {row[target]}")
    if row["truncated"]:
      print(f"warning: the input is longer than {summary['max_source_tokens']} tokens: cut")
    return {"input": row["input"], target: row[target], "num_tokens": row["num_tokens"],
            **summary, "rows": rows}  # fmt: skip
  tag = exp.decode.tag + _ensemble_tag(variables)
  path = config.get("predict_output", "") or os.path.join(
    workdir, "predict", f"predictions_{tag}.jsonl"
  )
  if jax.process_index() == 0:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
      for row in rows:
        f.write(json.dumps(row, ensure_ascii=False) + "\n")
    print(predict.report_table(summary))
    print(
      f"{sum(c['summarised'] for c in summary['kinds'].values())} inputs summarised in "
      f"{summary['seconds']:.1f} s ({summary['inputs_per_sec']:.1f}/s); wrote {path}"
    )
    for row in rows:
      if row.get("rejected"):
        print(f"rejected {row['id']}: {row['rejected']}")
  return {**summary, "path": path, "rows": rows}


def print_tables(result: dict) -> None:
  for name, res in result.items():
    print(metrics.protocol_table(res, name=name))
    print(json.dumps({k: res[k] for k in ("loss", "accuracy", "num_examples") if k in res}))
