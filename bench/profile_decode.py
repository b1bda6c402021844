r"""Where a decode batch's time goes: per-HLO-op times of greedy / beam search.

    python bench/profile_decode.py --beams 1 --top 30 --out_json bench/results/profile_decode_greedy.json

The same model, batch, kernels and fixed length as bench_decode.py (T5-small
shape with the CPU kernels, batch 32, source 64, 32 new tokens, EOS
suppressed). Warms the jitted ``decoding.decode_batch`` up, traces ``--runs``
batches with jax.profiler and sums the XLA:CPU thunk events by HLO op,
classified as in profile_t5_step.py. The ops inside the while loop run once
per step, so their sums are over all steps of the batch.
"""

from __future__ import annotations

import os
import sys

from absl import app, flags
import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_decode
import common
import profile_t5_step as prof


def main(argv):
  del argv
  args = common.main_flags()
  module = bench_decode.NoEOS(bench_decode.model_config())
  batch = bench_decode.make_batch(args.batch, args.src, bench_decode.VOCAB)
  params = bench_decode.init_params(module, batch)
  fn = bench_decode.decode_fn(module, args.new_tokens, args.beams)
  variables = {"params": params}
  hlo = fn.lower(variables, batch).compile().as_text()
  if args.dump_hlo:
    with open(args.dump_hlo, "w") as f:
      f.write(hlo)
  ops, comps = prof.parse_hlo(hlo)
  for _ in range(2):
    jax.block_until_ready(fn(variables, batch))

  wall, per_op, calls = prof.op_times(
    lambda: jax.block_until_ready(fn(variables, batch)), ops, args.runs
  )
  prof.report(args, wall, per_op, calls, ops, comps, "batch")


def _define_flags() -> None:
  flags.DEFINE_integer("beams", 1, "Beam size (1: greedy).")
  flags.DEFINE_integer("batch", 32, "Sequences per batch.")
  flags.DEFINE_integer("src", 64, "Source length.")
  flags.DEFINE_integer("new_tokens", 32, "Tokens generated per sequence (EOS suppressed).")
  flags.DEFINE_integer("runs", 1, "Traced batches.")
  flags.DEFINE_integer("top", 30, "Rows of the per-op-group table.")
  flags.DEFINE_string("dump_hlo", "", "Also write the compiled HLO here.")
  flags.DEFINE_string("out_json", "", "Also write the results here.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
