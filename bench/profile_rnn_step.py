r"""Where the conv + BiGRU seq2seq train step's time goes: per-HLO-op times.

    python bench/profile_rnn_step.py --top 30 --out_json bench/results/profile_rnn.json

The same model, kernels, batch and optimizer as bench_rnn.py (Appendix A sizes,
the CPU kernels, batch 8, 64 frames, Adam); warms the donated jitted step up, traces ``--steps`` steps
and sums the XLA:CPU thunk events by HLO op, classified as in
profile_t5_step.py. Ops inside the GRU scans run once per time step; their
sums are over the whole step.
"""

from __future__ import annotations

import os
import sys

from absl import app, flags
import jax
import optax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_rnn
import common
import profile_t5_step as prof

from alfsum_jax import steps


def main(argv):
  del argv
  args = common.main_flags()
  batch = bench_rnn.make_batch(args.batch, args.frames, args.tgt, args.vocab)
  module, tx = bench_rnn.model(args.vocab), optax.adam(1e-4)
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


def _define_flags() -> None:
  flags.DEFINE_integer("batch", 8, "Examples per batch.")
  flags.DEFINE_integer("frames", 64, "Frames per example (the longest; others 1/2 to all of it).")
  flags.DEFINE_integer("tgt", 24, "Target length.")
  flags.DEFINE_integer("vocab", 1383, "Target vocabulary (1383: the real summary word vocabulary).")
  flags.DEFINE_integer("steps", 2, "Traced train steps.")
  flags.DEFINE_integer("top", 30, "Rows of the per-op-group table.")
  flags.DEFINE_string("out_json", "", "Also write the results here.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
