"""The paper's conv + BiGRU seq2seq with an attention GRU decoder (Appendix A), and its text twin.

:class:`FrameSeq2Seq` reads frame features (1x1 convs, then a 3-layer BiGRU over
the frames); :class:`TextSeq2Seq` reads source tokens through an embedding and
the same BiGRU. Both share the attention-GRU decoder. GRUs use PyTorch's
parameter layout and gate order (r, z, n), and each direction runs over the
valid prefix of a row only, so padding never changes a logit. docs/MODELS.md
gives the reading of Appendix A and the parameter counts.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from alfsum_jax import backends
from alfsum_jax.contract import PAD_ID

Array = jax.Array
# A memory the decoder attends to: keys [B, M, H], values [B, M, C], mask [B, M].
Memory = dict[str, Array]

NEG_INF = -1.0e9


@dataclasses.dataclass(frozen=True)
class RNNConfig:
  """Sizes of the conv + GRU seq2seq models; defaults are Appendix A's.

  The paper gives no dropout or batch-norm setting (both were tuned), so those
  defaults are ours. ``batch_norm=True`` adds a 'batch_stats' collection: the
  train step must apply with ``mutable=['batch_stats']`` and eval/decoding
  must pass it in ``variables`` (steps that pass only 'params' cannot use it).

  ``source_vocab_size`` is the text encoder's vocabulary (None: same as
  ``vocab_size``). ``attention`` is read by the multimodal model only: 'image'
  attends over the image memory (the paper) and feeds a text summary, 'both'
  attends over image and text memories. ``custom_gru_vjp`` is a kernel choice
  (:meth:`with_kernels`): the same gradients either way.
  """

  vocab_size: int
  source_vocab_size: int | None = None
  conv_channels: tuple[int, ...] = (128, 32)
  hidden: int = 512
  num_layers: int = 3
  embed_dim: int = 512
  decoder_input_dim: int = 512
  dropout: float = 0.1
  batch_norm: bool = False
  bn_momentum: float = 0.99
  attention: str = "image"
  dtype: Any = jnp.float32
  custom_gru_vjp: bool = True

  def with_kernels(self, kernels: str) -> RNNConfig:
    """This config with a kernel set's choice (:data:`alfsum_jax.backends.KERNEL_SETS`)."""
    return dataclasses.replace(self, custom_gru_vjp=backends.kernel_set(kernels)["custom_gru_vjp"])

  @property
  def src_vocab_size(self) -> int:
    return self.vocab_size if self.source_vocab_size is None else self.source_vocab_size


def count_params(params: Any) -> int:
  """Number of scalars in a parameter pytree (a ``variables`` dict counts only 'params')."""
  if isinstance(params, dict) and "params" in params:
    params = params["params"]
  return int(sum(np.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(params)))


# ----------------------------------------------------------------- helpers


def _mm(x: Array, w: Array, dtype: Any) -> Array:
  """Matmul in the compute dtype, accumulated and returned in float32."""
  return jnp.dot(x.astype(dtype), w.astype(dtype), preferred_element_type=jnp.float32)


def lengths_from_mask(mask_BxT: Array) -> Array:
  return jnp.sum(mask_BxT.astype(jnp.int32), axis=1)


def prefix_mask(lengths_B: Array, length: int) -> Array:
  return jnp.arange(length)[None, :] < lengths_B[:, None]


def reverse_within_length(x_BxTxD: Array, lengths_B: Array) -> Array:
  """Reverses each row's first ``lengths_B[b]`` steps, leaving its padding in place.

  Self-inverse. A backward GRU run forward on the result starts at the row's
  last real step instead of at padding.
  """
  t_1xT = jnp.arange(x_BxTxD.shape[1])[None, :]
  len_Bx1 = lengths_B[:, None]
  src_BxT = jnp.where(t_1xT < len_Bx1, len_Bx1 - 1 - t_1xT, t_1xT)
  return jax.vmap(lambda row, idx: row[idx])(x_BxTxD, src_BxT)


