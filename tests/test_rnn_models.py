"""Tests for the conv + BiGRU seq2seq, its text twin and the multimodal models."""

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from alfsum_jax.data import features
from alfsum_jax.models import multimodal, rnn, t5

NUM_OBJECTS = 5
VOCAB = features.FIRST_OBJECT_ID + NUM_OBJECTS
CHANNELS, HW = 16, 2


def tiny_config(**overrides):
  kwargs = dict(
    vocab_size=VOCAB,
    hidden=32,
    num_layers=2,
    embed_dim=16,
    decoder_input_dim=24,
    conv_channels=(8, 4),
    dropout=0.0,
  )
  kwargs.update(overrides)
  return rnn.RNNConfig(**kwargs)


def tiny_t5_multimodal(use_text=True, **overrides):
  t5_config = t5.T5Config(
    vocab_size=VOCAB,
    d_model=32,
    d_kv=8,
    d_ff=64,
    num_layers=2,
    num_heads=4,
    relative_attention_num_buckets=8,
    relative_attention_max_distance=16,
    dropout_rate=0.0,
  )
  kwargs = dict(conv_channels=(8, 4), dropout=0.0, use_text=use_text)
  kwargs.update(overrides)
  return multimodal.T5Multimodal(multimodal.T5MultimodalConfig(t5_config, **kwargs))


MODELS = {
  "frame": lambda **kw: rnn.FrameSeq2Seq(tiny_config(**kw)),
  "text": lambda **kw: rnn.TextSeq2Seq(tiny_config(**kw)),
  "multimodal": lambda **kw: multimodal.MultimodalSeq2Seq(tiny_config(**kw)),
  "multimodal_both": lambda **kw: multimodal.MultimodalSeq2Seq(tiny_config(attention="both", **kw)),
  "t5_multimodal": tiny_t5_multimodal,
  "t5_frames_only": lambda **kw: tiny_t5_multimodal(use_text=False, **kw),
}


def learnable_batch(num_examples=16, seed=0, max_frames=5):
  batch = features.make_learnable_batch(
    num_examples,
    num_objects=NUM_OBJECTS,
    channels=CHANNELS,
    height=HW,
    width=HW,
    max_frames=max_frames,
    seed=seed,
  )
  return {k: jnp.asarray(v) for k, v in batch.items()}


# Everything runs under jit (eager scans dispatch op by op and are far slower), and
# each helper is one compiled program: on CPU the cost of these tests is compilation.


def init(model, batch, seed=0):
  return jax.jit(lambda b: model.init(jax.random.PRNGKey(seed), b, deterministic=True))(batch)


@functools.cache
def default_model_and_variables(name):
  """One initialisation per model for the tests that need no particular batch."""
  model = MODELS[name]()
  return model, init(model, learnable_batch(num_examples=2), seed=5)


def apply(model, variables, batch, *, deterministic=True, mutable=False):
  return jax.jit(lambda v, b: model.apply(v, b, deterministic=deterministic, mutable=mutable))(
    variables, batch
  )


def _decode_loop(model, variables, batch, num_steps, next_tokens_fn, first_tokens_B):
  """encode -> init_cache -> scan of decode_step; next_tokens_fn(logits, t) picks the inputs."""
  encoded = model.apply(variables, batch, method=model.encode)
  cache = model.apply(variables, encoded, num_steps, method=model.init_cache)

  def body(carry, t):
    tokens_B, cache = carry
    logits_BxV, cache = model.apply(
      variables, encoded, cache, tokens_B, t, method=model.decode_step
    )
    return (next_tokens_fn(logits_BxV, t), cache), logits_BxV

  _, logits_TxBxV = jax.lax.scan(body, (first_tokens_B, cache), jnp.arange(num_steps))
  return jnp.swapaxes(logits_TxBxV, 0, 1)


@functools.partial(jax.jit, static_argnums=0)
def teacher_forced_and_stepped(model, variables, batch):
  """Teacher-forced logits and decode_step logits fed the same inputs, one per position."""
  tokens_BxT = batch["decoder_input_tokens"]
  num_steps = tokens_BxT.shape[1]
  feed = lambda logits_BxV, t: tokens_BxT[:, jnp.minimum(t + 1, num_steps - 1)]
  stepped = _decode_loop(model, variables, batch, num_steps, feed, tokens_BxT[:, 0])
  return model.apply(variables, batch, deterministic=True), stepped


