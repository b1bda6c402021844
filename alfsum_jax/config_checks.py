"""Checking a config's values before anything is built, compiled or written.

:func:`validate_config` catches what would otherwise fail late (at the first
step, after compiling, at the first checkpoint) or silently: non-positive sizes
and intervals, a batch that does not split over the devices / processes /
accumulation steps, bucket lengths that do not increase, unknown views, models,
sizes, optimizers or dtypes, a mesh that does not fit the devices. Every
problem is listed in one :class:`ConfigError`, each named by its dotted key.
Keys a config does not have are skipped (configs saved by older runs).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import ml_collections

from alfsum_jax import backends, optim, sharding
from alfsum_jax.data import mixture, pipeline, pretrain, qa_shards, stepwise, views
from alfsum_jax.data.pretrain import SPAN_CORRUPTION, TEXT_VIEW
from alfsum_jax.models import registry, t5


class ConfigError(ValueError):
  """Config values that cannot run, each named by its dotted key (``config.data.batch_size``)."""


_MISSING = object()


def _is_int(value) -> bool:
  return isinstance(value, int) and not isinstance(value, bool)


class _Checks:
  """The problems found in one config, and the checks that find them."""

  def __init__(self, config: ml_collections.ConfigDict):
    self.config, self.problems = config, []

  def get(self, dotted: str) -> Any:
    node = self.config
    for part in dotted.split("."):
      try:
        node = node[part]
      except (KeyError, TypeError, AttributeError):
        return _MISSING
    return node

  def bad(self, key: str, value, message: str) -> None:
    self.problems.append(f"config.{key}={value!r}: {message}")

  def int_at_least(self, key: str, low: int) -> int | None:
    value = self.get(key)
    if value is _MISSING:
      return None
    if not _is_int(value) or value < low:
      self.bad(key, value, f"expected an integer >= {low}")
      return None
    return value

  def number_in(self, key: str, low, high, *, low_open=False, high_open=True) -> None:
    value = self.get(key)
    if value is _MISSING:
      return
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    ok = (
      ok
      and (value > low if low_open else value >= low)
      and (value < high if high_open else value <= high)
    )
    if not ok:
      lo, hi = "(" if low_open else "[", ")" if high_open else "]"
      self.bad(key, value, f"expected a finite number in {lo}{low}, {high}{hi}")

  def one_of(self, key: str, allowed, *, allow_empty=False) -> None:
    value = self.get(key)
    if value is _MISSING or (allow_empty and not value):
      return
    if value not in allowed:
      self.bad(key, value, f"expected one of {sorted(allowed)}")

  def buckets(self, key: str) -> None:
    value = self.get(key)
    if value is _MISSING:
      return
    items = list(value) if isinstance(value, list | tuple) else None
    if not items or not all(map(_is_int, items)) or items != sorted(set(items)) or items[0] < 2:
      self.bad(key, value, "expected strictly increasing integer lengths >= 2, e.g. (32, 64, 128)")


def _loop_and_batch(c: _Checks, device_count: int, process_count: int) -> None:
  for key in ("num_train_steps", "log_every", "checkpoint_every", "keep_checkpoints"):
    c.int_at_least(key, 1)
  for key in (
    "eval_every", "seed", "data.length_grouping", "data.read_threads", "data.prefetch_batches",
  ):  # fmt: skip
    c.int_at_least(key, 0)
  accum = c.int_at_least("accum_steps", 1) or 1
  batch = c.int_at_least("data.batch_size", 1)
  if batch is None:
    return
  if batch % device_count:
    c.bad(
      "data.batch_size",
      batch,
      f"not divisible by the {device_count} devices (each holds an equal slice)",
    )
  if batch % process_count:
    c.bad("data.batch_size", batch, f"not divisible by the {process_count} processes")
  if batch % accum:
    c.bad("data.batch_size", batch, f"not divisible by accum_steps={accum}")


def _model_and_data(c: _Checks) -> None:
  name = c.get("model.name")
  c.one_of("model.name", registry.MODELS)
  c.one_of("model.kernels", backends.KERNELS)
  c.buckets("data.target_buckets")
  c.one_of("data.target_view", pipeline.TARGET_VIEWS)
  c.one_of("data.retrieval", views.RETRIEVALS)
  fam = registry.FAMILIES.get(name) if isinstance(name, str) else None
  if (
    fam is not None and fam.reads_text and not (fam.text_optional and not c.get("data.source_view"))
  ):
    c.buckets("data.source_buckets")
    c.one_of("data.source_view", pipeline.SOURCE_VIEWS)
  else:
    c.one_of("data.source_view", pipeline.SOURCE_VIEWS, allow_empty=True)
  if fam is None:
    return
  _task(c, fam)
  if fam.reads_frames:
    c.buckets("data.frame_buckets")
    c.int_at_least("data.feature_channels", 1)
  if fam.uses_t5:
    _t5_block(c)
  if fam.name != "t5":
    _rnn_block(c, fam)


def _task(c: _Checks, fam: registry.Family) -> None:
  """A QA / joint task's prompt is text: the model must read text, and 'none' needs frames."""
  task, view = c.get("data.task"), c.get("data.source_view")
  view = "" if view is _MISSING else view
  if task not in (_MISSING, "summary") and not fam.reads_text:
    c.bad(
      "data.task", task, f"the question is text, and model {fam.name!r} reads frames only: use "
      "model.name 'multimodal' or 't5_multimodal' (frames + the question: "
      "configs/frames.py:model=multimodal,task=qa)",
    )  # fmt: skip
  elif task not in (_MISSING, "summary") and fam.text_optional and not view:
    c.bad(
      "data.source_view", view, f"model {fam.name!r} reads no text without a source view, but "
      f"data.task={task!r} asks a question: set it to '{qa_shards.NO_CONTEXT}' (the question "
      "alone) or a context view such as 'pddl'",
    )  # fmt: skip
  if task == SPAN_CORRUPTION:
    _span_corruption(c, fam)
  if task == mixture.MIXTURE:
    _mixture(c)
  if task == stepwise.STEPWISE:
    _stepwise(c, fam)
  if view == qa_shards.NO_CONTEXT and not fam.reads_frames:
    c.bad(
      "data.source_view", view, f"the prompt without a text context is for models that read "
      f"frames; model {fam.name!r} would see no trajectory: give it a context view "
      f"({', '.join(qa_shards.TEXT_CONTEXT_VIEWS)})",
    )  # fmt: skip


