"""Flax T5 vs transformers' PyTorch T5 on tiny random checkpoints (CPU, float32).

Checkpoints are made here with transformers + torch, saved with
``save_pretrained`` into a pytest tmp dir and loaded with our
``t5_hf.from_pretrained``; nothing touches the hub.
"""

import copy
import dataclasses
import functools
import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from alfsum_jax.models import t5_hf  # noqa: E402
from alfsum_jax.models.t5 import T5, T5Config, init_params, relative_position_bucket  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

TOL = 1e-5
VOCAB = 96

# Two families, both with d_kv != d_model / num_heads and unequal stack depths in one.
FAMILIES = {
  # T5 v1.0: ReLU, tied LM head with d_model**-0.5 scaling; short-range buckets
  # so that the log-spaced buckets are exercised by ~12-token inputs.
  "v1.0": dict(
    feed_forward_proj="relu",
    num_layers=2,
    num_decoder_layers=3,
    relative_attention_num_buckets=8,
    relative_attention_max_distance=12,
  ),
  # T5 v1.1 / flan: gated GELU, untied (an injected distinct lm_head), no scaling.
  "v1.1": dict(
    feed_forward_proj="gated-gelu",
    tie_word_embeddings=False,
    num_layers=3,
    num_decoder_layers=3,
  ),
}


def make_hf_checkpoint(
  out_dir, family, *, seed=0, vocab=VOCAB, d_model=64, lm_head_std=None, **overrides
):
  """A random HF T5ForConditionalGeneration saved with ``save_pretrained``.

  The injected v1.1 ``lm_head`` has std ``d_model**-0.5`` by default (logits
  of order 1-5, like a trained model's). HF's own untied init (std 1) gives
  logits near 30, where float32 rounding alone exceeds 1e-5 absolute (for
  torch itself too: see ``test_as_accurate_as_torch_float32``).
  """
  lm_head_std = d_model**-0.5 if lm_head_std is None else lm_head_std
  torch.manual_seed(seed)
  kwargs = dict(
    vocab_size=vocab,
    d_model=d_model,
    d_kv=32,
    d_ff=96,
    num_heads=4,
    dropout_rate=0.1,
    decoder_start_token_id=0,
  )
  kwargs.update(FAMILIES[family])
  kwargs.update(overrides)
  model = transformers.T5ForConditionalGeneration(transformers.T5Config(**kwargs))
  if family == "v1.1":
    # transformers 5.x ties at construction; a distinct stored lm_head unties it.
    model.lm_head.weight = torch.nn.Parameter(torch.randn(vocab, d_model) * lm_head_std)
  _make_greedy_output_varied(model, family)
  model.eval()
  model.save_pretrained(out_dir)
  reloaded = transformers.T5ForConditionalGeneration.from_pretrained(out_dir).eval()
  return reloaded


def _make_greedy_output_varied(model, family):
  """Nudges a random model so greedy decoding is a real test, not PAD PAD PAD.

  Untrained, the tied v1.0 model mostly repeats PAD (its residual stream is
  dominated by the input embedding): shrink the PAD row and the embedding
  scale. For v1.1 a louder EOS row makes some rows stop early, so the
  EOS-then-zeros convention is compared too.
  """
  with torch.no_grad():
    if family == "v1.0":
      model.shared.weight.mul_(0.3)
    else:
      model.lm_head.weight[1].mul_(2.0)
    model.shared.weight[0].mul_(0.1)


