"""Tests for the conv + BiGRU seq2seq, its text twin and the multimodal models (RNN and T5)."""

import functools
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import support

from alfsum_jax import decoding as D
from alfsum_jax.models import multimodal, rnn, t5
from alfsum_jax.models.interface import BeamLayout

NUM_OBJECTS = 5
VOCAB = support.FIRST_OBJECT_ID + NUM_OBJECTS
CHANNELS, HW = 16, 2


def tiny_config(**overrides):
  """One GRU layer (compile time grows with depth); stacked layers are checked against
  torch.nn.GRU and at the paper's sizes."""
  kwargs = dict(
    vocab_size=VOCAB,
    hidden=32,
    num_layers=1,
    embed_dim=16,
    decoder_input_dim=24,
    conv_channels=(8, 4),
    dropout=0.0,
  )
  kwargs.update(overrides)
  return rnn.RNNConfig(**kwargs)


T5_D_KV = 8


def tiny_t5_multimodal(use_text=True, **overrides):
  t5_config = t5.T5Config(
    vocab_size=VOCAB,
    d_model=32,
    d_kv=T5_D_KV,
    d_ff=64,
    num_layers=1,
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
  batch = support.make_learnable_batch(
    num_examples,
    num_objects=NUM_OBJECTS,
    channels=CHANNELS,
    height=HW,
    width=HW,
    max_frames=max_frames,
    seed=seed,
  )
  return {k: jnp.asarray(v) for k, v in batch.items()}


# On CPU the cost of these tests is compilation: everything runs under jit (eager scans
# dispatch op by op), each helper is one compiled program, variables are drawn with numpy
# on init's shapes (no compiled initialiser), and a model's forward, padded-forward and
# cached-step checks are one program (``model_outputs``).


def random_variables(model, batch, seed=0):
  """Variables of ``model.init``'s shapes, drawn with numpy.

  Matrices: normal with std fan_in**-0.5 (embeddings: features**-0.5, flax's default), T5's
  as T5 initialises them (its shared embedding std 1, queries (fan_in * d_kv)**-0.5: its
  attention has no 1/sqrt(d_kv)); scales and batch-norm variances 1; biases and means 0.
  """
  shapes = jax.eval_shape(lambda b: model.init(jax.random.PRNGKey(0), b, deterministic=True), batch)
  rng = np.random.default_rng(seed)

  def draw(path, s):
    name = jax.tree_util.keystr(path)
    if len(s.shape) == 1:
      fill = 1.0 if ("scale" in name or "var" in name) else 0.0
      return jnp.full(s.shape, fill, s.dtype)
    fan_in = s.shape[-1] if "embedding" in name else int(np.prod(s.shape[:-1]))
    std = fan_in**-0.5
    if "['shared']" in name:
      std = 1.0
    elif "['q']" in name:
      std = (fan_in * T5_D_KV) ** -0.5
    return jnp.asarray(rng.normal(scale=std, size=s.shape), s.dtype)

  return jax.tree_util.tree_map_with_path(draw, shapes)


@functools.cache
def default_model_and_variables(name):
  """One set of variables per model for the tests that need no particular values."""
  model = MODELS[name]()
  return model, random_variables(model, learnable_batch(num_examples=2), seed=5)


def apply(model, variables, batch):
  return jax.jit(lambda v, b: model.apply(v, b, deterministic=True))(variables, batch)


def stepped_logits(model, variables, batch):
  """encode -> init_cache -> decode_step fed the teacher-forced inputs, one per position."""
  tokens_BxT = batch["decoder_input_tokens"]
  encoded = model.apply(variables, batch, method=model.encode)
  cache = model.apply(variables, encoded, tokens_BxT.shape[1], method=model.init_cache)

  def body(cache, t):
    logits_BxV, cache = model.apply(
      variables, encoded, cache, tokens_BxT[:, t], t, method=model.decode_step
    )
    return cache, logits_BxV

  _, logits_TxBxV = jax.lax.scan(body, cache, jnp.arange(tokens_BxT.shape[1]))
  return jnp.swapaxes(logits_TxBxV, 0, 1)


@functools.partial(jax.jit, static_argnums=0)
def _model_outputs(models, variables, batch, padded):
  return [
    (
      model.apply(v, batch, deterministic=True),
      model.apply(v, padded, deterministic=True),
      stepped_logits(model, v, batch),
    )
    for model, v in zip(models, variables)
  ]


@functools.cache
def all_model_outputs():
  """name -> (teacher-forced logits, the same of ``pad_batch(batch)``, decode_step logits).

  All models in one program: XLA compiles it in less time than one program per model.
  """
  names = list(MODELS)
  models, variables = zip(*(default_model_and_variables(name) for name in names))
  batch = learnable_batch(num_examples=4, seed=1)
  outputs = _model_outputs(tuple(models), list(variables), batch, pad_batch(batch))
  return {name: tuple(np.asarray(x) for x in out) for name, out in zip(names, outputs)}


def model_outputs(name):
  return all_model_outputs()[name]


decode = jax.jit(D.decode_batch, static_argnums=(0, 3))


def weighted_xent(logits_BxTxV, batch):
  ce = optax.softmax_cross_entropy_with_integer_labels(logits_BxTxV, batch["decoder_target_tokens"])
  weights = batch["decoder_loss_weights"]
  return jnp.sum(ce * weights) / jnp.sum(weights)


# ------------------------------------------------------------------ learning


# The source text of the learnable batch holds the target ids, so a model that reads text may
# learn to copy it: the frame pathways learn in 'frame' and 't5_frames_only', the text one in
# 'multimodal_both' (both encoders, two memories). Every model's forward, padding and decode
# steps are checked below.
@pytest.mark.parametrize("name", ["frame", "multimodal_both", "t5_frames_only"])
def test_overfits_synthetic_set_and_greedy_decodes_exactly(name):
  """A few hundred Adam steps fit the synthetic set; decode_batch's greedy search then
  reproduces every target (EOS, then PAD) exactly."""
  model = MODELS[name]()
  batch = learnable_batch()
  params = random_variables(model, batch, seed=5)["params"]
  optimizer = optax.adam(3e-3 if name.startswith("t5") else 1e-2)  # T5 oscillates at 1e-2

  loss_fn = lambda p: weighted_xent(model.apply({"params": p}, batch, deterministic=True), batch)

  @jax.jit
  def train_step(params, opt_state):
    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  opt_state = optimizer.init(params)
  for step in range(400):
    params, opt_state, loss = train_step(params, opt_state)
    if step % 10 == 9 and float(loss) < 0.005:  # well past the bound: stop early
      break
  assert float(loss) < 0.02, f"{name}: final loss {float(loss)}"
  targets = np.asarray(batch["decoder_target_tokens"])
  settings = D.DecodeSettings(max_len=targets.shape[1])
  decoded = np.asarray(decode(model, {"params": params}, batch, settings))
  np.testing.assert_array_equal(decoded, targets)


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
  logits, padded, _ = model_outputs(name)
  np.testing.assert_allclose(padded[:, : logits.shape[1]], logits, atol=1e-5, rtol=0)


def test_masked_batch_norm_ignores_padding_in_training_mode():
  model = MODELS["multimodal"](batch_norm=True)
  batch = learnable_batch(num_examples=4, seed=2)
  variables = random_variables(model, batch)
  assert set(variables) == {"params", "batch_stats"}

  @jax.jit
  def train(variables, batch, padded):
    run = lambda b: model.apply(variables, b, deterministic=False, mutable=["batch_stats"])
    return run(batch), run(padded)

  (logits, stats), (padded, padded_stats) = train(variables, batch, pad_batch(batch))
  assert not np.allclose(stats["batch_stats"]["frame_encoder"]["convs"]["bn1"]["mean"], 0.0)
  np.testing.assert_allclose(padded[:, : logits.shape[1]], logits, atol=1e-5, rtol=0)
  jax.tree_util.tree_map(
    lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), stats, padded_stats
  )


