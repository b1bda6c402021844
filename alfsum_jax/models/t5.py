"""T5 (v1.0 and v1.1 / flan-t5) as a pure-functional Flax module matching transformers' PyTorch T5.

v1.0 (``t5-small/base/large``): ReLU feed-forward, LM head tied to the shared
embedding, decoder output scaled by ``d_model**-0.5``. v1.1 / flan-t5: gated
GELU, a separate ``lm_head``, no scaling. The relative position bias is held
once per stack, so every layer is the same function of its own parameters and
a stack can be scanned (``scan_layers``) and rematerialised (``remat``).
Layers are in :mod:`alfsum_jax.models.t5_layers`, Hugging Face I/O in
:mod:`alfsum_jax.models.t5_hf`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from alfsum_jax.contract import PAD_ID, constrain_batch
from alfsum_jax.models import fast_ops
from alfsum_jax.models.interface import BeamLayout
from alfsum_jax.models.t5_config import SHAPE_FIELDS, SIZES, T5Config
from alfsum_jax.models.t5_layers import (
  MLP,
  Attention,
  LMHead,
  RelativePositionBias,
  RMSNorm,
  dropout_layer,
  head_major,
  keys_transposed,
)

__all__ = [
  "SHAPE_FIELDS",
  "SIZES",
  "T5",
  "T5Config",
  "forward_flops",
  "init_params",
  "param_shapes",
]

Array = jax.Array

# --------------------------------------------------------------------------- blocks


class EncoderBlock(nn.Module):
  """Pre-norm self-attention + feed-forward. Scan-compatible: (x, cache, ctx) -> (x, None)."""

  config: T5Config
  deterministic: bool = True

  @nn.compact
  def __call__(self, x_BxLxD: Array, cache: None, ctx: Mapping[str, Array]):
    cfg, det = self.config, self.deterministic
    drop = dropout_layer(cfg, deterministic=det)
    h = RMSNorm(cfg, name="pre_self_attention_norm")(x_BxLxD)
    h = Attention(cfg, det, name="self_attention")(h, h, ctx["bias"], ctx["mask"])
    x_BxLxD = x_BxLxD + drop(h)
    h = MLP(cfg, det, name="mlp")(RMSNorm(cfg, name="pre_mlp_norm")(x_BxLxD))
    return constrain_batch(x_BxLxD + drop(h)), None


class DecoderBlock(nn.Module):
  """Causal self-attention + cross-attention + feed-forward, in one of three modes.

  ``'full'``: teacher forcing over all positions. ``'cross_kv'``: only this
  layer's head-major cross-attention keys and values of
  ``ctx['encoder_outputs']``. ``'step'``: one position; ``cache`` holds this
  layer's ``self_k``/``self_v`` ([N, H, K, T] / [N, H, T, K]) and
  ``cross_k``/``cross_v`` for N / ``group`` rows; the new self-attention keys
  and values are written at ``ctx['step']`` and returned (the cross part is
  not, so a scanned stack never copies it). With ``ctx['origin']`` the
  self-attention cache is read as beam search's addressed layout
  (``Attention.attend_addressed``).
  """

  config: T5Config
  deterministic: bool = True
  mode: str = "full"
  group: int = 1

  @nn.compact
  def __call__(self, x_BxTxD: Array, cache: Any, ctx: Mapping[str, Array]):
    cfg, det = self.config, self.deterministic
    self_attn = Attention(cfg, det, name="self_attention")
    cross_attn = Attention(cfg, det, name="cross_attention")
    if self.mode == "cross_kv":
      cross_k, cross_v = cross_attn.project_kv(ctx["encoder_outputs"])
      return x_BxTxD, {"cross_k": keys_transposed(cross_k), "cross_v": head_major(cross_v)}

    drop = dropout_layer(cfg, deterministic=det)
    h = RMSNorm(cfg, name="pre_self_attention_norm")(x_BxTxD)
    q, k, v = self_attn.project_qkv(h)
    new_cache = None
    if self.mode == "step":
      step = ctx["step"]
      # [N, 1, H, K] -> [N, H, K, 1] / [N, H, 1, K] moves a unit axis: no data movement.
      k = jax.lax.dynamic_update_slice_in_dim(
        cache["self_k"], keys_transposed(k).astype(cache["self_k"].dtype), step, 3
      )
      v = jax.lax.dynamic_update_slice_in_dim(
        cache["self_v"], head_major(v).astype(cache["self_v"].dtype), step, 2
      )
      new_cache = {"self_k": k, "self_v": v}
      if ctx.get("origin") is not None and self.group > 1:
        h = self_attn.attend_addressed(
          head_major(q), k, v, ctx["origin"], self.group, ctx["self_bias"], ctx["self_mask"]
        )
      else:
        h = self_attn.attend_cached(head_major(q), k, v, ctx["self_bias"], ctx["self_mask"])
    else:
      h = self_attn.attend(q, k, v, ctx["self_bias"], ctx["self_mask"])
    x_BxTxD = x_BxTxD + drop(h)

    h = RMSNorm(cfg, name="pre_cross_attention_norm")(x_BxTxD)
    if self.mode == "step":
      q = head_major(cross_attn.project_q(h))
      h = cross_attn.attend_cached(
        q, cache["cross_k"], cache["cross_v"], None, ctx["cross_mask"], group=self.group
      )
    else:
      cross_k, cross_v = cross_attn.project_kv(ctx["encoder_outputs"])
      h = cross_attn.attend(cross_attn.project_q(h), cross_k, cross_v, None, ctx["cross_mask"])
    x_BxTxD = x_BxTxD + drop(h)

    h = MLP(cfg, det, name="mlp")(RMSNorm(cfg, name="pre_mlp_norm")(x_BxTxD))
    return constrain_batch(x_BxTxD + drop(h)), new_cache


def run_layers(block_cls, cfg: T5Config, num_layers: int, x, caches, ctx, **block_kwargs):
  """Applies ``num_layers`` copies of ``block_cls`` (inside a compact method).

  With ``scan_layers`` the parameters live under ``layers`` with a leading
  layer axis and per-layer caches / outputs are stacked on axis 1 (every leaf
  stays batch-leading, [B, num_layers, ...]); otherwise the blocks are
  ``layers_0 .. layers_{n-1}`` and caches are a list, one dict per layer.
  """
  if cfg.remat:
    block_cls = nn.remat(block_cls, prevent_cse=not cfg.scan_layers)
  if cfg.scan_layers:
    scanned = nn.scan(
      block_cls,
      variable_axes={"params": 0},
      split_rngs={"params": True, "dropout": True},
      in_axes=(1, nn.broadcast),
      out_axes=1,
      length=num_layers,
      metadata_params={nn.PARTITION_NAME: "layers"},
    )
    return scanned(cfg, name="layers", **block_kwargs)(x, caches, ctx)
  outputs = []
  for i in range(num_layers):
    layer_cache = None if caches is None else caches[i]
    x, out = block_cls(cfg, name=f"layers_{i}", **block_kwargs)(x, layer_cache, ctx)
    outputs.append(out)
  return x, (None if all(o is None for o in outputs) else outputs)


def _merge_layers(base: Any, update: Any) -> Any:
  """Per-layer cache dicts (lists of dicts, or dicts of stacked leaves), ``update`` winning."""
  if isinstance(base, list):
    return [dict(b, **u) for b, u in zip(base, update)]
  return dict(base, **update)


class Encoder(nn.Module):
  """Bidirectional stack over already-embedded inputs (tokens or projected features)."""

  config: T5Config

  @nn.compact
  def __call__(self, x_BxLxD: Array, mask_BxL: Array, *, deterministic: bool) -> Array:
    cfg = self.config
    positions_L = jnp.arange(x_BxLxD.shape[1])
    ctx = {
      "bias": RelativePositionBias(cfg, bidirectional=True, name="relative_attention_bias")(
        positions_L, positions_L
      ),
      "mask": mask_BxL.astype(bool)[:, None, None, :],
    }
    x_BxLxD = dropout_layer(cfg)(x_BxLxD.astype(cfg.dtype), deterministic=deterministic)
    x_BxLxD, _ = run_layers(
      EncoderBlock, cfg, cfg.num_layers, x_BxLxD, None, ctx, deterministic=deterministic
    )
    x_BxLxD = RMSNorm(cfg, name="final_norm")(x_BxLxD)
    return dropout_layer(cfg)(x_BxLxD, deterministic=deterministic)


class Decoder(nn.Module):
  """Causal stack with cross-attention; see :class:`DecoderBlock` for the modes."""

  config: T5Config

  @nn.compact
  def __call__(
    self,
    x_BxTxD: Array | None,
    encoder_mask_BxL: Array,
    *,
    mode: str = "full",
    encoder_outputs_BxLxD: Array | None = None,
    cache: Any = None,
    step: Array | None = None,
    origin: Array | None = None,
    group: int = 1,
    deterministic: bool = True,
  ):
    cfg = self.config
    position_bias = RelativePositionBias(cfg, bidirectional=False, name="relative_attention_bias")
    ctx = {"cross_mask": encoder_mask_BxL.astype(bool)[:, None, None, :]}
    if mode == "cross_kv":
      ctx["encoder_outputs"] = encoder_outputs_BxLxD
      _, cross = run_layers(
        DecoderBlock, cfg, cfg.num_decoder_layers, encoder_outputs_BxLxD, None, ctx, mode=mode
      )
      return cross
    if mode == "full":
      positions_T = jnp.arange(x_BxTxD.shape[1])
      ctx["encoder_outputs"] = encoder_outputs_BxLxD
      ctx["self_bias"] = position_bias(positions_T, positions_T)
      ctx["self_mask"] = (positions_T[None, :] <= positions_T[:, None])[None, None]
    elif mode == "step":
      layer = cache[0] if isinstance(cache, list) else cache
      key_pos_S = jnp.arange(layer["self_v"].shape[-2])
      ctx["step"] = step
      ctx["origin"] = origin
      ctx["self_bias"] = position_bias(jnp.reshape(step, (1,)), key_pos_S)
      ctx["self_mask"] = (key_pos_S <= step)[None, None, None, :]
    else:
      raise ValueError(f"unknown decoder mode {mode!r}")
    x_BxTxD = dropout_layer(cfg)(x_BxTxD.astype(cfg.dtype), deterministic=deterministic)
    x_BxTxD, new_cache = run_layers(
      DecoderBlock,
      cfg,
      cfg.num_decoder_layers,
      x_BxTxD,
      cache,
      ctx,
      deterministic=deterministic,
      mode=mode,
      group=group,
    )
    x_BxTxD = RMSNorm(cfg, name="final_norm")(x_BxTxD)
    return dropout_layer(cfg)(x_BxTxD, deterministic=deterministic), new_cache


# ---------------------------------------------------------------------------- model


class T5(nn.Module):
  """T5 encoder-decoder implementing :mod:`alfsum_jax.models.interface`.

  ``encoded`` = {'encoder_outputs': [B, L, D], 'encoder_mask': bool [B, L]}.
  The decode cache holds, per decoder layer, the self-attention keys and
  values (``self_k`` [N, H, d_kv, T], ``self_v`` [N, H, T, d_kv]) and the
  cross-attention ones (``cross_k`` / ``cross_v``, over the source), as a list
  of per-layer dicts or, with ``scan_layers``, dicts of leaves stacked on
  axis 1. Where they sit is ``config.beam_layout``: TILED puts all four under
  ``cache['layers']``; SHARED keeps cross K/V under ``cache['shared']`` (one row
  per example) and self K/V under ``cache['beams']``; ADDRESSED moves self K/V to
  ``cache['addressed']`` and keeps ``cache['beams']['origin']`` (int32 [N, T]):
  which row of its example holds each position of a beam's history.
  """

  config: T5Config

  @property
  def beam_layout(self) -> BeamLayout:
    return BeamLayout(self.config.beam_layout)

  @property
  def vocab_size(self) -> int:
    return self.config.vocab_size

  def setup(self):
    cfg = self.config
    self.shared = nn.Embed(
      cfg.vocab_size,
      cfg.d_model,
      dtype=cfg.dtype,
      param_dtype=cfg.param_dtype,
      embedding_init=nn.initializers.normal(1.0),
      name="shared",
    )
    self.encoder = Encoder(cfg, name="encoder")
    self.decoder = Decoder(cfg, name="decoder")
    if not cfg.tie_word_embeddings:
      self.lm_head = LMHead(cfg, name="lm_head")

  # -- pieces a multimodal wrapper reuses ----------------------------------

  def embed_tokens(self, tokens_BxL: Array) -> Array:
    """Shared token embedding in the compute dtype.

    With ``fast_matmul`` rows are gathered from the parameter-dtype table and
    then cast (the same values), so the backward scatter-adds into a float32
    table instead of converting it.
    """
    cfg = self.config
    if cfg.fast_matmul:
      if not jnp.issubdtype(tokens_BxL.dtype, jnp.integer):
        raise ValueError("Input type must be an integer or unsigned integer.")
      return constrain_batch(jnp.take(self.shared.embedding, tokens_BxL, axis=0).astype(cfg.dtype))
    return constrain_batch(self.shared(tokens_BxL))

  def encode_embeds(
    self, embeds_BxLxD: Array, mask_BxL: Array, *, deterministic: bool = True
  ) -> dict:
    """Runs the encoder over given input embeddings (``inputs_embeds`` in HF terms)."""
    outputs = self.encoder(embeds_BxLxD, mask_BxL, deterministic=deterministic)
    return {"encoder_outputs": outputs, "encoder_mask": mask_BxL.astype(bool)}

  def decode(
    self, encoded: dict, decoder_input_tokens_BxT: Array, *, deterministic: bool = True
  ) -> Array:
    """Teacher-forced float32 logits [B, T, V] given the encoder's output."""
    y_BxTxD, _ = self.decoder(
      self.embed_tokens(decoder_input_tokens_BxT),
      encoded["encoder_mask"],
      mode="full",
      encoder_outputs_BxLxD=encoded["encoder_outputs"],
      deterministic=deterministic,
    )
    return self.logits(y_BxTxD)

  def logits(self, y_BxTxD: Array) -> Array:
    """Decoder output -> float32 vocabulary logits (scaled and tied for v1.0)."""
    return constrain_batch(self._logits(y_BxTxD))

  def _logits(self, y_BxTxD: Array) -> Array:
    cfg = self.config
    if cfg.scale_decoder_outputs:
      y_BxTxD = y_BxTxD * (cfg.d_model**-0.5)
    if not cfg.tie_word_embeddings:
      return self.lm_head(y_BxTxD)
    if cfg.fast_matmul:
      return fast_ops.dense(
        y_BxTxD, self.shared.embedding, dtype=cfg.dtype, out_dtype=jnp.float32,
        kernel_transposed=True,
      )  # fmt: skip
    embedding_VxD = self.shared.embedding.astype(cfg.dtype)
    return jnp.einsum("btd,vd->btv", y_BxTxD, embedding_VxD, preferred_element_type=jnp.float32)

  # -- the model interface ---------------------------------------------------

  def __call__(self, batch: Mapping[str, Array], *, deterministic: bool) -> Array:
    tokens_BxL = batch["encoder_input_tokens"]
    encoded = self.encode_embeds(
      self.embed_tokens(tokens_BxL), tokens_BxL != PAD_ID, deterministic=deterministic
    )
    return self.decode(encoded, batch["decoder_input_tokens"], deterministic=deterministic)

  def encode(self, batch: Mapping[str, Array]) -> dict:
    tokens_BxL = batch["encoder_input_tokens"]
    return self.encode_embeds(
      self.embed_tokens(tokens_BxL), tokens_BxL != PAD_ID, deterministic=True
    )

  def init_cache(self, encoded: dict, max_decode_len: int, num_beams: int = 1) -> dict:
    """Zero self-attention K/V for ``max_decode_len`` steps; cross K/V computed once."""
    cfg, layout = self.config, self.beam_layout
    if layout is BeamLayout.TILED and num_beams != 1:
      raise ValueError("a TILED cache has one row per hypothesis: beam search tiles it")
    cross = self.decoder(
      None,
      encoded["encoder_mask"],
      mode="cross_kv",
      encoder_outputs_BxLxD=encoded["encoder_outputs"],
    )
    rows = encoded["encoder_outputs"].shape[0] * num_beams
    k_shape = (rows, cfg.num_heads, cfg.d_kv, max_decode_len)
    v_shape = (rows, cfg.num_heads, max_decode_len, cfg.d_kv)
    if cfg.scan_layers:
      n = cfg.num_decoder_layers
      own = {
        "self_k": jnp.zeros((rows, n) + k_shape[1:], cfg.dtype),
        "self_v": jnp.zeros((rows, n) + v_shape[1:], cfg.dtype),
      }
    else:
      zeros_k, zeros_v = jnp.zeros(k_shape, cfg.dtype), jnp.zeros(v_shape, cfg.dtype)
      own = [{"self_k": zeros_k, "self_v": zeros_v} for _ in cross]
    if layout is BeamLayout.TILED:
      return {"layers": _merge_layers(own, cross)}
    if layout is BeamLayout.SHARED:
      return {"shared": {"layers": cross}, "beams": {"layers": own}}
    origin = jnp.zeros((rows, max_decode_len), jnp.int32)
    return {"shared": {"layers": cross}, "beams": {"origin": origin}, "addressed": {"layers": own}}

  def decode_step(
    self, encoded: dict, cache: dict, tokens_N: Array, step: Array, num_beams: int = 1
  ):
    """One cached decoder step at position ``step`` -> (float32 logits [N, V], cache).

    ADDRESSED: row ``r`` writes this position's K/V into its own cache row and
    records ``origin[r, step] = r mod num_beams``.
    """
    step = jnp.asarray(step, jnp.int32)
    layout = self.beam_layout
    embedded = self.embed_tokens(tokens_N[:, None])
    mask = encoded["encoder_mask"]
    if layout is BeamLayout.TILED:
      y, own = self.decoder(embedded, mask, mode="step", cache=cache["layers"], step=step)
      return self.logits(y)[:, 0], {"layers": _merge_layers(cache["layers"], own)}
    cross = cache["shared"]["layers"]
    if layout is BeamLayout.SHARED:
      layers = _merge_layers(cache["beams"]["layers"], cross)
      y, own = self.decoder(embedded, mask, mode="step", cache=layers, step=step, group=num_beams)
      return self.logits(y)[:, 0], dict(cache, beams={"layers": own})
    rows = tokens_N.shape[0]
    own_N = (jnp.arange(rows, dtype=jnp.int32) % num_beams)[:, None]
    origin = jax.lax.dynamic_update_slice_in_dim(cache["beams"]["origin"], own_N, step, 1)
    layers = _merge_layers(cache["addressed"]["layers"], cross)
    y, own = self.decoder(
      embedded, mask, mode="step", cache=layers, step=step, origin=origin, group=num_beams
    )
    new = dict(cache, beams={"origin": origin}, addressed={"layers": own})
    return self.logits(y)[:, 0], new