def _span_corruption(c: _Checks, fam: registry.Family) -> None:
  """Pretraining (data.pretrain): a T5 on texts only, no eval (its targets are dropped spans)."""
  if fam.name != "t5":
    c.bad("model.name", fam.name, f"data.task={SPAN_CORRUPTION!r} pretrains a text T5: use 't5'")
  for key in ("data.source_view", "data.target_view"):
    if c.get(key) != TEXT_VIEW:
      c.bad(key, c.get(key), f"data.task={SPAN_CORRUPTION!r} reads and writes {TEXT_VIEW!r}")
  evals = c.get("evals")
  if evals not in (_MISSING, None) and len(evals):
    c.bad(
      "evals", sorted(evals), f"data.task={SPAN_CORRUPTION!r} has no references to score "
      "against: set --config.evals to an empty dict (configs/pretrain.py does)",
    )  # fmt: skip
  c.number_in("data.noise_density", 0, 1, low_open=True)
  if c.get("data.mean_span") is not _MISSING:
    c.number_in("data.mean_span", 1, 1000)
  views = c.get("data.pretrain_views")
  if views is not _MISSING:
    try:
      pretrain.check_views(views)
    except (TypeError, ValueError) as e:
      c.bad("data.pretrain_views", views, str(e))


def _mixture(c: _Checks) -> None:
  """Multi-task (data.mixture): valid rows and repeats; every eval scores one of the rows."""
  rows, repeats = c.get("data.mixture_rows"), c.get("data.mixture_repeats")
  try:
    mixture.check_rows(rows, repeats)
  except (TypeError, ValueError) as e:
    c.bad("data.mixture_rows", rows, str(e))
    rows = ()
  context = c.get("data.mixture_context")
  if context is not _MISSING and rows:
    try:
      mixture.check_context(rows, context)
    except ValueError as e:
      c.bad("data.mixture_context", context, str(e))
  evals = c.get("evals")
  for name, ecfg in ({} if evals in (_MISSING, None) else evals).items():
    if ecfg.get("row") not in rows:
      c.bad(
        f"evals.{name}.row", ecfg.get("row"), f"a multi-task model is scored one row at a "
        f"time: one of {tuple(rows)}",
      )  # fmt: skip


