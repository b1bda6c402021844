"""An experiment built from a config: model, tokenizers, batch shapes, mesh, decode settings.

Train, eval, predict, pipeline and compile modes, the notebooks and the
benchmarks all build one with :func:`build`, so a setting has one meaning
everywhere. :func:`load_for_inference` adds a trained run's variables.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import dataclasses
import json
import os
import sys
from typing import Any

import flax.linen as nn
import jax
import ml_collections
import numpy as np

from alfsum_jax import (
  averaging,
  backends,
  checkpointing,
  config_lib,
  contract,
  decoding,
  optim,
  sharding,
  steps,
)
from alfsum_jax.config_checks import ConfigError, validate_config
from alfsum_jax.data import frames, mixture, pipeline, stepwise, tokenizers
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


def _check_prefixes(tok, spec: str, prefixes: dict[str, str]) -> None:
  """A multi-task prefix (or the step-wise mark) read as unknown words would tell nothing."""
  for target, prefix in prefixes.items():
    ids = tok.encode(prefix)
    if not ids or contract.UNK_ID in ids:
      raise ConfigError(
        f"data.source_tokenizer={spec!r} reads the {target} prefix {prefix!r} as "
        f"{ids} (unknown words, id {contract.UNK_ID}): use a vocabulary built on ALFRED's "
        "text (words:all) or a SentencePiece model"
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
  if kind == "hf":  # its shape first: the model's layout (scanned or not) decides the params'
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
    own = data.target_tokenizer.startswith("hf:")  # a T5 tokenizer pads to the model's 32128
    mismatch = target_tok is not None and target_tok.vocab_size != pretrained_cfg.vocab_size
    if mismatch and not own and data.get("check_vocab", True):
      # the checkpoint's embeddings belong to another vocabulary, and it can generate ids the
      # tokenizer cannot decode ("piece id is out of range" at the first eval)
      raise ConfigError(
        f"init_from={config.init_from!r} was trained with a vocabulary of "
        f"{pretrained_cfg.vocab_size}, but data.target_tokenizer={data.target_tokenizer!r} has "
        f"{target_tok.vocab_size} pieces: use the checkpoint's own tokenizer "
        f"(data.source_tokenizer = data.target_tokenizer = 'hf:{config.init_from}'), or set "
        "data.check_vocab=False for a stand-in whose weights mean nothing"
      )
    if load_weights:  # in the model's own layout and parameter dtype
      t5_cfg = module.config if isinstance(module.config, t5.T5Config) else module.config.t5
      _, pretrained_params = t5_hf.from_pretrained(
        config.init_from, scan_layers=t5_cfg.scan_layers, param_dtype=t5_cfg.param_dtype
      )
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
    task=data.get("task", "summary"),
    qa_dir=data.get("qa_dir", ""),
    summary_repeat=data.get("summary_repeat", 1),
    pretrain_views=tuple(data.get("pretrain_views", pipeline.PipelineSpec.pretrain_views)),
    noise_density=data.get("noise_density", pipeline.PipelineSpec.noise_density),
    mean_span=data.get("mean_span", pipeline.PipelineSpec.mean_span),
    mixture_rows=tuple(data.get("mixture_rows", ())),
    mixture_repeats=tuple(data.get("mixture_repeats", ())),
    mixture_context=data.get("mixture_context", 0),
    retrieval=data.get("retrieval", "words"),
    step_context=data.get("step_context", pipeline.PipelineSpec.step_context),
  )
  if spec.task == mixture.MIXTURE and source_tok is not None:
    marks = {"retrieved context": mixture.CONTEXT_MARK} if spec.mixture_context else {}
    _check_prefixes(source_tok, data.source_tokenizer, {**mixture.PREFIXES, **marks})
  if spec.task == stepwise.STEPWISE and source_tok is not None:
    _check_prefixes(source_tok, data.source_tokenizer, {"step-wise": stepwise.MARK})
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


RUN_CONFIG = "config.json"
# model settings that may differ from the run's: they change how it computes, not its parameters
_FREE_MODEL_KEYS = ("dtype", "remat", "kernels", "dropout_rate", "dropout")
_SHAPE_DATA_KEYS = ("source_view", "target_view", "source_tokenizer", "target_tokenizer")


def load_run_config(workdir: str) -> ml_collections.ConfigDict:
  """The config a run was trained with (``workdir/config.json``)."""
  path = os.path.join(workdir, RUN_CONFIG)
  try:
    with open(path) as f:
      return ml_collections.ConfigDict(json.load(f))
  except FileNotFoundError:
    raise FileNotFoundError(f"{path} not found: is {workdir!r} a trained alfsum_jax run?") from None
  except ValueError as e:
    raise ConfigError(f"{path}: not valid JSON ({e})") from None


def _differences(config, run, keys: tuple[str, ...] = _SHAPE_DATA_KEYS) -> list[tuple]:
  """``(key, here, in the run)`` for every model field (but the free ones) and data ``keys``."""

  def flat(model):  # tuples (a config) and lists (the run's JSON) compare equal
    values = config_lib.flatten(model.to_dict(), "config.model.")
    return {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}

  mine, theirs = flat(config.model), flat(run.model)
  for key in keys:
    section, _, field = key.rpartition(".")
    section = section or "data"
    mine[f"config.{section}.{field}"] = config[section].get(field)
    theirs[f"config.{section}.{field}"] = run[section].get(field) if section in run else None
  return [
    (key, mine.get(key), theirs.get(key))
    for key in sorted(set(mine) | set(theirs))
    if key.rsplit(".", 1)[-1] not in _FREE_MODEL_KEYS and mine.get(key) != theirs.get(key)
  ]


def check_against_run(config: ml_collections.ConfigDict, run: ml_collections.ConfigDict, path: str):
  """Refuses a config whose model or vocabularies differ from the run's (its checkpoint's shapes)."""
  problems = [f"{key}: {a!r} here, {b!r} in {path}" for key, a, b in _differences(config, run)]
  if problems:
    raise ConfigError(
      f"the config does not describe the run it loads ({len(problems)} differences; leave "
      "--config out to use the run's own):\n  " + "\n  ".join(problems)
    )


class RunMismatchError(ConfigError):
  """Resuming a run with a config of another task, data or model."""


# what a resumed run must keep: its task, data, vocabularies, and every shape of its state
_RESUME_KEYS = _SHAPE_DATA_KEYS + ("feature_channels", "optimizer.name")


def check_resume(config: ml_collections.ConfigDict, workdir: str) -> None:
  """Refuses, in one line, to resume ``workdir`` with a config of another task, data or model.

  Its checkpoint would restore into the new model or be continued on the new data without a
  word. Anything else may change (steps, time limit, log / eval / checkpoint cadence, learning
  rate, dropout, dtype). A run without a readable ``config.json`` is not compared.
  """
  path = os.path.join(workdir, RUN_CONFIG)
  if not os.path.isfile(path):
    return
  try:
    run = load_run_config(workdir)
  except ConfigError as e:
    print(f"warning: {e}: the run's task is not compared", file=sys.stderr)
    return
  diffs = _differences(config, run, _RESUME_KEYS)
  if diffs:
    fields = "; ".join(f"{k.removeprefix('config.')} {a!r} (run: {b!r})" for k, a, b in diffs)
    raise RunMismatchError(
      f"cannot resume {workdir}: the config changes its task, data or model ({fields}); "
      "train in another --workdir, or set these back"
    )


def _with_run_tokenizers(config: ml_collections.ConfigDict, workdir: str):
  """``config`` reading the run's verified tokenizer copies, where it has them."""
  mapped = tokenizers.run_specs(workdir)
  if not mapped:
    return config
  config = ml_collections.ConfigDict(config.to_dict())
  for key in ("source_tokenizer", "target_tokenizer"):
    spec = config.data[key]
    if spec in mapped:
      config.data[key] = mapped[spec]
  return config


