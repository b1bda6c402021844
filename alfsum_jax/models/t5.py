"""A pure-functional Flax (linen) T5 that matches Hugging Face's PyTorch T5.

transformers 5.x dropped its Flax T5, so this module owns one. It covers both
families that share the architecture:

* T5 v1.0 (``t5-small/base/large``): ReLU feed-forward, LM head tied to the
  shared embedding, decoder output scaled by ``d_model**-0.5`` before the head.
* T5 v1.1 / flan-t5: gated-GELU (tanh GELU) feed-forward, separate
  ``lm_head``, no output scaling.

The relative position bias is computed once per stack (layer 0 of each stack
owns the table, exactly as in the original), so every layer of a stack is the
same function of its own parameters and the stack can be ``nn.scan``-ed
(``scan_layers``) and rematerialised (``remat``).

The model implements ``alfsum_jax.models.interface``: ``__call__``,
``encode``, ``init_cache`` and ``decode_step``, plus the lower-level
``embed_tokens`` / ``encode_embeds`` / ``decode`` used by multimodal
wrappers that feed projected frame features through the encoder.

Numerics: RMS norm, softmax, the position bias and the mask arithmetic run in
float32 whatever ``dtype`` is; logits are always float32. Attention logits are
not scaled by 1/sqrt(d_kv) (T5 folds that into the initialisation).
"""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses
import math
from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from alfsum_jax.models import fast_ops
from alfsum_jax.models.interface import PAD_ID

Array = jax.Array
Cache = Any

_F32 = jnp.float32
_MASK_VALUE = float(np.finfo(np.float32).min)

# Hugging Face activation names (config.dense_act_fn) -> functions.
_ACTIVATIONS = {
  "relu": jax.nn.relu,
  "gelu": lambda x: jax.nn.gelu(x, approximate=False),
  "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
  "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
  "silu": jax.nn.silu,
}


# --------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------


def _as_dtype(value: Any) -> jnp.dtype:
  return jnp.dtype(value)