def _stepwise(c: _Checks, fam: registry.Family) -> None:
  """Step-wise instructions (data.stepwise): a text T5 reading marked plans."""
  if fam.name != "t5":
    c.bad("model.name", fam.name, f"data.task={stepwise.STEPWISE!r} reads plans: use 't5'")
  if c.get("data.step_context") is not _MISSING:
    c.one_of("data.step_context", stepwise.CONTEXTS)
  views = {"data.source_view": mixture.SOURCE_VIEW, "data.target_view": mixture.TARGET_VIEW}
  for key, want in views.items():
    if c.get(key) != want:
      c.bad(
        key, c.get(key), f"data.task={stepwise.STEPWISE!r} reads {mixture.SOURCE_VIEW!r} (a "
        f"marked plan) and writes {mixture.TARGET_VIEW!r} (that step's instruction)",
      )  # fmt: skip


def _t5_block(c: _Checks) -> None:
  size = c.get("model.t5.size")
  if size is not _MISSING:
    c.one_of("model.t5.size", tuple(t5.SIZES) + (registry.PRETRAINED,))
    if size == registry.PRETRAINED and not c.get("init_from"):
      c.bad("model.t5.size", size, "takes the shapes of init_from, which is not set")
  for key in ("d_model", "d_kv", "d_ff", "num_layers", "num_decoder_layers", "num_heads"):
    if c.get(f"model.t5.{key}") not in (None, 0):  # None: the size's value (0: older configs')
      c.int_at_least(f"model.t5.{key}", 1)
  c.number_in("model.t5.dropout_rate", 0, 1)
  for key in ("dtype", "param_dtype"):
    c.one_of(f"model.t5.{key}", ("float32", "bfloat16", "float16"))


def _rnn_block(c: _Checks, fam: registry.Family) -> None:
  if not fam.uses_t5:
    for key in ("hidden", "num_layers", "embed_dim", "decoder_input_dim"):
      c.int_at_least(f"model.rnn.{key}", 1)
  channels = c.get("model.rnn.conv_channels")
  ok = (
    isinstance(channels, list | tuple) and channels and all(_is_int(x) and x >= 1 for x in channels)
  )
  if channels is not _MISSING and not ok:
    c.bad("model.rnn.conv_channels", channels, "expected a non-empty tuple of integers >= 1")
  c.number_in("model.rnn.dropout", 0, 1)


def _optimizer_and_decode(c: _Checks) -> None:
  c.one_of("optimizer.name", optim.OPTIMIZERS)
  c.one_of("optimizer.schedule", optim.SCHEDULES)
  c.number_in("optimizer.learning_rate", 0, math.inf, low_open=True)
  c.int_at_least("optimizer.warmup_steps", 0)
  c.number_in("optimizer.grad_clip", 0, math.inf)
  c.int_at_least("decode.beam_size", 1)
  c.int_at_least("decode.no_repeat_ngram", 0)


def _mesh(c: _Checks, device_count: int) -> None:
  mesh_data, mesh_fsdp = c.get("mesh.data"), c.get("mesh.fsdp")
  if mesh_fsdp is _MISSING:
    return
  mesh_data = -1 if mesh_data is _MISSING else mesh_data
  axis_ok = lambda v: _is_int(v) and (v >= 1 or v == -1)
  if not axis_ok(mesh_fsdp):
    c.bad("mesh.fsdp", mesh_fsdp, "expected an integer >= 1, or -1 (the devices mesh.data leaves)")
  elif not axis_ok(mesh_data):
    c.bad("mesh.data", mesh_data, "expected an integer >= 1, or -1 (the devices mesh.fsdp leaves)")
  else:
    data, fsdp = sharding.resolve_mesh_shape(mesh_data, mesh_fsdp, device_count)
    if fsdp < 1 or device_count % fsdp:
      c.bad("mesh.fsdp", mesh_fsdp, f"does not divide the {device_count} devices")
    elif data * fsdp != device_count:
      c.bad("mesh.data", mesh_data, f"mesh.data x mesh.fsdp must equal the {device_count} devices")


def validate_config(
  config: ml_collections.ConfigDict,
  *,
  device_count: int | None = None,
  process_count: int | None = None,
) -> None:
  """Raises :class:`ConfigError` listing every problem of ``config`` (see the module doc)."""
  device_count = jax.device_count() if device_count is None else device_count
  process_count = jax.process_count() if process_count is None else process_count
  c = _Checks(config)
  _loop_and_batch(c, device_count, process_count)
  _model_and_data(c)
  _optimizer_and_decode(c)
  _mesh(c, device_count)
  if c.problems:
    plural = "s" * (len(c.problems) > 1)
    raise ConfigError(
      f"invalid config ({len(c.problems)} problem{plural}):\n  " + "\n  ".join(c.problems)
    )
