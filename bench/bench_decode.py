r"""Decoding: alfsum_jax greedy / beam-4 vs transformers ``generate()``, T5-small shape.

    python bench/bench_decode.py --out_json bench/results/decode.json

Batch 32, source 64, exactly ``--new_tokens`` new tokens (EOS suppressed in
both so that every row runs the full length: a fair, fixed amount of work).
The same random weights in both: ours are exported to a transformers
directory with ``t5_hf.save_pretrained`` and loaded by transformers.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import tempfile

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common

from alfsum_jax import decoding
from alfsum_jax.models import t5, t5_hf

SHAPE = dict(vocab_size=32128, d_model=512, d_kv=64, d_ff=2048, num_layers=6, num_heads=8)


class NoEOS(t5.T5):
  """T5 whose EOS logit is -inf, so every row decodes the full length (as generate's min_new_tokens)."""

  def decode_step(self, encoded, cache, tokens_B, step):
    logits, cache = super().decode_step(encoded, cache, tokens_B, step)
    return logits.at[:, 1].set(-1e9), cache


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


def main():
  parser = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument("--batch", type=int, default=32)
  parser.add_argument("--src", type=int, default=64)
  parser.add_argument("--new_tokens", type=int, default=32)
  parser.add_argument("--rounds", type=int, default=3)
  parser.add_argument("--threads", type=int, default=os.cpu_count())
  parser.add_argument("--out_json", default="")
  args = parser.parse_args()

  import torch
  import transformers

  torch.set_num_threads(args.threads)

  cfg = t5.T5Config(**SHAPE, dropout_rate=0.0)
  module = NoEOS(cfg)
  batch = make_batch(args.batch, args.src, SHAPE["vocab_size"])
  source = batch["encoder_input_tokens"]
  params = init_params(module, batch)
  with tempfile.TemporaryDirectory() as tmp:
    t5_hf.save_pretrained(cfg, params, tmp)
    hf = transformers.T5ForConditionalGeneration.from_pretrained(tmp).eval()
  input_ids = torch.from_numpy(source).long()

  rows = []
  for beams in (1, 4):
    fn = jax.jit(
      functools.partial(
        decoding.decode_batch, module, max_len=args.new_tokens, beam_size=beams, length_penalty=0.0
      )
    )
    variables = {"params": params}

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
    for impl, t in times.items():
      rows.append(
        {
          "decode": name,
          "impl": "alfsum_jax" if impl == "ours" else "transformers generate()",
          "seconds": t["median_s"],
          "sequences_per_s": args.batch / t["median_s"],
        }
      )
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
  print(common.table(rows, ["decode", "impl", "seconds", "sequences_per_s", "same_tokens"]))
  payload = {"machine": common.machine(), "args": vars(args), "rows": rows}
  print(payload["machine"])
  common.write_json(args.out_json, payload)


if __name__ == "__main__":
  main()
