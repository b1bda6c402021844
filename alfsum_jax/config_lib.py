"""Shared config defaults and the ``key=value`` argument parser of the config files.

Config files in ``configs/`` define ``get_config(arg)``; ``arg`` is the text
after ``:`` in ``--config configs/t5.py:input=pddl,target=summary,size=base``.
"""

from __future__ import annotations

import ml_collections

VIEW_ALIASES = {
  "pddl": "pddl",
  "actions": "actions",
  "actions_compact": "actions_compact",
  "summary": "summary",
  "sum": "summary",
  "instructions": "instructions",
  "inst": "instructions",
  "images": None,
  "frames": None,
}


def parse_arg(arg: str | None, **defaults) -> ml_collections.ConfigDict:
  """``"a=1,b=x,smoke"`` -> ConfigDict; keys must exist in ``defaults`` (typo -> error)."""
  out = ml_collections.ConfigDict(defaults)
  for item in filter(None, (arg or "").split(",")):
    key, _, value = item.partition("=")
    if key not in defaults:
      raise KeyError(f"config argument {key!r} unknown; expected one of {sorted(defaults)}")
    default = defaults[key]
    if not value and isinstance(default, bool):
      out[key] = True
    elif isinstance(default, bool):
      out[key] = value.lower() in ("1", "true", "yes")
    elif isinstance(default, int):
      out[key] = int(value)
    elif isinstance(default, float):
      out[key] = float(value)
    else:
      out[key] = value
  return out


def view(name: str) -> str | None:
  if name not in VIEW_ALIASES:
    raise KeyError(f"unknown text view {name!r}; expected one of {sorted(VIEW_ALIASES)}")
  return VIEW_ALIASES[name]


def base_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.init_from = ""  # Hugging Face T5 dir / hub id, or another run's workdir (params only)
  c.resume = ""  # another run's workdir: continue its state and data iterator

  c.model = ml_collections.ConfigDict()
  c.model.name = "t5"
  c.model.t5 = ml_collections.ConfigDict(
    dict(
      preset="small",
      d_model=0,
      d_kv=0,
      d_ff=0,
      num_layers=0,
      num_decoder_layers=0,
      num_heads=0,
      dropout_rate=0.1,
      feed_forward_proj="relu",
      tie_word_embeddings=True,
      dtype="float32",
      param_dtype="float32",
      scan_layers=False,
      remat=False,
    )
  )
  c.model.rnn = ml_collections.ConfigDict(
    dict(
      conv_channels=(128, 32),
      hidden=512,
      num_layers=3,
      embed_dim=512,
      decoder_input_dim=512,
      dropout=0.1,
      batch_norm=False,
      attention="image",
      dtype="float32",
    )
  )

  c.data = ml_collections.ConfigDict(
    dict(
      data_dir="data/alfred",
      source_view="pddl",
      target_view="summary",
      source_tokenizer="spm",
      target_tokenizer="spm",
      source_buckets=(32, 64, 128),
      target_buckets=(16, 32, 64),
      frame_buckets=(64, 128, 256),
      feature_channels=512,
      batch_size=32,
      dedup_eval=True,
      length_grouping=0,  # > 0: length-grouped train batches, sorted in windows of this many batches
      read_threads=1,
      prefetch_batches=4,
    )
  )  # train batches made ahead in a background thread

  c.optimizer = ml_collections.ConfigDict(
    dict(
      name="adamw",
      learning_rate=1e-3,
      warmup_steps=200,
      schedule="cosine",
      final_lr_fraction=0.05,
      b1=0.9,
      b2=0.98,
      eps=1e-9,
      weight_decay=0.01,
      grad_clip=1.0,
    )
  )
  c.loss = ml_collections.ConfigDict(dict(label_smoothing=0.0, z_loss=0.0, normalizing_factor=0.0))
  c.accum_steps = 1

  c.num_train_steps = 2000
  c.max_train_seconds = 0.0  # > 0: stop (checkpoint + final eval) once this wall time is spent
  c.log_every = 50
  c.eval_every = 500
  c.checkpoint_every = 500
  c.keep_checkpoints = 3
  c.async_checkpoints = True
  c.progress_bar = True
  c.num_samples_logged = 8

  # no_repeat_ngram > 0: never repeat an n-gram of the output (transformers' no_repeat_ngram_size)
  c.decode = ml_collections.ConfigDict(
    dict(beam_size=1, length_penalty=0.6, max_len=0, no_repeat_ngram=0)
  )
  c.evals = ml_collections.ConfigDict()
  c.evals.valid_seen = ml_collections.ConfigDict(
    dict(split="valid_seen", dedup=True, max_examples=0)
  )

  c.mesh = ml_collections.ConfigDict(dict(data=-1, fsdp=1))
  c.peak_flops_per_device = 0.0  # e.g. 197e12 (v5e bf16), 989e12 (H100 bf16); 0: no MFU

  # main --mode=eval / predict
  c.eval_split = "valid_seen"
  c.eval_dedup = True
  c.predict_input = ""
  return c


