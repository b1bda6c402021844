"""Builds the model a config names, with the vocabulary sizes of its tokenizers.

``config.model.name``:

``t5``             text -> text T5 (source and target share one vocabulary)
``rnn_text``       embedding + 3-layer BiGRU encoder, attention GRU decoder
``rnn_frames``     Appendix A: 1x1 convs + BiGRU over frame features
``multimodal``     Appendix A: frames + text BiGRUs, concatenated
``t5_multimodal``  projected frames and text embeddings into one T5 encoder
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax.numpy as jnp
import ml_collections

from alfsum_jax.models import t5 as t5_lib

MODELS = ("t5", "rnn_text", "rnn_frames", "multimodal", "t5_multimodal")
USES_FRAMES = ("rnn_frames", "multimodal", "t5_multimodal")
USES_TEXT_SOURCE = ("t5", "rnn_text", "multimodal", "t5_multimodal")

# T5 shapes. 'small'/'base'/'large' are the public checkpoints' (v1.0);
# 'cpu_small' is a from-scratch size that trains usefully on a 2-core CPU.
T5_PRESETS = {
  "tiny": dict(d_model=64, d_kv=16, d_ff=128, num_layers=2, num_heads=4),
  "cpu_small": dict(d_model=256, d_kv=32, d_ff=1024, num_layers=3, num_heads=8),
  "small": dict(d_model=512, d_kv=64, d_ff=2048, num_layers=6, num_heads=8),
  "base": dict(d_model=768, d_kv=64, d_ff=3072, num_layers=12, num_heads=12),
  "large": dict(d_model=1024, d_kv=64, d_ff=4096, num_layers=24, num_heads=16),
}


def _dtype(name: str):
  return jnp.dtype(name)


def t5_config(cfg: ml_collections.ConfigDict, vocab_size: int) -> t5_lib.T5Config:
  """A from-scratch T5 config: the preset, then explicit overrides from ``cfg``."""
  if cfg.preset not in T5_PRESETS:
    raise ValueError(f"model.t5.preset: expected one of {sorted(T5_PRESETS)}, got {cfg.preset!r}")
  sizes = dict(T5_PRESETS[cfg.preset])
  for key in ("d_model", "d_kv", "d_ff", "num_layers", "num_decoder_layers", "num_heads"):
    if cfg.get(key):
      sizes[key] = cfg[key]
  return t5_lib.T5Config(
    vocab_size=vocab_size,
    dropout_rate=cfg.dropout_rate,
    feed_forward_proj=cfg.feed_forward_proj,
    tie_word_embeddings=cfg.tie_word_embeddings,
    scale_decoder_outputs=cfg.tie_word_embeddings,
    dtype=_dtype(cfg.dtype),
    param_dtype=_dtype(cfg.param_dtype),
    scan_layers=cfg.scan_layers,
    remat=cfg.remat,
    **sizes,
  )


def t5_runtime_overrides(cfg: ml_collections.ConfigDict) -> dict:
  """What a config may change on a pretrained T5: numerics and layout, not shapes."""
  return dict(
    dtype=_dtype(cfg.dtype),
    param_dtype=_dtype(cfg.param_dtype),
    scan_layers=cfg.scan_layers,
    remat=cfg.remat,
    dropout_rate=cfg.dropout_rate,
  )


def rnn_config(cfg: ml_collections.ConfigDict, vocab_size: int, source_vocab_size: int | None):
  from alfsum_jax.models import rnn

  fields = {f.name for f in dataclasses.fields(rnn.RNNConfig)}
  kwargs = {
    k: (tuple(v) if isinstance(v, (list, tuple)) else v) for k, v in cfg.items() if k in fields
  }
  if "dtype" in kwargs:
    kwargs["dtype"] = _dtype(kwargs["dtype"])
  return rnn.RNNConfig(vocab_size=vocab_size, source_vocab_size=source_vocab_size, **kwargs)


def build_model(
  config: ml_collections.ConfigDict,
  target_vocab: int,
  source_vocab: int | None = None,
  t5_cfg: t5_lib.T5Config | None = None,
) -> nn.Module:
  """The flax module of ``config.model.name`` (``t5_cfg``: from a pretrained checkpoint)."""
  name = config.model.name
  if name not in MODELS:
    raise ValueError(f"model.name: expected one of {MODELS}, got {name!r}")
  if name == "t5":
    return t5_lib.T5(t5_cfg or t5_config(config.model.t5, target_vocab))
  from alfsum_jax.models import multimodal, rnn

  if name == "t5_multimodal":
    return multimodal.T5Multimodal(
      multimodal.T5MultimodalConfig(
        t5=t5_cfg or t5_config(config.model.t5, target_vocab),
        conv_channels=tuple(config.model.rnn.conv_channels),
        dropout=config.model.rnn.dropout,
        use_text=bool(config.data.source_view),
      )
    )
  rcfg = rnn_config(config.model.rnn, target_vocab, source_vocab)
  if name == "rnn_text":
    return rnn.TextSeq2Seq(rcfg)
  if name == "rnn_frames":
    return rnn.FrameSeq2Seq(rcfg)
  return multimodal.MultimodalSeq2Seq(rcfg)