@dataclasses.dataclass(frozen=True)
class T5Config:
  """Architecture and numerics of a T5 model (hashable: usable as a static arg).

  ``tie_word_embeddings`` says whether the LM head reuses the shared
  embedding; ``scale_decoder_outputs`` whether the decoder output is
  multiplied by ``d_model**-0.5`` before the head. transformers 5.x treats
  these as independent facts (tying is decided by whether the checkpoint
  stores a distinct ``lm_head.weight``), so they are two fields here too.

  ``fast_matmul`` routes the projections and the LM head through
  ``fast_ops.dense`` (custom VJP: bf16 dots accumulate in f32 and the weight
  gradient avoids XLA:CPU's slow transposed layouts; float32 forward
  unchanged). ``fast_dropout`` draws dropout masks from ``fast_ops.dropout``'s
  counter hash instead of threefry (same distribution, another random
  stream). Both are pure speed switches; see docs/PERFORMANCE.md.
  """

  vocab_size: int = 32128
  d_model: int = 512
  d_kv: int = 64
  d_ff: int = 2048
  num_layers: int = 6
  num_decoder_layers: int | None = None
  num_heads: int = 8
  relative_attention_num_buckets: int = 32
  relative_attention_max_distance: int = 128
  dropout_rate: float = 0.1
  layer_norm_epsilon: float = 1e-6
  feed_forward_proj: str = "relu"
  tie_word_embeddings: bool = True
  scale_decoder_outputs: bool = True
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32
  scan_layers: bool = False
  remat: bool = False
  fast_matmul: bool = True
  fast_dropout: bool = True

  def __post_init__(self):
    if self.num_decoder_layers is None:
      object.__setattr__(self, "num_decoder_layers", self.num_layers)
    object.__setattr__(self, "dtype", _as_dtype(self.dtype))
    object.__setattr__(self, "param_dtype", _as_dtype(self.param_dtype))
    _ = self.activation  # validates feed_forward_proj

  @property
  def is_gated(self) -> bool:
    return self.feed_forward_proj.startswith("gated-")

  @property
  def dense_act_fn(self) -> str:
    """The Hugging Face activation name; 'gated-gelu' means the tanh GELU."""
    if self.feed_forward_proj == "gated-gelu":
      return "gelu_new"
    return self.feed_forward_proj.split("-")[-1]

  @property
  def activation(self):
    parts = self.feed_forward_proj.split("-")
    valid = len(parts) == 1 or (len(parts) == 2 and parts[0] == "gated")
    if not valid or self.dense_act_fn not in _ACTIVATIONS:
      raise ValueError(
        f"feed_forward_proj={self.feed_forward_proj!r} is not supported; use "
        f"'ACT' or 'gated-ACT' with ACT in {sorted(_ACTIVATIONS)}"
      )
    return _ACTIVATIONS[self.dense_act_fn]

  @classmethod
  def from_hf_dict(cls, hf: Mapping[str, Any], **overrides) -> T5Config:
    """Builds a config from a Hugging Face ``config.json`` dict.

    ``scale_decoder_outputs`` follows transformers 5.x: the stored key wins,
    otherwise it is ``tie_word_embeddings is not False`` (older configs used
    ``tie_word_embeddings: false`` to mark v1.1). ``tie_word_embeddings``
    here is only the config's word; ``t5_hf.from_pretrained`` overrides it
    with what the weights say.
    """
    defaults = cls()
    if "scale_decoder_outputs" in hf:
      scale = bool(hf["scale_decoder_outputs"])
    else:
      scale = hf.get("tie_word_embeddings", None) is not False
    kwargs = {
      name: hf.get(name, getattr(defaults, name))
      for name in (
        "vocab_size",
        "d_model",
        "d_kv",
        "d_ff",
        "num_layers",
        "num_heads",
        "relative_attention_num_buckets",
        "relative_attention_max_distance",
        "dropout_rate",
        "layer_norm_epsilon",
        "feed_forward_proj",
      )
    }
    kwargs["num_decoder_layers"] = hf.get("num_decoder_layers") or kwargs["num_layers"]
    kwargs["tie_word_embeddings"] = bool(hf.get("tie_word_embeddings", True))
    kwargs["scale_decoder_outputs"] = scale
    kwargs.update(overrides)
    return cls(**kwargs)

  def to_hf_dict(self) -> dict[str, Any]:
    """The ``config.json`` dict transformers (4.x and 5.x) reads back the same way."""
    return {
      "architectures": ["T5ForConditionalGeneration"],
      "model_type": "t5",
      "vocab_size": self.vocab_size,
      "d_model": self.d_model,
      "d_kv": self.d_kv,
      "d_ff": self.d_ff,
      "num_layers": self.num_layers,
      "num_decoder_layers": self.num_decoder_layers,
      "num_heads": self.num_heads,
      "relative_attention_num_buckets": self.relative_attention_num_buckets,
      "relative_attention_max_distance": self.relative_attention_max_distance,
      "dropout_rate": self.dropout_rate,
      "layer_norm_epsilon": self.layer_norm_epsilon,
      "initializer_factor": 1.0,
      "feed_forward_proj": self.feed_forward_proj,
      "dense_act_fn": self.dense_act_fn,
      "is_gated_act": self.is_gated,
      "tie_word_embeddings": self.tie_word_embeddings,
      "scale_decoder_outputs": self.scale_decoder_outputs,
      "is_encoder_decoder": True,
      "use_cache": True,
      "pad_token_id": 0,
      "eos_token_id": 1,
      "decoder_start_token_id": 0,
      "dtype": jnp.dtype(self.param_dtype).name,
    }


# --------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------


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


def _dropout(cfg: T5Config, deterministic: bool | None = None) -> nn.Module:
  cls = FastDropout if cfg.fast_dropout else nn.Dropout
  return cls(cfg.dropout_rate, deterministic=deterministic)