def gru_gates(gx_x3H: Array, gh_x3H: Array, h_xH: Array) -> Array:
  """PyTorch's GRU update from the input and hidden projections (gate order r, z, n)."""
  xr, xz, xn = jnp.split(gx_x3H, 3, axis=-1)
  hr, hz, hn = jnp.split(gh_x3H, 3, axis=-1)
  r = jax.nn.sigmoid(xr + hr)
  z = jax.nn.sigmoid(xz + hz)
  n = jnp.tanh(xn + r * hn)
  return (1.0 - z) * n + z * h_xH


def declare_gru(module: nn.Module, input_dim: int, hidden: int) -> tuple[Array, ...]:
  """Declares one GRU direction's parameters on ``module`` (inside its compact method)."""
  w_ih = module.param("w_ih", nn.initializers.lecun_normal(), (input_dim, 3 * hidden))
  w_hh = module.param("w_hh", nn.initializers.orthogonal(), (hidden, 3 * hidden))
  b_ih = module.param("b_ih", nn.initializers.zeros_init(), (3 * hidden,))
  b_hh = module.param("b_hh", nn.initializers.zeros_init(), (3 * hidden,))
  return w_ih, b_ih, w_hh, b_hh


# ------------------------------------------------------------------ encoder


class GRUParams(nn.Module):
  """Holds one GRU direction's parameters (``w_ih, b_ih, w_hh, b_hh``, torch layout)."""

  hidden: int

  @nn.compact
  def __call__(self, input_dim: int) -> tuple[Array, ...]:
    return declare_gru(self, input_dim, self.hidden)


def _gru_cell(gx_2xBx3H: Array, gh_2xBx3H: Array, h_2xBxH: Array, valid_B: Array) -> Array:
  """One step of both directions; padded rows (``valid_B`` False) keep their state."""
  return jnp.where(valid_B[None, :, None], gru_gates(gx_2xBx3H, gh_2xBx3H, h_2xBxH), h_2xBxH)


def _gru_scan(
  gx_Tx2xBx3H: Array, w_hh_2xHx3H: Array, b_hh_2x3H: Array, valid_TxB: Array, dtype: Any
):
  """The recurrence of bidirectional_gru_layer -> (h_last, outputs, (h_prev, gh) of every step)."""

  def step(h_2xBxH, inputs):
    gx_2xBx3H, valid_B = inputs
    gh_2xBx3H = (
      jnp.einsum(
        "dbh,dhg->dbg",
        h_2xBxH.astype(dtype),
        w_hh_2xHx3H.astype(dtype),
        preferred_element_type=jnp.float32,
      )
      + b_hh_2x3H[:, None, :]
    )
    h_new_2xBxH = _gru_cell(gx_2xBx3H, gh_2xBx3H, h_2xBxH, valid_B)
    y_2xBxH = jnp.where(valid_B[None, :, None], h_new_2xBxH, 0.0)
    return h_new_2xBxH, (y_2xBxH, h_2xBxH, gh_2xBx3H)

  batch, hidden = gx_Tx2xBx3H.shape[2], w_hh_2xHx3H.shape[1]
  h0_2xBxH = jnp.zeros((2, batch, hidden), jnp.float32)
  h_last_2xBxH, (ys_Tx2xBxH, h_prev_Tx2xBxH, gh_Tx2xBx3H) = jax.lax.scan(
    step, h0_2xBxH, (gx_Tx2xBx3H, valid_TxB)
  )
  return h_last_2xBxH, ys_Tx2xBxH, (h_prev_Tx2xBxH, gh_Tx2xBx3H)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def _gru_recurrence(gx_Tx2xBx3H, w_hh_2xHx3H, b_hh_2x3H, valid_TxB, dtype):
  h_last, ys, _ = _gru_scan(gx_Tx2xBx3H, w_hh_2xHx3H, b_hh_2x3H, valid_TxB, dtype)
  return h_last, ys


