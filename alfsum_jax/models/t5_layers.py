"""T5's layers: RMS norm, relative position bias, attention, feed-forward, LM head.

The semantics are t5x's (``examples/t5/layers.py``): RMS norm in float32, no
1/sqrt(d) in the attention logits, softmax, bias and masks in float32 whatever
the compute dtype. ``config.fast_matmul`` routes projections and attention
matmuls through :mod:`alfsum_jax.models.fast_ops` (the CPU kernels);
otherwise they are plain ``nn.Dense`` / ``einsum`` as t5x writes them. The
architecture that stacks these is :mod:`alfsum_jax.models.t5`.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from alfsum_jax.models import fast_ops
from alfsum_jax.models.t5_config import T5Config

Array = jax.Array

_F32 = jnp.float32
_MASK_VALUE = float(np.finfo(np.float32).min)


def relative_position_bucket(
  relative_position: Array, *, bidirectional: bool, num_buckets: int, max_distance: int
) -> Array:
  """T5's bucketing of ``memory_position - query_position`` (int32 in, int32 out).

  Half the buckets are exact small distances, the rest log-spaced up to
  ``max_distance``. The float arithmetic mirrors transformers' order of
  operations in float32 so that bucket boundaries fall on the same integers.
  """
  buckets = jnp.zeros_like(relative_position)
  if bidirectional:
    num_buckets //= 2
    buckets = buckets + (relative_position > 0).astype(jnp.int32) * num_buckets
    distance = jnp.abs(relative_position)
  else:
    distance = -jnp.minimum(relative_position, 0)
  max_exact = num_buckets // 2
  is_small = distance < max_exact
  # Clamp below only to keep log() finite where the result is discarded.
  safe = jnp.maximum(distance, max_exact).astype(_F32)
  large = max_exact + (
    jnp.log(safe / max_exact) / math.log(max_distance / max_exact) * (num_buckets - max_exact)
  ).astype(jnp.int32)
  large = jnp.minimum(large, num_buckets - 1)
  return buckets + jnp.where(is_small, distance, large)


class RMSNorm(nn.Module):
  """T5 layer norm: scale only, no mean subtraction, statistics in float32."""

  config: T5Config

  @nn.compact
  def __call__(self, x: Array) -> Array:
    cfg = self.config
    scale = self.param("scale", nn.initializers.ones, (x.shape[-1],), cfg.param_dtype)
    x32 = x.astype(_F32)
    variance = jnp.mean(jnp.square(x32), axis=-1, keepdims=True)
    y = x32 * jax.lax.rsqrt(variance + cfg.layer_norm_epsilon)
    return (scale.astype(_F32) * y).astype(cfg.dtype)


class RelativePositionBias(nn.Module):
  """The per-stack learned bias table: [num_buckets, H] -> bias [1, H, Q, K] (float32)."""

  config: T5Config
  bidirectional: bool

  @nn.compact
  def __call__(self, query_pos_Q: Array, key_pos_K: Array) -> Array:
    cfg = self.config
    table_NxH = self.param(
      "embedding",
      nn.initializers.normal(cfg.d_model**-0.5),
      (cfg.relative_attention_num_buckets, cfg.num_heads),
      cfg.param_dtype,
    )
    bucket_QxK = relative_position_bucket(
      key_pos_K[None, :] - query_pos_Q[:, None],
      bidirectional=self.bidirectional,
      num_buckets=cfg.relative_attention_num_buckets,
      max_distance=cfg.relative_attention_max_distance,
    )
    bias_QxKxH = jnp.take(table_NxH.astype(_F32), bucket_QxK, axis=0)
    return jnp.transpose(bias_QxKxH, (2, 0, 1))[None]


class Dense(nn.Module):
  """Bias-free ``x @ kernel`` through ``fast_ops.dense``; parameters exactly as ``nn.Dense``'s.

  The kernel is created in ``setup`` (its input size is given), so sibling
  projections of one input can be run as one matmul (:func:`dense_group`).
  """

  features: int
  in_features: int
  config: T5Config
  kernel_init: Any

  def setup(self):
    cfg = self.config
    self.kernel = self.param(
      "kernel", self.kernel_init, (self.in_features, self.features), cfg.param_dtype
    )

  def __call__(self, x: Array) -> Array:
    return fast_ops.dense(x, self.kernel, dtype=self.config.dtype)


def dense_group(x: Array, projections: tuple[nn.Module, ...]) -> tuple[Array, ...]:
  """``tuple(p(x) for p in projections)``; ``fast_ops`` projections as one matmul.

  Q/K/V of self-attention (and K/V of cross-attention, wi_0/wi_1 of a gated
  MLP) share their input: concatenating the kernels makes one larger dot
  in each of forward, input gradient and weight gradient, and one transpose
  of ``x`` instead of one per projection. The parameters stay separate.
  """
  if len(projections) == 1 or not all(isinstance(p, Dense) for p in projections):
    return tuple(p(x) for p in projections)
  cfg = projections[0].config
  kernel = jnp.concatenate([p.kernel for p in projections], axis=1)
  y = fast_ops.dense(x, kernel, dtype=cfg.dtype)
  splits = np.cumsum([p.features for p in projections])[:-1]
  return tuple(jnp.split(y, splits, axis=-1))


class FastDropout(nn.Module):
  """``nn.Dropout`` with ``fast_ops.dropout``'s hash-based mask (same call signature)."""

  rate: float
  deterministic: bool | None = None

  @nn.compact
  def __call__(self, x: Array, deterministic: bool | None = None) -> Array:
    deterministic = nn.merge_param("deterministic", self.deterministic, deterministic)
    if deterministic or self.rate == 0.0:
      return x
    return fast_ops.dropout(x, self.rate, self.make_rng("dropout"))