def random_batch(seed, batch=4, src_len=13, tgt_len=9, vocab=VOCAB):
  """Padded batch with random (not only trailing) holes in the encoder mask."""
  rng = np.random.default_rng(seed)
  mask = rng.random((batch, src_len)) < 0.75
  mask[:, 0] = True
  mask[-1, src_len // 2 :] = False  # one row with plain right padding
  enc = np.where(mask, rng.integers(2, vocab, (batch, src_len)), 0).astype(np.int32)
  dec = rng.integers(1, vocab, (batch, tgt_len)).astype(np.int32)
  dec[:, 0] = 0
  return {"encoder_input_tokens": enc, "decoder_input_tokens": dec}


def torch_forward(model, batch):
  with torch.no_grad():
    out = model(
      input_ids=torch.from_numpy(batch["encoder_input_tokens"]).long(),
      attention_mask=torch.from_numpy(batch["encoder_input_tokens"] != 0).long(),
      decoder_input_ids=torch.from_numpy(batch["decoder_input_tokens"]).long(),
    )
  return out.encoder_last_hidden_state.numpy(), out.logits.numpy()


def max_abs(a, b):
  return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


@pytest.fixture(scope="module", params=sorted(FAMILIES))
def family(request, tmp_path_factory):
  """(name, torch model, checkpoint dir) per family, built once per module."""
  out_dir = tmp_path_factory.mktemp(f"t5_{request.param}")
  return request.param, make_hf_checkpoint(out_dir, request.param), out_dir


def load(ckpt_dir, **overrides):
  cfg, params = t5_hf.from_pretrained(ckpt_dir, **overrides)
  return cfg, T5(cfg), {"params": params}


# ------------------------------------------------------------------ parity


def test_config_read_from_checkpoint(family):
  name, _, ckpt_dir = family
  cfg, _, variables = load(ckpt_dir)
  if name == "v1.0":
    assert (cfg.feed_forward_proj, cfg.tie_word_embeddings, cfg.scale_decoder_outputs) == (
      "relu",
      True,
      True,
    )
    assert "lm_head" not in variables["params"]
    assert (cfg.num_layers, cfg.num_decoder_layers) == (2, 3)
  else:
    assert (cfg.feed_forward_proj, cfg.tie_word_embeddings, cfg.scale_decoder_outputs) == (
      "gated-gelu",
      False,
      False,
    )
    assert "lm_head" in variables["params"]
  assert cfg.d_kv == 32 and cfg.d_model // cfg.num_heads != cfg.d_kv


@pytest.mark.parametrize("scan_layers", [False, True])
def test_outputs_match_transformers(family, scan_layers):
  name, torch_model, ckpt_dir = family
  _, model, variables = load(ckpt_dir, scan_layers=scan_layers)
  batch = random_batch(1)
  want_enc, want_logits = torch_forward(torch_model, batch)

  encoded = model.apply(variables, batch, method=T5.encode)
  logits = model.apply(variables, batch, deterministic=True)
  mask = batch["encoder_input_tokens"] != 0
  enc_err = max_abs(np.asarray(encoded["encoder_outputs"])[mask], want_enc[mask])
  logit_err = max_abs(logits, want_logits)
  print(f"{name} scan={scan_layers}: encoder max abs {enc_err:.2e}, logits max abs {logit_err:.2e}")
  assert logits.dtype == jnp.float32
  assert enc_err < TOL and logit_err < TOL


def test_as_accurate_as_torch_float32(family, tmp_path):
  """Against torch float64 as ground truth, our float32 error is torch float32's size.

  Uses HF's own untied init (lm_head std 1, logits ~30) too, where absolute
  errors of ~1e-5 are plain float32 rounding.
  """
  name, torch_model, ckpt_dir = family
  models = [(torch_model, ckpt_dir)]
  if name == "v1.1":
    big_dir = tmp_path / "std1"
    models.append((make_hf_checkpoint(big_dir, name, lm_head_std=1.0), big_dir))
  batch = random_batch(13)
  mask = batch["encoder_input_tokens"] != 0
  for torch32, path in models:
    enc32, logits32 = torch_forward(torch32, batch)
    enc64, logits64 = torch_forward(copy.deepcopy(torch32).double(), batch)
    _, model, variables = load(path)
    enc = np.asarray(model.apply(variables, batch, method=T5.encode)["encoder_outputs"])
    logits = model.apply(variables, batch, deterministic=True)
    ours = max_abs(enc[mask], enc64[mask]), max_abs(logits, logits64)
    theirs = max_abs(enc32[mask], enc64[mask]), max_abs(logits32, logits64)
    print(
      f"{name} |logits|max={np.abs(logits64).max():.1f}: vs float64 ours {ours}, torch f32 {theirs}"
    )
    assert ours[0] <= 2 * theirs[0] + 1e-7 and ours[1] <= 2 * theirs[1] + 1e-7


def test_scan_and_loop_layouts_agree(family):
  _, _, ckpt_dir = family
  batch = random_batch(2)
  outs = []
  for scan in (False, True):
    _, model, variables = load(ckpt_dir, scan_layers=scan)
    outs.append(np.asarray(model.apply(variables, batch, deterministic=True)))
  assert max_abs(*outs) < TOL  # same math; XLA fuses a scan body differently


def test_remat_changes_nothing(family):
  _, _, ckpt_dir = family
  batch = random_batch(3)
  _, model, variables = load(ckpt_dir)
  _, remat_model, _ = load(ckpt_dir, remat=True, scan_layers=True)
  _, scan_model, scan_vars = load(ckpt_dir, scan_layers=True)
  ref = model.apply(variables, batch, deterministic=True)
  assert max_abs(remat_model.apply(scan_vars, batch, deterministic=True), ref) < TOL
  grads = [
    jax.grad(lambda v, m=m: m.apply(v, batch, deterministic=True).sum())(scan_vars)
    for m in (scan_model, remat_model)
  ]
  assert max(jax.tree.leaves(jax.tree.map(max_abs, *grads))) < 1e-4


def test_encode_embeds_accepts_inputs_embeds(family):
  """encode_embeds(embed_tokens(x), mask) == HF's encoder(inputs_embeds=..., attention_mask=...)."""
  _, torch_model, ckpt_dir = family
  _, model, variables = load(ckpt_dir)
  rng = np.random.default_rng(4)
  embeds = rng.normal(size=(3, 10, 64)).astype(np.float32)
  mask = rng.random((3, 10)) < 0.7
  mask[:, 0] = True
  encoded = model.apply(variables, embeds, mask, method=T5.encode_embeds)
  with torch.no_grad():
    want = torch_model.encoder(
      inputs_embeds=torch.from_numpy(embeds), attention_mask=torch.from_numpy(mask).long()
    ).last_hidden_state.numpy()
  assert max_abs(np.asarray(encoded["encoder_outputs"])[mask], want[mask]) < TOL

  batch = random_batch(5)
  tokens = batch["encoder_input_tokens"]
  embedded = model.apply(variables, tokens, method=T5.embed_tokens)
  via_embeds = model.apply(variables, embedded, tokens != 0, method=T5.encode_embeds)
  direct = model.apply(variables, batch, method=T5.encode)
  assert max_abs(via_embeds["encoder_outputs"], direct["encoder_outputs"]) == 0.0


def test_relative_position_buckets_match_transformers():
  rel = np.arange(-300, 301)[None, :]
  bucket_fn = transformers.models.t5.modeling_t5.T5Attention._relative_position_bucket
  for bidirectional in (True, False):
    for num_buckets, max_distance in ((32, 128), (8, 12), (64, 256)):
      want = bucket_fn(torch.from_numpy(rel), bidirectional, num_buckets, max_distance).numpy()
      got = relative_position_bucket(
        jnp.asarray(rel, jnp.int32),
        bidirectional=bidirectional,
        num_buckets=num_buckets,
        max_distance=max_distance,
      )
      np.testing.assert_array_equal(np.asarray(got), want)


# ------------------------------------------------------------- decoding


def _jitted_step(model):
  return jax.jit(
    lambda v, enc, cache, tok, step: model.apply(v, enc, cache, tok, step, method=T5.decode_step)
  )


@pytest.mark.parametrize("scan_layers", [False, True])
def test_cached_step_equals_full_forward(family, scan_layers):
  _, _, ckpt_dir = family
  _, model, variables = load(ckpt_dir, scan_layers=scan_layers)
  batch = random_batch(6)
  full = np.asarray(model.apply(variables, batch, deterministic=True))
  tgt_len = batch["decoder_input_tokens"].shape[1]
  encoded = model.apply(variables, batch, method=T5.encode)
  cache = model.apply(variables, encoded, tgt_len + 3, method=T5.init_cache)
  step_fn = _jitted_step(model)
  errs = []
  for t in range(tgt_len):
    logits, cache = step_fn(
      variables, encoded, cache, batch["decoder_input_tokens"][:, t], jnp.int32(t)
    )
    errs.append(max_abs(logits, full[:, t]))
  assert max(errs) < TOL, errs


def _cache_leaf_shapes(cache):
  return {leaf.shape[0] for leaf in jax.tree.leaves(cache)}


def test_cache_is_batch_leading_and_shaped(family):
  _, _, ckpt_dir = family
  for scan in (False, True):
    cfg, model, variables = load(ckpt_dir, scan_layers=scan)
    batch = random_batch(7, batch=3)
    encoded = model.apply(variables, batch, method=T5.encode)
    cache = model.apply(variables, encoded, 11, method=T5.init_cache)
    assert _cache_leaf_shapes(cache) == {3} and _cache_leaf_shapes(encoded) == {3}
    # head-major, keys transposed: k [B, H, K, positions], v [B, H, positions, K]
    shapes = {
      "self_k": (3, cfg.num_heads, cfg.d_kv, 11),
      "self_v": (3, cfg.num_heads, 11, cfg.d_kv),
      "cross_k": (3, cfg.num_heads, cfg.d_kv, 13),
      "cross_v": (3, cfg.num_heads, 13, cfg.d_kv),
    }
    if scan:
      for key, shape in shapes.items():
        assert cache["layers"][key].shape == shape[:1] + (cfg.num_decoder_layers,) + shape[1:]
    else:
      assert len(cache["layers"]) == cfg.num_decoder_layers
      for key, shape in shapes.items():
        assert cache["layers"][0][key].shape == shape


def own_greedy(model, variables, batch, max_len):
  """Reference loop over decode_step (independent of alfsum_jax.decoding)."""
  encoded = model.apply(variables, batch, method=T5.encode)
  cache = model.apply(variables, encoded, max_len, method=T5.init_cache)
  step_fn = _jitted_step(model)
  batch_size = batch["encoder_input_tokens"].shape[0]
  tokens = jnp.zeros((batch_size,), jnp.int32)
  done = np.zeros((batch_size,), bool)
  out = []
  for t in range(max_len):
    logits, cache = step_fn(variables, encoded, cache, tokens, jnp.int32(t))
    nxt = np.where(done, 0, np.asarray(jnp.argmax(logits, -1)))
    out.append(nxt)
    done |= nxt == 1
    tokens = jnp.asarray(nxt, jnp.int32)
  return np.stack(out, 1)


def hf_generate(torch_model, batch, max_len):
  src = torch.from_numpy(batch["encoder_input_tokens"]).long()
  with torch.no_grad():
    out = torch_model.generate(
      input_ids=src,
      attention_mask=(src != 0).long(),
      max_new_tokens=max_len,
      do_sample=False,
      num_beams=1,
      decoder_start_token_id=0,
      # transformers 5.x sizes generate()'s cache by num_layers, which breaks
      # when num_decoder_layers is larger; uncached greedy gives the same tokens.
      use_cache=False,
    ).numpy()[:, 1:]
  return np.pad(out, ((0, 0), (0, max_len - out.shape[1])))


MAX_LEN = 12


@pytest.mark.parametrize("scan_layers", [False, True])
def test_greedy_matches_generate(family, scan_layers):
  _, torch_model, ckpt_dir = family
  _, model, variables = load(ckpt_dir, scan_layers=scan_layers)
  batch = random_batch(8, batch=6)
  want = hf_generate(torch_model, batch, MAX_LEN)
  assert len(np.unique(want)) > 4, "degenerate reference output"
  got = own_greedy(model, variables, batch, MAX_LEN)
  np.testing.assert_array_equal(got, want)


def _decoding_module():
  if importlib.util.find_spec("alfsum_jax.decoding") is None:
    pytest.skip("alfsum_jax.decoding is not there yet")
  import alfsum_jax.decoding as decoding

  return decoding


def test_greedy_decode_module_matches_generate(family):
  decoding = _decoding_module()
  _, torch_model, ckpt_dir = family
  _, model, variables = load(ckpt_dir, scan_layers=True)
  batch = random_batch(9, batch=5)
  want = hf_generate(torch_model, batch, MAX_LEN)

  encoded = model.apply(variables, batch, method=T5.encode)
  cache = model.apply(variables, encoded, MAX_LEN, method=T5.init_cache)

  def step_fn(tokens_B, state, step):
    logits, new_cache = model.apply(
      variables, encoded, state, tokens_B, step, method=T5.decode_step
    )
    return logits, new_cache

  greedy = jax.jit(
    functools.partial(decoding.greedy_decode, step_fn, batch_size=5, max_len=MAX_LEN)
  )
  np.testing.assert_array_equal(np.asarray(greedy(cache)), want)

  for scan in (False, True):
    _, model, variables = load(ckpt_dir, scan_layers=scan)
    decode = jax.jit(functools.partial(decoding.decode_batch, model, max_len=MAX_LEN))
    np.testing.assert_array_equal(np.asarray(decode(variables, batch)), want)


@pytest.mark.parametrize("scan_layers", [False, True])
def test_beam_search_without_gathering_encoder_state_is_exact(family, scan_layers):
  """decode_batch leaves the encoder output and cross-attention K/V out of the beam gather.

  Those are the same for all beams of an example, so beam search must give
  exactly the same tokens and scores as when everything is gathered.
  """
  decoding = _decoding_module()
  _, _, ckpt_dir = family
  _, model, variables = load(ckpt_dir, scan_layers=scan_layers)
  batch = random_batch(10, batch=4)
  encoded = model.apply(variables, batch, method=T5.encode)
  state = {
    "encoded": encoded,
    "cache": model.apply(variables, encoded, MAX_LEN, method=T5.init_cache),
  }

  def step_fn(tokens_B, state, step):
    logits, cache = model.apply(
      variables, state["encoded"], state["cache"], tokens_B, step, method=T5.decode_step
    )
    return logits, {"encoded": state["encoded"], "cache": cache}

  skipped = [
    jax.tree_util.keystr(p)
    for p, _ in jax.tree_util.tree_leaves_with_path(state)
    if decoding.beam_invariant_state(model)(p)
  ]
  assert any("cross_k" in p for p in skipped) and any("encoder_outputs" in p for p in skipped)
  assert not any("self_k" in p or "self_v" in p for p in skipped)
  out = {}
  invariant = decoding.beam_invariant_state(model)
  shared = dict(
    invariant=invariant,
    share_invariant=True,
    addressed=decoding.cache_keys_state(model, "beam_addressed_cache_keys"),
  )
  for name, kwargs in (("all", {}), ("skip", dict(invariant=invariant)), ("shared", shared)):
    fn = jax.jit(
      functools.partial(
        decoding.beam_search, step_fn, batch_size=4, beam_size=4, max_len=MAX_LEN, **kwargs
      )
    )
    out[name] = [np.asarray(x) for x in fn(state)]
  assert len(np.unique(out["all"][0])) > 4, "degenerate beams"
  np.testing.assert_array_equal(out["skip"][0], out["all"][0])
  np.testing.assert_array_equal(out["skip"][1], out["all"][1])
  # Encoder state not tiled at all (the cross K/V broadcast over the beams inside attention)
  # and the self-attention K/V never reordered (read through cache['origin']): the same
  # tokens; the scores to float rounding, as the attention sums are grouped differently.
  np.testing.assert_array_equal(out["shared"][0], out["all"][0])
  np.testing.assert_allclose(out["shared"][1], out["all"][1], rtol=1e-5, atol=1e-5)


# ------------------------------------------------------- dtype and dropout


def _top1_agreement(params, cfg, batch):
  top1 = []
  for dtype in (jnp.float32, jnp.bfloat16):
    model = T5(dataclasses.replace(cfg, dtype=dtype))
    logits = model.apply({"params": params}, batch, deterministic=True)
    assert logits.dtype == jnp.float32
    top1.append(np.asarray(jnp.argmax(logits, -1)))
  return float(np.mean(top1[0] == top1[1])), top1[0].size


def _successor_batch(rng, batch=32, length=16, vocab=256):
  """Targets 5, s, s+1, s+2, ... (s random): learnable in a few dozen steps."""
  src = rng.integers(2, vocab, (batch, length)).astype(np.int32)
  start = rng.integers(0, vocab - 2, (batch, 1))
  tgt = (2 + (start + np.arange(length)[None]) % (vocab - 2)).astype(np.int32)
  tgt[:, 0] = 5
  dec_in = np.concatenate([np.zeros((batch, 1), np.int32), tgt[:, :-1]], 1)
  return {"encoder_input_tokens": src, "decoder_input_tokens": dec_in, "decoder_target_tokens": tgt}


def test_bfloat16_top1_agrees_with_float32():
  """bf16 compute (f32 params) vs f32: top-1 next token on every decoder position.

  Untrained random logits are full of near-ties, where any rounding flips the
  argmax, so the asserted check uses a trained-ish model: 40 Adam steps on a
  successor task make its logits peaked like a trained model's (one position
  per row, the random start, stays unpredictable and is counted too).
  """
  optax = pytest.importorskip("optax")
  vocab = 256
  cfg = T5Config(
    vocab_size=vocab,
    d_model=128,
    d_kv=32,
    d_ff=256,
    num_layers=2,
    num_decoder_layers=2,
    num_heads=4,
    feed_forward_proj="gated-gelu",
    tie_word_embeddings=False,
    scale_decoder_outputs=False,
    dropout_rate=0.0,
  )
  model = T5(cfg)
  params = init_params(cfg, jax.random.PRNGKey(0))
  opt = optax.adam(1e-2)

  @jax.jit
  def train_step(params, opt_state, batch):
    def loss_fn(p):
      logits = model.apply({"params": p}, batch, deterministic=True)
      return optax.softmax_cross_entropy_with_integer_labels(
        logits, batch["decoder_target_tokens"]
      ).mean()

    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss

  rng = np.random.default_rng(0)
  opt_state = opt.init(params)
  for _ in range(40):
    params, opt_state, loss = train_step(params, opt_state, _successor_batch(rng, vocab=vocab))
  assert float(loss) < 1.0
  agreement, n = _top1_agreement(
    params, cfg, _successor_batch(np.random.default_rng(1), vocab=vocab)
  )
  print(f"bf16 vs f32 top-1 agreement (trained-ish): {agreement:.4f} over {n} positions")
  assert agreement >= 0.99


def test_bfloat16_top1_on_random_hf_model(tmp_path):
  """Same measure on an untrained HF v1.1 model (lm_head std 1): reported, looser bound."""
  make_hf_checkpoint(
    tmp_path,
    "v1.1",
    seed=3,
    vocab=512,
    d_model=256,
    d_ff=512,
    num_layers=4,
    num_decoder_layers=4,
    lm_head_std=1.0,
  )
  cfg, params = t5_hf.from_pretrained(tmp_path)
  batch = random_batch(10, batch=8, src_len=24, tgt_len=16, vocab=512)
  agreement, n = _top1_agreement(params, cfg, batch)
  print(f"bf16 vs f32 top-1 agreement (random HF model): {agreement:.4f} over {n} positions")
  assert agreement >= 0.95


def test_bfloat16_params_and_cache(family):
  _, _, ckpt_dir = family
  cfg, model, variables = load(ckpt_dir, dtype=jnp.bfloat16, param_dtype=jnp.bfloat16)
  assert {leaf.dtype for leaf in jax.tree.leaves(variables)} == {jnp.dtype(jnp.bfloat16)}
  batch = random_batch(11)
  encoded = model.apply(variables, batch, method=T5.encode)
  cache = model.apply(variables, encoded, 4, method=T5.init_cache)
  kv = {k: v for k, v in cache.items() if k != "origin"}  # origin: int32 row indices
  assert {leaf.dtype for leaf in jax.tree.leaves(kv)} == {jnp.dtype(jnp.bfloat16)}
  assert cache["origin"].dtype == jnp.int32
  logits, _ = model.apply(
    variables, encoded, cache, jnp.zeros((4,), jnp.int32), 0, method=T5.decode_step
  )
  assert logits.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(logits)))