# -------------------------------------------------------------------------- helpers


def forward_flops(cfg: T5Config, batch: int, src: int, tgt: int) -> float:
  """Matmul FLOPs (2 per multiply-add) of one teacher-forced forward pass, padding included."""
  d, h, k, f = cfg.d_model, cfg.num_heads, cfg.d_kv, cfg.d_ff
  inner = h * k
  ffn = (3 if cfg.is_gated else 2) * d * f
  enc_layer = src * (4 * d * inner + ffn) + 2 * src * src * inner  # q,k,v,o + mlp; QK^T and AV
  dec_layer = (
    tgt * (4 * d * inner + 2 * d * inner + ffn)  # self q,k,v,o + cross q,o + mlp
    + 2 * src * d * inner  # cross k,v
    + 2 * tgt * tgt * inner
    + 2 * tgt * src * inner
  )
  head = tgt * d * cfg.vocab_size
  return 2.0 * batch * (cfg.num_layers * enc_layer + cfg.num_decoder_layers * dec_layer + head)


def dummy_batch(batch_size: int = 1, length: int = 1) -> dict:
  """Smallest batch that ``T5.init`` needs (parameter shapes do not depend on it)."""
  tokens = jnp.ones((batch_size, length), jnp.int32)
  return {"encoder_input_tokens": tokens, "decoder_input_tokens": tokens}


def init_params(config: T5Config, rng: Array) -> dict:
  """Freshly initialised parameters (the ``'params'`` collection)."""
  return T5(config).init(rng, dummy_batch(), deterministic=True)["params"]


def param_shapes(config: T5Config) -> dict:
  """The params pytree of ``jax.ShapeDtypeStruct`` leaves, without allocating."""
  return jax.eval_shape(lambda: init_params(config, jax.random.PRNGKey(0)))