def dropout_layer(cfg: T5Config, deterministic: bool | None = None) -> nn.Module:
  cls = FastDropout if cfg.fast_dropout else nn.Dropout
  return cls(cfg.dropout_rate, deterministic=deterministic)


def dense_layer(
  cfg: T5Config, features: int, in_features: int, fan_in: float, name: str
) -> nn.Module:
  """Bias-free projection initialised like Hugging Face's T5 (std = fan_in**-0.5)."""
  if cfg.fast_matmul:
    return Dense(features, in_features, cfg, nn.initializers.normal(fan_in**-0.5), name=name)
  return nn.Dense(
    features,
    use_bias=False,
    dtype=cfg.dtype,
    param_dtype=cfg.param_dtype,
    kernel_init=nn.initializers.normal(fan_in**-0.5),
    name=name,
  )


class Attention(nn.Module):
  """Multi-head attention without 1/sqrt(d) scaling; bias/mask/softmax in float32.

  Split into projections and ``attend`` so the decoder can cache K/V.
  """

  config: T5Config
  deterministic: bool = True

  def setup(self):
    cfg = self.config
    inner = cfg.num_heads * cfg.d_kv
    self.q = dense_layer(cfg, inner, cfg.d_model, cfg.d_model * cfg.d_kv, "q")
    self.k = dense_layer(cfg, inner, cfg.d_model, cfg.d_model, "k")
    self.v = dense_layer(cfg, inner, cfg.d_model, cfg.d_model, "v")
    self.o = dense_layer(cfg, cfg.d_model, inner, inner, "o")
    self.dropout = dropout_layer(cfg, deterministic=self.deterministic)

  def _split_heads(self, x_BxTxI: Array) -> Array:
    cfg = self.config
    return x_BxTxI.reshape(*x_BxTxI.shape[:-1], cfg.num_heads, cfg.d_kv)

  def project_q(self, x_BxTxD: Array) -> Array:
    return self._split_heads(self.q(x_BxTxD))

  def project_kv(self, x_BxSxD: Array) -> tuple[Array, Array]:
    k, v = dense_group(x_BxSxD, (self.k, self.v))
    return self._split_heads(k), self._split_heads(v)

  def project_qkv(self, x_BxTxD: Array) -> tuple[Array, Array, Array]:
    """Self-attention's q, k, v of one input (one matmul with ``fast_matmul``)."""
    return tuple(self._split_heads(y) for y in dense_group(x_BxTxD, (self.q, self.k, self.v)))

  def attend(self, q_BxTxHxK, k_BxSxHxK, v_BxSxHxK, bias_1xHxTxS, mask_Bx1xTxS) -> Array:
    """Softmax(q.k + bias) @ v, masked where ``mask`` is False; returns BxTxD."""
    if self.config.fast_matmul and q_BxTxHxK.shape[1] > 1:
      return self._attend_head_major(q_BxTxHxK, k_BxSxHxK, v_BxSxHxK, bias_1xHxTxS, mask_Bx1xTxS)
    logits_BxHxTxS = jnp.einsum(
      "bthk,bshk->bhts", q_BxTxHxK, k_BxSxHxK, preferred_element_type=_F32
    )
    if bias_1xHxTxS is not None:
      logits_BxHxTxS = logits_BxHxTxS + bias_1xHxTxS
    logits_BxHxTxS = jnp.where(mask_Bx1xTxS, logits_BxHxTxS, _MASK_VALUE)
    probs_BxHxTxS = jax.nn.softmax(logits_BxHxTxS, axis=-1)
    probs_BxHxTxS = self.dropout(probs_BxHxTxS).astype(self.config.dtype)
    out_BxTxHxK = jnp.einsum("bhts,bshk->bthk", probs_BxHxTxS, v_BxSxHxK)
    return self.o(out_BxTxHxK.reshape(*out_BxTxHxK.shape[:2], -1))

  def _attend_head_major(
    self, q_BxTxHxK, k_BxSxHxK, v_BxSxHxK, bias_1xHxTxS, mask_Bx1xTxS
  ) -> Array:
    """``attend`` on [B*H, T, K] copies with ``fast_ops.bmm`` (training / teacher forcing).

    The same math; the two attention matmuls and their four gradients all
    run as batch-leading, row-major dots (bf16 operands, f32 results in
    bf16 mode). Cached single-position decoding uses ``attend_cached``.
    """
    cfg = self.config
    b, t, h, k = q_BxTxHxK.shape
    s = k_BxSxHxK.shape[1]

    def heads(x_BxLxHxK):
      return jnp.transpose(x_BxLxHxK, (0, 2, 1, 3)).reshape(b * h, x_BxLxHxK.shape[1], k)

    logits_BxHxTxS = fast_ops.bmm(
      heads(q_BxTxHxK), heads(k_BxSxHxK), transpose_b=True, dtype=cfg.dtype, out_dtype=_F32
    ).reshape(b, h, t, s)
    if bias_1xHxTxS is not None:
      if bias_1xHxTxS.shape == (1,) + logits_BxHxTxS.shape[1:]:
        logits_BxHxTxS = fast_ops.add_broadcast(logits_BxHxTxS, bias_1xHxTxS)
      else:
        logits_BxHxTxS = logits_BxHxTxS + bias_1xHxTxS
    logits_BxHxTxS = jnp.where(mask_Bx1xTxS, logits_BxHxTxS, _MASK_VALUE)
    probs_BxHxTxS = jax.nn.softmax(logits_BxHxTxS, axis=-1)
    probs_BxHxTxS = self.dropout(probs_BxHxTxS).astype(cfg.dtype)
    out_BHxTxK = fast_ops.bmm(probs_BxHxTxS.reshape(b * h, t, s), heads(v_BxSxHxK), dtype=cfg.dtype)
    out_BxTxI = jnp.transpose(out_BHxTxK.reshape(b, h, t, k), (0, 2, 1, 3)).reshape(b, t, h * k)
    return self.o(out_BxTxI)

  def attend_cached(
    self, q_NxHx1xK, kT_BxHxKxS, v_BxHxSxK, bias_1xHx1xS, mask_Bx1x1xS, group: int = 1
  ) -> Array:
    """``attend`` for one query position against a head-major cache.

    Keys are stored transposed, [B, H, K, S], values [B, H, S, K] (the layout
    t5x uses on TPU): both dots are batched [M, K] x [K, N] products over the
    cache as it is stored. ``group`` queries share one cache row (beam search's
    beams of one example reading its cross-attention keys and values): they
    attend as one [group, S] block per example and head.
    """
    cfg = self.config
    n, h, _, d = q_NxHx1xK.shape
    b, g = kT_BxHxKxS.shape[0], group
    if n != b * g:
      raise ValueError(f"{n} query rows for a cache of {b} rows in groups of {g}")
    q_BxHxGxK = jnp.transpose(q_NxHx1xK.reshape(b, g, h, d), (0, 2, 1, 3))
    logits_BxHxGxS = jnp.einsum(
      "bhqk,bhks->bhqs", q_BxHxGxK, kT_BxHxKxS, preferred_element_type=_F32
    )
    if bias_1xHx1xS is not None:
      logits_BxHxGxS = logits_BxHxGxS + bias_1xHx1xS
    logits_BxHxGxS = jnp.where(mask_Bx1x1xS, logits_BxHxGxS, _MASK_VALUE)
    probs_BxHxGxS = jax.nn.softmax(logits_BxHxGxS, axis=-1)
    probs_BxHxGxS = self.dropout(probs_BxHxGxS).astype(cfg.dtype)
    out_BxHxGxK = jnp.einsum("bhqs,bhsk->bhqk", probs_BxHxGxS, v_BxHxSxK)
    return self.o(jnp.transpose(out_BxHxGxK, (0, 2, 1, 3)).reshape(n, 1, h * d))

  def attend_addressed(
    self, q_NxHx1xK, kT_NxHxKxT, v_NxHxTxK, origin_NxT, group: int, bias_1xHx1xT, mask_1x1x1xT
  ) -> Array:
    """Self-attention of beam search's rows over a cache that is never reordered.

    The N = B * G rows are G beams per example; row (b, g) wrote the K/V of
    position t into its own row, slot t, whatever beam it was then, and
    ``origin[(b, g), t]`` (in [0, G)) says which row of example b holds
    the t-th position of beam g's history now (the model writes it, beam
    search reorders it with the beams: an int per position instead of the
    whole K/V cache). Every cache row j of example b scores the G queries
    of b in one batched dot per (row, head), [G, K] x [K, T], on the cache
    as it is stored (no reshape of it, which made XLA copy it), and for
    each query and position the row ``origin`` names is selected; the
    values are summed the same way. The selection is exact (a choice, not
    a product); only the order of the float sum over positions differs
    from reading a gathered cache.
    """
    cfg = self.config
    n, h, _, d = q_NxHx1xK.shape
    b, t = n // group, kT_NxHxKxT.shape[-1]
    # queries of row j's example, for every row j: [N, H, G, K] (small)
    q_BxHxGxK = jnp.transpose(q_NxHx1xK.reshape(b, group, h, d), (0, 2, 1, 3))
    q_NxHxGxK = jnp.repeat(q_BxHxGxK, group, axis=0)
    scores_NxHxGxT = jnp.einsum(
      "nhgk,nhkt->nhgt", q_NxHxGxK, kT_NxHxKxT, preferred_element_type=_F32
    )
    # pick[(b, j), 0, g, t]: row j of example b holds position t of beam g
    origin_Bx1xGxT = origin_NxT.reshape(b, 1, group, t)
    rows_1xGx1x1 = jnp.arange(group, dtype=origin_NxT.dtype).reshape(1, group, 1, 1)
    pick_Nx1xGxT = (origin_Bx1xGxT == rows_1xGx1x1).reshape(n, 1, group, t)
    picked_BxJxHxGxT = jnp.where(pick_Nx1xGxT, scores_NxHxGxT, 0.0).reshape(b, group, h, group, t)
    logits_BxHxGxT = jnp.sum(picked_BxJxHxGxT, axis=1)
    if bias_1xHx1xT is not None:
      logits_BxHxGxT = logits_BxHxGxT + bias_1xHx1xT
    logits_BxHxGxT = jnp.where(mask_1x1x1xT, logits_BxHxGxT, _MASK_VALUE)
    probs_BxHxGxT = jax.nn.softmax(logits_BxHxGxT, axis=-1)
    probs_BxHxGxT = self.dropout(probs_BxHxGxT)
    probs_NxHxGxT = jnp.where(pick_Nx1xGxT, jnp.repeat(probs_BxHxGxT, group, axis=0), 0.0)
    out_NxHxGxK = jnp.einsum(
      "nhgt,nhtk->nhgk", probs_NxHxGxT.astype(cfg.dtype), v_NxHxTxK, preferred_element_type=_F32
    )
    out_BxHxGxK = jnp.sum(out_NxHxGxK.reshape(b, group, h, group, d), axis=1).astype(cfg.dtype)
    return self.o(jnp.transpose(out_BxHxGxK, (0, 2, 1, 3)).reshape(n, 1, h * d))

  def __call__(self, x_BxTxD, kv_BxSxD, bias_1xHxTxS, mask_Bx1xTxS) -> Array:
    if kv_BxSxD is x_BxTxD:
      return self.attend(*self.project_qkv(x_BxTxD), bias_1xHxTxS, mask_Bx1xTxS)
    return self.attend(
      self.project_q(x_BxTxD), *self.project_kv(kv_BxSxD), bias_1xHxTxS, mask_Bx1xTxS
    )


