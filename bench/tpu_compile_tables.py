r"""The compiled TPU tables of docs/SCALING.md: ``--mode=compile`` over models x topologies x strategies.

    ulimit -s unlimited   # libtpu's compiler needs it for rematerialised scans
    python bench/tpu_compile_tables.py --out bench/results/tpu_compile [--only base_pddl_v5e8,...]

Each entry is one ``alfsum_jax.aot.run`` (the same as ``python -m alfsum_jax.main
--mode=compile`` with that config); its JSON and Markdown go to ``--out/<entry>/compile/``
and an entry whose JSON exists is not compiled again. ``--tables`` prints the
collected Markdown of every finished entry.
"""

from __future__ import annotations

import glob
import json
import os
import time

from absl import app, flags

from alfsum_jax import aot, config_lib

# Every entry says its strategy in full (configs/t5.py's sizes bring defaults of their own).
_BF16_SCAN = {
  "model.t5.dtype": "bfloat16",
  "model.t5.scan_layers": True,
  "model.t5.remat": False,
  "mesh.data": -1,
  "mesh.fsdp": 1,
}
_FSDP = {"mesh.data": -1, "mesh.fsdp": -1}
_REMAT = {"model.t5.remat": True}
_SUMMARY_WORDS = 1383  # words in ALFRED train summaries (the RNN models' target vocabulary)
_PDDL_WORDS = 92

# name -> (config file:arg, topology, overrides, compile options)
_TRAIN = {"programs": ("train",)}
# The Table-1 rows on t5-base use the size=base preset's strategy (FSDP over every chip).
ENTRIES = {  # in the order they are compiled (the ones the docs lean on first)
  "base_pddl_v5e8": (
    "configs/t5.py:size=base,input=pddl,target=summary",
    "v5e:2x4",
    _BF16_SCAN,
    {"find_max_batch": True},
  ),
  "xl_pddl_v5e256_fsdp_remat": (
    "configs/t5.py:size=xl,input=pddl,target=summary",
    "v5e:16x16",
    {**_BF16_SCAN, **_FSDP, **_REMAT, "data.batch_size": 256},
    {},
  ),
  "large_pddl_v5e8_dp": (
    "configs/t5.py:size=large,input=pddl,target=summary",
    "v5e:2x4",
    _BF16_SCAN,
    _TRAIN,
  ),
  "large_pddl_v5e8_fsdp": (
    "configs/t5.py:size=large,input=pddl,target=summary",
    "v5e:2x4",
    {**_BF16_SCAN, **_FSDP},
    _TRAIN,
  ),
  "base_pddl_v5e8_fsdp": (
    "configs/t5.py:size=base,input=pddl,target=summary",
    "v5e:2x4",
    {**_BF16_SCAN, **_FSDP},
    _TRAIN,
  ),
  "xl_pddl_v5e8_fsdp_remat": (
    "configs/t5.py:size=xl,input=pddl,target=summary",
    "v5e:2x4",
    {**_BF16_SCAN, **_FSDP, **_REMAT},
    _TRAIN,
  ),
  "base_pddl_v4_8": (
    "configs/t5.py:size=base,input=pddl,target=summary",
    "v4:2x2x1",
    _BF16_SCAN,
    _TRAIN,
  ),
  "base_actions_v5e8_fsdp": (
    "configs/t5.py:size=base,input=actions,target=summary",
    "v5e:2x4",
    {**_BF16_SCAN, **_FSDP},
    {"programs": ("train",), "find_max_batch": True},
  ),
  "multimodal_pddl_summary_v5e8": (
    "configs/frames.py:input=pddl,target=summary",
    "v5e:2x4",
    {"model.rnn.dtype": "bfloat16"},
    {"vocab_size": _SUMMARY_WORDS, "source_vocab_size": _PDDL_WORDS, **_TRAIN},
  ),
  "frames_summary_v5e8": (
    "configs/frames.py:input=images,target=summary",
    "v5e:2x4",
    {"model.rnn.dtype": "bfloat16"},
    {"vocab_size": _SUMMARY_WORDS},
  ),
  "large_pddl_v5e8_fsdp_remat": (
    "configs/t5.py:size=large,input=pddl,target=summary",
    "v5e:2x4",
    {**_BF16_SCAN, **_FSDP, **_REMAT},
    _TRAIN,
  ),
  "large_actions_v5e8_fsdp": (
    "configs/t5.py:size=large,input=actions,target=summary",
    "v5e:2x4",
    {**_BF16_SCAN, **_FSDP},
    _TRAIN,
  ),
  "base_pddl_inst_v5e8_fsdp": (
    "configs/t5.py:size=base,input=pddl,target=instructions",
    "v5e:2x4",
    {**_BF16_SCAN, **_FSDP},
    _TRAIN,
  ),
  "xl_pddl_v5e8_fsdp": (
    "configs/t5.py:size=xl,input=pddl,target=summary",
    "v5e:2x4",
    {**_BF16_SCAN, **_FSDP},
    _TRAIN,
  ),
  "xl_pddl_v5e256_dp": (
    "configs/t5.py:size=xl,input=pddl,target=summary",
    "v5e:16x16",
    {**_BF16_SCAN, "data.batch_size": 256},
    _TRAIN,
  ),
  "xl_pddl_v5e256_fsdp": (
    "configs/t5.py:size=xl,input=pddl,target=summary",
    "v5e:16x16",
    {**_BF16_SCAN, **_FSDP, "data.batch_size": 256},
    _TRAIN,
  ),
  "xl_actions_v5e256_fsdp_remat": (
    "configs/t5.py:size=xl,input=actions,target=summary",
    "v5e:16x16",
    {**_BF16_SCAN, **_FSDP, **_REMAT, "data.batch_size": 256},
    _TRAIN,
  ),
  "base_actions_inst_v5e8_fsdp": (
    "configs/t5.py:size=base,input=actions,target=instructions",
    "v5e:2x4",
    {**_BF16_SCAN, **_FSDP},
    _TRAIN,
  ),
  "base_actions_v4_8_fsdp": (
    "configs/t5.py:size=base,input=actions,target=summary",
    "v4:2x2x1",
    {**_BF16_SCAN, **_FSDP},
    _TRAIN,
  ),
  "base_pddl_inst_v4_8_fsdp": (
    "configs/t5.py:size=base,input=pddl,target=instructions",
    "v4:2x2x1",
    {**_BF16_SCAN, **_FSDP},
    _TRAIN,
  ),
  "base_actions_inst_v4_8_fsdp": (
    "configs/t5.py:size=base,input=actions,target=instructions",
    "v4:2x2x1",
    {**_BF16_SCAN, **_FSDP},
    _TRAIN,
  ),
}


