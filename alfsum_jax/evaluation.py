"""Periodic and final evaluation: teacher-forced loss, decoding, the paper's metrics.

Each entry of ``config.evals`` (e.g. ``valid_seen``) names a split, whether to
use the paper's dedup subset, a cap on examples and decoding settings. One
evaluation decodes every example once (padding rows are masked, never
scored) and reports both protocols:

``single/*``  one prediction per annotation, that annotation as the reference
``multi/*``   one prediction per trajectory, all its annotations as references
              (the protocol whose BLEU matches the paper's scale)
"""

from __future__ import annotations

import functools
import json
import os

import jax
from jax.experimental import multihost_utils
import ml_collections
import numpy as np

from alfsum_jax import decoding, metrics, sharding, steps
from alfsum_jax.data import pipeline


def _text(value) -> str:
  return value.decode("utf-8") if isinstance(value, bytes) else str(value)


class Evaluator:
  """Runs the ``config.evals`` entries for one experiment (jitted once per shape)."""

  def __init__(self, exp, config: ml_collections.ConfigDict, batch_sharding, repl):
    self.exp, self.config = exp, config
    self.batch_sharding, self.repl = batch_sharding, repl
    self._eval_step = jax.jit(steps.make_eval_step(exp.module), out_shardings=repl)
    self._decoders = {}

  def _decoder(self, max_len: int, beam_size: int, length_penalty: float, no_repeat_ngram: int = 0):
    key = (max_len, beam_size, length_penalty, no_repeat_ngram)
    if key not in self._decoders:
      fn = functools.partial(
        decoding.decode_batch,
        self.exp.module,
        max_len=max_len,
        beam_size=beam_size,
        length_penalty=length_penalty,
        no_repeat_ngram=no_repeat_ngram,
      )
      self._decoders[key] = jax.jit(fn)
    return self._decoders[key]

  def evaluate(
    self,
    variables,
    split: str,
    *,
    dedup: bool = True,
    max_examples: int = 0,
    beam_size: int | None = None,
    max_decode_len: int | None = None,
    length_penalty: float | None = None,
  ) -> tuple[dict, list[dict]]:
    """``(metrics, rows)``: rows hold id, input, reference and prediction per example.

    ``variables``: ``{'params': ..., **model_state}`` (``TrainState.variables``).
    """
    exp, cfg = self.exp, self.config
    dcfg = cfg.decode
    beam_size = dcfg.beam_size if beam_size is None else beam_size
    max_len = max_decode_len or dcfg.max_len or exp.spec.target_buckets[-1]
    length_penalty = dcfg.length_penalty if length_penalty is None else length_penalty
    no_repeat_ngram = int(dcfg.get("no_repeat_ngram", 0))
    from alfsum_jax import train

    ds = pipeline.eval_dataset(
      cfg.data.data_dir,
      exp.spec,
      exp.source_tok,
      exp.target_tok,
      split=split,
      dedup=dedup,
      max_examples=max_examples,
      process_index=jax.process_index(),
      process_count=jax.process_count(),
      batch_maps=train.batch_maps(exp, split),
    )
    indices, records = pipeline.eval_records(cfg.data.data_dir, split, dedup)
    position = {index: i for i, index in enumerate(indices)}
    limit = max_examples or len(indices)
    sums: dict[str, float] = {}
    predicted: dict[int, np.ndarray] = {}
    decoder = self._decoder(max_len, beam_size, length_penalty, no_repeat_ngram)
    for local in ds:
      gbatch = sharding.global_batch(steps.model_inputs(local), exp.mesh)
      stats = jax.device_get(self._eval_step(variables, gbatch))
      for k, v in stats.items():
        sums[k] = sums.get(k, 0.0) + float(v)
      tokens = decoder(variables, gbatch)
      tokens = np.asarray(multihost_utils.process_allgather(tokens, tiled=True))
      example_index = np.asarray(
        multihost_utils.process_allgather(
          sharding.global_batch({"i": local["example_index"]}, exp.mesh)["i"], tiled=True
        )
      )
      for row, index in zip(tokens, example_index):
        if index >= 0:
          predicted[int(index)] = row
    missing = [i for i in indices[:limit] if i not in predicted]
    if missing:
      raise RuntimeError(
        f"eval {split}: {len(missing)} example(s) were not decoded (first: {missing[0]})"
      )
    chosen = indices[:limit]
    rows = []
    for index in chosen:
      record = records[position[index]]
      rows.append(
        {
          "example_id": _text(record["example_id"]),
          "task": _text(record["task"]),
          "repeat_idx": int(record["repeat_idx"]),
          "input": _text(record[exp.spec.source_view]) if exp.spec.source_view else "(frames)",
          "reference": _text(record[exp.spec.target_view]),
          "prediction": exp.target_tok.decode(predicted[index]),
        }
      )
    result = score_rows(rows, records, exp.spec.target_view)
    weight = max(sums.get("weight_sum", 0.0), 1.0)
    result.update(
      loss=sums.get("loss_sum", 0.0) / weight,
      accuracy=sums.get("correct_sum", 0.0) / weight,
      split=split,
      dedup=bool(dedup),
      beam_size=beam_size,
      max_decode_len=max_len,
      length_penalty=length_penalty,
      no_repeat_ngram=no_repeat_ngram,
    )
    return result, rows

  def run_all(self, variables, step: int, writer) -> dict:
    out = {}
    for name, ecfg in self.config.evals.items():
      result, rows = self.evaluate(
        variables,
        ecfg.split,
        dedup=ecfg.dedup,
        max_examples=ecfg.max_examples,
        beam_size=ecfg.get("beam_size"),
        max_decode_len=ecfg.get("max_decode_len"),
      )
      writer.write_scalars(step, result, prefix=f"eval/{name}/")
      writer.write_samples(step, name, rows[: self.config.num_samples_logged])
      out[name] = result
      if jax.process_index() == 0 and self.config.progress_bar:
        print(f"\n[step {step}] eval {name}: " + format_brief(result))
    return out


