"""An experiment built from a config: model, tokenizers, batch shapes, mesh, decode settings.

Train, eval, predict, pipeline and compile modes, the notebooks and the
benchmarks all build one with :func:`build`, so a setting has one meaning
everywhere. :func:`load_for_inference` adds a trained run's variables.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import dataclasses
import math
import os
from typing import Any

import flax.linen as nn
import jax
import ml_collections
import numpy as np

from alfsum_jax import backends, checkpointing, decoding, optim, sharding, steps
from alfsum_jax.data import frames, pipeline, tokenizers
from alfsum_jax.models import registry, t5, t5_hf


@dataclasses.dataclass
class Experiment:
  """Everything built from a config before the first step."""

  config: ml_collections.ConfigDict
  family: registry.Family
  module: nn.Module
  spec: pipeline.PipelineSpec
  source_tok: Any
  target_tok: Any
  mesh: jax.sharding.Mesh
  decode: decoding.DecodeSettings
  kernels: str  # 'cpu' or 'xla' (alfsum_jax.backends)
  init_from: str = ""  # '', 'run' (another run's params) or 'hf' (a Hugging Face T5)
  pretrained_params: Any = None

  @property
  def platform(self) -> str:
    return self.mesh.devices.flat[0].platform

  def decode_settings(self, **overrides) -> decoding.DecodeSettings:
    """The run's decode settings with some fields replaced (None: keep)."""
    return dataclasses.replace(self.decode, **{k: v for k, v in overrides.items() if v is not None})

  def batch_shapes(self, rows: int, bucket: int = 0) -> dict[str, jax.ShapeDtypeStruct]:
    """The model inputs of a batch of ``rows`` at the ``bucket``-th length of each input."""
    s, t = self.spec.source_buckets[bucket], self.spec.target_buckets[bucket]
    sd = jax.ShapeDtypeStruct
    shapes = {
      "decoder_input_tokens": sd((rows, t), np.int32),
      "decoder_target_tokens": sd((rows, t), np.int32),
      "decoder_loss_weights": sd((rows, t), np.float32),
      "example_valid": sd((rows,), np.bool_),
    }
    if self.spec.source_view is not None:
      shapes["encoder_input_tokens"] = sd((rows, s), np.int32)
    if self.family.reads_frames:
      f = self.spec.frame_buckets[bucket]
      channels = self.config.data.feature_channels
      shapes["encoder_features"] = sd((rows, f, 7, 7, channels), np.float16)
      shapes["encoder_feature_mask"] = sd((rows, f), np.bool_)
    return shapes

  def dummy_batch(self, rows: int) -> dict[str, np.ndarray]:
    """A concrete batch of the smallest shapes (initialisation)."""
    batch = {k: np.ones(v.shape, v.dtype) for k, v in self.batch_shapes(rows).items()}
    batch["decoder_input_tokens"][:] = 0
    if "encoder_features" in batch:
      batch["encoder_features"][:] = 0
    return batch

  def batch_maps(self, split: str) -> list:
    """Per-process batch transforms: frame features for the models that read them."""
    if not self.family.reads_frames:
      return []
    return [frames.AddFrames(self.config.data.data_dir, split)]

  def optimizer(self):
    return optim.make_optimizer(self.config.optimizer, self.config.num_train_steps)

  def state_setup(self, tx, rng) -> tuple[Callable, Any, Any]:
    """``(init_fn, abstract_state, state_shardings)``; nothing is allocated."""
    batch = self.dummy_batch(1)
    params = self.pretrained_params

    def init_fn(rng):
      return steps.init_state(self.module, tx, batch, rng, params=params)

    abstract = jax.eval_shape(init_fn, rng)
    return init_fn, abstract, sharding.state_shardings(abstract, self.mesh)

  def train_step_flops(self, shapes: dict[str, Any]) -> float:
    return registry.train_step_flops(self.family, self.module, {k: v for k, v in shapes.items()})


# --------------------------------------------------------------------------- building


def init_from_kind(init_from: str) -> str:
  """``''``, ``'run'`` (another run's workdir) or ``'hf'`` (a T5 directory or a hub id).

  A directory with ``checkpoints/`` is a run, one with ``config.json`` a Hugging
  Face checkpoint; a name that is no local path is a hub id (``t5-base``,
  ``google/flan-t5-base``), resolved as transformers resolves it.
  """
  if not init_from:
    return ""
  if os.path.isdir(init_from):
    if os.path.isdir(os.path.join(init_from, checkpointing.CHECKPOINTS)):
      return "run"
    if os.path.isfile(os.path.join(init_from, t5_hf.CONFIG)):
      return "hf"
    raise FileNotFoundError(
      f"init_from={init_from!r}: a directory with neither checkpoints/ (a run) nor "
      f"{t5_hf.CONFIG} (a Hugging Face T5)"
    )
  if os.path.exists(init_from):
    raise FileNotFoundError(f"init_from={init_from!r} is a file, not a run or checkpoint directory")
  return "hf"