@functools.partial(jax.jit, static_argnums=(0, 3))
def greedy_decode(model, variables, batch, max_len):
  """Argmax decoding through decode_step; returns tokens [B, max_len]."""
  argmax = lambda logits_BxV, t: jnp.argmax(logits_BxV, axis=-1).astype(jnp.int32)
  start_B = jnp.zeros((batch["decoder_input_tokens"].shape[0],), jnp.int32)
  logits_BxTxV = _decode_loop(model, variables, batch, max_len, argmax, start_B)
  return jnp.argmax(logits_BxTxV, axis=-1)


def weighted_xent(logits_BxTxV, batch):
  ce = optax.softmax_cross_entropy_with_integer_labels(logits_BxTxV, batch["decoder_target_tokens"])
  weights = batch["decoder_loss_weights"]
  return jnp.sum(ce * weights) / jnp.sum(weights)


# ------------------------------------------------------------------ learning


@pytest.mark.parametrize("name", list(MODELS))
def test_overfits_synthetic_set_and_greedy_decodes_exactly(name):
  model, variables = default_model_and_variables(name)
  batch = learnable_batch()
  params = variables["params"]
  optimizer = optax.adam(3e-3 if name.startswith("t5") else 1e-2)  # T5 oscillates at 1e-2

  loss_fn = lambda p: weighted_xent(model.apply({"params": p}, batch, deterministic=True), batch)

  @jax.jit
  def train_step(params, opt_state):
    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  opt_state = optimizer.init(params)
  for _ in range(300):
    params, opt_state, loss = train_step(params, opt_state)
  assert float(loss) < 0.02, f"{name}: final loss {float(loss)}"
  targets = np.asarray(batch["decoder_target_tokens"])
  decoded = np.asarray(greedy_decode(model, {"params": params}, batch, targets.shape[1]))
  real = targets != 0
  np.testing.assert_array_equal(decoded[real], targets[real])


# ------------------------------------------------------------------- masking


def pad_batch(batch, extra_frames=3, extra_tokens=4, extra_targets=2, seed=7):
  """Appends garbage padding frames (mask 0), padding tokens and padded decoder positions."""
  rng = np.random.default_rng(seed)
  num, _, h, w, c = batch["encoder_features"].shape
  garbage = rng.normal(size=(num, extra_frames, h, w, c)).astype(np.float32) * 10
  pad_int = lambda x, n: jnp.concatenate([x, jnp.zeros((num, n), x.dtype)], axis=1)
  return {
    "encoder_features": jnp.concatenate([batch["encoder_features"], garbage], axis=1),
    "encoder_feature_mask": pad_int(batch["encoder_feature_mask"], extra_frames),
    "encoder_input_tokens": pad_int(batch["encoder_input_tokens"], extra_tokens),
    "decoder_input_tokens": pad_int(batch["decoder_input_tokens"], extra_targets),
    "decoder_target_tokens": pad_int(batch["decoder_target_tokens"], extra_targets),
    "decoder_loss_weights": pad_int(batch["decoder_loss_weights"], extra_targets),
  }


@pytest.mark.parametrize("name", list(MODELS))
def test_padding_frames_and_tokens_do_not_change_logits(name):
  model, variables = default_model_and_variables(name)
  batch = learnable_batch(num_examples=4, seed=1)
  logits = apply(model, variables, batch)
  padded = apply(model, variables, pad_batch(batch))
  np.testing.assert_allclose(padded[:, : logits.shape[1]], logits, atol=1e-5, rtol=0)


def test_masked_batch_norm_ignores_padding_in_training_mode():
  model = MODELS["multimodal"](batch_norm=True)
  batch = learnable_batch(num_examples=4, seed=2)
  variables = init(model, batch)
  train = lambda b: apply(model, variables, b, deterministic=False, mutable=["batch_stats"])
  (logits, stats), (padded, padded_stats) = train(batch), train(pad_batch(batch))
  np.testing.assert_allclose(padded[:, : logits.shape[1]], logits, atol=1e-5, rtol=0)
  jax.tree_util.tree_map(
    lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), stats, padded_stats
  )