def test_masked_batch_norm_statistics_are_over_real_frames():
  bn = rnn.MaskedBatchNorm(momentum=0.0)
  x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 3, 2, 2, 5)) + 4.0, jnp.float32)
  mask = jnp.array([[1, 1, 0], [1, 0, 0]])
  variables = jax.eval_shape(
    lambda: bn.init(jax.random.PRNGKey(1), x, mask, use_running_average=True)
  )
  variables = jax.tree.map(lambda s: jnp.ones(s.shape, s.dtype), variables)  # var 1, scale 1
  _, updated = jax.jit(
    lambda v: bn.apply(v, x, mask, use_running_average=False, mutable=["batch_stats"])
  )(variables)
  real = np.concatenate([np.asarray(x)[0, :2], np.asarray(x)[1, :1]]).reshape(-1, 5)
  np.testing.assert_allclose(updated["batch_stats"]["mean"], real.mean(0), rtol=1e-5)
  np.testing.assert_allclose(updated["batch_stats"]["var"], real.var(0), rtol=1e-4)


def test_reverse_within_length():
  x = jnp.arange(10).reshape(2, 5)[..., None]
  out = jax.jit(rnn.reverse_within_length)(x, jnp.array([3, 5]))[..., 0]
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
  shapes = jax.eval_shape(
    lambda: module.init(jax.random.PRNGKey(0), xs, jnp.array(lengths), deterministic=True)
  )
  rng = np.random.default_rng(1)
  variables = jax.tree.map(
    lambda s: jnp.asarray(rng.normal(scale=0.5, size=s.shape), s.dtype), shapes
  )  # random biases too: torch adds b_ih and b_hh at different places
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
  joint, mask = jax.jit(multimodal.pack_tokens_and_frames)(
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
  teacher, _, stepped = model_outputs(name)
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
  model = MODELS["multimodal"](dropout=0.5, num_layers=2)  # dropout between GRU layers too
  batch = learnable_batch(num_examples=2)
  variables = random_variables(model, batch)

  @jax.jit
  def run(variables, batch, keys):
    train = jax.vmap(
      lambda k: model.apply(variables, batch, deterministic=False, rngs={"dropout": k})
    )(keys)
    return model.apply(variables, batch, deterministic=True), train

  key = jax.random.PRNGKey
  det, (train0, train1, train1_again) = run(variables, batch, jnp.stack([key(0), key(1), key(1)]))
  assert not np.allclose(train0, det)
  assert not np.allclose(train0, train1)
  np.testing.assert_array_equal(train1, train1_again)


def test_bfloat16_compute_keeps_float32_logits():
  model = MODELS["frame"](dtype=jnp.bfloat16)
  batch = learnable_batch(num_examples=2)
  shapes = jax.eval_shape(lambda b: model.init(jax.random.PRNGKey(0), b, deterministic=True), batch)
  assert all(p.dtype == jnp.float32 for p in jax.tree_util.tree_leaves(shapes))  # f32 params
  variables = default_model_and_variables("frame")[1]
  assert jax.tree_util.tree_structure(shapes) == jax.tree_util.tree_structure(variables)
  logits = apply(model, variables, batch)
  assert logits.dtype == jnp.float32 and np.isfinite(np.asarray(logits)).all()


def test_bad_attention_option_is_an_error():
  model = MODELS["multimodal"](attention="txt")
  with pytest.raises(ValueError, match="attention"):
    random_variables(model, learnable_batch(num_examples=1))


# ----------------------------------------------------------- parameter counts

PAPER_IMAGE_V = 4646  # nearest V to the paper's 26,467,579 under our reading
PAPER_MULTIMODAL_V = 4829  # nearest shared V (= V_src) to 43,133,948


def test_image_model_param_count_at_paper_sizes():
  count = lambda v: rnn.param_count(rnn.FrameSeq2Seq(rnn.RNNConfig(vocab_size=v)))
  assert count(PAPER_IMAGE_V) == 19_327_136 + 1_537 * PAPER_IMAGE_V == 26_468_038
  v_real, v_int, gap = support.vocab_for_count(count, 26_467_579)
  assert (v_int, gap) == (PAPER_IMAGE_V, 459) and abs(v_real - 4645.70) < 0.01


def test_multimodal_param_count_at_paper_sizes():
  count = lambda v, v_src=None: rnn.param_count(
    multimodal.MultimodalSeq2Seq(rnn.RNNConfig(vocab_size=v, source_vocab_size=v_src))
  )
  assert count(PAPER_MULTIMODAL_V) == 33_239_200 + 2_049 * PAPER_MULTIMODAL_V == 43_133_821
  assert count(4646, 5379) == 43_134_150
  assert support.vocab_for_count(count, 43_133_948)[1:] == (PAPER_MULTIMODAL_V, -127)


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


def test_real_size_forward_backward():
  """Appendix A's sizes (the multimodal model: the frame encoder of FrameSeq2Seq and the text
  encoder) compile and run a forward + backward in under a minute, with finite values."""
  model = multimodal.MultimodalSeq2Seq(rnn.RNNConfig(vocab_size=1000))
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
  """The written-out backward (state gradient scan + one weight-gradient dot) is the scan's
  autodiff (``custom_vjp=False``): the same value and gradients."""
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
  want_v, want_g = loss(functools.partial(rnn.gru_recurrence, custom_vjp=False))(gx, w_hh, b_hh)
  assert float(got_v) == float(want_v)  # the same forward scan
  for got, want in zip(got_g, want_g):
    assert float(jnp.max(jnp.abs(want))) > 1e-2
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_gru_kernel_choice_is_a_config_switch():
  cfg = tiny_config(custom_gru_vjp=False)
  assert cfg.with_kernels("cpu").custom_gru_vjp and cfg.with_kernels("tpu").custom_gru_vjp
  assert not cfg.with_kernels("xla").custom_gru_vjp
  with pytest.raises(ValueError, match="kernels"):
    cfg.with_kernels("gpu")
  # The switch reaches both encoders' BiGRUs (and changes no parameter).
  model = multimodal.MultimodalSeq2Seq(cfg)
  bigrus = []

  def interceptor(next_fun, args, kwargs, context):
    if isinstance(context.module, rnn.BiGRU):
      bigrus.append(context.module.custom_vjp)
    return next_fun(*args, **kwargs)

  with nn.intercept_methods(interceptor):
    shapes = jax.eval_shape(
      lambda b: model.init(jax.random.PRNGKey(0), b, deterministic=True), learnable_batch(2)
    )
  assert bigrus == [False, False]
  assert jax.tree_util.tree_structure(shapes) == jax.tree_util.tree_structure(
    default_model_and_variables("multimodal")[1]
  )


def test_t5_multimodal_decodes_through_its_t5s_beam_layout():
  """T5Multimodal declares its T5's beam layout and builds the T5's cache for it."""
  cpu = tiny_t5_multimodal().config.t5.with_kernels("cpu")
  model = multimodal.T5Multimodal(multimodal.T5MultimodalConfig(cpu, conv_channels=(8, 4)))
  assert D.beam_layout(model) is BeamLayout.ADDRESSED
  assert D.beam_layout(MODELS["t5_multimodal"]()) is BeamLayout.TILED
  assert D.beam_layout(MODELS["multimodal"]()) is BeamLayout.TILED  # the RNNs declare none
  batch = learnable_batch(num_examples=3)
  variables = jax.eval_shape(
    lambda b: model.init(jax.random.PRNGKey(0), b, deterministic=True), batch
  )
  encoded = jax.eval_shape(lambda v, b: model.apply(v, b, method=model.encode), variables, batch)
  cache = jax.eval_shape(
    lambda v, e: model.apply(v, e, 8, 2, method=model.init_cache), variables, encoded
  )
  assert set(cache) == BeamLayout.ADDRESSED.cache_keys
  assert cache["beams"]["origin"].shape == (3 * 2, 8)
  logits, _ = jax.eval_shape(
    lambda v, e, c: model.apply(
      v, e, c, jnp.zeros((6,), jnp.int32), 0, 2, method=model.decode_step
    ),
    variables,
    encoded,
    cache,
  )
  assert logits.shape == (6, VOCAB) and logits.dtype == jnp.float32
