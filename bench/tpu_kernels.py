r"""Each CPU kernel path on and off, compiled for a TPU topology: what it costs TPU.

    python bench/tpu_kernels.py [--topology v5e:2x4] [--out_json bench/results/tpu_kernels.json]

Compiled with libtpu on this host (no TPU), data parallel over the topology:

* T5 train step at t5-base width (d_model 768, d_ff 3072, 12 heads), 2 layers
  unscanned (so XLA's costs are exact), bf16 compute, f32 params, AdamW, batch
  16 per chip, source 128, target 48: ``fast_matmul`` and ``fast_dropout`` on / off.
* T5 decoding at the same width (greedy and beam 4, 48 steps): the three beam
  layouts, the chunked top-k and the two-pass argmax against ``lax.top_k`` /
  ``jnp.argmax``. XLA's cost analysis counts the decoding loop's body once, so
  FLOPs and bytes are per decoding step (plus the encoder); memory is the
  program's.
* The paper's BiGRU (frames -> summary, hidden 512, 3 layers, 64 frames) train
  step: the custom GRU VJP on / off (per time step, likewise).

Prints per-chip FLOPs, bytes accessed, temp and peak memory, and each variant
against the plain XLA form (ratios).
"""

from __future__ import annotations

import dataclasses
import functools
import json

from absl import app, flags
import jax
import jax.numpy as jnp
import numpy as np
import optax

from alfsum_jax import aot, decoding, sharding, steps
from alfsum_jax.models import rnn, t5

BASE_WIDTH = dict(
  vocab_size=32128, d_model=768, d_kv=64, d_ff=3072, num_layers=2, num_heads=12,
  dtype=jnp.bfloat16, param_dtype=jnp.float32,
)  # fmt: skip
SRC, TGT, PER_CHIP = 128, 48, 16


def _compile(fn, args, in_shardings, out_shardings=None, donate=()):
  jitted = jax.jit(
    fn, in_shardings=in_shardings, out_shardings=out_shardings, donate_argnums=donate
  )
  compiled = jitted.lower(*args).compile()
  cost, memory = aot._cost(compiled), aot._memory(compiled)
  return {
    "flops": cost["flops"],
    "bytes": cost["bytes"],
    "temp": memory["temp"],
    "peak": memory["total"],
  }


def _abstract(tree, shardings):
  return jax.tree.map(
    lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings
  )


def _batch(rows: int, mesh, frames: int = 0):
  s = sharding.batch_sharding(mesh)
  sd = lambda shape, dtype: jax.ShapeDtypeStruct(shape, dtype, sharding=s)
  batch = {
    "decoder_input_tokens": sd((rows, TGT), np.int32),
    "decoder_target_tokens": sd((rows, TGT), np.int32),
    "decoder_loss_weights": sd((rows, TGT), np.float32),
    "example_valid": sd((rows,), np.bool_),
  }
  if frames:
    batch["encoder_features"] = sd((rows, frames, 7, 7, 512), np.float16)
    batch["encoder_feature_mask"] = sd((rows, frames), np.bool_)
  else:
    batch["encoder_input_tokens"] = sd((rows, SRC), np.int32)
  return batch


def train_cost(module, mesh, rows, frames=0):
  tx = optax.adamw(1e-4)
  batch = _batch(rows, mesh, frames)
  small = jax.tree.map(lambda x: np.zeros((1,) + x.shape[1:], x.dtype), batch)
  abstract = jax.eval_shape(lambda r: steps.init_state(module, tx, small, r), jax.random.PRNGKey(0))
  shardings = sharding.state_shardings(abstract, mesh)
  repl = sharding.replicated(mesh)
  rng = jax.ShapeDtypeStruct((2,), np.uint32, sharding=repl)
  return _compile(
    steps.make_train_step(module, tx),
    (_abstract(abstract, shardings), batch, rng),
    (shardings, sharding.batch_sharding(mesh), repl),
    (shardings, repl),
    donate=(0,),
  )


