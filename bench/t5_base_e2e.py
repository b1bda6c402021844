r"""The paper's model size end to end on this CPU: a t5-base-shaped checkpoint in, trained, evaluated, out.

    python bench/t5_base_e2e.py --work /tmp/t5_base_e2e [--steps 8] [--data_dir data/alfred]

1. A transformers ``T5ForConditionalGeneration`` with t5-base's config (random
   weights: no pretrained weights are reachable offline) saved with
   ``save_pretrained``.
2. ``python -m alfsum_jax.main`` fine-tunes it through ``init_from=<that dir>``
   (``configs/t5.py:init_from=...,size=base``: bf16 compute, f32 params, scanned layers) on real
   ALFRED PDDL -> summary for a few steps, with a final eval on valid_seen.
3. ``--mode=eval`` on the run.
4. The trained params go back out with ``t5_hf.save_pretrained``; transformers
   loads them and its logits are compared with ours on a validation batch.

Prints a table: wall time of each stage, train step time, peak memory of each
process (``resource.getrusage`` of the children) and the export's logit parity.
"""

from __future__ import annotations

import dataclasses
import json
import os
import resource
import subprocess
import sys
import time

from absl import app, flags
import numpy as np
import torch
import transformers

from alfsum_jax import config_lib, experiment
from alfsum_jax.models import t5, t5_hf

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(REPO), "shared", "alfred")
T5_BASE = dict(
  vocab_size=32128, d_model=768, d_kv=64, d_ff=3072, num_layers=12, num_heads=12,
  feed_forward_proj="relu", tie_word_embeddings=True,
)  # fmt: skip