def reads_text(family: registry.Family, config: ml_collections.ConfigDict) -> bool:
  """Whether this experiment's model gets a text source (optional for some families)."""
  return family.reads_text and (bool(config.data.source_view) or not family.text_optional)


def _vocab_sizes(config, family, load_tokenizers: bool, pretrained):
  data = config.data
  if not load_tokenizers:
    target = config.get("compile", {}).get("vocab_size") or (
      pretrained.vocab_size if pretrained is not None else t5.T5Config().vocab_size
    )
    source = config.get("compile", {}).get("source_vocab_size") or target
    return None, None, target, (source if reads_text(family, config) else None)
  target_tok = tokenizers.load_tokenizer(data.target_tokenizer, data.data_dir)
  source_tok = (
    tokenizers.load_tokenizer(data.source_tokenizer, data.data_dir)
    if reads_text(family, config)
    else None
  )
  if family.uses_t5 and source_tok is not None and source_tok.vocab_size != target_tok.vocab_size:
    raise ConfigError(
      "T5 shares one vocabulary: data.source_tokenizer and data.target_tokenizer must match"
    )
  return (
    source_tok,
    target_tok,
    target_tok.vocab_size,
    source_tok.vocab_size if source_tok is not None else None,
  )


def build(
  config: ml_collections.ConfigDict,
  *,
  devices: Sequence[Any] | None = None,
  load_tokenizers: bool = True,
  load_weights: bool = True,
) -> Experiment:
  """The experiment of a config, on ``devices`` (default: all of this job's).

  ``load_tokenizers=False`` takes vocabulary sizes from the config instead
  (``compile.vocab_size``; the checkpoint's or T5's 32128 otherwise) and
  ``load_weights=False`` reads a pretrained checkpoint's shapes only: what
  ``--mode=compile`` needs on a machine without the data or the weights.
  """
  devices = list(jax.devices() if devices is None else devices)
  validate_config(config, device_count=len(devices), process_count=jax.process_count())
  fam = registry.family(config.model.name)
  data = config.data
  if fam.reads_text and not fam.text_optional and not data.source_view:
    raise ConfigError(f"model {fam.name!r} reads text: set data.source_view")
  kernels = backends.resolve_kernels(config.model.get("kernels", "auto"), devices[0].platform)
  kind = init_from_kind(config.init_from)
  if kind == "hf" and not fam.uses_t5:
    raise ConfigError(f"init_from={config.init_from!r} is a T5 checkpoint; {fam.name} is no T5")
  pretrained_cfg = pretrained_params = None
  if kind == "hf":
    if load_weights:
      pretrained_cfg, pretrained_params = t5_hf.from_pretrained(config.init_from)
    else:
      pretrained_cfg = t5_hf.pretrained_config(config.init_from)
  source_tok, target_tok, target_vocab, source_vocab = _vocab_sizes(
    config, fam, load_tokenizers, pretrained_cfg
  )
  module = fam.build(config, target_vocab, source_vocab, pretrained_cfg, kernels)
  if pretrained_cfg is not None:
    if pretrained_cfg.vocab_size < target_vocab:
      raise ConfigError(
        f"init_from={config.init_from!r}: model vocabulary {pretrained_cfg.vocab_size} < "
        f"the tokenizer's {target_vocab} (data.target_tokenizer={data.target_tokenizer!r})"
      )
    if pretrained_params is not None:  # loaded as float32, kept in the configured dtype
      t5_cfg = module.config if isinstance(module.config, t5.T5Config) else module.config.t5
      pretrained_params = jax.tree.map(lambda x: x.astype(t5_cfg.param_dtype), pretrained_params)
  spec = pipeline.PipelineSpec(
    source_view=data.source_view if reads_text(fam, config) else None,
    target_view=data.target_view,
    source_buckets=tuple(data.source_buckets),
    target_buckets=tuple(data.target_buckets),
    batch_size=data.batch_size,
    dedup_eval=data.dedup_eval,
    frame_buckets=tuple(data.frame_buckets) if fam.reads_frames else (),
    length_grouping=data.get("length_grouping", 0),
    read_threads=data.get("read_threads", pipeline.PipelineSpec.read_threads),
    prefetch_batches=data.get("prefetch_batches", pipeline.PipelineSpec.prefetch_batches),
  )
  mesh = sharding.make_mesh(config.mesh.data, config.mesh.fsdp, devices)
  decode = decoding.DecodeSettings.from_config(config.decode, spec.target_buckets, kernels)
  return Experiment(
    config=config,
    family=fam,
    module=module,
    spec=spec,
    source_tok=source_tok,
    target_tok=target_tok,
    mesh=mesh,
    decode=decode,
    kernels=kernels,
    init_from=kind,
    pretrained_params=pretrained_params,
  )