def _gru_recurrence_fwd(gx_Tx2xBx3H, w_hh_2xHx3H, b_hh_2x3H, valid_TxB, dtype):
  h_last, ys, (h_prev, gh) = _gru_scan(gx_Tx2xBx3H, w_hh_2xHx3H, b_hh_2x3H, valid_TxB, dtype)
  return (h_last, ys), (gx_Tx2xBx3H, h_prev, gh, w_hh_2xHx3H, valid_TxB)


def _gru_recurrence_bwd(dtype, residuals, cotangents):
  gx_Tx2xBx3H, h_prev_Tx2xBxH, gh_Tx2xBx3H, w_hh_2xHx3H, valid_TxB = residuals
  dh_last_2xBxH, dys_Tx2xBxH = cotangents
  w_hhT_2x3HxH = jnp.swapaxes(w_hh_2xHx3H, 1, 2).astype(dtype)  # once, not at every step

  def step(dh_2xBxH, inputs):
    gx_2xBx3H, gh_2xBx3H, h_2xBxH, valid_B, dy_2xBxH = inputs
    dh_new_2xBxH = dh_2xBxH + jnp.where(valid_B[None, :, None], dy_2xBxH, 0.0)
    _, cell_vjp = jax.vjp(
      lambda a, b, c: _gru_cell(a, b, c, valid_B), gx_2xBx3H, gh_2xBx3H, h_2xBxH
    )
    dgx_2xBx3H, dgh_2xBx3H, dh_prev_2xBxH = cell_vjp(dh_new_2xBxH)
    dh_prev_2xBxH = dh_prev_2xBxH + jnp.einsum(
      "dbg,dgh->dbh", dgh_2xBx3H.astype(dtype), w_hhT_2x3HxH, preferred_element_type=jnp.float32
    )
    return dh_prev_2xBxH, (dgx_2xBx3H, dgh_2xBx3H)

  _, (dgx_Tx2xBx3H, dgh_Tx2xBx3H) = jax.lax.scan(
    step,
    dh_last_2xBxH,
    (gx_Tx2xBx3H, gh_Tx2xBx3H, h_prev_Tx2xBxH, valid_TxB, dys_Tx2xBxH),
    reverse=True,
  )
  # The weight gradient of all steps as one dot (contracting time and batch), not 2T rank-B updates.
  dw_hh_2xHx3H = jnp.einsum(
    "tdbh,tdbg->dhg",
    h_prev_Tx2xBxH.astype(dtype),
    dgh_Tx2xBx3H.astype(dtype),
    preferred_element_type=jnp.float32,
  )
  db_hh_2x3H = jnp.sum(dgh_Tx2xBx3H, axis=(0, 2))
  return (
    dgx_Tx2xBx3H.astype(gx_Tx2xBx3H.dtype),
    dw_hh_2xHx3H.astype(w_hh_2xHx3H.dtype),
    db_hh_2x3H.astype(w_hh_2xHx3H.dtype),
    None,
  )


_gru_recurrence.defvjp(_gru_recurrence_fwd, _gru_recurrence_bwd)


def gru_recurrence(
  gx_Tx2xBx3H: Array,
  w_hh_2xHx3H: Array,
  b_hh_2x3H: Array,
  valid_TxB: Array,
  dtype: Any = jnp.float32,
  custom_vjp: bool = True,
) -> tuple[Array, Array]:
  """Both directions' recurrence over precomputed input projections -> (h_last [2, B, H], ys [T, 2, B, H]).

  The forward pass is a ``lax.scan``. With ``custom_vjp`` the backward is
  written out: the reverse scan carries only the state gradient (the
  transposed recurrent weight made once), and the recurrent weight gradient
  is one dot over all steps afterwards instead of an update per step.
  Without it, plain autodiff of the scan; both give the same gradients.
  """
  if not custom_vjp:
    h_last, ys, _ = _gru_scan(gx_Tx2xBx3H, w_hh_2xHx3H, b_hh_2x3H, valid_TxB, jnp.dtype(dtype))
    return h_last, ys
  return _gru_recurrence(gx_Tx2xBx3H, w_hh_2xHx3H, b_hh_2x3H, valid_TxB, jnp.dtype(dtype))