def _dense(cfg: T5Config, features: int, in_features: int, fan_in: float, name: str) -> nn.Module:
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
    self.q = _dense(cfg, inner, cfg.d_model, cfg.d_model * cfg.d_kv, "q")
    self.k = _dense(cfg, inner, cfg.d_model, cfg.d_model, "k")
    self.v = _dense(cfg, inner, cfg.d_model, cfg.d_model, "v")
    self.o = _dense(cfg, cfg.d_model, inner, inner, "o")
    self.dropout = _dropout(cfg, deterministic=self.deterministic)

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

  def attend_cached(self, q_NxHx1xK, kT_BxHxKxS, v_BxHxSxK, bias_1xHx1xS, mask_Bx1x1xS) -> Array:
    """``attend`` for one query position against a head-major cache.

    Keys are stored transposed, [B, H, K, S], values as [B, H, S, K]: both
    dots are then plain batched [M, K] x [K, N] products with the batch and
    head axes leading, which XLA runs on the cache as it is stored. With the
    [B, S, H, K] layout of the projections it copied the whole cache to
    head-major order at every step and layer (a quarter of a T5-small
    decode); with untransposed keys the grouped logits dot below ran 3x
    slower. The query may have G = N / B rows per cache row (beam search's
    G beams of one example sharing its cross-attention K/V, see ``T5``):
    the G queries then attend as one [G, S] block per example and head.
    """
    cfg = self.config
    n, h, _, d = q_NxHx1xK.shape
    b = kT_BxHxKxS.shape[0]
    if n % b:
      raise ValueError(f"{n} query rows for a cache of {b} rows: not a multiple")
    g = n // b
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
          _dense(cfg, cfg.d_ff, cfg.d_model, cfg.d_model, "wi_0"),
          _dense(cfg, cfg.d_ff, cfg.d_model, cfg.d_model, "wi_1"),
        ),
      )
      h = cfg.activation(h0) * h1
    else:
      h = cfg.activation(_dense(cfg, cfg.d_ff, cfg.d_model, cfg.d_model, "wi")(x_BxTxD))
    h = _dropout(cfg)(h, deterministic=self.deterministic)
    return _dense(cfg, cfg.d_model, cfg.d_ff, cfg.d_ff, "wo")(h)


class EncoderBlock(nn.Module):
  """Pre-norm self-attention + feed-forward. Scan-compatible: (x, cache, ctx) -> (x, None)."""

  config: T5Config
  deterministic: bool = True

  @nn.compact
  def __call__(self, x_BxLxD: Array, cache: None, ctx: Mapping[str, Array]):
    cfg, det = self.config, self.deterministic
    drop = _dropout(cfg, deterministic=det)
    h = RMSNorm(cfg, name="pre_self_attention_norm")(x_BxLxD)
    h = Attention(cfg, det, name="self_attention")(h, h, ctx["bias"], ctx["mask"])
    x_BxLxD = x_BxLxD + drop(h)
    h = MLP(cfg, det, name="mlp")(RMSNorm(cfg, name="pre_mlp_norm")(x_BxLxD))
    return x_BxLxD + drop(h), None