class MLP(nn.Module):
  """T5 feed-forward: wi -> act (-> * wi_1 when gated) -> dropout -> wo."""

  config: T5Config
  deterministic: bool = True

  @nn.compact
  def __call__(self, x_BxTxD: Array) -> Array:
    cfg = self.config
    if cfg.is_gated:
      h0, h1 = dense_group(
        x_BxTxD,
        (
          dense_layer(cfg, cfg.d_ff, cfg.d_model, cfg.d_model, "wi_0"),
          dense_layer(cfg, cfg.d_ff, cfg.d_model, cfg.d_model, "wi_1"),
        ),
      )
      h = cfg.activation(h0) * h1
    else:
      h = cfg.activation(dense_layer(cfg, cfg.d_ff, cfg.d_model, cfg.d_model, "wi")(x_BxTxD))
    h = dropout_layer(cfg)(h, deterministic=self.deterministic)
    return dense_layer(cfg, cfg.d_model, cfg.d_ff, cfg.d_ff, "wo")(h)


def head_major(x_BxLxHxK: Array) -> Array:
  """[B, L, H, K] -> [B, H, L, K], the decode cache layout."""
  return jnp.swapaxes(x_BxLxHxK, 1, 2)


def keys_transposed(k_BxLxHxK: Array) -> Array:
  """[B, L, H, K] -> [B, H, K, L], the decode cache layout of keys."""
  return jnp.transpose(k_BxLxHxK, (0, 2, 3, 1))


class LMHead(nn.Module):
  """Untied output projection; kernel [D, V] (= Hugging Face ``lm_head.weight``.T)."""

  config: T5Config

  @nn.compact
  def __call__(self, x_BxTxD: Array) -> Array:
    cfg = self.config
    kernel = self.param(
      "kernel",
      nn.initializers.normal(cfg.d_model**-0.5),
      (cfg.d_model, cfg.vocab_size),
      cfg.param_dtype,
    )
    if cfg.fast_matmul:
      return fast_ops.dense(x_BxTxD, kernel, dtype=cfg.dtype, out_dtype=_F32)
    return jnp.einsum("btd,dv->btv", x_BxTxD, kernel.astype(cfg.dtype), preferred_element_type=_F32)
