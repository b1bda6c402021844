"""The training loop: state init / resume, periodic eval, checkpoints, metric writers.

``train_and_evaluate(config, workdir)`` is what ``main --mode=train`` and the
notebooks call. Resume order (big_vision's): a checkpoint in ``workdir``, then
``config.resume`` (another run's workdir: state and data iterator), then
``config.init_from`` (params only: a Hugging Face T5 directory / hub id, or
another run's workdir), then scratch.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import socket
import time
from typing import Any

import jax
import ml_collections
import numpy as np
import tqdm

from alfsum_jax import (
  checkpointing,
  config_lib,
  evaluation,
  flops,
  metric_writers,
  optim,
  sharding,
  steps,
)
from alfsum_jax.data import pipeline
from alfsum_jax.models import registry


class NonFiniteLossError(FloatingPointError):
  pass


@dataclasses.dataclass
class Experiment:
  """Everything built from a config before the first step."""

  config: ml_collections.ConfigDict
  module: Any
  spec: pipeline.PipelineSpec
  source_tok: Any
  target_tok: Any
  mesh: Any
  pretrained_params: Any = None


def check_workdir(workdir: str, min_free_bytes: int = 50 * 2**20) -> None:
  """Fails at start, not at the first checkpoint, on an unwritable or full workdir."""
  try:
    os.makedirs(workdir, exist_ok=True)
    # one probe per process: the processes of a multi-process run share the workdir
    probe = os.path.join(workdir, f".write_probe.{socket.gethostname()}.{os.getpid()}")
    with open(probe, "w") as f:
      f.write("ok")
    os.remove(probe)
  except OSError as e:
    raise OSError(f"workdir {workdir!r} is not writable: {e.strerror or e}") from None
  free = shutil.disk_usage(workdir).free
  if free < min_free_bytes:
    raise OSError(
      f"workdir {workdir!r} has only {free / 2**20:.1f} MiB free; need >= {min_free_bytes / 2**20:.0f} MiB"
    )


def build_experiment(config: ml_collections.ConfigDict) -> Experiment:
  from alfsum_jax.data import tokenizers

  config_lib.validate_config(config)  # impossible values fail here, named, not after compiling
  name = config.model.name
  data = config.data
  uses_text = name in registry.USES_TEXT_SOURCE
  if uses_text and not data.source_view:
    raise ValueError(f"model {name!r} reads text: set data.source_view")
  spec = pipeline.PipelineSpec(
    source_view=data.source_view if uses_text else None,
    target_view=data.target_view,
    source_buckets=tuple(data.source_buckets),
    target_buckets=tuple(data.target_buckets),
    batch_size=data.batch_size,
    dedup_eval=data.dedup_eval,
    frame_buckets=tuple(data.frame_buckets) if name in registry.USES_FRAMES else (),
    length_grouping=data.get("length_grouping", 0),  # configs saved before these keys existed
    read_threads=data.get("read_threads", pipeline.PipelineSpec.read_threads),
    prefetch_batches=data.get("prefetch_batches", pipeline.PipelineSpec.prefetch_batches),
  )
  pretrained, t5_cfg = None, None
  init_from = config.init_from
  target_tok = tokenizers.load_tokenizer(data.target_tokenizer, data.data_dir)
  source_tok = (
    tokenizers.load_tokenizer(data.source_tokenizer, data.data_dir) if uses_text else None
  )
  if name.startswith("t5") and init_from and _is_hf_checkpoint(init_from):
    from alfsum_jax.models import t5_hf

    t5_cfg, pretrained = t5_hf.from_pretrained(
      init_from, **registry.t5_runtime_overrides(config.model.t5)
    )
  if (
    name.startswith("t5")
    and source_tok is not None
    and source_tok.vocab_size != target_tok.vocab_size
  ):
    raise ValueError(
      "T5 shares one vocabulary: data.source_tokenizer and data.target_tokenizer must match"
    )
  module = registry.build_model(
    config, target_tok.vocab_size, source_tok.vocab_size if source_tok is not None else None, t5_cfg
  )
  if t5_cfg is not None and t5_cfg.vocab_size < target_tok.vocab_size:
    raise ValueError(
      f"{init_from}: model vocabulary {t5_cfg.vocab_size} < tokenizer's {target_tok.vocab_size}"
    )
  mesh = sharding.make_mesh(config.mesh.data, config.mesh.fsdp)
  return Experiment(config, module, spec, source_tok, target_tok, mesh, pretrained)


def _is_hf_checkpoint(path: str) -> bool:
  if os.path.isdir(path):
    # A run's workdir has a config.json too (the run's config): its checkpoints/ tells them apart.
    return os.path.exists(os.path.join(path, "config.json")) and not os.path.isdir(
      os.path.join(path, "checkpoints")
    )
  return not os.path.exists(path) and "/" in path  # a hub id like google-t5/t5-base


def dummy_batch(exp: Experiment, rows: int) -> dict[str, np.ndarray]:
  """A batch of the model's keys with the smallest bucket shapes (init / compile)."""
  s, t = exp.spec.source_buckets[0], exp.spec.target_buckets[0]
  batch = {
    "decoder_input_tokens": np.zeros((rows, t), np.int32),
    "decoder_target_tokens": np.ones((rows, t), np.int32),
    "decoder_loss_weights": np.ones((rows, t), np.float32),
    "example_valid": np.ones((rows,), bool),
  }
  if exp.spec.source_view is not None:
    batch["encoder_input_tokens"] = np.ones((rows, s), np.int32)
  if exp.config.model.name in registry.USES_FRAMES:
    f = exp.config.data.frame_buckets[0]
    batch["encoder_features"] = np.zeros(
      (rows, f, 7, 7, exp.config.data.feature_channels), np.float16
    )
    batch["encoder_feature_mask"] = np.ones((rows, f), bool)
  return batch