def bidirectional_gru_layer(
  xs_BxTxI: Array,
  lengths_B: Array,
  fwd: Sequence[Array],
  bwd: Sequence[Array],
  dtype: Any,
  custom_vjp: bool = True,
) -> tuple[Array, Array, Array]:
  """Both directions of one GRU layer in a single scan over padded sequences.

  The backward direction reads each row reversed within its length, so both
  start at a real step; on padded steps the state is held and the output is
  zero. Returns fwd outputs [B, T, H], bwd outputs [B, T, H] (original order)
  and final states [2, B, H]: fwd after the last real step, bwd after the
  first step.
  """
  w_ih, b_ih, w_hh, b_hh = (jnp.stack(pair) for pair in zip(fwd, bwd))
  length = xs_BxTxI.shape[1]
  xs_2xBxTxI = jnp.stack([xs_BxTxI, reverse_within_length(xs_BxTxI, lengths_B)])
  gx_2xBxTx3H = (
    jnp.einsum(
      "dbti,dig->dbtg",
      xs_2xBxTxI.astype(dtype),
      w_ih.astype(dtype),
      preferred_element_type=jnp.float32,
    )
    + b_ih[:, None, None, :]
  )
  valid_TxB = prefix_mask(lengths_B, length).T
  h_last_2xBxH, ys_Tx2xBxH = gru_recurrence(
    jnp.moveaxis(gx_2xBxTx3H, 2, 0), w_hh, b_hh, valid_TxB, dtype, custom_vjp
  )
  ys_2xBxTxH = jnp.moveaxis(ys_Tx2xBxH, 0, 2)
  return ys_2xBxTxH[0], reverse_within_length(ys_2xBxTxH[1], lengths_B), h_last_2xBxH


class BiGRU(nn.Module):
  """Stacked bidirectional GRU with dropout between layers (as ``torch.nn.GRU``)."""

  hidden: int
  num_layers: int
  dropout: float = 0.0
  dtype: Any = jnp.float32
  custom_vjp: bool = True

  @nn.compact
  def __call__(
    self, xs_BxTxI: Array, lengths_B: Array, *, deterministic: bool
  ) -> tuple[Array, Array]:
    """Returns the top layer's outputs [B, T, 2H] and summary [B, 2H] (fwd last; bwd first)."""
    x = xs_BxTxI
    for layer in range(self.num_layers):
      if layer > 0:
        x = nn.Dropout(self.dropout)(x, deterministic=deterministic)
      fwd = GRUParams(self.hidden, name=f"l{layer}_fwd")(x.shape[-1])
      bwd = GRUParams(self.hidden, name=f"l{layer}_bwd")(x.shape[-1])
      out_fwd, out_bwd, h_last_2xBxH = bidirectional_gru_layer(
        x, lengths_B, fwd, bwd, self.dtype, self.custom_vjp
      )
      x = jnp.concatenate([out_fwd, out_bwd], axis=-1)
    return x, jnp.concatenate([h_last_2xBxH[0], h_last_2xBxH[1]], axis=-1)


