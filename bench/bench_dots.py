r"""Isolated XLA:CPU dots in the shapes and layouts of a T5-small train step.

    python bench/bench_dots.py --out_json bench/results/dots.json

A projection y[N, O] = x[N, I] @ W[I, O] needs three dots per train step:

* ``fwd``    x @ W                        NN: contract lhs dim 1 with rhs dim 0
* ``dx``     dy @ W^T                     NT: contract lhs dim 1 with rhs dim 1
* ``dW``     x^T @ dy                     TN: contract lhs dim 0 with rhs dim 0 (the
                                           "transposed-left" weight-gradient form)
* ``dW_T``   (dy^T as a copy) @ x -> [O, I], NN on an explicit transpose

each timed in float32 and in bfloat16 with bf16 or float32 results. All
variants of one shape run interleaved, so load drift hits them alike; the
numbers are GFLOP/s (2*N*I*O per dot) from the median time.
"""

from __future__ import annotations

import os
import sys

from absl import app, flags
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common

# (name, N, I, O) of the T5-small step at batch 16, source 128, target 32.
SHAPES = [
  ("enc qkvo 2048x512x512", 2048, 512, 512),
  ("enc wi 2048x512x2048", 2048, 512, 2048),
  ("enc wo 2048x2048x512", 2048, 2048, 512),
  ("dec wi 512x512x2048", 512, 512, 2048),
  ("head 512x512x32128", 512, 512, 32128),
]


def variants(n, i, o, dtype, out):
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(n, i)), dtype)
  w = jnp.asarray(rng.normal(size=(i, o)), dtype)
  dy = jnp.asarray(rng.normal(size=(n, o)), dtype)
  dyT = jnp.asarray(np.asarray(dy, np.float32).T, dtype)
  kw = {"preferred_element_type": out}
  dg = jax.lax.dot_general
  fns = {
    "fwd NN": (jax.jit(lambda a, b: dg(a, b, (((1,), (0,)), ((), ())), **kw)), (x, w)),
    "dx NT": (jax.jit(lambda a, b: dg(a, b, (((1,), (1,)), ((), ())), **kw)), (dy, w)),
    "dW TN": (jax.jit(lambda a, b: dg(a, b, (((0,), (0,)), ((), ())), **kw)), (x, dy)),
    "dW^T NN (dy^T given)": (
      jax.jit(lambda a, b: dg(a, b, (((1,), (0,)), ((), ())), **kw)),
      (dyT, x),
    ),
  }
  return fns


def main(argv):
  del argv
  args = common.main_flags()
  rows = []
  combos = [
    ("float32", jnp.float32, jnp.float32),
    ("bf16->bf16", jnp.bfloat16, jnp.bfloat16),
    ("bf16->f32", jnp.bfloat16, jnp.float32),
  ]
  for name, n, i, o in SHAPES:
    if args.shapes != "all" and not any(s in name for s in args.shapes.split(",")):
      continue
    fns, syncs, labels = {}, {}, {}
    for cname, dtype, out in combos:
      for vname, (f, operands) in variants(n, i, o, dtype, out).items():
        key = f"{cname} {vname}"
        fns[key] = lambda f=f, operands=operands: f(*operands)
        syncs[key] = jax.block_until_ready
        labels[key] = (cname, vname)
    times = common.interleaved(fns, syncs, warmup=1, rounds=args.rounds)
    for key, t in times.items():
      rows.append(
        {
          "shape": name,
          "dtypes": labels[key][0],
          "dot": labels[key][1],
          "ms": 1e3 * t["median_s"],
          "GFLOP/s": 2 * n * i * o / t["median_s"] / 1e9,
        }
      )
  print(common.table(rows, ["shape", "dtypes", "dot", "ms", "GFLOP/s"]))
  payload = {
    "machine": common.machine(),
    "args": vars(args),
    "rows": rows,
    "jax": jax.__version__,
    "xla_flags": os.environ.get("XLA_FLAGS", ""),
  }
  print(payload["machine"])
  common.write_json(args.out_json, payload)


def _define_flags() -> None:
  flags.DEFINE_integer("rounds", 5, "Timed rounds (every variant once per round).")
  flags.DEFINE_string(
    "shapes", "all", "Comma-separated parts of shape names to run (all: every shape)."
  )
  flags.DEFINE_string("out_json", "", "Also write the results here.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
