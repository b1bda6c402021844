"""Multimodal models: frames + text (PDDL or actions) -> text.

:class:`MultimodalSeq2Seq` (Appendix A, "Multimodal Image and text to text")
---------------------------------------------------------------------------
The image encoder of :class:`~alfsum_jax.models.rnn.FrameSeq2Seq` plus a text
encoder (``Embed(V_src, 512)`` + 3-layer BiGRU 512) over
``encoder_input_tokens``, and the same attention-GRU decoder, whose fuse layer
becomes Linear(3072 -> 512). Our reading of 3072::

    3072 = token embedding (512) + image attention context (1024)
           + text representation (1536 = BiGRU part 1024 + embedding part 512)

The paper attends over the image memory only and "concatenates the resulting
vector representation" of the text with the image representations, so with
``attention='image'`` (default) the text representation is a per-example
summary fed at every step: ``[fwd state at the last token; bwd state at the
first token; mean of the real tokens' embeddings]``. With ``attention='both'``
it is instead an attention context over the text memory ``[BiGRU output_j;
embedding_j]`` (its own key projection 1536 -> 512), so the fuse layer keeps
3072 inputs. The initial decoder state is ``tanh(Linear(2048 -> 512))`` of the
image and text summaries. The output layer is Linear(1024 -> V) over
``[h_t; x_t]`` as in the image model.

Parameter count at paper sizes ('image' attention), output vocabulary V,
source vocabulary V_src::

    frame encoder (convs + BiGRU)            15,915,168
    text BiGRU (first layer sees 512)        12,601,344
    image keys 1024 -> 512                      524,288
    bridge Linear(2048, 512)                  1,049,088
    Linear(3072, 512)                         1,573,376
    GRU(512, 512)                             1,575,936
    text embedding                                512 V_src
    decoder embedding + output               1,537 V
    total                                    33,239,200 + 512 V_src + 1,537 V

The paper's 43,133,948 leaves 9,894,748 = 512 V_src + 1,537 V. One shared
vocabulary size (V = V_src) gives V = 4,829.06: V = 4,829 yields 43,133,821
(127 fewer). Keeping the image model's V = 4,646 gives V_src = 5,378.6
(V_src = 5,379: 202 more). As for the image model, the step in V is so small
that some V always lands within a few hundred parameters: the closeness is
not evidence for this reading, only consistency with it.

:class:`T5Multimodal` (beyond the paper)
----------------------------------------
Frames through the conv stack, flattened and projected by a Dense to the T5
``d_model``, concatenated along the sequence axis after T5's token
embeddings of ``encoder_input_tokens``; the T5 encoder runs on that joint
sequence with the joint mask (``T5.encode_embeds``), and the T5 decoder is
used unchanged (``encoded`` and the cache are T5's). Each row is packed as
``[real tokens; real frames; padding]`` so that T5's relative positions
between tokens and frames do not depend on how much padding the batch has.
With ``use_text=False`` the encoder sees the frames only (the paper's
"CNN features sized to feed a T5" experiment). Pretrained T5 weights go
under ``params['t5']``.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

from alfsum_jax.models import rnn, t5
from alfsum_jax.models.interface import PAD_ID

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
  beam_invariant_cache_keys: ClassVar[frozenset] = t5.T5.beam_invariant_cache_keys  # its T5's cache
  beam_shares_invariant_state: ClassVar[bool] = t5.T5.beam_shares_invariant_state
  beam_addressed_cache_keys: ClassVar[frozenset] = t5.T5.beam_addressed_cache_keys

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

  def init_cache(self, encoded: dict, max_decode_len: int) -> dict:
    return self.t5.init_cache(encoded, max_decode_len)

  def decode_step(self, encoded: dict, cache: dict, tokens_B: jax.Array, step: jax.Array):
    return self.t5.decode_step(encoded, cache, tokens_B, step)