class DecoderBlock(nn.Module):
  """Causal self-attention + cross-attention + feed-forward, in one of three modes.

  ``mode='full'``: teacher forcing over all positions (no cache).
  ``mode='step'``: one position; writes this step's K/V into ``cache`` at
  ``ctx['step']`` and reads cross-attention K/V from it. Cache leaves are
  head-major: keys [B, H, K, positions], values [B, H, positions, K] (see
  ``Attention.attend_cached``).
  ``mode='cross_kv'``: only projects ``ctx['encoder_outputs']`` to this
  layer's head-major cross-attention K/V (the carry passes through untouched).
  One ``__call__`` keeps the block scan/remat-able in every mode.
  """

  config: T5Config
  deterministic: bool = True
  mode: str = "full"

  @nn.compact
  def __call__(self, x_BxTxD: Array, cache: Cache, ctx: Mapping[str, Array]):
    cfg, det = self.config, self.deterministic
    self_attn = Attention(cfg, det, name="self_attention")
    cross_attn = Attention(cfg, det, name="cross_attention")
    if self.mode == "cross_kv":
      cross_k, cross_v = cross_attn.project_kv(ctx["encoder_outputs"])
      return x_BxTxD, {"cross_k": _keys_transposed(cross_k), "cross_v": _head_major(cross_v)}

    drop = _dropout(cfg, deterministic=det)
    h = RMSNorm(cfg, name="pre_self_attention_norm")(x_BxTxD)
    q, k, v = self_attn.project_qkv(h)
    new_cache = None
    if self.mode == "step":
      step = ctx["step"]
      # [N, 1, H, K] -> [N, H, K, 1] / [N, H, 1, K] moves a unit axis: no data movement.
      k = jax.lax.dynamic_update_slice_in_dim(
        cache["self_k"], _keys_transposed(k).astype(cache["self_k"].dtype), step, 3
      )
      v = jax.lax.dynamic_update_slice_in_dim(
        cache["self_v"], _head_major(v).astype(cache["self_v"].dtype), step, 2
      )
      new_cache = dict(cache, self_k=k, self_v=v)
      group = k.shape[0] // cache["cross_k"].shape[0]
      if group > 1:  # beam search's rows, cross K/V shared per example: see attend_addressed
        h = self_attn.attend_addressed(
          _head_major(q), k, v, ctx["origin"], group, ctx["self_bias"], ctx["self_mask"]
        )
      else:
        h = self_attn.attend_cached(_head_major(q), k, v, ctx["self_bias"], ctx["self_mask"])
    else:
      h = self_attn.attend(q, k, v, ctx["self_bias"], ctx["self_mask"])
    x_BxTxD = x_BxTxD + drop(h)

    h = RMSNorm(cfg, name="pre_cross_attention_norm")(x_BxTxD)
    if self.mode == "step":
      h = cross_attn.attend_cached(
        _head_major(cross_attn.project_q(h)),
        cache["cross_k"],
        cache["cross_v"],
        None,
        ctx["cross_mask"],
      )
    else:
      cross_k, cross_v = cross_attn.project_kv(ctx["encoder_outputs"])
      h = cross_attn.attend(cross_attn.project_q(h), cross_k, cross_v, None, ctx["cross_mask"])
    x_BxTxD = x_BxTxD + drop(h)

    h = MLP(cfg, det, name="mlp")(RMSNorm(cfg, name="pre_mlp_norm")(x_BxTxD))
    return x_BxTxD + drop(h), new_cache