def test_masked_batch_norm_statistics_are_over_real_frames():
  bn = rnn.MaskedBatchNorm(momentum=0.0)
  x = jax.random.normal(jax.random.PRNGKey(0), (2, 3, 2, 2, 5)) + 4.0
  mask = jnp.array([[1, 1, 0], [1, 0, 0]])
  variables = bn.init(jax.random.PRNGKey(1), x, mask, use_running_average=True)
  _, updated = bn.apply(variables, x, mask, use_running_average=False, mutable=["batch_stats"])
  real = np.concatenate([np.asarray(x)[0, :2], np.asarray(x)[1, :1]]).reshape(-1, 5)
  np.testing.assert_allclose(updated["batch_stats"]["mean"], real.mean(0), rtol=1e-5)
  np.testing.assert_allclose(updated["batch_stats"]["var"], real.var(0), rtol=1e-4)


def test_reverse_within_length():
  x = jnp.arange(10).reshape(2, 5)[..., None]
  out = rnn.reverse_within_length(x, jnp.array([3, 5]))[..., 0]
  np.testing.assert_array_equal(out, [[2, 1, 0, 3, 4], [9, 8, 7, 6, 5]])


def _torch_reference_bigru(params, xs_BxTxI, lengths, hidden, num_layers):
  """torch.nn.GRU (bidirectional, packed sequences) loaded with our parameters."""
  torch = pytest.importorskip("torch")
  gru = torch.nn.GRU(xs_BxTxI.shape[-1], hidden, num_layers, batch_first=True, bidirectional=True)
  with torch.no_grad():
    for layer in range(num_layers):
      for direction, suffix in (("fwd", ""), ("bwd", "_reverse")):
        p = params[f"l{layer}_{direction}"]
        for ours, theirs, transpose in (
          ("w_ih", "weight_ih", True),
          ("w_hh", "weight_hh", True),
          ("b_ih", "bias_ih", False),
          ("b_hh", "bias_hh", False),
        ):
          value = np.asarray(p[ours]).T if transpose else np.asarray(p[ours])
          getattr(gru, f"{theirs}_l{layer}{suffix}").copy_(torch.from_numpy(value.copy()))
    packed = torch.nn.utils.rnn.pack_padded_sequence(
      torch.from_numpy(np.asarray(xs_BxTxI)),
      torch.tensor(lengths),
      batch_first=True,
      enforce_sorted=False,
    )
    out, h_n = gru(packed)
    out, _ = torch.nn.utils.rnn.pad_packed_sequence(
      out, batch_first=True, total_length=xs_BxTxI.shape[1]
    )
  return out.numpy(), np.concatenate([h_n[-2].numpy(), h_n[-1].numpy()], axis=-1)


def test_bigru_matches_torch_gru_on_packed_sequences_both_directions():
  hidden, num_layers = 8, 2
  lengths = [5, 2, 4]
  xs = np.random.default_rng(0).normal(size=(3, 6, 7)).astype(np.float32)
  xs[1, 2:] = 100.0  # garbage in the padding must not reach either direction
  xs[2, 4:] = -50.0
  module = rnn.BiGRU(hidden, num_layers)
  variables = jax.jit(lambda x, n: module.init(jax.random.PRNGKey(0), x, n, deterministic=True))(
    xs, jnp.array(lengths)
  )
  out, summary = jax.jit(lambda v, x, n: module.apply(v, x, n, deterministic=True))(
    variables, xs, jnp.array(lengths)
  )
  ref_out, ref_summary = _torch_reference_bigru(
    variables["params"], xs, lengths, hidden, num_layers
  )
  np.testing.assert_allclose(out, ref_out, atol=1e-5)
  np.testing.assert_allclose(summary, ref_summary, atol=1e-5)


def test_pack_tokens_and_frames_puts_frames_right_after_real_tokens():
  text = jnp.array([[[1.0], [2.0], [0.0]], [[3.0], [0.0], [0.0]]])
  frames = jnp.array([[[10.0], [11.0]], [[12.0], [0.0]]])
  joint, mask = multimodal.pack_tokens_and_frames(
    text, jnp.array([[1, 1, 0], [1, 0, 0]]), frames, jnp.array([[1, 1], [1, 0]])
  )
  np.testing.assert_array_equal(joint[..., 0], [[1, 2, 10, 11, 0], [3, 12, 0, 0, 0]])
  np.testing.assert_array_equal(mask, [[1, 1, 1, 1, 0], [1, 1, 0, 0, 0]])


