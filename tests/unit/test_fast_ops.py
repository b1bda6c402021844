"""fast_ops: the custom-VJP dots and the hash dropout against plain jax autodiff.

Every op here must be the same math as the obvious jnp expression; only the
form of the compiled dots (and, for dropout, the random stream) may differ.
"""

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from alfsum_jax.models import fast_ops
from alfsum_jax.models.t5 import T5, T5Config, param_shapes

jax.config.update("jax_default_matmul_precision", "highest")

F32 = jnp.float32
BF16 = jnp.bfloat16


def _rand(shape, seed, dtype=F32):
  return jnp.asarray(np.random.default_rng(seed).normal(size=shape), dtype)


def _plain_dense(x, kernel, kernel_transposed):
  return jnp.einsum("...i,oi->...o" if kernel_transposed else "...i,io->...o", x, kernel)


def _grads(fn, *args):
  """jax.grad of fn over all of ``args``, jitted (one program, not one per op)."""
  return jax.jit(jax.grad(fn, tuple(range(len(args)))))(*args)


# (shape [B, T, I, O], kernel_transposed, weight-gradient plan): the four backward forms.
DENSE_CASES = [
  ((3, 5, 16, 8), False, "x"),
  ((3, 5, 16, 8), True, "dy"),
  ((3, 8, 64, 4), False, "dy"),  # many tokens, wide input: dy^T x, then transposed
  ((3, 8, 4, 64), True, "x"),  # many tokens, wide output, kernel [O, I]: x^T dy, transposed
]


@pytest.mark.parametrize(("shape", "kernel_transposed", "plan"), DENSE_CASES)
def test_dense_float32_forward_bitwise_and_grads_match_autodiff(shape, kernel_transposed, plan):
  b, t, d_in, d_out = shape
  assert fast_ops.weight_grad_plan(b * t, d_in, d_out, 4, kernel_transposed) == plan
  x = _rand((b, t, d_in), 0)
  kernel = _rand((d_out, d_in) if kernel_transposed else (d_in, d_out), 1)
  cot = _rand((b, t, d_out), 2)

  ours = fast_ops.dense(x, kernel, kernel_transposed=kernel_transposed)
  ref = jax.lax.dot_general(x, kernel, (((2,), (1 if kernel_transposed else 0,)), ((), ())))
  np.testing.assert_array_equal(np.asarray(ours), np.asarray(ref))

  def loss(fn):
    return lambda x, k: jnp.sum(fn(x, k) * cot)

  g_ours = _grads(
    loss(lambda x, k: fast_ops.dense(x, k, kernel_transposed=kernel_transposed)), x, kernel
  )
  g_ref = _grads(loss(lambda x, k: _plain_dense(x, k, kernel_transposed)), x, kernel)
  for a, r in zip(g_ours, g_ref):
    assert a.shape == r.shape and a.dtype == r.dtype
    np.testing.assert_allclose(np.asarray(a), np.asarray(r), rtol=1e-5, atol=1e-5)


def test_weight_grad_plan_transposes_the_smaller_operand():
  # x [N, I] smaller than dy [N, O]: transpose x.
  assert fast_ops.weight_grad_plan(4096, 512, 2048, 2, kernel_transposed=False) == "x"
  # x larger, but 'dy' needs the f32 result transposed too (counted 4x): for T5's
  # wo at 4096 tokens that still loses; with many more tokens it wins.
  assert fast_ops.weight_grad_plan(4096, 2048, 512, 2, kernel_transposed=False) == "x"
  assert fast_ops.weight_grad_plan(65536, 2048, 512, 2, kernel_transposed=False) == "dy"
  # A kernel stored [O, I] (tied embedding as LM head) wants dW^T: plan 'dy' unless dy is huge.
  assert fast_ops.weight_grad_plan(512, 512, 32128, 2, kernel_transposed=True) == "dy"