# what the members of an ensemble must share besides the model: what they read and write, and
# the optimizer whose state their checkpoints hold (each restores into the same state layout)
_ENSEMBLE_DATA_KEYS = _SHAPE_DATA_KEYS + (
  "task", "mixture_rows", "mixture_context", "qa_dir", "optimizer.name",
)  # fmt: skip


def ensemble_dirs(config: ml_collections.ConfigDict) -> list[str]:
  """The other runs ``config.ensemble`` names (comma-separated workdirs; empty: none)."""
  value = config.get("ensemble", "") or ""
  if not isinstance(value, str):
    raise ConfigError(
      f"config.ensemble: expected a comma-separated string of run folders, got {value!r}"
    )
  return [d.strip() for d in value.split(",") if d.strip()]


def load_ensemble(config: ml_collections.ConfigDict, exp: Experiment, variables, workdir: str):
  """``variables`` of ``workdir`` and of every run ``config.ensemble`` names, as a tuple.

  One model's variables come back unchanged when it names none. Each member must be a run of
  the same model, vocabularies and data (task, views, rows, retrieved context) as ``workdir``:
  anything else is refused, naming the member and the field. Each loads its latest checkpoint
  (``average_checkpoints`` applies to each); decoding and eval then follow the mean of the
  members' next-token probabilities (:func:`alfsum_jax.models.interface.mix_log_probs`).
  """
  others = ensemble_dirs(config)
  if not others:
    return variables
  own = tokenizers.run_hashes(workdir)
  members = [variables]
  named = [os.path.abspath(d) for d in [workdir, *others]]
  for other in others:
    if named.count(os.path.abspath(other)) > 1:
      raise ConfigError(f"config.ensemble: {other} is named twice (each member once)")
    if checkpointing.latest_step(other) is None:
      raise checkpointing.CheckpointError(f"config.ensemble: {other}: no checkpoint to load")
    run = load_run_config(other)
    path = os.path.join(other, RUN_CONFIG)
    problems = [
      f"{key}: {a!r} in {workdir}, {b!r} in {path}"
      for key, a, b in _differences(_plain(config), _plain(run), _ENSEMBLE_DATA_KEYS)
    ]
    hashes = tokenizers.run_hashes(other)
    if hashes != own:
      problems.append(f"tokenizer copies: {own} in {workdir}, {hashes} in {other}")
    if problems:
      raise ConfigError(
        f"config.ensemble: {other} is not a run of the same model and data as {workdir} "
        f"({len(problems)} differences):\n  " + "\n  ".join(problems)
      )
    member, step = _restore_variables(exp, config, other)  # exp: the same model, checked above
    print(f"ensemble: {other} (step {step})", flush=True)
    members.append(member)
  return tuple(members)


