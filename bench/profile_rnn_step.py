r"""Where the conv + BiGRU seq2seq train step's time goes: per-HLO-op times.

    python bench/profile_rnn_step.py --top 30 --out_json bench/results/profile_rnn.json

The same model, batch and optimizer as bench_rnn.py (Appendix A sizes, batch 8,
64 frames, Adam); warms the donated jitted step up, traces ``--steps`` steps
and sums the XLA:CPU thunk events by HLO op, classified as in
profile_t5_step.py. Ops inside the GRU scans run once per time step; their
sums are over the whole step.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import optax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_rnn
import profile_t5_step as prof

from alfsum_jax import steps
from alfsum_jax.models import rnn


def main():
  parser = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument("--batch", type=int, default=8)
  parser.add_argument("--frames", type=int, default=64)
  parser.add_argument("--tgt", type=int, default=24)
  parser.add_argument("--vocab", type=int, default=1383)
  parser.add_argument("--steps", type=int, default=2)
  parser.add_argument("--top", type=int, default=30)
  parser.add_argument("--out_json", default="")
  args = parser.parse_args()

  batch = bench_rnn.make_batch(args.batch, args.frames, args.tgt, args.vocab)
  module, tx = rnn.FrameSeq2Seq(rnn.RNNConfig(vocab_size=args.vocab, dropout=0.0)), optax.adam(1e-4)
  holder = {"state": steps.init_state(module, tx, batch, jax.random.PRNGKey(0))}
  step = jax.jit(steps.make_train_step(module, tx), donate_argnums=0)
  device_batch, rng = jax.device_put(batch), jax.random.PRNGKey(1)
  ops, comps = prof.parse_hlo(step.lower(holder["state"], device_batch, rng).compile().as_text())

  def call():
    holder["state"], metrics = step(holder["state"], device_batch, rng)
    jax.block_until_ready(metrics)

  for _ in range(2):
    call()
  wall, per_op, calls = prof.op_times(call, ops, args.steps)
  prof.report(args, wall, per_op, calls, ops, comps, "step")


if __name__ == "__main__":
  main()