def test_dense_bfloat16_accumulates_in_float32_and_returns_param_dtype_grads():
  x = _rand((4, 6, 32), 3)
  kernel = _rand((32, 24), 4)
  ours = fast_ops.dense(x, kernel, dtype=BF16, out_dtype=F32)
  ref = jax.lax.dot_general(
    x.astype(BF16), kernel.astype(BF16), (((2,), (0,)), ((), ())), preferred_element_type=F32
  )
  assert ours.dtype == F32
  np.testing.assert_array_equal(np.asarray(ours), np.asarray(ref))
  gx, gk = _grads(
    lambda x, k: jnp.sum(fast_ops.dense(x, k, dtype=BF16, out_dtype=F32) ** 2), x, kernel
  )
  rx, rk = _grads(lambda x, k: jnp.sum(_plain_dense(x, k, False) ** 2), x, kernel)
  assert gx.dtype == F32 and gk.dtype == F32  # f32 master params get f32 grads
  # bf16 operands: ~3 significant digits.
  np.testing.assert_allclose(
    np.asarray(gk), np.asarray(rk), rtol=0.05, atol=0.05 * float(jnp.abs(rk).max())
  )
  np.testing.assert_allclose(
    np.asarray(gx), np.asarray(rx), rtol=0.05, atol=0.05 * float(jnp.abs(rx).max())
  )


def _dot_dims(hlo_text):
  """(lhs_contracting, rhs_contracting) of every dot in compiled HLO text."""
  return re.findall(
    r"\bdot\(.*?lhs_contracting_dims=\{(\d+)\}.*?rhs_contracting_dims=\{(\d+)\}", hlo_text
  )


def test_compiled_bf16_weight_gradient_has_no_transposed_left_dot():
  x = _rand((256, 64), 5, BF16)
  kernel = _rand((64, 128), 6)

  def loss(x, k):
    return jnp.sum(fast_ops.dense(x, k, dtype=BF16, out_dtype=F32))

  ours = jax.jit(jax.grad(loss, (0, 1))).lower(x, kernel).compile().as_text()
  dims = _dot_dims(ours)
  assert dims, "no dot found in the compiled HLO"
  assert all(lhs == "1" for lhs, _ in dims), dims
  # The naive autodiff of the same product has the slow form (lhs contracting dim 0),
  # so the check above is not vacuous.
  naive = (
    jax.jit(
      jax.grad(lambda x, k: jnp.sum(jnp.dot(x, k.astype(BF16), preferred_element_type=F32)), (0, 1))
    )
    .lower(x, kernel)
    .compile()
    .as_text()
  )
  assert any(lhs == "0" for lhs, _ in _dot_dims(naive)), _dot_dims(naive)


@pytest.mark.parametrize("transpose_b", [False, True])
def test_bmm_matches_matmul_and_its_autodiff(transpose_b):
  a = _rand((6, 5, 8), 7)
  b = _rand((6, 9, 8) if transpose_b else (6, 8, 9), 8)
  cot = _rand((6, 5, 9), 9)

  def ref(a, b):
    return jnp.matmul(a, jnp.swapaxes(b, 1, 2) if transpose_b else b)

  np.testing.assert_allclose(
    np.asarray(fast_ops.bmm(a, b, transpose_b=transpose_b)),
    np.asarray(ref(a, b)),
    rtol=1e-6,
    atol=1e-6,
  )
  g = _grads(lambda a, b: jnp.sum(fast_ops.bmm(a, b, transpose_b=transpose_b) * cot), a, b)
  r = _grads(lambda a, b: jnp.sum(ref(a, b) * cot), a, b)
  for x, y in zip(g, r):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)


def test_add_broadcast_gradient_sums_the_leading_axis():
  x = _rand((5, 3, 4, 6), 10)
  bias = _rand((1, 3, 4, 6), 11)
  cot = _rand((5, 3, 4, 6), 12)
  np.testing.assert_array_equal(np.asarray(fast_ops.add_broadcast(x, bias)), np.asarray(x + bias))
  g = _grads(lambda x, b: jnp.sum(fast_ops.add_broadcast(x, b) * cot), x, bias)
  r = _grads(lambda x, b: jnp.sum((x + b) * cot), x, bias)
  for a, e in zip(g, r):
    assert a.shape == e.shape
    np.testing.assert_allclose(np.asarray(a), np.asarray(e), rtol=1e-5, atol=1e-5)


