"""Multimodal models: frames + text (PDDL or actions) -> text.

:class:`MultimodalSeq2Seq` is the paper's (Appendix A): the frame encoder of
:class:`~alfsum_jax.models.rnn.FrameSeq2Seq` beside a text BiGRU, concatenated
into one attention-GRU decoder. :class:`T5Multimodal` goes beyond the paper:
projected frame features and T5's token embeddings share one T5 encoder (as
scenic's vid2seq concatenates visual and text encodings). docs/MODELS.md gives
the reading of the paper's sizes.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

from alfsum_jax.contract import PAD_ID
from alfsum_jax.models import rnn, t5
from alfsum_jax.models.interface import BeamLayout

Array = jax.Array


class MultimodalSeq2Seq(rnn.AttentionSeq2Seq):
  """Frames + source text -> text: two BiGRU encoders, one attention-GRU decoder."""

  def memory_names(self):
    if self.config.attention == "image":
      return ("image",)
    if self.config.attention == "both":
      return ("image", "text")
    raise ValueError(
      f"RNNConfig.attention: expected 'image' or 'both', got {self.config.attention!r}"
    )

  def setup(self):
    super().setup()
    self.frame_encoder = rnn.FrameEncoder(self.config)
    self.text_encoder = rnn.TextEncoder(self.config)

  def _encode(self, batch, deterministic):
    mask_BxF = batch["encoder_feature_mask"].astype(bool)
    image_out, image_summary = self.frame_encoder(
      batch["encoder_features"], mask_BxF, deterministic=deterministic
    )
    text_out, text_summary, emb_BxLxE, mask_BxL = self.text_encoder(
      batch["encoder_input_tokens"], deterministic=deterministic
    )
    summary_BxS = jnp.concatenate([image_summary, text_summary], axis=-1)
    if self.config.attention == "both":
      text_memory = jnp.concatenate([text_out, emb_BxLxE], axis=-1)
      return self._pack([(image_out, mask_BxF), (text_memory, mask_BxL)], summary_BxS)
    count_Bx1 = jnp.maximum(jnp.sum(mask_BxL, axis=1, keepdims=True), 1)
    mean_emb_BxE = jnp.sum(emb_BxLxE, axis=1) / count_Bx1  # padding embeddings are zeroed
    static_BxS = jnp.concatenate([text_summary, mean_emb_BxE], axis=-1)
    return self._pack([(image_out, mask_BxF)], summary_BxS, static_BxS)


# --------------------------------------------------------------- T5 variant


@dataclasses.dataclass(frozen=True)
class T5MultimodalConfig:
  """A T5 plus the frame projector (conv stack as Appendix A, then Dense to d_model)."""

  t5: t5.T5Config
  conv_channels: tuple[int, ...] = (128, 32)
  dropout: float = 0.1
  batch_norm: bool = False
  bn_momentum: float = 0.99
  use_text: bool = True

  @property
  def vocab_size(self) -> int:
    return self.t5.vocab_size


def _take_rows(x_BxNxD: jax.Array, idx_BxM: jax.Array) -> jax.Array:
  return jax.vmap(lambda row, idx: row[idx])(x_BxNxD, idx_BxM)


def pack_tokens_and_frames(text_BxLxD, text_mask_BxL, frames_BxFxD, frame_mask_BxF):
  """Per row ``[real tokens; real frames; padding]`` of length L + F, and its mask.

  Both inputs are assumed left-aligned (padding at the end), as everywhere.
  """
  num_text_Bx1 = jnp.sum(text_mask_BxL, axis=1, keepdims=True)
  num_frames_Bx1 = jnp.sum(frame_mask_BxF, axis=1, keepdims=True)
  length, frames = text_BxLxD.shape[1], frames_BxFxD.shape[1]
  pos_1xP = jnp.arange(length + frames)[None, :]
  is_text_BxP = pos_1xP < num_text_Bx1
  is_frame_BxP = ~is_text_BxP & (pos_1xP < num_text_Bx1 + num_frames_Bx1)
  text_idx_BxP = jnp.broadcast_to(jnp.clip(pos_1xP, 0, length - 1), is_text_BxP.shape)
  text_BxPxD = _take_rows(text_BxLxD, text_idx_BxP)
  frame_BxPxD = _take_rows(frames_BxFxD, jnp.clip(pos_1xP - num_text_Bx1, 0, frames - 1))
  joint_BxPxD = jnp.where(
    is_text_BxP[..., None], text_BxPxD, jnp.where(is_frame_BxP[..., None], frame_BxPxD, 0)
  )
  return joint_BxPxD, is_text_BxP | is_frame_BxP


class T5Multimodal(nn.Module):
  """Frames (+ source text) -> text with a T5 whose encoder reads projected frame features."""

  config: T5MultimodalConfig

  @property
  def beam_layout(self) -> BeamLayout:  # the decoder is its T5's
    return BeamLayout(self.config.t5.beam_layout)

  @property
  def vocab_size(self) -> int:
    return self.config.vocab_size

  def setup(self):
    cfg = self.config
    self.t5 = t5.T5(cfg.t5)
    self.frame_convs = rnn.FrameConvStack(
      cfg.conv_channels, cfg.batch_norm, cfg.bn_momentum, cfg.t5.dtype
    )
    self.frame_proj = nn.Dense(cfg.t5.d_model, dtype=cfg.t5.dtype)
    self.frame_dropout = nn.Dropout(cfg.dropout)

  def _encode(self, batch: dict, deterministic: bool) -> dict:
    frame_mask_BxF = batch["encoder_feature_mask"].astype(bool)
    x_BxFxD = self.frame_convs(
      batch["encoder_features"], frame_mask_BxF, deterministic=deterministic
    )
    x_BxFxD = self.frame_dropout(x_BxFxD, deterministic=deterministic)
    frames_BxFxD = self.frame_proj(x_BxFxD)
    if not self.config.use_text:
      return self.t5.encode_embeds(frames_BxFxD, frame_mask_BxF, deterministic=deterministic)
    tokens_BxL = batch["encoder_input_tokens"]
    text_BxLxD = self.t5.embed_tokens(tokens_BxL)
    joint_BxPxD, mask_BxP = pack_tokens_and_frames(
      text_BxLxD, tokens_BxL != PAD_ID, frames_BxFxD.astype(text_BxLxD.dtype), frame_mask_BxF
    )
    return self.t5.encode_embeds(joint_BxPxD, mask_BxP, deterministic=deterministic)

  def __call__(self, batch: dict, *, deterministic: bool) -> jax.Array:
    encoded = self._encode(batch, deterministic)
    return self.t5.decode(encoded, batch["decoder_input_tokens"], deterministic=deterministic)

  def encode(self, batch: dict) -> dict:
    return self._encode(batch, True)

  def init_cache(self, encoded: dict, max_decode_len: int, num_beams: int = 1) -> dict:
    return self.t5.init_cache(encoded, max_decode_len, num_beams)

  def decode_step(
    self, encoded: dict, cache: dict, tokens_N: jax.Array, step: jax.Array, num_beams: int = 1
  ):
    return self.t5.decode_step(encoded, cache, tokens_N, step, num_beams)
