r"""T5 train step: alfsum_jax vs transformers + PyTorch, side by side, f32 and bf16.

    python bench/bench_t5_train.py --out_json bench/results/t5_train.json

T5-small shape (d_model 512, d_ff 2048, 6+6 layers, 8 heads, vocab 32128),
batch 16, source 128, target 32, AdamW, dropout 0.1 in both. Ours in bf16 is
bf16 compute with f32 params; theirs is ``torch.autocast('cpu', torch.bfloat16)``.
Both run alternately in one process after warm-up; the table gives medians,
the ratio, and achieved GFLOP/s (analytic matmul FLOPs, alfsum_jax.flops)
against the measured matmul peak of this machine at that precision.

The peak is an n^3 XLA matmul (bf16: bf16 operands, f32 result) timed inside
the same interleaved rounds as the train steps (``--peak_calls`` matmuls per
round), so it sees the same machine load; its median is the reference of
``MFU vs XLA peak``. ``--variants`` adds ablations of ours to the same rounds,
e.g. ``--variants "no fast ops:fast_matmul=0,fast_dropout=0;fast dropout only:fast_matmul=0"``
(``name:field=value,...`` of ``T5Config``, ';'-separated; "ours" is always the default config).
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common

from alfsum_jax import flops
from alfsum_jax.models import t5

SHAPE = dict(vocab_size=32128, d_model=512, d_kv=64, d_ff=2048, num_layers=6, num_heads=8)


def matmul_fn(dtype: str, n: int = 2048, calls: int = 1):
  """(zero-arg fn running ``calls`` n^3 XLA matmuls, its FLOPs); bf16: bf16 inputs, f32 results."""
  rng = np.random.default_rng(0)
  a = jnp.asarray(rng.normal(size=(n, n)), dtype)
  b = jnp.asarray(rng.normal(size=(n, n)), dtype)
  f = jax.jit(lambda a, b: jax.lax.dot(a, b, preferred_element_type=jnp.float32))

  def run():
    out = None
    for _ in range(calls):
      out = f(a, b)
      out.block_until_ready()
    return out

  return run, calls * 2.0 * n**3


def torch_matmul_peak(dtype: str, n: int = 2048, repeats: int = 10) -> float:
  import torch

  dt = {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype]
  a, b = torch.randn(n, n, dtype=dt), torch.randn(n, n, dtype=dt)
  t = common.time_calls(lambda: a @ b, warmup=2, repeats=repeats, sync=lambda _: None)
  return 2 * n**3 / t["min_s"] / 1e9


def make_batch(batch: int, src: int, tgt: int, vocab: int, seed: int = 0) -> dict:
  rng = np.random.default_rng(seed)
  source = rng.integers(3, vocab, (batch, src)).astype(np.int32)
  target = rng.integers(3, vocab, (batch, tgt)).astype(np.int32)
  target[:, -1] = 1
  return {
    "encoder_input_tokens": source,
    "decoder_target_tokens": target,
    "decoder_input_tokens": np.pad(target[:, :-1], ((0, 0), (1, 0))),
    "decoder_loss_weights": np.ones((batch, tgt), np.float32),
  }


def parse_variants(spec: str) -> dict[str, dict]:
  """'name:field=value,field=value;name2:...' -> {name: {field: value}} (ints/bools/floats parsed)."""
  out = {}
  for item in filter(None, (x.strip() for x in spec.split(";"))):
    name, _, fields = item.partition(":")
    kv = {}
    for pair in filter(None, fields.split(",")):
      key, _, value = pair.partition("=")
      kv[key.strip()] = {"0": False, "1": True, "false": False, "true": True}.get(
        value.strip().lower(), value.strip()
      )
    out[name.strip()] = kv
  return out


def ours(dtype: str, batch: dict, scan: bool, remat: bool, **overrides):
  cfg = t5.T5Config(
    **SHAPE,
    dropout_rate=0.1,
    dtype=dtype,
    param_dtype="float32",
    scan_layers=scan,
    remat=remat,
    **overrides,
  )
  run, _ = common.jax_train_runner(t5.T5(cfg), optax.adamw(1e-4), batch)
  return cfg, run


def theirs(dtype: str, batch: dict, threads: int):
  import torch
  import transformers

  torch.set_num_threads(threads)
  torch.manual_seed(0)
  config = transformers.T5Config(
    **SHAPE,
    dropout_rate=0.1,
    feed_forward_proj="relu",
    decoder_start_token_id=0,
    pad_token_id=0,
    eos_token_id=1,
  )
  model = transformers.T5ForConditionalGeneration(config).train()
  opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
  input_ids = torch.from_numpy(batch["encoder_input_tokens"]).long()
  labels = torch.from_numpy(batch["decoder_target_tokens"]).long()
  mask = torch.ones_like(input_ids)

  def run():
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bfloat16"):
      loss = model(input_ids=input_ids, attention_mask=mask, labels=labels).loss
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
    return loss

  return run


def main():
  parser = argparse.ArgumentParser(
    description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
  )
  parser.add_argument("--batch", type=int, default=16)
  parser.add_argument("--src", type=int, default=128)
  parser.add_argument("--tgt", type=int, default=32)
  parser.add_argument("--dtypes", default="float32,bfloat16")
  parser.add_argument("--rounds", type=int, default=5)
  parser.add_argument("--warmup", type=int, default=2)
  parser.add_argument("--scan", action="store_true")
  parser.add_argument("--remat", action="store_true")
  parser.add_argument("--threads", type=int, default=os.cpu_count())
  parser.add_argument("--variants", default="", help="extra configs of ours, see the module doc")
  parser.add_argument("--no_torch", action="store_true", help="time only ours (and its variants)")
  parser.add_argument(
    "--peak_calls", type=int, default=4, help="n^3 matmuls per round for the peak"
  )
  parser.add_argument("--out_json", default="")
  args = parser.parse_args()

  batch = make_batch(args.batch, args.src, args.tgt, SHAPE["vocab_size"])
  tokens = args.batch * (args.src + args.tgt)
  rows, load = [], {}
  variants = {"ours": {}, **parse_variants(args.variants)}
  for dtype in args.dtypes.split(","):
    fns, syncs = {}, {}
    cfg = None
    for name, overrides in variants.items():
      cfg_v, fns[name] = ours(dtype, batch, args.scan, args.remat, **overrides)
      cfg = cfg or cfg_v
      syncs[name] = jax.block_until_ready
    if not args.no_torch:
      fns["theirs"], syncs["theirs"] = theirs(dtype, batch, args.threads), (lambda _: None)
    peak_run, peak_flop = matmul_fn(dtype, calls=args.peak_calls)
    fns["peak"], syncs["peak"] = peak_run, jax.block_until_ready
    load[f"{dtype} before"] = os.getloadavg()[0]
    times = common.interleaved(fns, syncs, warmup=args.warmup, rounds=args.rounds)
    load[f"{dtype} after"] = os.getloadavg()[0]
    step_flops = 3 * flops.t5_forward_flops(cfg, args.batch, args.src, args.tgt)
    peak = peak_flop / times.pop("peak")["median_s"] / 1e9
    torch_peak = torch_matmul_peak(dtype) if not args.no_torch else float("nan")
    for name, t in times.items():
      gflops = step_flops / t["median_s"] / 1e9
      impl = (
        "transformers+torch"
        if name == "theirs"
        else ("alfsum_jax" if name == "ours" else f"alfsum_jax [{name}]")
      )
      rows.append(
        {
          "impl": impl,
          "dtype": dtype,
          "config": variants.get(name, {}),
          "step_s": t["median_s"],
          "tokens_per_s": tokens / t["median_s"],
          "GFLOP/s": gflops,
          "peak_GFLOP/s (XLA, interleaved)": peak,
          "peak_GFLOP/s (torch, after)": torch_peak,
          "MFU vs XLA peak": gflops / peak,
        }
      )
    if "theirs" in times:
      for name in variants:
        label = "ours" if name == "ours" else name
        rows.append(
          {
            "impl": f"ratio {label}/theirs (tokens/s)",
            "dtype": dtype,
            "tokens_per_s": times["theirs"]["median_s"] / times[name]["median_s"],
          }
        )
  cols = [
    "impl",
    "dtype",
    "step_s",
    "tokens_per_s",
    "GFLOP/s",
    "peak_GFLOP/s (XLA, interleaved)",
    "peak_GFLOP/s (torch, after)",
    "MFU vs XLA peak",
  ]
  print(common.table(rows, cols))
  print("load average (1 min) around each precision's rounds:", load)
  payload = {
    "machine": common.machine(),
    "args": vars(args),
    "rows": rows,
    "jax": jax.__version__,
    "load_avg_1m": load,
  }
  print(payload["machine"])
  common.write_json(args.out_json, payload)


if __name__ == "__main__":
  main()
