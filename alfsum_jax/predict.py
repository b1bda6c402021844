"""Summarize new inputs: a ``traj_data.json`` or a typed action log -> text."""

from __future__ import annotations

import functools
import os

import jax
import numpy as np

from alfsum_jax import decoding
from alfsum_jax.contract import EOS_ID, model_inputs
from alfsum_jax.data import alfred, pipeline
from alfsum_jax.experiment import Experiment


def source_text(path_or_text: str, view: str) -> str:
  """The model input: the ``view`` of a trajectory file, or the text itself (a typed log)."""
  if os.path.isfile(path_or_text):
    with open(path_or_text, "rb") as f:
      raw = f.read()
    if path_or_text.endswith(".json"):
      return getattr(alfred.example_from_json_bytes(raw, path=path_or_text), view)
    return raw.decode("utf-8").strip()
  return path_or_text.strip()


def _element(index: int, ids: list[int]) -> dict:
  return {
    "index": index,
    "source": np.asarray(ids, np.int32),
    "source_truncated": False,
    "target": np.asarray([EOS_ID], np.int32),
    "target_truncated": False,
  }


def predict_tokens(
  exp: Experiment, variables, texts: list[str], settings: decoding.DecodeSettings | None = None
) -> list[np.ndarray]:
  """The generated token ids of each input text (EOS included), batch by batch.

  ``variables``: ``{'params': ..., **model_state}`` (``experiment.load_for_inference``);
  ``settings``: the experiment's decode settings unless given.
  """
  spec = exp.spec
  fn = jax.jit(
    functools.partial(decoding.decode_batch, exp.module, settings=settings or exp.decode)
  )
  rows = spec.batch_size
  outputs = []
  for start in range(0, len(texts), rows):
    chunk = texts[start : start + rows]
    elements = [
      _element(i, pipeline.with_eos(exp.source_tok.encode(t), spec.source_buckets[-1])[0])
      for i, t in enumerate(chunk)
    ]
    elements += [_element(-1, [])] * (rows - len(chunk))
    batch = model_inputs(pipeline.PadBatch(spec)(elements))
    tokens = np.asarray(fn(variables, batch))
    for row in tokens[: len(chunk)]:
      ends = np.flatnonzero(row == EOS_ID)
      outputs.append(row[: ends[0] + 1] if len(ends) else row)
  return outputs


def predict_texts(
  exp: Experiment, variables, texts: list[str], settings: decoding.DecodeSettings | None = None
) -> list[str]:
  """Decodes one output text per input text (see :func:`predict_tokens`)."""
  return [exp.target_tok.decode(t) for t in predict_tokens(exp, variables, texts, settings)]