class MaskedBatchNorm(nn.Module):
  """Batch norm over the channel axis whose statistics use real frames only.

  Running averages live in the 'batch_stats' collection and are updated only
  when the caller makes it mutable (``apply(..., mutable=['batch_stats'])``);
  in deterministic mode the running averages are used.
  """

  momentum: float = 0.99
  epsilon: float = 1e-5

  @nn.compact
  def __call__(self, x_BxFx___xC: Array, mask_BxF: Array, *, use_running_average: bool) -> Array:
    channels = x_BxFx___xC.shape[-1]
    scale = self.param("scale", nn.initializers.ones_init(), (channels,))
    bias = self.param("bias", nn.initializers.zeros_init(), (channels,))
    ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((channels,), jnp.float32))
    ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((channels,), jnp.float32))
    if use_running_average:
      mean, var = ra_mean.value, ra_var.value
    else:
      weight = mask_BxF.astype(jnp.float32).reshape(mask_BxF.shape + (1,) * (x_BxFx___xC.ndim - 2))
      axes = tuple(range(x_BxFx___xC.ndim - 1))
      count = jnp.maximum(jnp.sum(weight) * np.prod(x_BxFx___xC.shape[2:-1]), 1.0)
      mean = jnp.sum(x_BxFx___xC * weight, axis=axes) / count
      var = jnp.sum(jnp.square(x_BxFx___xC - mean) * weight, axis=axes) / count
      if self.is_mutable_collection("batch_stats") and not self.is_initializing():
        ra_mean.value = self.momentum * ra_mean.value + (1.0 - self.momentum) * mean
        ra_var.value = self.momentum * ra_var.value + (1.0 - self.momentum) * var
    return (x_BxFx___xC - mean) * jax.lax.rsqrt(var + self.epsilon) * scale + bias


class FrameConvStack(nn.Module):
  """Per-frame 1x1 convs with ReLU (a Dense over channels is a 1x1 conv), then flatten.

  Optional masked batch norm before each ReLU. Returns [B, F, H*W*C_last] in
  float32 (padded frames are zeroed so they cannot carry large values onwards).
  """

  conv_channels: tuple[int, ...]
  batch_norm: bool = False
  bn_momentum: float = 0.99
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(self, feats_BxFxHxWxC: Array, mask_BxF: Array, *, deterministic: bool) -> Array:
    x = feats_BxFxHxWxC.astype(jnp.float32)
    for i, channels in enumerate(self.conv_channels):
      x = nn.Dense(channels, dtype=self.dtype, name=f"conv{i + 1}")(x)
      if self.batch_norm:
        x = MaskedBatchNorm(self.bn_momentum, name=f"bn{i + 1}")(
          x, mask_BxF, use_running_average=deterministic
        )
      x = nn.relu(x)
    x_BxFxD = x.reshape(x.shape[:2] + (-1,)).astype(jnp.float32)
    return x_BxFxD * mask_BxF[..., None]


class FrameEncoder(nn.Module):
  """The image encoder: :class:`FrameConvStack`, dropout, BiGRU over the frames."""

  config: RNNConfig

  @nn.compact
  def __call__(
    self, feats_BxFxHxWxC: Array, mask_BxF: Array, *, deterministic: bool
  ) -> tuple[Array, Array]:
    """Returns outputs [B, F, 2H] (zeros at padded frames) and summary [B, 2H]."""
    cfg = self.config
    x_BxFxD = FrameConvStack(
      cfg.conv_channels, cfg.batch_norm, cfg.bn_momentum, cfg.dtype, name="convs"
    )(feats_BxFxHxWxC, mask_BxF, deterministic=deterministic)
    x_BxFxD = nn.Dropout(cfg.dropout)(x_BxFxD, deterministic=deterministic)
    return BiGRU(
      cfg.hidden, cfg.num_layers, cfg.dropout, cfg.dtype, cfg.custom_gru_vjp, name="bigru"
    )(x_BxFxD, lengths_from_mask(mask_BxF), deterministic=deterministic)