def batch_maps(exp: Experiment, split: str) -> list:
  """Per-process batch transforms: frame features for the models that read them."""
  if not exp.spec.frame_buckets:
    return []
  from alfsum_jax.data import frames

  return [frames.AddFrames(exp.config.data.data_dir, split)]


def _state_and_shardings(exp: Experiment, tx, rng):
  batch = dummy_batch(exp, 1)
  params = exp.pretrained_params

  def init_fn(rng):
    return steps.init_state(exp.module, tx, batch, rng, params=params)

  abstract = jax.eval_shape(init_fn, rng)
  shardings = sharding.state_shardings(abstract, exp.mesh)
  return init_fn, abstract, shardings


def _restore_params_from_run(path: str, state, shardings):
  abstract = checkpointing.abstract_like(state.params, shardings.params)
  return state.replace(params=checkpointing.restore_params(path, abstract))


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
  """Trains ``config.num_train_steps`` steps; returns the final eval metrics."""
  config_lib.validate_config(config)  # before the workdir is created or anything compiles
  check_workdir(workdir)
  exp = build_experiment(config)
  is_main = jax.process_index() == 0
  tx, lr_fn = optim.make_optimizer(config.optimizer, config.num_train_steps)
  rng = jax.random.PRNGKey(config.seed)
  init_rng, train_rng = jax.random.split(rng)
  init_fn, abstract_state, state_shardings = _state_and_shardings(exp, tx, init_rng)
  batch_sharding = sharding.batch_sharding(exp.mesh)
  repl = sharding.replicated(exp.mesh)

  train_ds = pipeline.train_dataset(
    config.data.data_dir,
    exp.spec,
    exp.source_tok,
    exp.target_tok,
    seed=config.seed,
    process_index=jax.process_index(),
    process_count=jax.process_count(),
    batch_maps=batch_maps(exp, "train"),
  )
  train_iter = iter(train_ds)

  manager = checkpointing.make_manager(
    workdir, keep=config.keep_checkpoints, async_save=config.async_checkpoints
  )
  abstract_with_sharding = checkpointing.abstract_like(abstract_state, state_shardings)
  origin = "scratch"
  if manager.latest_step() is not None:
    _, state, data_state = checkpointing.restore(manager, abstract_with_sharding)
    train_iter.set_state(data_state)
    origin = f"resumed {workdir} at step {int(state.step)}"
  elif config.resume:
    other = checkpointing.make_manager(config.resume, async_save=False)
    _, state, data_state = checkpointing.restore(other, abstract_with_sharding)
    train_iter.set_state(data_state)
    origin = f"resumed from {config.resume} at step {int(state.step)}"
  else:
    state = jax.jit(init_fn, out_shardings=state_shardings)(init_rng)
    if exp.pretrained_params is not None:
      origin = f"init_from {config.init_from} (Hugging Face T5)"
    elif config.init_from:
      state = _restore_params_from_run(config.init_from, state, state_shardings)
      origin = f"init_from {config.init_from} (params of another run)"

  writer = metric_writers.MetricWriter(workdir, enabled=is_main)
  if is_main:
    with open(os.path.join(workdir, "config.json"), "w") as f:
      f.write(config.to_json_best_effort(indent=1))
  config_json = checkpointing.config_to_json(config)

  train_step = jax.jit(
    steps.make_train_step(
      exp.module,
      tx,
      loss_cfg=loss_config(config),
      accum_steps=config.accum_steps,
      learning_rate_fn=lr_fn,
    ),
    in_shardings=(state_shardings, batch_sharding, repl),
    out_shardings=(state_shardings, repl),
    donate_argnums=0,
  )
  evaluator = evaluation.Evaluator(exp, config, batch_sharding, repl)

  start_step = int(state.step)
  num_steps = config.num_train_steps
  n_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(abstract_state.params)))
  if is_main:
    print(
      f"model {config.model.name}: {n_params:,} params; {origin}; mesh {dict(exp.mesh.shape)}; "
      f"{jax.device_count()} {jax.devices()[0].platform} device(s), {jax.process_count()} process(es)"
    )
  peak = config.peak_flops_per_device * jax.device_count() if config.peak_flops_per_device else 0.0

  run_start = time.time()
  last_good = {"step": start_step}
  final_metrics: dict = {}
  bar = tqdm.tqdm(
    total=num_steps,
    initial=start_step,
    desc="train",
    unit="step",
    dynamic_ncols=True,
    disable=not is_main or not config.progress_bar,
  )
  window_start, window_steps, window_tokens, window_examples, window_flops = (
    time.perf_counter(),
    0,
    0.0,
    0,
    0.0,
  )
  pending = []
  step = start_step
  try:
    while step < num_steps:
      local = next(train_iter)
      gbatch = sharding.global_batch(steps.model_inputs(local), exp.mesh)
      state, metrics = train_step(state, gbatch, train_rng)
      step += 1
      bar.update(1)
      window_steps += 1
      window_examples += int(local["example_valid"].sum()) * jax.process_count()
      window_tokens += (
        float(
          local["decoder_loss_weights"].sum() + (local["encoder_input_tokens"] != 0).sum()
          if "encoder_input_tokens" in local
          else local["decoder_loss_weights"].sum()
        )
        * jax.process_count()
      )
      window_flops += flops.train_step_flops(exp.module, {k: v.shape for k, v in gbatch.items()})
      pending.append(metrics)
      is_last = step == num_steps or (
        step % config.log_every == 0 and _out_of_time(config, run_start)
      )
      if step % config.log_every == 0 or is_last:
        fetched = jax.device_get(pending)
        pending = []
        _check_finite(fetched, step - len(fetched) + 1, manager, last_good)
        elapsed = time.perf_counter() - window_start
        scalars = {k: float(np.mean([m[k] for m in fetched])) for k in fetched[-1]}
        scalars.update(
          {
            "steps_per_sec": window_steps / elapsed,
            "examples_per_sec": window_examples / elapsed,
            "tokens_per_sec": window_tokens / elapsed,
            "tflops_per_sec": window_flops / elapsed / 1e12,
          }
        )
        if peak:
          scalars["mfu"] = window_flops / elapsed / peak
        writer.write_scalars(step, scalars, prefix="train/")
        bar.set_postfix(loss=f"{scalars['loss']:.3f}", acc=f"{scalars['accuracy']:.3f}")
        window_start, window_steps, window_tokens, window_examples, window_flops = (
          time.perf_counter(),
          0,
          0.0,
          0,
          0.0,
        )
      if (
        step % config.checkpoint_every == 0 or is_last
      ):  # saved before eval: a failed eval loses no steps
        if pending:  # never save a non-finite state; the metrics stay pending for the next log line
          _check_finite(jax.device_get(pending), step - len(pending) + 1, manager, last_good)
        checkpointing.save(manager, step, state, train_iter.get_state(), config_json, force=is_last)
        last_good["step"] = step
      if (config.eval_every and step % config.eval_every == 0) or is_last:
        final_metrics = evaluator.run_all(state.variables, step, writer)
      if is_last:
        break
  finally:
    bar.close()
    manager.wait_until_finished()
    writer.close()
  if is_main:
    metric_writers.plot_curves(workdir)
  return final_metrics