def score_rows(rows: list[dict], records: list[dict], target_view: str) -> dict:
  """Both protocols over the decoded rows; multi-reference uses every annotation of a trajectory."""
  if not rows:
    return {"num_examples": 0}
  single = metrics.compute_metrics([r["prediction"] for r in rows], [r["reference"] for r in rows])
  refs_by_task: dict[str, list[str]] = {}
  for record in records:
    refs_by_task.setdefault(_text(record["task"]), []).append(_text(record[target_view]))
  first: dict[str, str] = {}
  for r in rows:
    first.setdefault(r["task"], r["prediction"])
  multi = metrics.compute_metrics(list(first.values()), [refs_by_task[t] for t in first])
  out = {f"single/{k}": v for k, v in single.items()}
  out.update({f"multi/{k}": v for k, v in multi.items()})
  out["num_examples"] = len(rows)
  out["num_trajectories"] = len(first)
  return out


def write_eval_outputs(out_dir: str, name: str, result: dict, rows: list[dict]) -> tuple[str, str]:
  os.makedirs(out_dir, exist_ok=True)
  metrics_path = os.path.join(out_dir, f"metrics_{name}.json")
  with open(metrics_path, "w") as f:
    json.dump(result, f, indent=1, default=str)
  preds_path = os.path.join(out_dir, f"predictions_{name}.jsonl")
  with open(preds_path, "w") as f:
    for row in rows:
      f.write(json.dumps(row) + "\n")
  return metrics_path, preds_path


def format_brief(result: dict) -> str:
  keys = (
    "loss",
    "single/rouge1_recall",
    "single/rouge2_recall",
    "single/rougeL_f1",
    "single/bleu",
    "multi/bleu",
    "multi/bleu1_precision",
  )
  return (
    " ".join(f"{k}={result[k]:.3f}" for k in keys if k in result)
    + f" n={result.get('num_examples', 0)}"
  )