class TextEncoder(nn.Module):
  """Token embedding + BiGRU over the source tokens; lengths from ``tokens != PAD``."""

  config: RNNConfig

  @nn.compact
  def __call__(self, tokens_BxL: Array, *, deterministic: bool) -> tuple[Array, ...]:
    """Returns outputs [B, L, 2H], summary [B, 2H], embeddings [B, L, E], mask [B, L]."""
    cfg = self.config
    mask_BxL = tokens_BxL != PAD_ID
    emb_BxLxE = nn.Embed(cfg.src_vocab_size, cfg.embed_dim, name="embed")(tokens_BxL)
    emb_BxLxE = emb_BxLxE * mask_BxL[..., None]
    x_BxLxE = nn.Dropout(cfg.dropout)(emb_BxLxE, deterministic=deterministic)
    outputs, summary = BiGRU(
      cfg.hidden, cfg.num_layers, cfg.dropout, cfg.dtype, cfg.custom_gru_vjp, name="bigru"
    )(x_BxLxE, lengths_from_mask(mask_BxL), deterministic=deterministic)
    return outputs, summary, emb_BxLxE, mask_BxL


# ------------------------------------------------------------------ decoder


def attend(query_BxH: Array, memory: Memory) -> Array:
  """Masked dot-product attention of the query over projected keys; returns [B, C]."""
  scores_BxM = jnp.einsum("bh,bmh->bm", query_BxH, memory["keys"])
  scores_BxM = jnp.where(memory["mask"], scores_BxM, NEG_INF)
  weights_BxM = jax.nn.softmax(scores_BxM, axis=-1)
  return jnp.einsum("bm,bmc->bc", weights_BxM, memory["values"])


class AttentionGRUDecoder(nn.Module):
  """The recurrent part of the decoder: attention -> Linear(fuse) -> GRU, scanned over time.

  Per step: ``x_t = tanh(W [e_t; ctx_1; ...; ctx_K; static] + b)``,
  ``h_t = GRU(x_t, h_{t-1})``, where ``ctx_k`` attends with ``h_{t-1}`` over
  memory k and ``static`` is a per-example vector fed at every step. Returns
  the step features ``[h_t; x_t]`` for the output layer. The embedding and
  static parts of the fuse layer do not depend on the recurrence, so they are
  computed for all steps at once outside the scan. Decoding one token is the
  same computation with T = 1, so cached steps equal teacher forcing exactly.
  """

  hidden: int
  input_dim: int
  dtype: Any = jnp.float32

  @nn.compact
  def __call__(
    self, emb_BxTxE: Array, memories: Sequence[Memory], static_BxS: Array | None, h0_BxH: Array
  ) -> tuple[Array, Array]:
    """Returns the last state [B, H] and features [B, T, H + input_dim]."""
    part_dims = [emb_BxTxE.shape[-1]] + [m["values"].shape[-1] for m in memories]
    part_dims += [] if static_BxS is None else [static_BxS.shape[-1]]
    w_fuse = self.param(
      "fuse_kernel", nn.initializers.lecun_normal(), (sum(part_dims), self.input_dim)
    )
    b_fuse = self.param("fuse_bias", nn.initializers.zeros_init(), (self.input_dim,))
    w_ih, b_ih, w_hh, b_hh = declare_gru(self, self.input_dim, self.hidden)
    w_parts = jnp.split(w_fuse, np.cumsum(part_dims)[:-1], axis=0)
    pre_BxTxD = _mm(emb_BxTxE, w_parts[0], self.dtype) + b_fuse
    if static_BxS is not None:
      pre_BxTxD = pre_BxTxD + _mm(static_BxS, w_parts[-1], self.dtype)[:, None, :]
    w_ctx = w_parts[1 : 1 + len(memories)]

    def step(h_BxH, pre_BxD):
      for memory, w in zip(memories, w_ctx):
        pre_BxD = pre_BxD + _mm(attend(h_BxH, memory), w, self.dtype)
      x_BxD = jnp.tanh(pre_BxD)
      gx_Bx3H = _mm(x_BxD, w_ih, self.dtype) + b_ih
      h_BxH = gru_gates(gx_Bx3H, _mm(h_BxH, w_hh, self.dtype) + b_hh, h_BxH)
      return h_BxH, jnp.concatenate([h_BxH, x_BxD], axis=-1)

    h_last, feats_TxBxF = jax.lax.scan(
      step, h0_BxH.astype(jnp.float32), jnp.swapaxes(pre_BxTxD, 0, 1)
    )
    return h_last, jnp.swapaxes(feats_TxBxF, 0, 1)