def _plain(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """``config`` with tuples as lists, as a run's JSON holds them (so the two compare equal)."""
  return ml_collections.ConfigDict(json.loads(json.dumps(config.to_dict())))


def load_for_inference(config: ml_collections.ConfigDict, workdir: str, step: int | None = None):
  """``(experiment, variables, step)`` of a trained run, or of an ``init_from`` T5 if it has none.

  ``variables`` is ``{'params': ..., **model_state}``, what decoding and eval take.
  A run's own tokenizer copies (``workdir/tokenizers``, hashes checked) are used
  instead of the dataset's, and ``config`` must describe the run's model
  (:func:`check_against_run`). Nothing is written to ``workdir``.
  """
  if checkpointing.latest_step(workdir) is None:
    if init_from_kind(config.init_from) != "hf":
      what = "no checkpoint to load" if os.path.isdir(workdir) else "no such folder"
      raise checkpointing.CheckpointError(f"{workdir}: {what} (is it a trained run?)")
    exp = build(config)
    return exp, {"params": exp.pretrained_params}, 0
  run_config = os.path.join(workdir, RUN_CONFIG)
  if os.path.isfile(run_config):
    check_against_run(config, load_run_config(workdir), run_config)
  exp = build(_with_run_tokenizers(config, workdir))
  variables, restored_step = _restore_variables(exp, config, workdir, step)
  return exp, variables, restored_step


def _restore_variables(exp: Experiment, config, workdir: str, step: int | None = None):
  """``(variables, step)`` of ``workdir``'s checkpoint (the latest unless ``step``) in ``exp``'s
  state layout; ``config.average_checkpoints`` applies to the latest."""
  tx, _ = exp.optimizer()
  _, abstract, shardings = exp.state_setup(tx, jax.random.PRNGKey(0))
  manager = checkpointing.make_manager(workdir, async_save=False, create=False)
  restored_step, state, _ = checkpointing.restore(
    manager, checkpointing.abstract_like(abstract, shardings), step
  )
  variables = state.variables
  count = config.get("average_checkpoints", 0)
  if count > 1 and step is None:
    abstract_params = checkpointing.abstract_like(abstract.params, shardings.params)
    params, steps = averaging.average_newest(
      workdir, abstract_params, count, restored_step, state.params
    )
    print(f"{workdir}: parameters averaged over checkpoints {steps}", flush=True)
    variables = {**variables, "params": params}
  return variables, restored_step