def test_t5_multimodal_holds_a_plain_t5_under_params_t5():
  model, variables = default_model_and_variables("t5_multimodal")
  t5_shapes = jax.eval_shape(lambda: t5.init_params(model.config.t5, jax.random.PRNGKey(0)))
  assert jax.tree_util.tree_structure(variables["params"]["t5"]) == jax.tree_util.tree_structure(
    t5_shapes
  )


# -------------------------------------------------------------------- decoding


@pytest.mark.parametrize("name", list(MODELS))
def test_decode_step_equals_teacher_forcing(name):
  model, variables = default_model_and_variables(name)
  teacher, stepped = teacher_forced_and_stepped(model, variables, learnable_batch(3, seed=3))
  np.testing.assert_allclose(stepped, teacher, atol=1e-5, rtol=0)


def test_encoded_and_cache_are_batch_leading():
  model = MODELS["multimodal_both"]()
  batch = learnable_batch(num_examples=3)
  variables = jax.eval_shape(
    lambda b: model.init(jax.random.PRNGKey(0), b, deterministic=True), batch
  )
  encoded = jax.eval_shape(lambda v, b: model.apply(v, b, method=model.encode), variables, batch)
  cache = jax.eval_shape(
    lambda v, e: model.apply(v, e, 8, method=model.init_cache), variables, encoded
  )
  for leaf in jax.tree_util.tree_leaves((encoded, cache)):
    assert leaf.shape[0] == 3


def test_dropout_is_active_only_when_not_deterministic():
  model = MODELS["multimodal"](dropout=0.5)
  variables = default_model_and_variables("multimodal")[1]  # dropout has no parameters
  batch = learnable_batch(num_examples=2)
  train = jax.jit(lambda v, b, rng: model.apply(v, b, deterministic=False, rngs={"dropout": rng}))
  key0, key1 = jax.random.PRNGKey(0), jax.random.PRNGKey(1)
  assert not np.allclose(train(variables, batch, key0), apply(model, variables, batch))
  assert not np.allclose(train(variables, batch, key0), train(variables, batch, key1))
  np.testing.assert_array_equal(train(variables, batch, key1), train(variables, batch, key1))


def test_bfloat16_compute_keeps_float32_logits():
  model = MODELS["frame"](dtype=jnp.bfloat16)
  batch = learnable_batch(num_examples=2)
  variables = init(model, batch)
  assert jax.tree_util.tree_structure(variables) == jax.tree_util.tree_structure(
    default_model_and_variables("frame")[1]
  )
  logits = apply(model, variables, batch)
  assert logits.dtype == jnp.float32 and np.isfinite(np.asarray(logits)).all()
  assert all(p.dtype == jnp.float32 for p in jax.tree_util.tree_leaves(variables))


def test_bad_attention_option_is_an_error():
  model = MODELS["multimodal"](attention="txt")
  with pytest.raises(ValueError, match="attention"):
    init(model, learnable_batch(num_examples=1))


# ----------------------------------------------------------- parameter counts

PAPER_IMAGE_V = 4646  # nearest V to the paper's 26,467,579 under our reading
PAPER_MULTIMODAL_V = 4829  # nearest shared V (= V_src) to 43,133,948


def test_image_model_param_count_at_paper_sizes():
  count = lambda v: rnn.param_count(rnn.FrameSeq2Seq(rnn.RNNConfig(vocab_size=v)))
  assert count(PAPER_IMAGE_V) == 19_327_136 + 1_537 * PAPER_IMAGE_V == 26_468_038
  v_real, v_int, gap = rnn.vocab_for_count(count, 26_467_579)
  assert (v_int, gap) == (PAPER_IMAGE_V, 459) and abs(v_real - 4645.70) < 0.01


def test_multimodal_param_count_at_paper_sizes():
  count = lambda v, v_src=None: rnn.param_count(
    multimodal.MultimodalSeq2Seq(rnn.RNNConfig(vocab_size=v, source_vocab_size=v_src))
  )
  assert count(PAPER_MULTIMODAL_V) == 33_239_200 + 2_049 * PAPER_MULTIMODAL_V == 43_133_821
  assert count(4646, 5379) == 43_134_150
  assert rnn.vocab_for_count(count, 43_133_948)[1:] == (PAPER_MULTIMODAL_V, -127)


def test_text_model_param_count_formula():
  count = rnn.param_count(rnn.TextSeq2Seq(rnn.RNNConfig(vocab_size=1000, source_vocab_size=100)))
  assert count == 16_013_312 + 512 * 100 + 1_537 * 1000