def load_for_inference(config: ml_collections.ConfigDict, workdir: str, step: int | None = None):
  """``(experiment, variables, step)`` of a trained run, or of an ``init_from`` T5 if it has none.

  ``variables`` is ``{'params': ..., **model_state}``, what decoding and eval take.
  Nothing is written to ``workdir``.
  """
  if checkpointing.latest_step(workdir) is None:
    if init_from_kind(config.init_from) != "hf":
      raise checkpointing.CheckpointError(
        f"{workdir}: no checkpoint to load (is it a trained run?)"
      )
    exp = build(config)
    return exp, {"params": exp.pretrained_params}, 0
  exp = build(config)
  tx, _ = exp.optimizer()
  _, abstract, shardings = exp.state_setup(tx, jax.random.PRNGKey(0))
  manager = checkpointing.make_manager(workdir, async_save=False, create=False)
  restored_step, state, _ = checkpointing.restore(
    manager, checkpointing.abstract_like(abstract, shardings), step
  )
  return exp, state.variables, restored_step


# ------------------------------------------------------------------------- validation


class ConfigError(ValueError):
  """Config values that cannot run, each named by its dotted key (``config.data.batch_size``)."""


_MISSING = object()


def _lookup(config, dotted: str):
  node = config
  for part in dotted.split("."):
    try:
      node = node[part]
    except (KeyError, TypeError, AttributeError):
      return _MISSING
  return node


