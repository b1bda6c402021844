"""Summarize new inputs: a ``traj_data.json`` or a typed action log -> text."""

from __future__ import annotations

import functools
import os

import jax
import numpy as np

from alfsum_jax import decoding, steps
from alfsum_jax.data import alfred, pipeline, tokenizers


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
  eos = np.asarray([tokenizers.EOS_ID], np.int32)
  return {
    "index": index,
    "source": np.asarray(ids, np.int32),
    "source_truncated": False,
    "target": eos,
    "target_truncated": False,
  }


def predict_texts(
  exp,
  variables,
  texts: list[str],
  *,
  max_len: int = 64,
  beam_size: int = 1,
  length_penalty: float = 0.6,
  no_repeat_ngram: int = 0,
) -> list[str]:
  """Decodes one output per input text, in batches of the config's batch size.

  ``variables``: ``{'params': ..., **model_state}`` as :func:`train.load_for_inference` returns.
  """
  spec = exp.spec
  fn = jax.jit(
    functools.partial(
      decoding.decode_batch,
      exp.module,
      max_len=max_len,
      beam_size=beam_size,
      length_penalty=length_penalty,
      no_repeat_ngram=no_repeat_ngram,
    )
  )
  rows = spec.batch_size
  outputs = []
  for start in range(0, len(texts), rows):
    chunk = texts[start : start + rows]
    elements = [
      _element(i, pipeline._with_eos(exp.source_tok.encode(t), spec.source_buckets[-1])[0])
      for i, t in enumerate(chunk)
    ]
    elements += [_element(-1, [])] * (rows - len(chunk))
    batch = steps.model_inputs(pipeline.PadBatch(spec)(elements))
    tokens = np.asarray(fn(variables, batch))
    outputs += [exp.target_tok.decode(row) for row in tokens[: len(chunk)]]
  return outputs