def apply_smoke(c: ml_collections.ConfigDict) -> None:
  """Shrinks a config so that it runs in seconds on one CPU."""
  c.model.t5.preset = "tiny"
  c.model.rnn.update(
    dict(conv_channels=(8, 4), hidden=32, num_layers=1, embed_dim=32, decoder_input_dim=32)
  )
  c.data.batch_size = 8
  c.data.source_buckets = (64, 256)
  c.data.target_buckets = (32, 128)
  c.data.frame_buckets = (32, 128)
  c.data.length_grouping = 0
  c.num_train_steps = 6
  c.log_every = 2
  c.eval_every = 0
  c.checkpoint_every = 3
  c.optimizer.warmup_steps = 2
  c.evals.valid_seen.max_examples = 16
  c.decode.max_len = 24


# ----------------------------------------------------------------------------- validation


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
  dtypes, a mesh that does not fit the devices. Model sizes of 0 mean "the
  preset's value" (``model.t5.num_heads=0`` with ``preset=tiny`` is 4 heads).
  Every problem is listed in one error. Keys a config does not have are skipped.
  """
  import math

  if device_count is None or process_count is None:
    import jax

    device_count = jax.device_count() if device_count is None else device_count
    process_count = jax.process_count() if process_count is None else process_count
  from alfsum_jax import optim
  from alfsum_jax.data import pipeline
  from alfsum_jax.models import registry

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
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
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
    items = list(value) if isinstance(value, (list, tuple)) else None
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
  buckets("data.target_buckets")
  one_of("data.target_view", pipeline.TARGET_VIEWS)
  if name in registry.USES_TEXT_SOURCE:
    buckets("data.source_buckets")
    one_of("data.source_view", pipeline.SOURCE_VIEWS)
  else:
    one_of("data.source_view", pipeline.SOURCE_VIEWS, allow_empty=True)
  if name in registry.USES_FRAMES:
    buckets("data.frame_buckets")
    int_at_least("data.feature_channels", 1)

  if isinstance(name, str) and name.startswith("t5"):
    if not _lookup(config, "init_from"):  # a Hugging Face init_from brings its own shapes
      one_of("model.t5.preset", registry.T5_PRESETS)
    for key in ("d_model", "d_kv", "d_ff", "num_layers", "num_decoder_layers", "num_heads"):
      int_at_least(f"model.t5.{key}", 0)  # 0: the preset's value
    number_in("model.t5.dropout_rate", 0, 1)
    for key in ("dtype", "param_dtype"):
      one_of(f"model.t5.{key}", ("float32", "bfloat16", "float16"))
  if name in ("rnn_text", "rnn_frames", "multimodal", "t5_multimodal"):
    for key in ("hidden", "num_layers", "embed_dim", "decoder_input_dim"):
      if name != "t5_multimodal":
        int_at_least(f"model.rnn.{key}", 1)
    channels = _lookup(config, "model.rnn.conv_channels")
    if channels is not _MISSING and not (
      isinstance(channels, (list, tuple))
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

  fsdp = int_at_least("mesh.fsdp", 1)
  data = _lookup(config, "mesh.data")
  if fsdp is not None and device_count % fsdp:
    bad("mesh.fsdp", fsdp, f"does not divide the {device_count} devices")
  elif (
    fsdp is not None
    and data is not _MISSING
    and data != -1
    and (not isinstance(data, int) or isinstance(data, bool) or data * fsdp != device_count)
  ):
    bad(
      "mesh.data", data, f"mesh.data x mesh.fsdp must equal the {device_count} devices (or data=-1)"
    )
  if problems:
    raise ConfigError(
      f"invalid config ({len(problems)} problem{'s' * (len(problems) > 1)}):\n  "
      + "\n  ".join(problems)
    )