def test_explicit_transposes_are_transposes():
  a = _rand((7, 3), 13)
  np.testing.assert_array_equal(np.asarray(fast_ops.explicit_transpose(a)), np.asarray(a.T))
  c = _rand((2, 7, 3), 14)
  np.testing.assert_array_equal(
    np.asarray(fast_ops.explicit_transpose_last2(c)), np.asarray(jnp.swapaxes(c, 1, 2))
  )


@pytest.mark.parametrize("rate", [0.1, 0.5])
def test_dropout_keep_rate_scale_and_independence(rate):
  x = jnp.ones((400, 500), F32)
  key = jax.random.PRNGKey(0)
  y = np.asarray(fast_ops.dropout(x, rate, key))
  kept = y != 0
  n = kept.size
  # Binomial(n, 1-rate): 6 standard deviations.
  assert abs(kept.mean() - (1 - rate)) < 6 * np.sqrt(rate * (1 - rate) / n)
  np.testing.assert_allclose(y[kept], 1.0 / (1.0 - rate), rtol=1e-6)
  # Same key, same mask; another key, a mask uncorrelated with the first.
  np.testing.assert_array_equal(np.asarray(fast_ops.dropout(x, rate, key)), y)
  other = np.asarray(fast_ops.dropout(x, rate, jax.random.PRNGKey(1))) != 0
  both = (kept & other).mean()
  assert abs(both - (1 - rate) ** 2) < 6 * np.sqrt((1 - rate) ** 2 * (1 - (1 - rate) ** 2) / n)
  # Neighbouring elements are not correlated (row and column shifts).
  for shifted in (kept[1:, :], kept[:, 1:]):
    base = kept[: shifted.shape[0], : shifted.shape[1]]
    assert abs((base & shifted).mean() - (1 - rate) ** 2) < 0.01


def test_hash_bits_of_arrays_past_the_counter_limit_are_uniform_and_distinct():
  """Past 2**32 elements the counter is a pair (leading index, trailing index); shown here with
  a limit of 2**12 on a [64, 32, 16] array (2**15 elements)."""
  seed = jax.random.bits(jax.random.PRNGKey(0), (2,), jnp.uint32)
  small = np.asarray(fast_ops.hash_bits(seed, (64, 32, 16)))
  flat = np.arange(64 * 32 * 16, dtype=np.uint32).reshape(64, 32, 16)
  mix = lambda h: np.asarray(fast_ops._mix32(jnp.asarray(h)))
  np.testing.assert_array_equal(small, mix(mix(flat ^ np.asarray(seed[0])) + np.asarray(seed[1])))
  bits = np.asarray(fast_ops.hash_bits(seed, (64, 32, 16), counter_limit=2**12))
  assert bits.shape == (64, 32, 16) and len(np.unique(bits)) > 0.999 * bits.size
  keep = bits < fast_ops.keep_threshold(0.3)
  assert abs(keep.mean() - 0.7) < 6 * np.sqrt(0.21 / keep.size)
  for axis in range(3):  # neighbours along every axis are independent
    a, b = np.moveaxis(keep, axis, 0)[1:], np.moveaxis(keep, axis, 0)[:-1]
    assert abs((a & b).mean() - 0.49) < 0.02
  # A pod-sized global shape traces (nothing is allocated).
  out = jax.eval_shape(lambda s: fast_ops.hash_bits(s, (256, 32, 768, 768)), seed)
  assert out.shape == (256, 32, 768, 768) and out.dtype == jnp.uint32


def test_dropout_edge_rates():
  x = _rand((3, 4), 15)
  key = jax.random.PRNGKey(3)
  np.testing.assert_array_equal(np.asarray(fast_ops.dropout(x, 0.0, key)), np.asarray(x))
  np.testing.assert_array_equal(np.asarray(fast_ops.dropout(x, 1.0, key)), np.zeros((3, 4)))
  assert fast_ops.keep_threshold(0.0) == 2**32 - 1
  assert fast_ops.keep_threshold(0.5) == 2**31


# One layer per stack: the fast paths are per layer, and compile time grows with depth.
TINY = dict(
  vocab_size=64,
  d_model=32,
  d_kv=8,
  d_ff=48,
  num_layers=1,
  num_decoder_layers=1,
  num_heads=4,
  dropout_rate=0.0,
)


