r"""Decoding: alfsum_jax greedy / beam-4 vs transformers ``generate()``, T5-small shape.

    python bench/bench_decode.py --out_json bench/results/decode.json

Batch 32, source 64, exactly ``--new_tokens`` new tokens (EOS suppressed in
both so that every row runs the full length: a fair, fixed amount of work).
Ours is the T5 with the CPU kernels (``T5Config.with_kernels('cpu')``: the
addressed beam layout) decoded with ``DecodeSettings(kernels='cpu')``. The
same random weights in both: ours are exported to a transformers directory
with ``t5_hf.save_pretrained`` and loaded by transformers.
"""

from __future__ import annotations

import functools
import os
import sys
import tempfile

from absl import app, flags
import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common

from alfsum_jax import decoding
from alfsum_jax.contract import EOS_ID
from alfsum_jax.models import t5, t5_hf

SIZE = "small"  # alfsum_jax.models.t5.SIZES
VOCAB = 32128


class NoEOS(t5.T5):
  """T5 whose EOS logit is -inf, so every row decodes the full length (as generate's min_new_tokens)."""

  def decode_step(self, encoded, cache, tokens_N, step, num_beams=1):
    logits, cache = super().decode_step(encoded, cache, tokens_N, step, num_beams)
    return logits.at[:, EOS_ID].set(-1e9), cache


def model_config() -> t5.T5Config:
  """The decoded T5: T5-small's shape, no dropout, the CPU kernels."""
  return t5.T5Config.from_size(SIZE, vocab_size=VOCAB, dropout_rate=0.0).with_kernels("cpu")


def decode_fn(module, max_len: int, beams: int):
  """``decoding.decode_batch`` jitted with the module and settings bound: fn(variables, batch)."""
  settings = decoding.DecodeSettings(
    max_len=max_len, beam_size=beams, length_penalty=0.0, kernels="cpu"
  )
  return jax.jit(functools.partial(decoding.decode_batch, module, settings=settings))


def make_batch(batch_size: int, src_len: int, vocab_size: int) -> dict:
  """Random source tokens (ids >= 3: no PAD/EOS/UNK) and the one-token decoder input."""
  rng = np.random.default_rng(0)
  source = rng.integers(3, vocab_size, (batch_size, src_len)).astype(np.int32)
  return {
    "encoder_input_tokens": source,
    "example_valid": np.ones((batch_size,), bool),
    "decoder_input_tokens": np.zeros((batch_size, 1), np.int32),
  }


def init_params(module, batch: dict):
  return module.init(
    jax.random.PRNGKey(0),
    {**batch, "decoder_target_tokens": batch["decoder_input_tokens"]},
    deterministic=True,
  )["params"]


def time_beams(args, beams: int, module, variables, batch, hf, input_ids) -> list[dict]:
  """The table rows of one beam size: ours, theirs, their ratio (greedy: same_tokens too)."""
  import torch

  fn = decode_fn(module, args.new_tokens, beams)

  def run_ours():
    return fn(variables, batch)

  def run_theirs():
    with torch.inference_mode():
      return hf.generate(
        input_ids,
        attention_mask=torch.ones_like(input_ids),
        num_beams=beams,
        do_sample=False,
        max_new_tokens=args.new_tokens,
        min_new_tokens=args.new_tokens,
        length_penalty=0.0,
        early_stopping=False,
      )

  times = common.interleaved(
    {"ours": run_ours, "theirs": run_theirs},
    {"ours": jax.block_until_ready, "theirs": lambda _: None},
    warmup=1,
    rounds=args.rounds,
  )
  name = "greedy" if beams == 1 else f"beam-{beams}"
  rows = [
    {
      "decode": name,
      "impl": "alfsum_jax" if impl == "ours" else "transformers generate()",
      "seconds": t["median_s"],
      "sequences_per_s": args.batch / t["median_s"],
    }
    for impl, t in times.items()
  ]
  rows.append(
    {
      "decode": name,
      "impl": "ratio ours/theirs",
      "sequences_per_s": times["theirs"]["median_s"] / times["ours"]["median_s"],
    }
  )
  if beams == 1:  # the same tokens, as a sanity check of the comparison
    ours_tokens = np.asarray(run_ours())
    theirs_tokens = run_theirs().numpy()[:, 1:]
    rows[-1]["same_tokens"] = float(np.mean(ours_tokens == theirs_tokens))
  return rows


def main(argv):
  del argv
  args = common.main_flags()
  import torch
  import transformers

  torch.set_num_threads(args.threads)

  cfg = model_config()
  module = NoEOS(cfg)
  batch = make_batch(args.batch, args.src, VOCAB)
  params = init_params(module, batch)
  with tempfile.TemporaryDirectory() as tmp:
    t5_hf.save_pretrained(cfg, params, tmp)
    hf = transformers.T5ForConditionalGeneration.from_pretrained(tmp).eval()
  input_ids = torch.from_numpy(batch["encoder_input_tokens"]).long()

  rows = []
  for beams in (1, 4):
    rows += time_beams(args, beams, module, {"params": params}, batch, hf, input_ids)
  print(common.table(rows, ["decode", "impl", "seconds", "sequences_per_s", "same_tokens"]))
  payload = {"machine": common.machine(), "args": vars(args), "rows": rows}
  print(payload["machine"])
  common.write_json(args.out_json, payload)


def _define_flags() -> None:
  flags.DEFINE_integer("batch", 32, "Sequences per batch.")
  flags.DEFINE_integer("src", 64, "Source length.")
  flags.DEFINE_integer("new_tokens", 32, "Tokens generated per sequence (EOS suppressed).")
  flags.DEFINE_integer("rounds", 3, "Timed rounds (each implementation once per round).")
  flags.DEFINE_integer("threads", os.cpu_count(), "PyTorch threads.")
  flags.DEFINE_string("out_json", "", "Also write the results here.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