# ------------------------------------------------------------------- models


class AttentionSeq2Seq(nn.Module):
  """Shared decoder side and interface methods; subclasses define :meth:`_encode`.

  ``encoded`` = {'memories': tuple of Memory (fixed order), 'static': [B, S]
  (optional), 'init_hidden': [B, H]}; the cache is {'hidden': [B, H]}.
  """

  config: RNNConfig

  @property
  def vocab_size(self) -> int:
    return self.config.vocab_size

  def setup(self):
    cfg = self.config
    self.decoder_embed = nn.Embed(cfg.vocab_size, cfg.embed_dim)
    self.decoder = AttentionGRUDecoder(cfg.hidden, cfg.decoder_input_dim, cfg.dtype)
    self.bridge = nn.Dense(cfg.hidden, dtype=cfg.dtype)
    self.output = nn.Dense(cfg.vocab_size, dtype=jnp.float32)  # logits in float32 always
    self.embed_dropout = nn.Dropout(cfg.dropout)
    self.output_dropout = nn.Dropout(cfg.dropout)
    # One key projection per memory, in memory_names() order (params keys_0, keys_1, ...).
    self.keys = [nn.Dense(cfg.hidden, use_bias=False, dtype=cfg.dtype) for _ in self.memory_names()]

  def memory_names(self) -> tuple[str, ...]:
    raise NotImplementedError

  def _encode(self, batch: dict, deterministic: bool) -> dict:
    raise NotImplementedError

  def _pack(
    self,
    values_masks: Sequence[tuple[Array, Array]],
    summary_BxS: Array,
    static_BxS: Array | None = None,
  ) -> dict:
    """Projects memory keys once and computes the initial decoder state."""
    memories = tuple(
      {"keys": proj(values).astype(jnp.float32), "values": values, "mask": mask.astype(bool)}
      for proj, (values, mask) in zip(self.keys, values_masks)
    )
    encoded = {
      "memories": memories,
      "init_hidden": jnp.tanh(self.bridge(summary_BxS).astype(jnp.float32)),
    }
    if static_BxS is not None:
      encoded["static"] = static_BxS
    return encoded

  def _decode(
    self, encoded: dict, h0_BxH: Array, tokens_BxT: Array, deterministic: bool
  ) -> tuple[Array, Array]:
    emb = self.embed_dropout(self.decoder_embed(tokens_BxT), deterministic=deterministic)
    h_last, feats = self.decoder(emb, encoded["memories"], encoded.get("static"), h0_BxH)
    feats = self.output_dropout(feats, deterministic=deterministic)
    return h_last, self.output(feats).astype(jnp.float32)

  def __call__(self, batch: dict, *, deterministic: bool) -> Array:
    encoded = self._encode(batch, deterministic)
    return self._decode(
      encoded, encoded["init_hidden"], batch["decoder_input_tokens"], deterministic
    )[1]

  def encode(self, batch: dict) -> dict:
    return self._encode(batch, True)

  def init_cache(self, encoded: dict, max_decode_len: int, num_beams: int = 1) -> dict:
    del max_decode_len, num_beams  # an RNN's cache does not grow; beams are tiled rows
    return {"hidden": encoded["init_hidden"]}

  def decode_step(
    self, encoded: dict, cache: dict, tokens_B: Array, step: Array, num_beams: int = 1
  ) -> tuple[Array, dict]:
    del step, num_beams  # the recurrence carries the position
    h_BxH, logits_Bx1xV = self._decode(encoded, cache["hidden"], tokens_B[:, None], True)
    return logits_Bx1xV[:, 0], {"hidden": h_BxH}


