r"""T5 train step: alfsum_jax vs transformers + PyTorch, side by side, f32 and bf16.

    python bench/bench_t5_train.py --out_json bench/results/t5_train.json

T5-small shape (d_model 512, d_ff 2048, 6+6 layers, 8 heads, vocab 32128),
batch 16, source 128, target 32, AdamW, dropout 0.1 in both. Ours is the T5
with the CPU kernels (``T5Config.with_kernels('cpu')``); in bf16 it is bf16
compute with f32 params; theirs is ``torch.autocast('cpu', torch.bfloat16)``.
Both run alternately in one process after warm-up; the table gives medians,
the ratio, and achieved GFLOP/s (analytic matmul FLOPs, ``t5.forward_flops``)
against the measured matmul peak of this machine at that precision.

The peak is an n^3 XLA matmul (bf16: bf16 operands, f32 result) timed inside
the same interleaved rounds as the train steps (``--peak_calls`` matmuls per
round), so it sees the same machine load; its median is the reference of
``MFU vs XLA peak``. ``--variants`` adds ablations of ours to the same rounds,
e.g. ``--variants "no fast ops:fast_matmul=0,fast_dropout=0;fast dropout only:fast_matmul=0"``
(``name:field=value,...`` of ``T5Config`` set on top of ours, ';'-separated; "ours" is
always the CPU-kernel config).
"""

from __future__ import annotations

import dataclasses
import os
import sys

from absl import app, flags
import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common

from alfsum_jax.models import registry, t5, t5_hf

SIZE = "small"  # alfsum_jax.models.t5.SIZES
VOCAB = 32128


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


def parse_variants(spec: str) -> dict[str, dict[str, str]]:
  """'name:field=value,field=value;name2:...' -> {name: {field: value text}}."""
  out = {}
  for item in filter(None, (x.strip() for x in spec.split(";"))):
    name, _, fields = item.partition(":")
    kv = {}
    for pair in filter(None, fields.split(",")):
      key, _, value = pair.partition("=")
      kv[key.strip()] = value.strip()
    out[name.strip()] = kv
  return out


_BOOLEANS = {"0": False, "1": True, "false": False, "true": True}


def _typed(name: str, text: str, current):
  """``text`` as a value of T5Config field ``name``, typed like its value ``current``."""
  if isinstance(current, bool):
    if text.lower() not in _BOOLEANS:
      raise ValueError(f"variant field {name}={text!r}: expected one of {sorted(_BOOLEANS)}")
    return _BOOLEANS[text.lower()]
  if isinstance(current, int | float):
    return type(current)(text)
  return text  # str fields; dtypes are converted by T5Config


def with_fields(cfg: t5.T5Config, fields: dict[str, str]) -> tuple[t5.T5Config, dict]:
  """``cfg`` with the fields of a variant set -> (config, the typed values set)."""
  known = {f.name for f in dataclasses.fields(cfg)}
  unknown = sorted(set(fields) - known)
  if unknown:
    raise ValueError(f"variant fields {unknown} are not T5Config fields: {sorted(known)}")
  typed = {k: _typed(k, v, getattr(cfg, k)) for k, v in fields.items()}
  return dataclasses.replace(cfg, **typed), typed


def ours_config(dtype: str, scan: bool, remat: bool) -> t5.T5Config:
  """The benchmarked T5: T5-small's shape with the CPU kernels."""
  return t5.T5Config.from_size(
    SIZE,
    vocab_size=VOCAB,
    dropout_rate=0.1,
    dtype=dtype,
    param_dtype="float32",
    scan_layers=scan,
    remat=remat,
  ).with_kernels("cpu")


def ours(cfg: t5.T5Config, batch: dict):
  run, _ = common.jax_train_runner(t5.T5(cfg), optax.adamw(1e-4), batch)
  return run


def theirs(cfg: t5.T5Config, batch: dict, threads: int):
  """transformers' T5 of the same architecture and dropout (``t5_hf.config_to_hf``)."""
  import torch
  import transformers

  torch.set_num_threads(threads)
  torch.manual_seed(0)
  config = transformers.T5Config(**t5_hf.config_to_hf(cfg))
  model = transformers.T5ForConditionalGeneration(config).train()
  opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
  input_ids = torch.from_numpy(batch["encoder_input_tokens"]).long()
  labels = torch.from_numpy(batch["decoder_target_tokens"]).long()
  mask = torch.ones_like(input_ids)

  def run():
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.dtype == jnp.bfloat16):
      loss = model(input_ids=input_ids, attention_mask=mask, labels=labels).loss
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
    return loss

  return run


def main(argv):
  del argv
  args = common.main_flags()
  batch = make_batch(args.batch, args.src, args.tgt, VOCAB)
  tokens = args.batch * (args.src + args.tgt)
  rows, load = [], {}
  variants = {"ours": {}, **parse_variants(args.variants)}
  for dtype in args.dtypes.split(","):
    cfg = ours_config(dtype, args.scan, args.remat)
    fns, syncs, fields = {}, {}, {}
    for name, spec in variants.items():
      cfg_v, fields[name] = with_fields(cfg, spec)
      fns[name], syncs[name] = ours(cfg_v, batch), jax.block_until_ready
    if not args.no_torch:
      fns["theirs"], syncs["theirs"] = theirs(cfg, batch, args.threads), (lambda _: None)
    peak_run, peak_flop = matmul_fn(dtype, calls=args.peak_calls)
    fns["peak"], syncs["peak"] = peak_run, jax.block_until_ready
    load[f"{dtype} before"] = os.getloadavg()[0]
    times = common.interleaved(fns, syncs, warmup=args.warmup, rounds=args.rounds)
    load[f"{dtype} after"] = os.getloadavg()[0]
    step_flops = registry.TRAIN_FLOPS_PER_FORWARD * t5.forward_flops(
      cfg, args.batch, args.src, args.tgt
    )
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
          "config": fields.get(name, {}),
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
        rows.append(
          {
            "impl": f"ratio {name}/theirs (tokens/s)",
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


def _define_flags() -> None:
  flags.DEFINE_integer("batch", 16, "Batch size.")
  flags.DEFINE_integer("src", 128, "Source length.")
  flags.DEFINE_integer("tgt", 32, "Target length.")
  flags.DEFINE_string("dtypes", "float32,bfloat16", "Compute dtypes, comma-separated.")
  flags.DEFINE_integer("rounds", 5, "Timed rounds (each implementation once per round).")
  flags.DEFINE_integer("warmup", 2, "Untimed calls of each implementation first.")
  flags.DEFINE_bool("scan", False, "Ours with scan_layers.")
  flags.DEFINE_bool("remat", False, "Ours with remat.")
  flags.DEFINE_integer("threads", os.cpu_count(), "PyTorch threads.")
  flags.DEFINE_string("variants", "", "Extra configs of ours, see the module doc.")
  flags.DEFINE_bool("no_torch", False, "Time only ours (and its variants).")
  flags.DEFINE_integer("peak_calls", 4, "n^3 matmuls per round for the peak.")
  flags.DEFINE_string("out_json", "", "Also write the results here.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
