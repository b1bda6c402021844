r"""Where a decode batch's time goes: per-HLO-op times of greedy / beam search.

    python bench/profile_decode.py --beams 1 --top 30 --out_json bench/results/profile_decode_greedy.json

The same model, batch and fixed length as bench_decode.py (T5-small shape,
batch 32, source 64, 32 new tokens, EOS suppressed). Warms the jitted
``decoding.decode_batch`` up, traces ``--runs`` batches with jax.profiler and
sums the XLA:CPU thunk events by HLO op, classified as in profile_t5_step.py.
The ops inside the while loop run once per step, so their sums are over all
steps of the batch.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_decode
import profile_t5_step as prof

from alfsum_jax import decoding
from alfsum_jax.models import t5


def main():
  parser = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument("--beams", type=int, default=1)
  parser.add_argument("--batch", type=int, default=32)
  parser.add_argument("--src", type=int, default=64)
  parser.add_argument("--new_tokens", type=int, default=32)
  parser.add_argument("--runs", type=int, default=1)
  parser.add_argument("--top", type=int, default=30)
  parser.add_argument("--dump_hlo", default="")
  parser.add_argument("--out_json", default="")
  args = parser.parse_args()

  cfg = t5.T5Config(**bench_decode.SHAPE, dropout_rate=0.0)
  module = bench_decode.NoEOS(cfg)
  batch = bench_decode.make_batch(args.batch, args.src, bench_decode.SHAPE["vocab_size"])
  params = bench_decode.init_params(module, batch)
  fn = jax.jit(
    functools.partial(
      decoding.decode_batch,
      module,
      max_len=args.new_tokens,
      beam_size=args.beams,
      length_penalty=0.0,
    )
  )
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


if __name__ == "__main__":
  main()