class FrameSeq2Seq(AttentionSeq2Seq):
  """Frames -> text (Appendix A, 'Image to text CNN + RNN')."""

  def memory_names(self):
    return ("image",)

  def setup(self):
    super().setup()
    self.frame_encoder = FrameEncoder(self.config)

  def _encode(self, batch, deterministic):
    mask_BxF = batch["encoder_feature_mask"].astype(bool)
    outputs, summary = self.frame_encoder(
      batch["encoder_features"], mask_BxF, deterministic=deterministic
    )
    return self._pack([(outputs, mask_BxF)], summary)


class TextSeq2Seq(AttentionSeq2Seq):
  """Text -> text with the same seq2seq: a token BiGRU replaces the frame encoder."""

  def memory_names(self):
    return ("text",)

  def setup(self):
    super().setup()
    self.text_encoder = TextEncoder(self.config)

  def _encode(self, batch, deterministic):
    outputs, summary, _, mask_BxL = self.text_encoder(
      batch["encoder_input_tokens"], deterministic=deterministic
    )
    return self._pack([(outputs, mask_BxL)], summary)


# --------------------------------------------------------- parameter counts


def shape_batch(
  *,
  batch: int = 1,
  frames: int = 2,
  height: int = 7,
  width: int = 7,
  channels: int = 512,
  source_len: int = 2,
  target_len: int = 2,
) -> dict:
  """Abstract batch (``jax.ShapeDtypeStruct``s) for ``jax.eval_shape`` of ``init``."""
  s = jax.ShapeDtypeStruct
  return {
    "encoder_input_tokens": s((batch, source_len), jnp.int32),
    "encoder_features": s((batch, frames, height, width, channels), jnp.float32),
    "encoder_feature_mask": s((batch, frames), jnp.int32),
    "decoder_input_tokens": s((batch, target_len), jnp.int32),
  }


def param_count(model: nn.Module, batch: dict | None = None) -> int:
  """Parameter count from shapes only (``jax.eval_shape``; nothing is allocated)."""
  batch = shape_batch() if batch is None else batch
  variables = jax.eval_shape(
    lambda b: model.init(jax.random.PRNGKey(0), b, deterministic=True), batch
  )
  return count_params(variables)


# ------------------------------------------------------------------- FLOPs


def _gru_stack_flops(steps: int, input_dim: int, hidden: int, layers: int) -> float:
  total, dim = 0.0, input_dim
  for _ in range(layers):
    total += 2 * steps * 3 * hidden * (dim + hidden)  # two directions
    dim = 2 * hidden
  return total


def forward_flops(
  cfg: RNNConfig, batch: int, src: int, tgt: int, frames: int, *, text: bool, image: bool
) -> float:
  """Matmul FLOPs (2 per multiply-add) of one teacher-forced forward pass, padding included.

  ``text`` / ``image``: which encoders the model has (frames x 7 x 7 x 512 features).
  """
  h = cfg.hidden
  total = 0.0
  if image:
    c_in, spatial = 512, 49
    for c in cfg.conv_channels:
      total += frames * spatial * c_in * c
      c_in = c
    total += _gru_stack_flops(frames, c_in * spatial, h, cfg.num_layers)
  if text:
    total += _gru_stack_flops(src, cfg.embed_dim, h, cfg.num_layers)
  memory = frames if image else src
  fuse_in = cfg.embed_dim + 2 * h * (2 if text and image else 1)
  per_step = (
    fuse_in * cfg.decoder_input_dim
    + 3 * h * (cfg.decoder_input_dim + h)
    + 2 * memory * 2 * h
    + (h + cfg.decoder_input_dim) * cfg.vocab_size
  )
  total += memory * 2 * h * h + tgt * per_step  # attention keys once, then each decoder step
  return 2.0 * batch * total
