"""Summarize new inputs: a ``traj_data.json`` or a typed action log -> text."""

from __future__ import annotations

import functools
import os

import jax
import numpy as np

from alfsum_jax import decoding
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


def predict_texts(exp, params, texts: list[str], *, max_len: int = 64, beam_size: int = 1,
                  length_penalty: float = 0.6) -> list[str]:
  """Decodes one output per input text (batched to the pipeline's buckets)."""
  spec = exp.spec
  rows = []
  for text in texts:
    ids, _ = pipeline._with_eos(exp.source_tok.encode(text), spec.source_buckets[-1])  # pylint: disable=protected-access
    rows.append({"index": len(rows), "source": np.asarray(ids, np.int32),
                 "target": np.asarray([tokenizers.EOS_ID], np.int32), "target_truncated": False,
                 "source_truncated": False})
  batch = pipeline.PadBatch(spec)(rows)
  fn = functools.partial(decoding.decode_batch, exp.module, max_len=max_len, beam_size=beam_size,
                         length_penalty=length_penalty)
  model_batch = {k: batch[k] for k in ("encoder_input_tokens", "decoder_input_tokens",
                                       "decoder_target_tokens", "decoder_loss_weights", "example_valid")}
  tokens = np.asarray(jax.jit(fn)({"params": params}, model_batch))
  return [exp.target_tok.decode(row) for row in tokens]