def _batch(seed=0):
  rng = np.random.default_rng(seed)
  return {
    "encoder_input_tokens": jnp.asarray(rng.integers(1, 64, (3, 9)), jnp.int32),
    "decoder_input_tokens": jnp.asarray(rng.integers(1, 64, (3, 6)), jnp.int32),
    "decoder_target_tokens": jnp.asarray(rng.integers(1, 64, (3, 6)), jnp.int32),
  }


def _random_params(cfg, seed=0):
  """Normal parameters, std fan_in**-0.5 (norm scales 1), drawn with numpy: no compiled init."""
  rng = np.random.default_rng(seed)

  def draw(s):
    if len(s.shape) == 1:
      return jnp.ones(s.shape, s.dtype)
    return jnp.asarray(rng.normal(scale=s.shape[0] ** -0.5, size=s.shape), s.dtype)

  return jax.tree.map(draw, param_shapes(cfg))


@functools.partial(jax.jit, static_argnums=0)
def _losses_and_grads(cfgs, params, batch):
  """value_and_grad of the token cross-entropy under each config (one program)."""

  def loss(cfg, p):
    logits = T5(cfg).apply({"params": p}, batch, deterministic=True)
    logp = jax.nn.log_softmax(logits)
    return -jnp.mean(jnp.take_along_axis(logp, batch["decoder_target_tokens"][..., None], -1))

  return [jax.value_and_grad(functools.partial(loss, cfg))(params) for cfg in cfgs]


def test_t5_fast_matmul_equals_plain_path_logits_and_grads():
  """Every fast_ops path of T5 in one model: grouped q/k/v, k/v and wi_0/wi_1 matmuls
  (gated), single projections (q of cross-attention, o, wo), the head-major attention
  bmm and bias add, and the tied embedding as output layer (kernel_transposed). The
  untied LM head is a plain fast_ops.dense (test_t5.py checks its logits)."""
  plain_cfg = T5Config(**TINY, feed_forward_proj="gated-gelu", tie_word_embeddings=True)
  assert not plain_cfg.fast_matmul  # the default: XLA's plain kernels
  fast_cfg = dataclasses.replace(plain_cfg, fast_matmul=True)
  # Same parameter tree either way (checkpoints are interchangeable).
  assert jax.tree.structure(param_shapes(plain_cfg)) == jax.tree.structure(param_shapes(fast_cfg))
  params = _random_params(plain_cfg)
  batch = _batch()
  (l_plain, g_plain), (l_fast, g_fast) = _losses_and_grads((plain_cfg, fast_cfg), params, batch)
  np.testing.assert_allclose(float(l_fast), float(l_plain), rtol=1e-6)
  for path, a in jax.tree_util.tree_leaves_with_path(g_fast):
    b = _get(g_plain, path)
    assert float(jnp.max(jnp.abs(b))) > 0, jax.tree_util.keystr(path)
    np.testing.assert_allclose(
      np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6, err_msg=jax.tree_util.keystr(path)
    )


def _get(tree, path):
  for k in path:
    tree = tree[k.key]
  return tree


def test_t5_fast_dropout_is_a_dropout():
  cfg = T5Config(**{**TINY, "dropout_rate": 0.3}, fast_dropout=True)
  assert cfg.with_kernels("cpu").fast_dropout and not cfg.with_kernels("xla").fast_dropout
  params = _random_params(cfg)
  batch = _batch()
  model = T5(cfg)
  variables = {"params": params}

  @jax.jit
  def run(keys):
    train = jax.vmap(
      lambda k: model.apply(variables, batch, deterministic=False, rngs={"dropout": k})
    )(keys)
    return model.apply(variables, batch, deterministic=True), train

  key = jax.random.PRNGKey
  det, (a, a2, b) = run(jnp.stack([key(1), key(1), key(2)]))
  np.testing.assert_array_equal(np.asarray(a), np.asarray(a2))
  assert not np.allclose(np.asarray(a), np.asarray(b))
  assert not np.allclose(np.asarray(a), np.asarray(det))
