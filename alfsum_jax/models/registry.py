"""One table of model families: what each reads, how it is built from a config, its FLOPs.

``config.model.name`` picks a :class:`Family`:

``t5``             text -> text T5 (source and target share one vocabulary)
``rnn_text``       embedding + BiGRU encoder, attention GRU decoder
``rnn_frames``     Appendix A: 1x1 convs + BiGRU over frame features
``multimodal``     Appendix A: frames + text BiGRUs, concatenated
``t5_multimodal``  projected frames and text embeddings into one T5 encoder

T5 sizes are :data:`alfsum_jax.models.t5.SIZES`; a config names one in
``model.t5.size`` (or ``'pretrained'``: the shapes of ``init_from``) and may
override single fields, which a pretrained checkpoint must then match.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
import dataclasses
from typing import Any

import flax.linen as nn
import jax.numpy as jnp
import ml_collections

from alfsum_jax.models import multimodal, rnn, t5

PRETRAINED = "pretrained"  # model.t5.size: the shapes of the init_from checkpoint


@dataclasses.dataclass(frozen=True)
class Family:
  """A model family: its inputs, builder and analytic FLOP count.

  ``build(config, target_vocab, source_vocab, pretrained, kernels)`` returns the
  flax module of an experiment config; ``pretrained`` is the :class:`~alfsum_jax.models.t5.T5Config` of an
  ``init_from`` checkpoint (T5 families) or None. ``forward_flops(module, shapes)``
  counts the matmul FLOPs of one forward pass on a batch of those array shapes.
  """

  name: str
  reads_text: bool
  reads_frames: bool
  build: Callable[..., nn.Module]
  forward_flops: Callable[[nn.Module, Mapping[str, tuple]], float]
  uses_t5: bool = False
  text_optional: bool = False  # frames alone when data.source_view is empty


class ConfigMismatchError(ValueError):
  """The configured model sizes disagree with a pretrained checkpoint."""


# ------------------------------------------------------------------------------ T5


def t5_config(
  cfg: ml_collections.ConfigDict, vocab_size: int, pretrained: t5.T5Config | None, kernels: str
) -> t5.T5Config:
  """The T5Config of ``config.model.t5``: a named size (or the checkpoint's) plus overrides."""
  size = cfg.get("size") or cfg.get("preset")  # 'preset' + zeros: configs saved before 2026-12-16
  # None: not set; 0: a size left unset by those old configs. False is a setting (False == 0).
  overrides = {
    k: v for k in t5.SHAPE_FIELDS if (v := cfg.get(k)) is not None and (v is False or v != 0)
  }
  numerics = dict(
    dropout_rate=cfg.dropout_rate,
    dtype=jnp.dtype(cfg.dtype),
    param_dtype=jnp.dtype(cfg.param_dtype),
    scan_layers=cfg.scan_layers,
    remat=cfg.remat,
  )
  if pretrained is not None:
    if size not in (PRETRAINED, None, ""):
      named = t5.SIZES.get(size, {})
      overrides = {**named, **overrides}
    wrong = {
      k: (v, getattr(pretrained, k)) for k, v in overrides.items() if getattr(pretrained, k) != v
    }
    if wrong:
      listed = ", ".join(f"model.t5.{k}={v!r} (checkpoint: {c!r})" for k, (v, c) in wrong.items())
      raise ConfigMismatchError(
        f"init_from's T5 does not have the configured shape: {listed}. "
        f"Set model.t5.size='{PRETRAINED}' and drop the overrides to take the checkpoint's."
      )
    config = dataclasses.replace(pretrained, **numerics)
  else:
    if size == PRETRAINED:
      raise ConfigMismatchError(f"model.t5.size='{PRETRAINED}' needs init_from (a T5 checkpoint)")
    config = t5.T5Config.from_size(size, vocab_size=vocab_size, **overrides, **numerics)
  return config.with_kernels(kernels)


def _build_t5(config, target_vocab, source_vocab, pretrained, kernels):
  del source_vocab  # one shared vocabulary
  return t5.T5(t5_config(config.model.t5, target_vocab, pretrained, kernels))


def _build_t5_multimodal(config, target_vocab, source_vocab, pretrained, kernels):
  del source_vocab
  return multimodal.T5Multimodal(
    multimodal.T5MultimodalConfig(
      t5=t5_config(config.model.t5, target_vocab, pretrained, kernels),
      conv_channels=tuple(config.model.rnn.conv_channels),
      dropout=config.model.rnn.dropout,
      use_text=bool(config.data.source_view),
    )
  )


def _t5_flops(module, shapes) -> float:
  batch, tgt = shapes["decoder_input_tokens"]
  src = shapes.get("encoder_input_tokens", (batch, 0))[1]
  frames = shapes.get("encoder_features", (batch, 0))[1]
  cfg = module.config.t5 if isinstance(module, multimodal.T5Multimodal) else module.config
  return t5.forward_flops(cfg, batch, src + frames, tgt)


# ----------------------------------------------------------------------------- RNN


def rnn_config(
  cfg: ml_collections.ConfigDict, vocab_size: int, source_vocab_size: int | None, kernels: str
) -> rnn.RNNConfig:
  fields = {f.name for f in dataclasses.fields(rnn.RNNConfig)}
  kwargs = {
    k: (tuple(v) if isinstance(v, list | tuple) else v) for k, v in cfg.items() if k in fields
  }
  if "dtype" in kwargs:
    kwargs["dtype"] = jnp.dtype(kwargs["dtype"])
  config = rnn.RNNConfig(vocab_size=vocab_size, source_vocab_size=source_vocab_size, **kwargs)
  return config.with_kernels(kernels)


def _rnn_builder(cls):
  def build(config, target_vocab, source_vocab, pretrained, kernels):
    del pretrained
    return cls(rnn_config(config.model.rnn, target_vocab, source_vocab, kernels))

  return build


def _rnn_flops(module, shapes) -> float:
  batch, tgt = shapes["decoder_input_tokens"]
  src = shapes.get("encoder_input_tokens", (batch, 0))[1]
  frames = shapes.get("encoder_features", (batch, 0))[1]
  return rnn.forward_flops(module.config, batch, src, tgt, frames, text=src > 0, image=frames > 0)


# --------------------------------------------------------------------------- table

FAMILIES: dict[str, Family] = {
  f.name: f
  for f in (
    Family("t5", True, False, _build_t5, _t5_flops, uses_t5=True),
    Family("rnn_text", True, False, _rnn_builder(rnn.TextSeq2Seq), _rnn_flops),
    Family("rnn_frames", False, True, _rnn_builder(rnn.FrameSeq2Seq), _rnn_flops),
    Family("multimodal", True, True, _rnn_builder(multimodal.MultimodalSeq2Seq), _rnn_flops),
    Family(
      "t5_multimodal",
      True,
      True,
      _build_t5_multimodal,
      _t5_flops,
      uses_t5=True,
      text_optional=True,
    ),  # fmt: skip
  )
}
MODELS = tuple(FAMILIES)
TRAIN_FLOPS_PER_FORWARD = 3  # forward + two matmuls per weight in the backward


def family(name: str) -> Family:
  if name not in FAMILIES:
    raise ValueError(f"model.name: expected one of {MODELS}, got {name!r}")
  return FAMILIES[name]


def train_step_flops(fam: Family, module: nn.Module, shapes: Mapping[str, Any]) -> float:
  """Matmul FLOPs of one train step on a (global) batch of these shapes (MFU convention)."""
  shapes = {k: tuple(v) for k, v in shapes.items()}
  return TRAIN_FLOPS_PER_FORWARD * fam.forward_flops(module, shapes)