def run_layers(block_cls, cfg: T5Config, num_layers: int, x, caches, ctx, **block_kwargs):
  """Applies ``num_layers`` copies of ``block_cls`` (called inside a compact method).

  With ``scan_layers`` the parameters live under ``layers`` with a leading
  layer axis, and per-layer caches/outputs are stacked on axis 1 so that every
  cache leaf stays batch-leading ([B, num_layers, ...]). Otherwise the blocks
  are ``layers_0..layers_{n-1}`` and caches are a list, one dict per layer.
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
    x_BxLxD = _dropout(cfg)(x_BxLxD.astype(cfg.dtype), deterministic=deterministic)
    x_BxLxD, _ = run_layers(
      EncoderBlock, cfg, cfg.num_layers, x_BxLxD, None, ctx, deterministic=deterministic
    )
    x_BxLxD = RMSNorm(cfg, name="final_norm")(x_BxLxD)
    return _dropout(cfg)(x_BxLxD, deterministic=deterministic)


class Decoder(nn.Module):
  """Causal stack with cross-attention; see ``DecoderBlock`` for the modes."""

  config: T5Config

  @nn.compact
  def __call__(
    self,
    x_BxTxD: Array | None,
    encoder_mask_BxL: Array,
    *,
    mode: str = "full",
    encoder_outputs_BxLxD: Array | None = None,
    cache: Cache = None,
    step: Array | None = None,
    origin: Array | None = None,
    deterministic: bool = True,
  ):
    cfg = self.config
    position_bias = RelativePositionBias(cfg, bidirectional=False, name="relative_attention_bias")
    ctx = {"cross_mask": encoder_mask_BxL.astype(bool)[:, None, None, :]}
    if mode == "cross_kv":
      ctx["encoder_outputs"] = encoder_outputs_BxLxD
      carry = encoder_outputs_BxLxD
      _, cross = run_layers(DecoderBlock, cfg, cfg.num_decoder_layers, carry, None, ctx, mode=mode)
      return cross
    if mode == "full":
      positions_T = jnp.arange(x_BxTxD.shape[1])
      ctx["encoder_outputs"] = encoder_outputs_BxLxD
      ctx["self_bias"] = position_bias(positions_T, positions_T)
      ctx["self_mask"] = (positions_T[None, :] <= positions_T[:, None])[None, None]
    elif mode == "step":
      max_len = _cache_max_len(cache)
      key_pos_S = jnp.arange(max_len)
      ctx["step"] = step
      ctx["origin"] = origin
      ctx["self_bias"] = position_bias(jnp.reshape(step, (1,)), key_pos_S)
      ctx["self_mask"] = (key_pos_S <= step)[None, None, None, :]
    else:
      raise ValueError(f"unknown decoder mode {mode!r}")
    x_BxTxD = _dropout(cfg)(x_BxTxD.astype(cfg.dtype), deterministic=deterministic)
    x_BxTxD, new_cache = run_layers(
      DecoderBlock,
      cfg,
      cfg.num_decoder_layers,
      x_BxTxD,
      cache,
      ctx,
      deterministic=deterministic,
      mode=mode,
    )
    x_BxTxD = RMSNorm(cfg, name="final_norm")(x_BxTxD)
    return _dropout(cfg)(x_BxTxD, deterministic=deterministic), new_cache


def _head_major(x_BxLxHxK: Array) -> Array:
  """[B, L, H, K] -> [B, H, L, K], the decode cache layout."""
  return jnp.swapaxes(x_BxLxHxK, 1, 2)


def _keys_transposed(k_BxLxHxK: Array) -> Array:
  """[B, L, H, K] -> [B, H, K, L], the decode cache layout of keys."""
  return jnp.transpose(k_BxLxHxK, (0, 2, 3, 1))


def _cache_max_len(cache: Cache) -> int:
  """Decode length from a cache leaf: values [B, H, max_len, K] or [B, n, H, max_len, K]."""
  layer = cache[0] if isinstance(cache, (list, tuple)) else cache
  return layer["self_v"].shape[-2]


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


# --------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------


class T5(nn.Module):
  """T5 encoder-decoder implementing ``alfsum_jax.models.interface``.

  ``encoded`` = {'encoder_outputs': [B, L, D], 'encoder_mask': bool [B, L]}.
  ``cache`` = {'layers': per-layer {'self_k': [B, H, d_kv, max_len], 'self_v': [B, H, max_len, d_kv],
  'cross_k': [B, H, d_kv, L], 'cross_v': [B, H, L, d_kv]}} (head-major, keys transposed)
  as a list (``scan_layers=False``), and 'origin': int32 [B, max_len] (see ``decode_step``)
  or one dict of leaves stacked on axis 1 ([B, n_layers, ...]) when scanning.
  In beam search ``encoded`` and the cross K/V may keep one row per example
  while the tokens and the self-attention cache have one per beam
  (``beam_shares_invariant_state``, models.interface).
  """

  config: T5Config
  # Cache entries that depend only on the encoder input (see models.interface).
  beam_invariant_cache_keys: ClassVar[frozenset] = frozenset({"cross_k", "cross_v"})
  # decode_step takes ``encoded`` and the cross K/V untiled ([B, ...]) while
  # the tokens and self-attention cache have one row per beam ([B*K, ...]).
  beam_shares_invariant_state: ClassVar[bool] = True
  # ... and then reads the self-attention K/V through cache['origin'], so beam
  # search reorders only that, never the K/V themselves (see models.interface).
  beam_addressed_cache_keys: ClassVar[frozenset] = frozenset({"self_k", "self_v"})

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

  @property
  def vocab_size(self) -> int:
    return self.config.vocab_size

  # -- pieces a multimodal wrapper reuses ------------------------------

  def embed_tokens(self, tokens_BxL: Array) -> Array:
    """Shared token embedding (compute dtype), to concatenate with other features.

    With ``fast_matmul`` the rows are gathered from the parameter-dtype table
    and then cast (the same values as casting the table first), so the
    backward scatter-adds into a float32 table instead of converting it.
    """
    cfg = self.config
    if cfg.fast_matmul:
      if not jnp.issubdtype(tokens_BxL.dtype, jnp.integer):
        raise ValueError("Input type must be an integer or unsigned integer.")
      return jnp.take(self.shared.embedding, tokens_BxL, axis=0).astype(cfg.dtype)
    return self.shared(tokens_BxL)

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
    """Decoder output -> float32 vocabulary logits (scaled + tied for v1.0)."""
    cfg = self.config
    if cfg.scale_decoder_outputs:
      y_BxTxD = y_BxTxD * (cfg.d_model**-0.5)
    if not cfg.tie_word_embeddings:
      return self.lm_head(y_BxTxD)
    if cfg.fast_matmul:
      return fast_ops.dense(
        y_BxTxD, self.shared.embedding, dtype=cfg.dtype, out_dtype=_F32, kernel_transposed=True
      )
    embedding_VxD = self.shared.embedding.astype(cfg.dtype)
    return jnp.einsum("btd,vd->btv", y_BxTxD, embedding_VxD, preferred_element_type=_F32)

  # -- the model interface ----------------------------------------------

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

  def init_cache(self, encoded: dict, max_decode_len: int) -> dict:
    """Zero self-attention K/V for ``max_decode_len`` steps + cross K/V computed once."""
    cfg = self.config
    cross = self.decoder(
      None,
      encoded["encoder_mask"],
      mode="cross_kv",
      encoder_outputs_BxLxD=encoded["encoder_outputs"],
    )
    batch = encoded["encoder_outputs"].shape[0]
    k_shape = (batch, cfg.num_heads, cfg.d_kv, max_decode_len)
    v_shape = (batch, cfg.num_heads, max_decode_len, cfg.d_kv)
    origin = jnp.zeros((batch, max_decode_len), jnp.int32)
    if cfg.scan_layers:
      k_shape, v_shape = (
        (batch, cfg.num_decoder_layers) + shape[1:] for shape in (k_shape, v_shape)
      )
      return {
        "layers": dict(
          cross, self_k=jnp.zeros(k_shape, cfg.dtype), self_v=jnp.zeros(v_shape, cfg.dtype)
        ),
        "origin": origin,
      }
    zeros_k, zeros_v = jnp.zeros(k_shape, cfg.dtype), jnp.zeros(v_shape, cfg.dtype)
    return {
      "layers": [dict(layer, self_k=zeros_k, self_v=zeros_v) for layer in cross],
      "origin": origin,
    }

  def decode_step(self, encoded: dict, cache: dict, tokens_B: Array, step: Array):
    """One cached decoder step at position ``step`` -> (float32 logits [B, V], cache).

    With G = rows / encoder rows > 1 (beam search sharing the encoder state)
    row r writes this position's K/V into its own cache row and records
    ``origin[r, step] = r mod G`` (see ``Attention.attend_addressed``).
    """
    step = jnp.asarray(step, jnp.int32)
    rows = tokens_B.shape[0]
    group = rows // encoded["encoder_mask"].shape[0]
    own_N = (jnp.arange(rows, dtype=jnp.int32) % group)[:, None]
    origin = jax.lax.dynamic_update_slice_in_dim(cache["origin"], own_N, step, 1)
    y_Bx1xD, layers = self.decoder(
      self.embed_tokens(tokens_B[:, None]),
      encoded["encoder_mask"],
      mode="step",
      cache=cache["layers"],
      step=step,
      origin=origin,
    )
    return self.logits(y_Bx1xD)[:, 0], {"layers": layers, "origin": origin}


# --------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------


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
