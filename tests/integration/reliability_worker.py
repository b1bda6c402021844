"""Child side of tests/integration/test_reliability_train.py: training processes that the test kills with SIGKILL.

Every restart of a plain ``python -m alfsum_jax.main`` pays the imports again (seconds of CPU
on a small machine), so most training processes are forked from a ``multiprocessing`` fork
server that has imported ``alfsum_jax.train`` once (``PRELOAD``) and never touched JAX's
backend: each child is a fresh process that initialises JAX, builds, restores and compiles on
its own, exactly as ``main`` does, and is killed by pid. The test also kills one real
``python -m alfsum_jax.main`` process with the same config file.

``write_config`` writes that config file: configs/t5.py's smoke config, made smaller still (one
layer, one bucket length, so one train-step compile), no eval, a checkpoint every step, async
checkpoints on.
"""

from __future__ import annotations

import os
import sys

PRELOAD = ["alfsum_jax.train", "alfsum_jax.runner", "reliability_worker"]

CONFIG_FILE = '''"""Written by tests/integration/reliability_worker.py: the crash tests' training config."""
import importlib.util
import ml_collections

_spec = importlib.util.spec_from_file_location("t5_config_for_crash_tests", {t5_config!r})
_t5 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_t5)


def get_config(arg=None):
  c = _t5.get_config("smoke,data_dir={data_dir}")
  c.model.t5.update(dict(d_model=32, d_ff=64, d_kv=8, num_heads=2, num_layers=1, dropout_rate=0.1))
  c.data.source_buckets = (64,)
  c.data.target_buckets = (32,)
  c.evals = ml_collections.ConfigDict()
  c.progress_bar = False
  c.num_train_steps = {num_train_steps}
  c.checkpoint_every = {checkpoint_every}
  c.keep_checkpoints = {keep_checkpoints}
  c.log_every = {log_every}
  c.async_checkpoints = True
  return c
'''


def write_config(
  path: str,
  repo_root: str,
  data_dir: str,
  *,
  num_train_steps: int,
  checkpoint_every: int = 1,
  keep_checkpoints: int = 2,
  log_every: int = 1,
) -> str:
  with open(path, "w") as f:
    f.write(
      CONFIG_FILE.format(
        t5_config=os.path.join(repo_root, "configs", "t5.py"),
        data_dir=data_dir,
        num_train_steps=num_train_steps,
        checkpoint_every=checkpoint_every,
        keep_checkpoints=keep_checkpoints,
        log_every=log_every,
      )
    )
  return path


def load_config(path: str):
  """``get_config()`` of a config file, as ``--config path`` gives it."""
  from alfsum_jax import config_lib

  return config_lib.load_config_file(path)


def compilation_cache_env(cache_dir: str) -> dict:
  return {
    "JAX_COMPILATION_CACHE_DIR": cache_dir,
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
  }


def run_training(
  config_path: str,
  workdir: str,
  log_path: str,
  cache_dir: str,
  poison_step: int | None = None,
  step_seconds: float = 0.0,
):
  """The body of one training process (a fork-server child): train, output into ``log_path``.

  ``poison_step``: the loss weights of that step's batch are NaN (the test's NaN injection).
  ``step_seconds``: each batch is handed over that much later (slow steps, so that a signal
  sent after a step is logged lands before the run ends). A run stopped by SIGTERM / SIGINT
  exits with its code (143 / 130), as ``main`` does.
  """
  fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
  os.dup2(fd, 1)
  os.dup2(fd, 2)
  sys.stdout = os.fdopen(1, "w", buffering=1, closefd=False)
  sys.stderr = os.fdopen(2, "w", buffering=1, closefd=False)
  print(f"child {os.getpid()} starts", flush=True)
  import jax
  import numpy as np

  jax.config.update("jax_platforms", "cpu")  # bitwise comparisons are made on CPU
  jax.config.update("jax_compilation_cache_dir", cache_dir)  # jax was imported before: no env vars
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  from alfsum_jax import train

  config = load_config(config_path)
  if poison_step is not None:
    original = train.sharding.global_batch
    calls = [0]

    def poisoned(local, mesh):
      calls[0] += 1
      if calls[0] == poison_step:
        local = dict(
          local, decoder_loss_weights=np.full_like(local["decoder_loss_weights"], np.nan)
        )
      return original(local, mesh)

    train.sharding.global_batch = poisoned
  if step_seconds:
    import time

    handed_over = train.sharding.global_batch

    def slow(local, mesh):
      time.sleep(step_seconds)
      return handed_over(local, mesh)

    train.sharding.global_batch = slow
  try:
    train.train_and_evaluate(config, workdir)
  except train.NonFiniteLossError as e:
    print(f"NonFiniteLossError: {e}", flush=True)
    sys.exit(3)
  except train.TrainingInterrupted as e:
    print(e, flush=True)
    sys.exit(e.exit_code)
  print("TRAINING DONE", flush=True)