def _out_of_time(config: ml_collections.ConfigDict, run_start: float) -> bool:
  """``max_train_seconds`` reached (decided by process 0 so that all processes stop together)."""
  if not config.get("max_train_seconds"):
    return False
  over = np.asarray(time.time() - run_start >= config.max_train_seconds)
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils

    over = multihost_utils.broadcast_one_to_all(over)
  return bool(over)


def _check_finite(fetched: list[dict], first_step: int, manager, last_good: dict) -> None:
  for i, m in enumerate(fetched):
    if not np.isfinite(m["loss"]) or not np.isfinite(m["grad_norm"]):
      manager.wait_until_finished()
      raise NonFiniteLossError(
        f"non-finite loss {m['loss']} / grad norm {m['grad_norm']} at step {first_step + i}; "
        f"training stopped. The last good checkpoint is step {last_good['step']} "
        f"(in {manager.directory}); lower the learning rate or enable grad clipping."
      )


def loss_config(config: ml_collections.ConfigDict) -> steps.LossConfig:
  return steps.LossConfig(
    label_smoothing=config.loss.label_smoothing,
    z_loss=config.loss.z_loss,
    loss_normalizing_factor=config.loss.normalizing_factor or None,
  )


def load_for_inference(config: ml_collections.ConfigDict, workdir: str, step: int | None = None):
  """``(experiment, variables, step)`` of a trained run (or a Hugging Face T5 via init_from).

  ``variables`` is ``{'params': ..., **model_state}``, what decoding and eval take.
  """
  exp = build_experiment(config)
  manager = checkpointing.make_manager(workdir, async_save=False)
  if manager.latest_step() is None and exp.pretrained_params is not None:
    return exp, {"params": exp.pretrained_params}, 0
  tx, _ = optim.make_optimizer(config.optimizer, config.num_train_steps)
  _, abstract, shardings = _state_and_shardings(exp, tx, jax.random.PRNGKey(0))
  restored_step, state, _ = checkpointing.restore(
    manager, checkpointing.abstract_like(abstract, shardings), step
  )
  return exp, state.variables, restored_step


def summarize_metrics_json(metrics: dict) -> str:
  return json.dumps(
    {k: v for k, v in metrics.items() if isinstance(v, (int, float, str))}, indent=1
  )