def test_dropout_only_when_not_deterministic(family):
  _, _, ckpt_dir = family
  cfg, model, variables = load(ckpt_dir)
  assert cfg.dropout_rate == pytest.approx(0.1)
  batch = random_batch(12)
  ref = model.apply(variables, batch, deterministic=True)
  again = model.apply(variables, batch, deterministic=True, rngs={"dropout": jax.random.PRNGKey(5)})
  assert max_abs(ref, again) == 0.0
  drop_a = model.apply(
    variables, batch, deterministic=False, rngs={"dropout": jax.random.PRNGKey(1)}
  )
  drop_b = model.apply(
    variables, batch, deterministic=False, rngs={"dropout": jax.random.PRNGKey(2)}
  )
  assert max_abs(drop_a, ref) > 1e-3 and max_abs(drop_a, drop_b) > 1e-3
  # Rate 0 with deterministic=False is the deterministic model.
  _, no_drop_model, _ = load(ckpt_dir, dropout_rate=0.0)
  no_drop = no_drop_model.apply(
    variables, batch, deterministic=False, rngs={"dropout": jax.random.PRNGKey(1)}
  )
  assert max_abs(no_drop, ref) < 1e-6


def test_init_and_config_round_trip():
  cfg = T5Config(
    vocab_size=50,
    d_model=32,
    d_kv=16,
    d_ff=48,
    num_layers=2,
    num_decoder_layers=1,
    num_heads=2,
    feed_forward_proj="gated-gelu",
    tie_word_embeddings=False,
    scale_decoder_outputs=False,
    scan_layers=True,
  )
  params = init_params(cfg, jax.random.PRNGKey(0))
  assert params["encoder"]["layers"]["mlp"]["wi_0"]["kernel"].shape == (2, 32, 48)
  assert params["lm_head"]["kernel"].shape == (32, 50)
  back = T5Config.from_hf_dict(cfg.to_hf_dict(), scan_layers=True)
  assert back == cfg
  hf_back = transformers.T5Config.from_dict(cfg.to_hf_dict())
  assert hf_back.scale_decoder_outputs is False and hf_back.dense_act_fn == "gelu_new"
  with pytest.raises(ValueError, match="feed_forward_proj"):
    T5Config(feed_forward_proj="gated-gelu-tanh")
  assert T5(cfg).vocab_size == 50
