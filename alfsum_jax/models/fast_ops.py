"""CPU kernels: projections, batched matmuls and dropout whose backward stays in XLA:CPU's fast forms.

Used when ``model.kernels`` resolves to ``cpu`` (:mod:`alfsum_jax.backends`).
:func:`dense` / :func:`bmm` are ``x @ W`` with custom VJPs whose three dots are
all row-major-lhs dots (16-bit operands accumulate in float32), the one needed
transpose made explicitly on the smaller operand; float32 forwards are the same
``dot_general`` as ``nn.Dense``. :func:`dropout` draws its mask from a counter
hash of the element index (same distribution as threefry, another stream).
Why each exists, with the measurements, is in docs/PERFORMANCE.md.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array
_F32 = jnp.float32


def accumulation_dtype(dtype: Any) -> Any:
  """``preferred_element_type`` for a dot in ``dtype``: f32 for 16-bit floats, else default."""
  return _F32 if jnp.dtype(dtype).itemsize < 4 else None


def _dot2d(a: Array, b: Array, a_dim: int, b_dim: int, acc: Any) -> Array:
  return jax.lax.dot_general(a, b, (((a_dim,), (b_dim,)), ((), ())), preferred_element_type=acc)


def explicit_transpose(a: Array) -> Array:
  """``a.T`` (2-D) as a materialised copy that XLA does not fold back into a consuming dot.

  XLA:CPU folds ``dot(transpose(a), b)`` into a dot contracting ``a``'s
  leading dimension, the slow form (and for bf16 it then upcasts the dot to
  f32). An ``optimization_barrier`` does not stop it (XLA:CPU expands the
  barriers first), but a transpose of the [n, d, 1] view does: XLA emits a
  plain copy and the dot keeps its row-major bf16 operands.
  ``tests/unit/test_fast_ops.py`` checks this in the compiled HLO.
  """
  n, d = a.shape
  return jnp.transpose(a.reshape(n, d, 1), (1, 0, 2)).reshape(d, n)


# ----------------------------------------------------------------------------- dense


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _dense(x: Array, kernel: Array, dtype: Any, out_dtype: Any, kernel_transposed: bool) -> Array:
  return _dense_fwd(x, kernel, dtype, out_dtype, kernel_transposed)[0]


def _dense_fwd(x, kernel, dtype, out_dtype, kernel_transposed):
  xc, wc = x.astype(dtype), kernel.astype(dtype)
  y = jax.lax.dot_general(
    xc,
    wc,
    (((xc.ndim - 1,), (1 if kernel_transposed else 0,)), ((), ())),
    preferred_element_type=accumulation_dtype(dtype),
  )
  # Residuals: what the backward needs, in the compute dtype, plus the
  # input/kernel dtypes to hand gradients back in.
  return y.astype(out_dtype), (xc, wc, jnp.zeros((), x.dtype), jnp.zeros((), kernel.dtype))


def weight_grad_plan(n: int, d_in: int, d_out: int, itemsize: int, kernel_transposed: bool) -> str:
  """Which operand of the weight gradient to transpose: ``'x'`` or ``'dy'``.

  ``'x'``: dW[I, O] = x^T @ dy; ``'dy'``: dW^T[O, I] = dy^T @ x. Either needs
  one operand transposed, and a result in the other orientation than the
  kernel needs one (f32) weight-sized transpose more. Picks the fewer bytes,
  counting the result transpose four times: XLA fuses it into the optimizer
  update, where it becomes a strided read of several weight-sized arrays.
  """
  result_cost = 4 * d_in * d_out * 4
  cost_x = n * d_in * itemsize + (result_cost if kernel_transposed else 0)
  cost_dy = n * d_out * itemsize + (0 if kernel_transposed else result_cost)
  return "x" if cost_x <= cost_dy else "dy"


def _dense_bwd(dtype, out_dtype, kernel_transposed, res, g):
  xc, wc, x_proto, k_proto = res
  del out_dtype
  acc = accumulation_dtype(dtype)
  d_in = xc.shape[-1]
  d_out = g.shape[-1]
  x2 = xc.reshape(-1, d_in)
  g2 = g.astype(dtype).reshape(-1, d_out)
  # Input gradient: [N, O] . W^T, W stored [I, O] (contract O = dim 1: "NT") or [O, I] ("NN").
  dx = _dot2d(g2, wc, 1, 0 if kernel_transposed else 1, acc)
  plan = weight_grad_plan(x2.shape[0], d_in, d_out, jnp.dtype(dtype).itemsize, kernel_transposed)
  # (A plain jnp.transpose of the result would be folded into the dot as
  # its transposed-left form, which XLA:CPU then fails to run for bf16.)
  if plan == "x":
    dw = _dot2d(explicit_transpose(x2), g2, 1, 0, acc)  # [I, O]
    if kernel_transposed:
      dw = explicit_transpose(dw)
  else:
    dw = _dot2d(explicit_transpose(g2), x2, 1, 0, acc)  # [O, I]
    if not kernel_transposed:
      dw = explicit_transpose(dw)
  return dx.astype(x_proto.dtype).reshape(xc.shape), dw.astype(k_proto.dtype)


_dense.defvjp(_dense_fwd, _dense_bwd)


def dense(
  x: Array,
  kernel: Array,
  *,
  dtype: Any = None,
  out_dtype: Any = None,
  kernel_transposed: bool = False,
) -> Array:
  """``x @ kernel`` over the last axis of ``x``, with the fast backward described above.

  ``kernel`` is [I, O] (or [O, I] with ``kernel_transposed``, e.g. a tied
  embedding used as the output layer). Operands are cast to ``dtype``
  (default: ``x``'s), bf16/f16 dots accumulate in f32, and the result is
  ``out_dtype`` (default ``dtype``). Gradients come back in the dtypes of
  ``x`` and ``kernel`` (an f32 master kernel gets an f32 gradient, accumulated
  in f32 from bf16 operands).
  """
  dtype = jnp.dtype(dtype or x.dtype)
  out_dtype = jnp.dtype(out_dtype or dtype)
  return _dense(x, kernel, dtype, out_dtype, bool(kernel_transposed))


# --------------------------------------------------------------------------- dropout


def _mix32(h: Array) -> Array:
  """A 32-bit avalanche mix (xor-shift / multiply rounds), uint32 -> uint32."""
  h = h ^ (h >> 16)
  h = h * jnp.uint32(0x7FEB352D)
  h = h ^ (h >> 15)
  h = h * jnp.uint32(0x846CA68B)
  return h ^ (h >> 16)


def hash_bits(seed: Array, shape: tuple[int, ...], counter_limit: int = 2**32) -> Array:
  """uint32 bits for every element of ``shape`` from a uint32[2] seed (counter-based).

  The counter is the element's flat index. Arrays of ``counter_limit`` elements
  or more (a global attention-probability array on a pod: 256 x 32 x 768 x 768)
  hash a pair instead: the index within the trailing axes that stay under the
  limit, and the index over the leading ones, each mixed before they meet.
  """
  shape = tuple(shape)
  size = int(np.prod(shape, dtype=np.int64))
  if size < counter_limit:
    counter = jax.lax.iota(jnp.uint32, size).reshape(shape)
    return _mix32(_mix32(counter ^ seed[0]) + seed[1])
  split = len(shape)
  while split > 0 and int(np.prod(shape[split - 1 :], dtype=np.int64)) < counter_limit:
    split -= 1
  lead, tail = shape[:split], shape[split:]
  if int(np.prod(lead, dtype=np.int64)) >= counter_limit or not tail:
    raise ValueError(f"hash_bits: no split of {shape} into two counters under {counter_limit}")
  low = jax.lax.iota(jnp.uint32, int(np.prod(tail))).reshape((1,) * len(lead) + tail)
  high = jax.lax.iota(jnp.uint32, int(np.prod(lead))).reshape(lead + (1,) * len(tail))
  return _mix32(_mix32(low ^ seed[0]) + _mix32(high ^ seed[1]))


def keep_threshold(rate: float) -> int:
  """uint32 t with P(bits < t) = 1 - rate (to 2**-32)."""
  return min(int(round((1.0 - rate) * 2.0**32)), 2**32 - 1)


def dropout(x: Array, rate: float, rng: Array) -> Array:
  """Inverted dropout: zero with probability ``rate``, scale the rest by 1/(1-rate)."""
  if rate == 0.0:
    return x
  if rate >= 1.0:
    return jnp.zeros_like(x)
  seed = jax.random.bits(rng, (2,), jnp.uint32)
  keep = hash_bits(seed, x.shape) < jnp.uint32(keep_threshold(rate))
  return jax.lax.select(keep, x / jnp.asarray(1.0 - rate, x.dtype), jnp.zeros_like(x))


# ------------------------------------------------------------------ batched matmul


def explicit_transpose_last2(a: Array) -> Array:
  """Swap the last two axes of a 3-D array as a copy XLA does not fold into a dot."""
  g, m, n = a.shape
  return jnp.transpose(a.reshape(g, m, n, 1), (0, 2, 1, 3)).reshape(g, n, m)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _bmm(a: Array, b: Array, transpose_b: bool, dtype: Any, out_dtype: Any) -> Array:
  return _bmm_fwd(a, b, transpose_b, dtype, out_dtype)[0]


def _bdot(a: Array, b: Array, b_contract: int, acc: Any) -> Array:
  return jax.lax.dot_general(
    a, b, (((2,), (b_contract,)), ((0,), (0,))), preferred_element_type=acc
  )


def _bmm_fwd(a, b, transpose_b, dtype, out_dtype):
  ac, bc = a.astype(dtype), b.astype(dtype)
  y = _bdot(ac, bc, 2 if transpose_b else 1, accumulation_dtype(dtype))
  return y.astype(out_dtype), (ac, bc, jnp.zeros((), a.dtype), jnp.zeros((), b.dtype))


def _bmm_bwd(transpose_b, dtype, out_dtype, res, g):
  del out_dtype
  ac, bc, a_proto, b_proto = res
  acc = accumulation_dtype(dtype)
  g = g.astype(dtype)
  if transpose_b:  # y = a b^T, b [G, N, K]
    da = _bdot(g, bc, 1, acc)  # g b      (NN)
    db = _bdot(explicit_transpose_last2(g), ac, 1, acc)  # g^T a    (NN on a copy)
  else:  # y = a b, b [G, K, N]
    da = _bdot(g, bc, 2, acc)  # g b^T    (NT)
    db = _bdot(explicit_transpose_last2(ac), g, 1, acc)  # a^T g    (NN on a copy)
  return da.astype(a_proto.dtype), db.astype(b_proto.dtype)


_bmm.defvjp(_bmm_fwd, _bmm_bwd)


def bmm(
  a: Array, b: Array, *, transpose_b: bool = False, dtype: Any = None, out_dtype: Any = None
) -> Array:
  """Batched ``a @ b`` ([G, M, K] x [G, K, N]) or ``a @ b^T`` (b [G, N, K]) with fast-form gradients.

  The batched analogue of :func:`dense` for attention: batch axis leading,
  16-bit operands accumulate in f32, and the two gradients that would
  contract a leading (row) axis run on an explicitly transposed copy.
  """
  dtype = jnp.dtype(dtype or a.dtype)
  out_dtype = jnp.dtype(out_dtype or dtype)
  return _bmm(a, b, bool(transpose_b), dtype, out_dtype)


# ------------------------------------------------------------ broadcast bias add


@jax.custom_vjp
def add_broadcast(x: Array, bias: Array) -> Array:
  """``x + bias`` with ``bias`` [1, ...] broadcast over ``x``'s leading axis.

  Same forward as ``+``; the bias gradient (a sum over the leading axis) is
  taken as ``ones[1, B] @ g[B, -1]``, a dot, where XLA:CPU's reduction over a
  leading axis is slow (the relative-position-bias gradient of T5's encoder).
  """
  return x + bias


def _add_broadcast_fwd(x, bias):
  return x + bias, jnp.zeros((), bias.dtype)


def _add_broadcast_bwd(bias_proto, g):
  batch = g.shape[0]
  flat = g.reshape(batch, -1)
  db = jax.lax.dot_general(
    jnp.ones((1, batch), flat.dtype),
    flat,
    (((1,), (0,)), ((), ())),
    preferred_element_type=accumulation_dtype(flat.dtype),
  )
  return g, db.reshape((1,) + g.shape[1:]).astype(bias_proto.dtype)


add_broadcast.defvjp(_add_broadcast_fwd, _add_broadcast_bwd)