def _child(cmd: list[str], env: dict) -> tuple[float, float, str]:
  """Runs ``cmd``; returns (wall s, the peak RSS in GiB of any child so far, output)."""
  start = time.perf_counter()
  proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, check=False)
  wall = time.perf_counter() - start
  if proc.returncode:
    raise SystemExit(
      f"{cmd} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    )
  peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
  return wall, peak, proc.stdout


def main(argv):
  del argv
  f = flags.FLAGS
  os.makedirs(f.work, exist_ok=True)
  env = dict(os.environ, HF_HUB_OFFLINE="1", JAX_PLATFORMS="cpu", PYTHONPATH=REPO)
  rows = []
  hf_dir = os.path.join(f.work, "t5-base-random")
  if not os.path.exists(os.path.join(hf_dir, "config.json")):
    start = time.perf_counter()
    torch.manual_seed(0)
    model = transformers.T5ForConditionalGeneration(transformers.T5Config(**T5_BASE))
    model.save_pretrained(hf_dir)
    rows.append(("save_pretrained t5-base (random weights)", time.perf_counter() - start, None))
  data_dir = f.data_dir or os.path.join(f.work, "alfred")
  if not os.path.exists(os.path.join(data_dir, "manifest.json")):
    wall, peak, _ = _child(
      [sys.executable, "-m", "alfsum_jax.data.preprocess", "--alfred_root",
       os.path.join(SHARED, "json_2.1.0-train-valid_seen.tar.xz"), "--split_file",
       os.path.join(SHARED, "oct21.json"), "--out", data_dir],
      env,
    )  # fmt: skip
    rows.append(("preprocess real ALFRED", wall, peak))
  arg = f"init_from={hf_dir},size=base,tokenizer=spm,data_dir={data_dir}"
  common = [
    "--config", f"configs/t5.py:{arg}", "--workdir", os.path.join(f.work, "run"),
    "--config.progress_bar=False", f"--config.data.batch_size={f.batch}",
    "--config.evals.valid_seen.max_examples=16", "--config.log_every=1",
    # random t5-base weights of 32,128 ids with the dataset's SentencePiece (no t5 tokenizer offline)
    "--config.data.check_vocab=False",
    # one bucket per input, so that every step runs the same compiled program
    "--config.data.source_buckets=(128,)", "--config.data.target_buckets=(48,)",
  ]  # fmt: skip
  wall, peak, out = _child(
    [sys.executable, "-m", "alfsum_jax.main", *common, f"--config.num_train_steps={f.steps}",
     f"--config.checkpoint_every={f.steps}"],
    env,
  )  # fmt: skip
  rows.append((f"train {f.steps} steps + final eval (16 examples)", wall, peak))
  with open(os.path.join(f.work, "run", "metrics.jsonl")) as fh:
    logged = [json.loads(line) for line in fh]
  step_s = [1 / r["train/steps_per_sec"] for r in logged if "train/steps_per_sec" in r]
  losses = [r["train/loss"] for r in logged if "train/loss" in r]
  wall, peak, _ = _child(
    [sys.executable, "-m", "alfsum_jax.main", *common, "--mode=eval",
     "--config.eval_split=valid_seen"],
    env,
  )  # fmt: skip
  rows.append(("eval mode (dedup valid_seen, greedy)", wall, peak))
  with open(os.path.join(f.work, "run", "eval", "metrics_valid_seen_dedup_greedy.json")) as fh:
    eval_metrics = json.load(fh)

  # Export: the trained params out with save_pretrained, back in with transformers.
  start = time.perf_counter()
  config = config_lib.load_config_file(f"configs/t5.py:{arg}")
  config.data.batch_size = f.batch
  exp, variables, step = experiment.load_for_inference(config, os.path.join(f.work, "run"))
  export_dir = os.path.join(f.work, "exported")
  t5_hf.save_pretrained(exp.module.config, variables["params"], export_dir)
  rows.append(("export with save_pretrained", time.perf_counter() - start, None))
  reloaded = transformers.T5ForConditionalGeneration.from_pretrained(export_dir).eval()
  batch = exp.dummy_batch(2)
  rng = np.random.default_rng(0)
  batch["encoder_input_tokens"] = rng.integers(3, 4000, batch["encoder_input_tokens"].shape).astype(
    np.int32
  )
  batch["decoder_input_tokens"] = rng.integers(3, 4000, batch["decoder_input_tokens"].shape).astype(
    np.int32
  )
  f32 = t5.T5(dataclasses.replace(exp.module.config, dtype=np.float32, fast_matmul=False))
  ours = np.asarray(f32.apply(variables, batch, deterministic=True))
  with torch.no_grad():
    theirs = reloaded(
      input_ids=torch.from_numpy(batch["encoder_input_tokens"]).long(),
      attention_mask=torch.from_numpy(batch["encoder_input_tokens"] != 0).long(),
      decoder_input_ids=torch.from_numpy(batch["decoder_input_tokens"]).long(),
    ).logits.numpy()
  diff = float(np.max(np.abs(ours - theirs)))
  scale = float(np.max(np.abs(theirs)))

  print(
    f"\nt5-base-shaped end to end on {os.cpu_count()} CPUs ({exp.module.config.dtype.name} compute)\n"
  )
  print("| stage | wall s | peak RSS GiB |\n|---|---|---|")
  for name, wall, peak in rows:
    print(f"| {name} | {wall:.1f} | {'' if peak is None else f'{peak:.2f}'} |")
  print(
    f"\ntrain: {len(step_s)} steps of {f.batch} examples, step time median of steps 2-"
    f"{len(step_s)} {np.median(step_s[1:]):.2f} s (first, with compile: {step_s[0]:.1f} s); loss "
    f"{losses[0]:.3f} -> {losses[-1]:.3f}; checkpoint step {step}\n"
    f"eval: {eval_metrics['num_examples']} examples, loss {eval_metrics['loss']:.3f}, "
    f"R-L F1 {eval_metrics['single/rougeL_f1']:.3f}\n"
    f"export: transformers' logits of the exported checkpoint vs ours (float32): max |diff| "
    f"{diff:.2e} (logit scale {scale:.1f})"
  )


if __name__ == "__main__":
  flags.DEFINE_string("work", "/tmp/t5_base_e2e", "Working folder (checkpoints, data).")
  flags.DEFINE_string("data_dir", "", "Preprocessed ALFRED (default: preprocess into --work).")
  flags.DEFINE_integer("steps", 8, "Train steps.")
  flags.DEFINE_integer("batch", 8, "Global batch.")
  app.run(main)