def decode_cost(module, mesh, rows, settings):
  batch = {
    k: v for k, v in _batch(rows, mesh).items() if k in ("encoder_input_tokens", "example_valid")
  }
  small = {
    "encoder_input_tokens": np.ones((1, 1), np.int32),
    "decoder_input_tokens": np.ones((1, 1), np.int32),
  }
  params = jax.eval_shape(
    lambda r: module.init(r, small, deterministic=True), jax.random.PRNGKey(0)
  )
  repl = sharding.replicated(mesh)
  p_shard = jax.tree.map(lambda _: repl, params)
  fn = functools.partial(decoding.decode_batch, module, settings=settings)
  return _compile(fn, (_abstract(params, p_shard), batch), (p_shard, sharding.batch_sharding(mesh)))


def main(argv):
  del argv
  f = flags.FLAGS
  devices = aot.topology_devices(f.topology)
  mesh = sharding.make_mesh(-1, 1, devices)
  rows = PER_CHIP * len(devices)
  results = {}
  plain = t5.T5Config(**BASE_WIDTH)
  for name, fields in {
    "plain XLA": {},
    "fast_matmul": {"fast_matmul": True},
    "fast_dropout": {"fast_dropout": True},
    "both (cpu kernels)": {"fast_matmul": True, "fast_dropout": True},
  }.items():
    results[f"T5 train / {name}"] = train_cost(
      t5.T5(dataclasses.replace(plain, **fields)), mesh, rows
    )
    print(name, results[f"T5 train / {name}"], flush=True)
  for layout in ("tiled", "shared", "addressed"):
    module = t5.T5(dataclasses.replace(plain, beam_layout=layout, dropout_rate=0.0))
    for kernels in ("xla", "cpu"):
      settings = decoding.DecodeSettings(max_len=TGT, beam_size=4, kernels=kernels)
      key = f"T5 beam-4 decode / {layout} layout, {kernels} top-k"
      results[key] = decode_cost(module, mesh, rows, settings)
      print(key, results[key], flush=True)
  module = t5.T5(dataclasses.replace(plain, dropout_rate=0.0))
  for kernels in ("xla", "cpu"):
    settings = decoding.DecodeSettings(max_len=TGT, beam_size=1, kernels=kernels)
    key = f"T5 greedy decode / {kernels} argmax"
    results[key] = decode_cost(module, mesh, rows, settings)
    print(key, results[key], flush=True)
  for custom in (False, True):
    cfg = rnn.RNNConfig(vocab_size=1383, custom_gru_vjp=custom, dtype=jnp.bfloat16)
    key = f"BiGRU train / {'custom' if custom else 'autodiff'} GRU VJP"
    results[key] = train_cost(rnn.FrameSeq2Seq(cfg), mesh, 2 * len(devices), frames=64)
    print(key, results[key], flush=True)

  print(f"\n{f.topology}, {len(devices)} x {devices[0].device_kind}, per chip\n")
  print(
    "| program / variant | GFLOP | GB accessed | temp GiB | peak GiB | bytes vs first | peak vs first |"
  )
  print("|---|---|---|---|---|---|---|")
  first = {}
  for key, r in results.items():
    group = key.split(" / ")[0]
    first.setdefault(group, r)
    b = first[group]
    print(
      f"| {key} | {r['flops'] / 1e9:.1f} | {r['bytes'] / 1e9:.2f} | {r['temp'] / 2**30:.3f} | "
      f"{r['peak'] / 2**30:.3f} | {r['bytes'] / b['bytes']:.3f} | {r['peak'] / b['peak']:.3f} |"
    )
  if f.out_json:
    with open(f.out_json, "w") as fh:
      json.dump({"topology": f.topology, "results": results}, fh, indent=1)


if __name__ == "__main__":
  flags.DEFINE_string("topology", "v5e:2x4", "TPU topology to compile for.")
  flags.DEFINE_string("out_json", "", "Also write the figures here.")
  app.run(main)