def validate_config(
  config: ml_collections.ConfigDict,
  *,
  device_count: int | None = None,
  process_count: int | None = None,
) -> None:
  """Checks a config before anything is built or compiled; raises :class:`ConfigError`.

  Catches what would otherwise fail late (at the first step, after compiling, or
  at the first checkpoint) or silently: non-positive sizes and intervals, a batch
  that does not split over the devices / processes / accumulation steps, bucket
  lengths that do not increase, unknown views, models, presets, optimizers or
  dtypes, a mesh that does not fit the devices. Every problem is listed in one
  error. Keys a config does not have are skipped (configs saved by older runs).
  """
  device_count = jax.device_count() if device_count is None else device_count
  process_count = jax.process_count() if process_count is None else process_count
  problems: list[str] = []

  def bad(key, value, message):
    problems.append(f"config.{key}={value!r}: {message}")

  def int_at_least(key, low):
    value = _lookup(config, key)
    if value is _MISSING:
      return None
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
      bad(key, value, f"expected an integer >= {low}")
      return None
    return value

  def number_in(key, low, high, *, low_open=False, high_open=True):
    value = _lookup(config, key)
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
      bad(key, value, f"expected a finite number in {lo}{low}, {high}{hi}")

  def one_of(key, allowed, *, allow_empty=False):
    value = _lookup(config, key)
    if value is _MISSING or (allow_empty and not value):
      return
    if value not in allowed:
      bad(key, value, f"expected one of {sorted(allowed)}")

  def buckets(key):
    value = _lookup(config, key)
    if value is _MISSING:
      return
    items = list(value) if isinstance(value, list | tuple) else None
    if (
      not items
      or not all(isinstance(b, int) and not isinstance(b, bool) for b in items)
      or items != sorted(set(items))
      or items[0] < 2
    ):
      bad(key, value, "expected strictly increasing integer lengths >= 2, e.g. (32, 64, 128)")

  for key in (
    "num_train_steps",
    "log_every",
    "checkpoint_every",
    "keep_checkpoints",
    "accum_steps",
  ):
    int_at_least(key, 1)
  for key in (
    "eval_every",
    "seed",
    "data.length_grouping",
    "data.read_threads",
    "data.prefetch_batches",
  ):
    int_at_least(key, 0)
  accum = int_at_least("accum_steps", 1) or 1
  batch = int_at_least("data.batch_size", 1)
  if batch is not None:
    if batch % device_count:
      bad(
        "data.batch_size",
        batch,
        f"not divisible by the {device_count} devices (each holds an equal slice)",
      )
    if batch % process_count:
      bad("data.batch_size", batch, f"not divisible by the {process_count} processes")
    if batch % accum:
      bad("data.batch_size", batch, f"not divisible by accum_steps={accum}")

  name = _lookup(config, "model.name")
  one_of("model.name", registry.MODELS)
  one_of("model.kernels", backends.KERNELS)
  buckets("data.target_buckets")
  one_of("data.target_view", pipeline.TARGET_VIEWS)
  fam = registry.FAMILIES.get(name) if isinstance(name, str) else None
  if (
    fam is not None
    and fam.reads_text
    and not (fam.text_optional and not _lookup(config, "data.source_view"))
  ):
    buckets("data.source_buckets")
    one_of("data.source_view", pipeline.SOURCE_VIEWS)
  else:
    one_of("data.source_view", pipeline.SOURCE_VIEWS, allow_empty=True)
  if name in registry.FAMILIES and registry.FAMILIES[name].reads_frames:
    buckets("data.frame_buckets")
    int_at_least("data.feature_channels", 1)

  if name in registry.FAMILIES and registry.FAMILIES[name].uses_t5:
    size = _lookup(config, "model.t5.size")
    if size is not _MISSING:
      one_of("model.t5.size", tuple(t5.SIZES) + (registry.PRETRAINED,))
      if size == registry.PRETRAINED and not _lookup(config, "init_from"):
        bad("model.t5.size", size, "takes the shapes of init_from, which is not set")
    for key in ("d_model", "d_kv", "d_ff", "num_layers", "num_decoder_layers", "num_heads"):
      if _lookup(config, f"model.t5.{key}") not in (None, 0):  # None: the size's value
        int_at_least(f"model.t5.{key}", 1)
    number_in("model.t5.dropout_rate", 0, 1)
    for key in ("dtype", "param_dtype"):
      one_of(f"model.t5.{key}", ("float32", "bfloat16", "float16"))
  if name in ("rnn_text", "rnn_frames", "multimodal", "t5_multimodal"):
    for key in ("hidden", "num_layers", "embed_dim", "decoder_input_dim"):
      if name != "t5_multimodal":
        int_at_least(f"model.rnn.{key}", 1)
    channels = _lookup(config, "model.rnn.conv_channels")
    if channels is not _MISSING and not (
      isinstance(channels, list | tuple)
      and channels
      and all(isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in channels)
    ):
      bad("model.rnn.conv_channels", channels, "expected a non-empty tuple of integers >= 1")
    number_in("model.rnn.dropout", 0, 1)

  one_of("optimizer.name", optim.OPTIMIZERS)
  one_of("optimizer.schedule", optim.SCHEDULES)
  number_in("optimizer.learning_rate", 0, math.inf, low_open=True)
  int_at_least("optimizer.warmup_steps", 0)
  number_in("optimizer.grad_clip", 0, math.inf)
  int_at_least("decode.beam_size", 1)
  int_at_least("decode.no_repeat_ngram", 0)

  mesh_data, mesh_fsdp = _lookup(config, "mesh.data"), _lookup(config, "mesh.fsdp")
  if mesh_fsdp is not _MISSING:
    mesh_data = -1 if mesh_data is _MISSING else mesh_data

    def axis_ok(v):
      return isinstance(v, int) and not isinstance(v, bool) and (v >= 1 or v == -1)

    if not axis_ok(mesh_fsdp):
      bad("mesh.fsdp", mesh_fsdp, "expected an integer >= 1, or -1 (the devices mesh.data leaves)")
    elif not axis_ok(mesh_data):
      bad("mesh.data", mesh_data, "expected an integer >= 1, or -1 (the devices mesh.fsdp leaves)")
    else:
      data, fsdp = sharding.resolve_mesh_shape(mesh_data, mesh_fsdp, device_count)
      if fsdp < 1 or device_count % fsdp:
        bad("mesh.fsdp", mesh_fsdp, f"does not divide the {device_count} devices")
      elif data * fsdp != device_count:
        bad("mesh.data", mesh_data, f"mesh.data x mesh.fsdp must equal the {device_count} devices")
  if problems:
    raise ConfigError(
      f"invalid config ({len(problems)} problem{'s' * (len(problems) > 1)}):\n  "
      + "\n  ".join(problems)
    )