def test_encoder_bigru_count_equals_torch_gru():
  torch = pytest.importorskip("torch")
  variables = jax.eval_shape(
    lambda b: rnn.FrameSeq2Seq(rnn.RNNConfig(vocab_size=10)).init(
      jax.random.PRNGKey(0), b, deterministic=True
    ),
    rnn.shape_batch(),
  )
  ours = rnn.count_params(variables["params"]["frame_encoder"]["bigru"])
  reference = torch.nn.GRU(32 * 7 * 7, 512, 3, bidirectional=True)
  assert ours == sum(p.numel() for p in reference.parameters()) == 15_845_376


# ------------------------------------------------------------------ real size


@pytest.mark.slow
@pytest.mark.parametrize("model_cls", [rnn.FrameSeq2Seq, multimodal.MultimodalSeq2Seq])
def test_real_size_forward_backward(model_cls):
  model = model_cls(rnn.RNNConfig(vocab_size=1000))
  rng = np.random.default_rng(0)
  batch = {
    "encoder_features": jnp.asarray(
      np.maximum(rng.normal(size=(2, 10, 7, 7, 512)), 0), jnp.float32
    ),
    "encoder_feature_mask": jnp.array([[1] * 10, [1] * 6 + [0] * 4]),
    "encoder_input_tokens": jnp.asarray(rng.integers(3, 1000, size=(2, 12)), jnp.int32),
    "decoder_input_tokens": jnp.asarray(rng.integers(3, 1000, size=(2, 8)), jnp.int32),
    "decoder_target_tokens": jnp.asarray(rng.integers(3, 1000, size=(2, 8)), jnp.int32),
    "decoder_loss_weights": jnp.ones((2, 8)),
  }
  # Random values on init's shapes: drawing 20-40M truncated normals with threefry costs
  # more CPU time than the step itself, and the step is what this test is about.
  shapes = jax.eval_shape(lambda b: model.init(jax.random.PRNGKey(0), b, deterministic=True), batch)
  params = jax.tree_util.tree_map(
    lambda s: jnp.asarray(rng.normal(scale=0.03, size=s.shape), s.dtype), shapes
  )
  start = time.time()
  loss_and_grad = jax.jit(
    jax.value_and_grad(
      lambda p: weighted_xent(
        model.apply(p, batch, deterministic=False, rngs={"dropout": jax.random.PRNGKey(1)}), batch
      )
    )
  )
  loss, grads = loss_and_grad(params)
  jax.block_until_ready(grads)
  elapsed = time.time() - start
  assert np.isfinite(float(loss))
  assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree_util.tree_leaves(grads))
  assert elapsed < 60, f"real-size forward + backward (with compilation) took {elapsed:.1f}s"


def test_gru_recurrence_custom_vjp_equals_autodiff_of_the_scan():
  """The written-out backward (state gradient scan + one weight-gradient dot) is the scan's autodiff."""
  rng = np.random.default_rng(3)
  steps, batch, hidden = 9, 4, 6
  gx = jnp.asarray(rng.normal(size=(steps, 2, batch, 3 * hidden)), jnp.float32)
  w_hh = jnp.asarray(rng.normal(size=(2, hidden, 3 * hidden)) * 0.5, jnp.float32)
  b_hh = jnp.asarray(rng.normal(size=(2, 3 * hidden)), jnp.float32)
  lengths = np.array([9, 5, 1, 7])  # padded steps hold the state and output zeros
  valid = jnp.asarray(np.arange(steps)[:, None] < lengths[None, :])
  ct_h = jnp.asarray(rng.normal(size=(2, batch, hidden)), jnp.float32)
  ct_ys = jnp.asarray(rng.normal(size=(steps, 2, batch, hidden)), jnp.float32)

  def loss(fn):
    def value(gx, w_hh, b_hh):
      h_last, ys = fn(gx, w_hh, b_hh, valid)
      return jnp.sum(h_last * ct_h) + jnp.sum(ys * ct_ys)

    return jax.jit(jax.value_and_grad(value, argnums=(0, 1, 2)))

  got_v, got_g = loss(rnn.gru_recurrence)(gx, w_hh, b_hh)
  want_v, want_g = loss(rnn.gru_recurrence_reference)(gx, w_hh, b_hh)
  assert float(got_v) == float(want_v)  # the same forward scan
  for got, want in zip(got_g, want_g):
    assert float(jnp.max(jnp.abs(want))) > 1e-2
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
