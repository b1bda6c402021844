r"""Scaling: the same small T5 run on 1, 2, 4, 8 fake CPU devices and 2 processes, plus a t5-base plan.

    python bench/scaling.py                      # measured table (a few CPU minutes) + analytic plan
    python bench/scaling.py --analytic_only      # the t5-base plan only (seconds)
    python bench/scaling.py --data_dir data/synthetic --devices 1,2,4,8 --steps 12

Measured: each run is ``python -m alfsum_jax.main`` in a subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (mesh ``data=N``) or
``launch/cpu_multiprocess.sh 2``, all with the same global batch, so the runs
must give the same losses. Throughput comes from each run's ``metrics.jsonl``
(``train/steps_per_sec`` etc., logged every step); the first ``--warmup`` steps
(compilation) are left out. Fake devices share the same CPU cores: the table is
a correctness check of the sharding, not a speedup measurement.

Analytic: FLOPs per example from ``alfsum_jax.models.t5.forward_flops``, parameter and
optimizer memory (with and without FSDP, using :mod:`alfsum_jax.sharding`'s
rule), an activation-memory estimate, the largest batch that fits, and the time
per epoch at an assumed MFU, for t5-base on TPU v4-8 / v5e-8 and 1-8 H100s.

This file is also the config of the measured runs (``--config bench/scaling.py:steps=12``):
``configs/t5.py:smoke`` without evaluation or intermediate checkpoints.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

from absl import app, flags, logging

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EPOCH_EXAMPLES = 21_023  # ALFRED train annotations (the official split file)
GiB = 2**30


# ----------------------------------------------------------------------------- the runs' config


def get_config(arg=None):
  import ml_collections

  from alfsum_jax import config_lib

  a = config_lib.parse_arg(arg, data_dir="data/synthetic", steps=12, batch=16)
  t5_config = os.path.join(REPO_ROOT, "configs", "t5.py")
  c = config_lib.load_config_file(f"{t5_config}:smoke,data_dir={a.data_dir}")
  c.data.batch_size = a.batch
  c.num_train_steps = a.steps
  c.log_every = 1
  c.checkpoint_every = 10**6  # only the final one
  c.evals = ml_collections.ConfigDict()
  c.progress_bar = False
  return c


# ----------------------------------------------------------------------------- measured


def make_synthetic_data(out: str) -> str:
  from alfsum_jax.data import preprocess, synthetic

  root, split_file = synthetic.write_synthetic_alfred(os.path.join(out, "raw"), num_train=300)
  data_dir = os.path.join(out, "data")
  preprocess.preprocess(root, split_file, data_dir, spm_vocab_size=300, show_progress=False)
  return data_dir


def _env(**extra) -> dict:
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PORT")}
  env.update(
    HF_HUB_OFFLINE="1",
    JAX_PLATFORMS="cpu",
    PYTHON=sys.executable,
    PATH=os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", ""),
    **extra,
  )
  return env


def run_one(name: str, devices: int, processes: int, config_arg: str, workdir: str) -> dict:
  args = [
    "--config",
    f"{os.path.join(REPO_ROOT, 'bench', 'scaling.py')}:{config_arg}",
    "--workdir",
    workdir,
  ]
  if processes == 1:
    cmd = [sys.executable, "-m", "alfsum_jax.main", *args]
    env = _env(XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
  else:
    cmd = ["bash", os.path.join(REPO_ROOT, "launch", "cpu_multiprocess.sh"), str(processes), *args]
    env = _env(LOG_PREFIX=workdir + "_process")
  start = time.perf_counter()
  proc = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=1800)
  wall = time.perf_counter() - start
  if proc.returncode:
    raise RuntimeError(
      f"{name} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    )
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    rows = [r for r in map(json.loads, f) if "train/loss" in r]
  return {"name": name, "devices": devices, "processes": processes, "wall_s": wall, "rows": rows}


def summarize(run: dict, warmup: int) -> dict:
  """Steady-state rates over the steps after ``warmup`` (each row is a one-step window)."""
  rows = [r for r in run["rows"] if r["step"] > warmup]
  seconds = sum(1.0 / r["train/steps_per_sec"] for r in rows)
  first = run["rows"][0]
  return {
    **{k: run[k] for k in ("name", "devices", "processes", "wall_s")},
    "steps_per_sec": len(rows) / seconds,
    "examples_per_sec": sum(r["train/examples_per_sec"] / r["train/steps_per_sec"] for r in rows)
    / seconds,
    "tokens_per_sec": sum(r["train/tokens_per_sec"] / r["train/steps_per_sec"] for r in rows)
    / seconds,
    "first_step_s": 1.0 / first["train/steps_per_sec"],
    "losses": {r["step"]: r["train/loss"] for r in run["rows"]},
  }


def max_loss_diff(a: dict, b: dict) -> float:
  return max(abs(a["losses"][s] - b["losses"][s]) for s in a["losses"])


def measured_table(results: list[dict]) -> str:
  """One row per run; losses compared with the 1-device run and with the 1-process run of as many devices."""
  one_process = {r["devices"]: r for r in results if r["processes"] == 1}
  lines = [
    "| run | devices | processes | steps/s | examples/s | tokens/s | first step (compile) s | "
    "run wall s | max abs loss diff vs 1 device | vs 1 process, same devices |",
    "|---|---|---|---|---|---|---|---|---|---|",
  ]
  for r in results:
    same = one_process.get(r["devices"]) if r["processes"] > 1 else None
    lines.append(
      f"| {r['name']} | {r['devices']} | {r['processes']} | {r['steps_per_sec']:.2f} | "
      f"{r['examples_per_sec']:.1f} | {r['tokens_per_sec']:.0f} | {r['first_step_s']:.1f} | "
      f"{r['wall_s']:.0f} | {max_loss_diff(r, results[0]):.2e} | "
      f"{f'{max_loss_diff(r, same):.2e}' if same else '-'} |"
    )
  return "\n".join(lines)


def loss_table(results: list[dict]) -> str:
  steps = sorted(results[0]["losses"])
  lines = [
    "| step | " + " | ".join(r["name"] for r in results) + " |",
    "|---" * (len(results) + 1) + "|",
  ]
  for s in steps:
    lines.append(f"| {s} | " + " | ".join(f"{r['losses'][s]:.7f}" for r in results) + " |")
  return "\n".join(lines)


# ----------------------------------------------------------------------------- analytic


# bf16 dense peak FLOP/s per device (a TPU chip is one JAX device from v4 on) and memory per device.
HARDWARE = {
  "TPU v4 chip": {"peak": 275e12, "hbm": 32 * GiB},
  "TPU v5e chip": {"peak": 197e12, "hbm": 16 * GiB},
  "H100 SXM": {"peak": 989e12, "hbm": 80 * GiB},
}
SETUPS = [("TPU v4-8", "TPU v4 chip", 4), ("TPU v5e-8", "TPU v5e chip", 8)] + [
  (f"{n}x H100", "H100 SXM", n) for n in (1, 2, 4, 8)
]
SHAPES = [("PDDL -> summary", 64, 32), ("actions -> summary", 512, 32)]
ADAMW_BYTES = 4 + 8 + 4  # f32 param + two f32 moments + f32 gradient
USABLE = 0.9  # of device memory for XLA's buffers
WORKSPACE = 1 * GiB  # compiler scratch, collectives' buffers, fragmentation


def t5_base_config():
  from alfsum_jax.models import t5

  return t5.T5Config.from_size("base", vocab_size=32128)


def param_bytes_per_device(cfg, fsdp: int) -> tuple[int, float]:
  """(parameter count, AdamW state bytes per device) with the parameters sharded over ``fsdp`` devices."""
  import jax
  import numpy as np

  from alfsum_jax import sharding
  from alfsum_jax.models import t5

  count, per_device = 0, 0.0
  for leaf in jax.tree.leaves(t5.param_shapes(cfg)):
    n = int(np.prod(leaf.shape))
    count += n
    sharded = "fsdp" in tuple(sharding.param_spec(tuple(leaf.shape), fsdp))
    per_device += ADAMW_BYTES * n / (fsdp if sharded else 1)
  return count, per_device


def activation_bytes(cfg, src: int, tgt: int, remat: bool = False) -> float:
  """Activation memory kept for the backward pass, bytes per example (bf16 compute).

  Per-layer counts in the style of Korthikanti et al. (2022), generalised to
  T5's shapes: bf16 tensors (2 bytes) kept as matmul / norm inputs, f32
  softmax outputs, 1-byte dropout masks; per attention 7 bytes per score
  (f32 probabilities, mask, dropped bf16 probabilities). Encoder layer:
  ``10 s d + 8 s i + 5 s f + 7 a s^2``; decoder layer: ``15 t d + 12 t i + 4 s i
  + 5 t f + 7 a t^2 + 7 a t s`` (self + cross attention, K/V of the encoder
  output per layer); the head keeps f32 logits and their gradient, ``8 t V``.
  ``remat``: only each layer's input (2 bytes x d per token) plus one layer's
  full set. An upper-side estimate: XLA may fuse some of these away.
  """
  d, i, f, a, v = cfg.d_model, cfg.num_heads * cfg.d_kv, cfg.d_ff, cfg.num_heads, cfg.vocab_size
  s, t = src, tgt
  enc = 10 * s * d + 8 * s * i + 5 * s * f + 7 * a * s * s
  dec = 15 * t * d + 12 * t * i + 4 * s * i + 5 * t * f + 7 * a * t * t + 7 * a * t * s
  head = 8 * t * v + 2 * s * d  # logits; the encoder output for cross attention
  if remat:
    return cfg.num_layers * 2 * s * d + cfg.num_decoder_layers * 2 * t * d + max(enc, dec) + head
  return cfg.num_layers * enc + cfg.num_decoder_layers * dec + head


def analytic_tables(mfu: float, global_batch: int) -> str:
  from alfsum_jax.models import registry, t5

  cfg = t5_base_config()
  count, replicated = param_bytes_per_device(cfg, 1)
  out = [
    f"t5-base: {count:,} parameters (d_model {cfg.d_model}, {cfg.num_layers}+{cfg.num_decoder_layers} "
    f"layers, d_ff {cfg.d_ff}, {cfg.num_heads} heads, vocabulary {cfg.vocab_size}, tied head). "
    f"AdamW state {ADAMW_BYTES} B/param = {replicated / GiB:.2f} GiB replicated.",
    "",
  ]
  out += [
    "| shape | source | target | train GFLOP / example | activations MiB / example | with remat MiB |",
    "|---|---|---|---|---|---|",
  ]
  per_shape = {}
  for name, s, t in SHAPES:
    fl = registry.TRAIN_FLOPS_PER_FORWARD * t5.forward_flops(cfg, 1, s, t)
    act, act_remat = activation_bytes(cfg, s, t), activation_bytes(cfg, s, t, remat=True)
    per_shape[name] = (fl, act, act_remat)
    out.append(
      f"| {name} | {s} | {t} | {fl / 1e9:.1f} | {act / 2**20:.1f} | {act_remat / 2**20:.1f} |"
    )
  out += [
    "",
    f"Per device, bf16 compute with f32 parameters; usable memory {USABLE:.0%} of HBM minus "
    f"{WORKSPACE / GiB:.0f} GiB workspace; time per epoch of {EPOCH_EXAMPLES:,} examples at "
    f"{mfu:.0%} MFU (FLOPs counted on the padded shapes above); steps per epoch at a global batch of "
    f"{global_batch}.",
    "",
  ]
  out += [
    "| setup | devices | shape | params+opt GiB/device (replicated / FSDP) | max batch/device "
    "(replicated / FSDP / FSDP+remat) | epoch s at MFU | examples/s | steps/epoch |",
    "|---|---|---|---|---|---|---|---|",
  ]
  for setup, hw_name, n in SETUPS:
    hw = HARDWARE[hw_name]
    _, sharded = param_bytes_per_device(cfg, n)
    budget = hw["hbm"] * USABLE - WORKSPACE
    for name, _, _ in SHAPES:
      fl, act, act_remat = per_shape[name]
      fits = [
        max(int((budget - p) // x), 0)
        for p, x in ((replicated, act), (sharded, act), (sharded, act_remat))
      ]
      rate = n * hw["peak"] * mfu / fl
      out.append(
        f"| {setup} | {n} | {name} | {replicated / GiB:.2f} / {sharded / GiB:.2f} | "
        f"{fits[0]} / {fits[1]} / {fits[2]} | {EPOCH_EXAMPLES / rate:.1f} | {rate:,.0f} | "
        f"{-(-EPOCH_EXAMPLES // global_batch)} |"
      )
  return "\n".join(out)


# ----------------------------------------------------------------------------- main


def main(argv) -> None:
  del argv
  if not flags.FLAGS["verbosity"].present:  # tfds' INFO lines would drown the tables
    logging.set_verbosity(logging.WARNING)
  args = flags.FLAGS
  sys.path.insert(0, REPO_ROOT)
  if not args.analytic_only:
    out = args.out or tempfile.mkdtemp(prefix="alfsum_scaling_")
    data_dir = args.data_dir or make_synthetic_data(out)
    config_arg = f"data_dir={os.path.abspath(data_dir)},steps={args.steps},batch={args.batch}"
    plan = [(f"{n} device{'s' * (n > 1)}", n, 1) for n in map(int, args.devices.split(","))]
    if args.processes:
      plan.append((f"{args.processes} processes", args.processes, args.processes))
    results = []
    for name, devices, processes in plan:
      run = run_one(name, devices, processes, config_arg, os.path.join(out, name.replace(" ", "_")))
      results.append(summarize(run, args.warmup))
      print(
        f"# {name}: {results[-1]['steps_per_sec']:.2f} steps/s, run {run['wall_s']:.0f} s",
        file=sys.stderr,
      )
    print(
      f"## Measured: T5 smoke (configs/t5.py:smoke), global batch {args.batch}, {args.steps} steps, "
      f"rates over steps {args.warmup + 1}-{args.steps}, {os.cpu_count()} CPU core(s)\n"
    )
    print(measured_table(results))
    print("\nTrain loss per step:\n")
    print(loss_table(results))
    print()
  print("## Analytic: t5-base fine-tuning\n")
  print(analytic_tables(args.mfu, args.global_batch))


def _define_flags() -> None:
  flags.DEFINE_string("data_dir", "", "Preprocessed data; default: a synthetic set made in --out.")
  flags.DEFINE_string("devices", "1,2,4,8", "Fake CPU device counts, one run each.")
  flags.DEFINE_integer("processes", 2, "Also N processes x 1 device (0: skip).")
  flags.DEFINE_integer("steps", 12, "Train steps of each run.")
  flags.DEFINE_integer("warmup", 2, "First steps left out of the rates.")
  flags.DEFINE_integer("batch", 16, "Global batch, the same in every run.")
  flags.DEFINE_string("out", "", "Workdirs (default: a temporary folder).")
  flags.DEFINE_bool("analytic_only", False, "Only the analytic t5-base plan.")
  flags.DEFINE_float("mfu", 0.35, "Assumed model FLOPs utilisation.")
  flags.DEFINE_integer("global_batch", 128, "For steps per epoch in the plan.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