def config_of(name: str):
  path_arg, topology, overrides, compile_options = ENTRIES[name]
  config = config_lib.load_config_file(path_arg)
  config.data.data_dir = "/nonexistent"  # vocabulary sizes from the config: no data needed
  config.update_from_flattened_dict(overrides)
  config.compile.topology = topology
  config.compile.update(compile_options)
  return config


def summary(out: str) -> str:
  """One row per compiled program of every finished entry (per chip figures)."""
  lines = [
    "| entry | topology | mesh | program | global batch | peak GiB | HBM | TFLOP | analytic TFLOP "
    "| GB accessed | roofline ms | epoch min |",
    "|---|---|---|---|---|---|---|---|---|---|---|---|",
  ]
  for name in ENTRIES:
    [path] = glob.glob(os.path.join(out, name, "compile", "*.json")) or [None]
    if path is None:
      continue
    with open(path) as fh:
      r = json.load(fh)
    mesh = "x".join(f"{k}={v}" for k, v in r["mesh"].items())
    for p in r["programs"]:
      roof = p["roofline"]
      fit = "FITS" if roof.get("fits") else "DOES NOT FIT"
      step = f"{roof['step_s'] * 1e3:.1f}" if roof.get("step_s") else "-"
      epoch = f"{r['epoch_s'] / 60:.1f}" if p["name"] == "train" and r.get("epoch_s") else "-"
      analytic = f"{p['analytic_flops'] / 1e12:.3f}" if p["analytic_flops"] else "-"
      lines.append(
        f"| {name} | {r['topology']} | {mesh} | {p['name']} | {p['global_batch']} | "
        f"{p['memory']['total'] / 2**30:.2f} | {fit} | {p['flops'] / 1e12:.3f} | {analytic} | "
        f"{p['bytes'] / 1e9:.1f} | {step} | {epoch} |"
      )
  return "\n".join(lines)


def main(argv):
  del argv
  f = flags.FLAGS
  if f.summary:
    print(summary(f.out))
    return
  if f.tables:
    for path in sorted(glob.glob(os.path.join(f.out, "*", "compile", "*.md"))):
      print(f"#### {path.split(os.sep)[-3]}\n")
      with open(path) as fh:
        print(fh.read())
    return
  if not aot.stack_is_unlimited():
    raise SystemExit("run under `ulimit -s unlimited` (libtpu compiles rematerialised scans)")
  names = f.only.split(",") if f.only else list(ENTRIES)
  for name in names:
    workdir = os.path.join(f.out, name)
    if glob.glob(os.path.join(workdir, "compile", "*.json")):
      print(f"{name}: done before")
      continue
    start = time.perf_counter()
    try:
      aot.run(config_of(name), workdir)
    except Exception as e:  # one failed entry must not stop the others; it is recorded
      os.makedirs(workdir, exist_ok=True)
      with open(os.path.join(workdir, "error.json"), "w") as fh:
        json.dump({"entry": name, "error": f"{type(e).__name__}: {e}"}, fh, indent=1)
      print(f"{name}: FAILED {type(e).__name__}: {e}")
    print(f"{name}: {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
  flags.DEFINE_string("out", "bench/results/tpu_compile", "Folder of the entries' outputs.")
  flags.DEFINE_string("only", "", "Comma-separated entry names (default: all).")
  flags.DEFINE_bool("tables", False, "Print the finished entries' Markdown tables and exit.")
  flags.DEFINE_bool("summary", False, "Print one summary table of the finished entries and exit.")
  app.run(main)
