"""Flax T5 vs transformers' PyTorch T5 on tiny random checkpoints (CPU, float32).

Checkpoints are made here with transformers + torch, saved with
``save_pretrained`` into a pytest tmp dir and loaded with our
``t5_hf.from_pretrained``; nothing touches the hub. The cost of these tests is
XLA compilation, so every model program is one module-level jitted function
(the model and settings static): tests that run the same model on the same
shapes share one compiled program, and the batches all have the same shapes.
Runs a test compares are compiled together, as one program (XLA compiles three
beam searches in one program in about half the time of three programs).
"""

import copy
import dataclasses
import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

import support  # noqa: E402

from alfsum_jax import config_lib  # noqa: E402
from alfsum_jax import decoding as D  # noqa: E402
from alfsum_jax.models import registry, t5_hf  # noqa: E402
from alfsum_jax.models.interface import BeamLayout  # noqa: E402
from alfsum_jax.models.t5 import T5, T5Config, forward_flops, param_shapes  # noqa: E402
from alfsum_jax.models.t5_layers import relative_position_bucket  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

TOL = 1e-5
VOCAB = 96
BATCH, SRC_LEN, TGT_LEN = 4, 13, 9  # every batch here has these shapes (one program per model)
MAX_LEN = 10  # decoding
BEAMS = 4

# Two families, both with d_kv != d_model / num_heads and unequal stack depths in one; as few
# layers as that takes (compile time grows with depth; checkpoints with deeper stacks are
# read and written in test_t5_hf.py).
FAMILIES = {
  # T5 v1.0: ReLU, tied LM head with d_model**-0.5 scaling; short-range buckets
  # so that the log-spaced buckets are exercised by ~12-token inputs.
  "v1.0": dict(
    feed_forward_proj="relu",
    num_layers=1,
    num_decoder_layers=2,
    relative_attention_num_buckets=8,
    relative_attention_max_distance=12,
  ),
  # T5 v1.1 / flan: gated GELU, untied (an injected distinct lm_head), no scaling.
  "v1.1": dict(
    feed_forward_proj="gated-gelu",
    tie_word_embeddings=False,
    num_layers=1,
    num_decoder_layers=1,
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
  return transformers.T5ForConditionalGeneration.from_pretrained(out_dir).eval()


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


def random_batch(seed, vocab=VOCAB, batch=BATCH, src_len=SRC_LEN, tgt_len=TGT_LEN):
  """Padded batch with random (not only trailing) holes in the encoder mask."""
  rng = np.random.default_rng(seed)
  mask = rng.random((batch, src_len)) < 0.75
  mask[:, 0] = True
  mask[-1, src_len // 2 :] = False  # one row with plain right padding
  enc = np.where(mask, rng.integers(2, vocab, (batch, src_len)), 0).astype(np.int32)
  dec = rng.integers(1, vocab, (batch, tgt_len)).astype(np.int32)
  dec[:, 0] = 0
  return {"encoder_input_tokens": enc, "decoder_input_tokens": dec}


def source_only(batch):
  """What decoding reads (the decoder inputs would only change the program's signature)."""
  return {"encoder_input_tokens": batch["encoder_input_tokens"]}


def torch_forward(model, batch):
  with torch.no_grad():
    out = model(
      input_ids=torch.from_numpy(batch["encoder_input_tokens"]).long(),
      attention_mask=torch.from_numpy(batch["encoder_input_tokens"] != 0).long(),
      decoder_input_ids=torch.from_numpy(batch["decoder_input_tokens"]).long(),
    )
  return out.encoder_last_hidden_state.numpy(), out.logits.numpy()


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


def max_abs(a, b):
  return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


# ------------------------------------------------------------- shared programs


@functools.partial(jax.jit, static_argnames=("model", "deterministic"))
def forward(model, variables, batch, rng, deterministic=True):
  """(logits, encoder outputs); ``rng`` is the dropout key (unused when deterministic)."""
  logits = model.apply(variables, batch, deterministic=deterministic, rngs={"dropout": rng})
  return logits, model.apply(variables, batch, method=T5.encode)["encoder_outputs"]


def logits_of(model, variables, batch):
  return np.asarray(forward(model, variables, batch, jax.random.PRNGKey(0))[0])


def stepped_logits(model, variables, batch, num_beams=1):
  """decode_step fed the teacher-forced inputs, one position per step -> [B * num_beams, T, V].

  With ``num_beams`` > 1 (SHARED / ADDRESSED) every example has that many rows
  that are never reordered, so each must equal its example's full forward pass.
  """
  tokens_NxT = jnp.repeat(batch["decoder_input_tokens"], num_beams, axis=0)
  encoded = model.apply(variables, batch, method=T5.encode)
  cache = model.apply(variables, encoded, tokens_NxT.shape[1] + 3, num_beams, method=T5.init_cache)

  def body(cache, t):
    logits, cache = model.apply(
      variables, encoded, cache, tokens_NxT[:, t], t, num_beams, method=T5.decode_step
    )
    return cache, logits

  _, logits_TxNxV = jax.lax.scan(body, cache, jnp.arange(tokens_NxT.shape[1]))
  return jnp.swapaxes(logits_TxNxV, 0, 1)


@functools.partial(jax.jit, static_argnums=0)
def stepped_cases(cases, variables, batch):
  """``stepped_logits`` of every (model, num_beams) in ``cases`` (variables aligned), one program."""
  return [stepped_logits(m, v, batch, k) for (m, k), v in zip(cases, variables)]


decode = jax.jit(D.decode_batch, static_argnums=(0, 3))
GREEDY = D.DecodeSettings(max_len=MAX_LEN)


@functools.partial(jax.jit, static_argnums=0)
def decode_cases(cases, variables, batch):
  """``decode_batch`` of every (model, settings) in ``cases`` (variables aligned), one program."""
  return [D.decode_batch(m, v, batch, settings) for (m, settings), v in zip(cases, variables)]


def beam_all(model, variables, batch):
  """All K beams and scores, the state laid out as the model's beam layout says.

  Built here from the interface's contract (independently of ``decode_batch``):
  TILED tiles everything and reorders all of it; SHARED / ADDRESSED keep
  ``encoded`` and ``cache['shared']`` at one row per example, give
  ``init_cache`` the beam count, and reorder ``cache['beams']`` only.
  """
  layout = model.beam_layout
  num_beams = 1 if layout is BeamLayout.TILED else BEAMS
  encoded = model.apply(variables, batch, method=T5.encode)
  cache = model.apply(variables, encoded, MAX_LEN, num_beams, method=T5.init_cache)

  def step_fn(tokens_N, state, step):
    logits, cache = model.apply(
      variables, state["encoded"], state["cache"], tokens_N, step, num_beams, method=T5.decode_step
    )
    return logits, {"encoded": state["encoded"], "cache": cache}

  state = {"encoded": encoded, "cache": cache}
  if layout is BeamLayout.TILED:
    state, reorder = D.tile_beams(state, BEAMS), D.gather_beams
  else:

    def reorder(state, flat_idx_N):
      beams = D.gather_beams(state["cache"]["beams"], flat_idx_N)
      return {"encoded": state["encoded"], "cache": dict(state["cache"], beams=beams)}

  return D.beam_search(
    step_fn,
    state,
    batch_size=BATCH,
    beam_size=BEAMS,
    max_len=MAX_LEN,
    reorder=reorder,
    top_k=jax.lax.top_k,
  )


@functools.partial(jax.jit, static_argnums=0)
def beam_all_cases(models, variables, batch):
  """``beam_all`` of every model (one set of variables), one program."""
  return [beam_all(m, variables, batch) for m in models]


# -------------------------------------------------------------------- fixtures


@dataclasses.dataclass
class Family:
  name: str
  torch_model: object
  ckpt_dir: object
  configs: dict  # scan_layers -> T5Config
  variables: dict  # scan_layers -> {'params': ...}
  beam_results: dict = dataclasses.field(default_factory=dict)

  def model(self, scan=False, **fields):
    return T5(dataclasses.replace(self.configs[scan], **fields))

  def beams(self, scan):
    """layout -> (tokens [B, K, T], scores [B, K]) of ``beam_all`` on the beam batch (once)."""
    if scan not in self.beam_results:
      models = tuple(self.model(scan, beam_layout=layout.value) for layout in BeamLayout)
      out = beam_all_cases(models, self.variables[scan], source_only(random_batch(10)))
      self.beam_results[scan] = {
        layout: tuple(np.asarray(x) for x in o) for layout, o in zip(BeamLayout, out)
      }
    return self.beam_results[scan]

  @functools.cached_property
  def greedy_reference(self):
    """(batch, transformers' greedy tokens) for the decoding tests."""
    batch = random_batch(GREEDY_BATCH_SEED[self.name])
    want = hf_generate(self.torch_model, batch, MAX_LEN)
    assert len(np.unique(want)) > 4, "degenerate reference output"
    return batch, want


# Batches on which the random models' greedy outputs are varied (several tokens, some EOS).
GREEDY_BATCH_SEED = {"v1.0": 9, "v1.1": 10}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
  """name -> Family, each built (checkpoint written, both layer layouts loaded) once."""
  built = {}

  def get(name):
    if name not in built:
      out_dir = tmp_path_factory.mktemp(f"t5_{name}")
      torch_model = make_hf_checkpoint(out_dir, name)
      loaded = {scan: t5_hf.from_pretrained(out_dir, scan_layers=scan) for scan in (False, True)}
      built[name] = Family(
        name,
        torch_model,
        out_dir,
        {scan: cfg for scan, (cfg, _) in loaded.items()},
        {scan: {"params": params} for scan, (_, params) in loaded.items()},
      )
    return built[name]

  return get


@pytest.fixture(params=sorted(FAMILIES))
def family(request, checkpoints):
  return checkpoints(request.param)


@pytest.fixture
def v10(checkpoints):
  return checkpoints("v1.0")


@pytest.fixture
def v11(checkpoints):
  return checkpoints("v1.1")


@pytest.fixture(scope="module")
def v11_std1(tmp_path_factory):
  """v1.1 with HF's own untied init (lm_head std 1, logits ~30): (torch model, config, params)."""
  out_dir = tmp_path_factory.mktemp("t5_v1.1_std1")
  torch_model = make_hf_checkpoint(out_dir, "v1.1", seed=3, lm_head_std=1.0)
  return (torch_model, *t5_hf.from_pretrained(out_dir))


# ---------------------------------------------------------------------- parity


def test_config_read_from_checkpoint(family):
  cfg, params = family.configs[False], family.variables[False]["params"]
  if family.name == "v1.0":
    assert (cfg.feed_forward_proj, cfg.tie_word_embeddings, cfg.scale_decoder_outputs) == (
      "relu",
      True,
      True,
    )
    assert "lm_head" not in params
    assert (cfg.num_layers, cfg.num_decoder_layers) == (1, 2)
  else:
    assert (cfg.feed_forward_proj, cfg.tie_word_embeddings, cfg.scale_decoder_outputs) == (
      "gated-gelu",
      False,
      False,
    )
    assert "lm_head" in params
    assert (cfg.num_layers, cfg.num_decoder_layers) == (1, 1)
  assert cfg.d_kv == 32 and cfg.d_model // cfg.num_heads != cfg.d_kv
  assert cfg.beam_layout == "tiled" and not cfg.fast_matmul  # the plain XLA kernels by default


def test_outputs_match_transformers_in_scan_and_loop_layouts(family):
  batch = random_batch(1)
  want_enc, want_logits = torch_forward(family.torch_model, batch)
  mask = batch["encoder_input_tokens"] != 0
  outs = []
  for scan in (False, True):
    logits, enc = forward(family.model(scan), family.variables[scan], batch, jax.random.PRNGKey(0))
    assert logits.dtype == jnp.float32
    enc_err = max_abs(np.asarray(enc)[mask], want_enc[mask])
    logit_err = max_abs(logits, want_logits)
    print(f"{family.name} scan={scan}: encoder max abs {enc_err:.2e}, logits {logit_err:.2e}")
    assert enc_err < TOL and logit_err < TOL
    outs.append(np.asarray(logits))
  assert max_abs(*outs) < TOL  # same math; XLA fuses a scan body differently


def test_as_accurate_as_torch_float32(family, v11_std1):
  """Against torch float64 as ground truth, our float32 error is torch float32's size.

  Uses HF's own untied init (lm_head std 1, logits ~30) too, where absolute
  errors of ~1e-5 are plain float32 rounding.
  """
  models = [(family.torch_model, family.configs[False], family.variables[False])]
  if family.name == "v1.1":
    torch_model, cfg, params = v11_std1
    models.append((torch_model, cfg, {"params": params}))
  batch = random_batch(13)
  mask = batch["encoder_input_tokens"] != 0
  for torch32, cfg, variables in models:
    enc32, logits32 = torch_forward(torch32, batch)
    enc64, logits64 = torch_forward(copy.deepcopy(torch32).double(), batch)
    logits, enc = forward(T5(cfg), variables, batch, jax.random.PRNGKey(0))
    ours = max_abs(np.asarray(enc)[mask], enc64[mask]), max_abs(logits, logits64)
    theirs = max_abs(enc32[mask], enc64[mask]), max_abs(logits32, logits64)
    print(f"{family.name} |logits|max={np.abs(logits64).max():.1f}: ours {ours}, torch {theirs}")
    assert ours[0] <= 2 * theirs[0] + 1e-7 and ours[1] <= 2 * theirs[1] + 1e-7


def test_remat_changes_nothing(v10):
  """Rematerialised scanned layers: the same loss and gradients as the plain scan."""
  batch = random_batch(3)

  models = (v10.model(True), v10.model(True, remat=True))

  @jax.jit
  def values_and_grads(variables):
    return [
      jax.value_and_grad(lambda v, m=m: m.apply(v, batch, deterministic=True).sum())(variables)
      for m in models
    ]

  (want_v, want_g), (got_v, got_g) = values_and_grads(v10.variables[True])
  assert abs(float(got_v) - float(want_v)) < 1e-4
  assert max(jax.tree.leaves(jax.tree.map(max_abs, got_g, want_g))) < 1e-4
  assert max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(want_g)) > 1e-2


def test_encode_embeds_accepts_inputs_embeds(v11):
  """encode_embeds(x, mask) == HF's encoder(inputs_embeds=x, attention_mask=mask), and
  encode(batch) is encode_embeds of the token embeddings."""
  model, variables = v11.model(), v11.variables[False]
  rng = np.random.default_rng(4)
  embeds = rng.normal(size=(BATCH, SRC_LEN, 64)).astype(np.float32)
  mask = rng.random((BATCH, SRC_LEN)) < 0.7
  mask[:, 0] = True
  batch = random_batch(5)
  tokens = batch["encoder_input_tokens"]

  @jax.jit
  def run(variables, embeds, mask, tokens):
    given = model.apply(variables, embeds, mask, method=T5.encode_embeds)["encoder_outputs"]
    embedded = model.apply(variables, tokens, method=T5.embed_tokens)
    via_embeds = model.apply(variables, embedded, tokens != 0, method=T5.encode_embeds)
    return given, via_embeds["encoder_outputs"]

  given, via_embeds = run(variables, embeds, mask, tokens)
  with torch.no_grad():
    want = v11.torch_model.encoder(
      inputs_embeds=torch.from_numpy(embeds), attention_mask=torch.from_numpy(mask).long()
    ).last_hidden_state.numpy()
  assert max_abs(np.asarray(given)[mask], want[mask]) < TOL
  direct = forward(model, variables, batch, jax.random.PRNGKey(0))[1]
  assert max_abs(via_embeds, direct) < 1e-6


def test_relative_position_buckets_match_transformers():
  rel = np.arange(-300, 301)[None, :]
  bucket_fn = transformers.models.t5.modeling_t5.T5Attention._relative_position_bucket
  settings = [(b, n, d) for b in (True, False) for n, d in ((32, 128), (8, 12), (64, 256))]

  @jax.jit
  def all_buckets(rel):
    return [
      relative_position_bucket(rel, bidirectional=b, num_buckets=n, max_distance=d)
      for b, n, d in settings
    ]

  for (b, n, d), got in zip(settings, all_buckets(jnp.asarray(rel, jnp.int32))):
    want = bucket_fn(torch.from_numpy(rel), b, n, d).numpy()
    np.testing.assert_array_equal(np.asarray(got), want)


# -------------------------------------------------------------------- decoding


# (scan_layers, beam layout, num_beams) per family: the TILED step, and the grouped (SHARED)
# and addressed (ADDRESSED) attention of several beams per example, which must each equal the
# full forward pass of its example. Every layout runs with both layer layouts in the greedy
# and beam-search tests below.
STEPPED = {
  "v1.0": [(False, "tiled", 1), (True, "addressed", 3)],
  "v1.1": [(False, "shared", 2)],
}


def test_cached_step_equals_full_forward(family):
  batch = random_batch(6)
  full = logits_of(family.model(), family.variables[False], batch)
  cases = STEPPED[family.name]
  models = tuple((family.model(scan, beam_layout=layout), k) for scan, layout, k in cases)
  variables = [family.variables[scan] for scan, _, _ in cases]
  for case, stepped in zip(cases, stepped_cases(models, variables, batch)):
    num_beams = case[2]
    assert stepped.shape == (BATCH * num_beams, TGT_LEN, VOCAB)
    assert max_abs(stepped, np.repeat(full, num_beams, axis=0)) < TOL, case


@pytest.mark.parametrize("scan", [False, True])
def test_cache_is_batch_leading_and_laid_out_per_beam_layout(v10, scan):
  cfg, variables = v10.configs[scan], v10.variables[scan]
  batch = source_only(random_batch(7))
  h, k, n = cfg.num_heads, cfg.d_kv, cfg.num_decoder_layers
  # head-major, keys transposed: k [rows, H, K, positions], v [rows, H, positions, K]
  self_shapes = {"self_k": (h, k, 11), "self_v": (h, 11, k)}
  cross_shapes = {"cross_k": (h, k, SRC_LEN), "cross_v": (h, SRC_LEN, k)}

  def check(layers, rows, shapes):
    per_layer = [layers] if scan else layers
    assert len(layers) == (len(shapes) if scan else n)
    for layer in per_layer:
      assert set(layer) == set(shapes)
      for key, shape in shapes.items():
        want = (rows, n) + shape if scan else (rows,) + shape
        assert layer[key].shape == want, key

  for layout in BeamLayout:
    model = T5(dataclasses.replace(cfg, beam_layout=layout.value))
    beams = 1 if layout is BeamLayout.TILED else 3
    encoded = jax.eval_shape(
      lambda v, b, m=model: m.apply(v, b, method=T5.encode), variables, batch
    )
    cache = jax.eval_shape(
      lambda v, e, m=model, k=beams: m.apply(v, e, 11, k, method=T5.init_cache), variables, encoded
    )
    assert {leaf.shape[0] for leaf in jax.tree.leaves(encoded)} == {BATCH}
    if layout is BeamLayout.TILED:
      assert set(cache) == {"layers"}
      check(cache["layers"], BATCH, {**self_shapes, **cross_shapes})
      with pytest.raises(ValueError, match="TILED"):
        jax.eval_shape(
          lambda v, e, m=model: m.apply(v, e, 11, 2, method=T5.init_cache), variables, encoded
        )
      continue
    assert set(cache) == layout.cache_keys
    check(cache["shared"]["layers"], BATCH, cross_shapes)  # one row per example
    if layout is BeamLayout.SHARED:
      check(cache["beams"]["layers"], BATCH * beams, self_shapes)
    else:
      assert cache["beams"]["origin"].shape == (BATCH * beams, 11)
      assert cache["beams"]["origin"].dtype == jnp.int32
      check(cache["addressed"]["layers"], BATCH * beams, self_shapes)


# (scan_layers, beam layout, kernels) per family: every layout, loop and scanned layers; the
# CPU kernels (fast matmuls, argmax_last; their layout is ADDRESSED) on v1.1.
GREEDY_CASES = {
  "v1.0": [(False, "tiled", "xla"), (True, "shared", "xla"), (False, "addressed", "xla")],
  "v1.1": [(True, "tiled", "xla"), (True, "addressed", "cpu")],
}


def test_greedy_matches_generate(family):
  batch, want = family.greedy_reference
  cases = []
  for scan, layout, kernels in GREEDY_CASES[family.name]:
    cfg = dataclasses.replace(family.configs[scan], beam_layout=layout)
    if kernels == "cpu":
      cfg = cfg.with_kernels("cpu")
      assert cfg.fast_matmul and cfg.fast_dropout and cfg.beam_layout == "addressed"
    cases.append((T5(cfg), dataclasses.replace(GREEDY, kernels=kernels)))
  variables = [family.variables[scan] for scan, _, _ in GREEDY_CASES[family.name]]
  got = decode_cases(tuple(cases), variables, source_only(batch))
  for case, tokens in zip(GREEDY_CASES[family.name], got):
    np.testing.assert_array_equal(np.asarray(tokens), want, err_msg=str(case))


def test_beam_layouts_give_the_same_beams_and_scores(v10):
  """TILED (all state tiled and reordered), SHARED (source state once per example) and
  ADDRESSED (self-attention K/V never reordered, read through ``origin``): the same
  tokens; the scores to float rounding (the attention sums are grouped differently)."""
  for scan in (False, True):
    out = v10.beams(scan)
    tokens, scores = out[BeamLayout.TILED]
    assert tokens.shape == (BATCH, BEAMS, MAX_LEN) and scores.shape == (BATCH, BEAMS)
    assert len(np.unique(tokens)) > 4, "degenerate beams"
    assert len({tuple(t) for t in tokens[0]}) == BEAMS, "distinct hypotheses"
    assert (np.diff(scores, axis=1) <= 0).all(), "best first"
    for layout in (BeamLayout.SHARED, BeamLayout.ADDRESSED):
      np.testing.assert_array_equal(out[layout][0], tokens, err_msg=f"{layout} scan={scan}")
      np.testing.assert_allclose(out[layout][1], scores, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(v10.beams(False)[BeamLayout.TILED][0], tokens)  # loop == scan


def test_cpu_and_xla_kernels_agree(v10, v11):
  """with_kernels('cpu') (fast_ops matmuls, ADDRESSED beams, argmax_last / top_k_last) and the
  plain XLA kernels: the same logits (untied v1.1 head; tied v1.0 in beam search) and, through
  decode_batch, the same beam-search tokens."""
  batch = random_batch(10)
  np.testing.assert_allclose(
    logits_of(T5(v11.configs[False].with_kernels("cpu")), v11.variables[False], batch),
    logits_of(v11.model(), v11.variables[False], batch),
    rtol=1e-5,
    atol=1e-5,
  )
  settings = D.DecodeSettings(max_len=MAX_LEN, beam_size=BEAMS, kernels="cpu")
  cpu_model = T5(v10.configs[False].with_kernels("cpu"))
  got = np.asarray(decode(cpu_model, v10.variables[False], source_only(batch), settings))
  np.testing.assert_array_equal(got, v10.beams(False)[BeamLayout.TILED][0][:, 0])


# ---------------------------------------------------------- dtype and dropout


def _successor_batch(rng, batch=32, length=16, vocab=256):
  """Targets 5, s, s+1, s+2, ... (s random): learnable in a few dozen steps."""
  src = rng.integers(2, vocab, (batch, length)).astype(np.int32)
  start = rng.integers(0, vocab - 2, (batch, 1))
  tgt = (2 + (start + np.arange(length)[None]) % (vocab - 2)).astype(np.int32)
  tgt[:, 0] = 5
  dec_in = np.concatenate([np.zeros((batch, 1), np.int32), tgt[:, :-1]], 1)
  return {"encoder_input_tokens": src, "decoder_input_tokens": dec_in, "decoder_target_tokens": tgt}


def random_params(cfg, seed=0):
  """Parameters of T5's init scales drawn with numpy (no compiled initialiser): embedding
  std 1, queries (d_model * d_kv)**-0.5, other matrices fan_in**-0.5, norm scales 1."""
  rng = np.random.default_rng(seed)

  def draw(path, s):
    name = jax.tree_util.keystr(path)
    if len(s.shape) == 1:
      return jnp.ones(s.shape, s.dtype)
    std = s.shape[0] ** -0.5
    if "['shared']" in name:
      std = 1.0
    elif "['q']" in name:
      std = (s.shape[0] * cfg.d_kv) ** -0.5
    return jnp.asarray(rng.normal(scale=std, size=s.shape), s.dtype)

  return jax.tree_util.tree_map_with_path(draw, param_shapes(cfg))


@functools.partial(jax.jit, static_argnums=0)
def _float32_and_bfloat16_logits(cfg, params, batch):
  return [
    T5(dataclasses.replace(cfg, dtype=dtype)).apply(params, batch, deterministic=True)
    for dtype in (jnp.float32, jnp.bfloat16)
  ]


def _top1_agreement(params, cfg, batch):
  """Fraction of positions whose argmax is the same in float32 and bfloat16 compute."""
  logits = _float32_and_bfloat16_logits(cfg, {"params": params}, batch)
  assert all(x.dtype == jnp.float32 for x in logits)
  top1 = [np.asarray(jnp.argmax(x, -1)) for x in logits]
  return float(np.mean(top1[0] == top1[1])), top1[0].size


def test_bfloat16_top1_agrees_with_float32():
  """bf16 compute (f32 params) vs f32: top-1 next token on every decoder position.

  Untrained random logits are full of near-ties, where any rounding flips the
  argmax, so the asserted check uses a trained-ish model: 15 Adam steps on a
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
    num_layers=1,
    num_heads=4,
    feed_forward_proj="gated-gelu",
    tie_word_embeddings=False,
    scale_decoder_outputs=False,
    dropout_rate=0.0,
  )
  model = T5(cfg)
  params = random_params(cfg)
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
  for _ in range(15):  # the loss is at its floor (the unpredictable first position) by then
    params, opt_state, loss = train_step(params, opt_state, _successor_batch(rng, vocab=vocab))
  assert float(loss) < 1.0
  agreement, n = _top1_agreement(
    params, cfg, _successor_batch(np.random.default_rng(1), vocab=vocab)
  )
  print(f"bf16 vs f32 top-1 agreement (trained-ish): {agreement:.4f} over {n} positions")
  assert agreement >= 0.99


def test_bfloat16_top1_on_random_hf_model(v11_std1):
  """Same measure on an untrained HF v1.1 model (lm_head std 1): reported, looser bound."""
  _, cfg, params = v11_std1
  agreement, n = _top1_agreement(params, cfg, random_batch(10, batch=8, src_len=24, tgt_len=16))
  print(f"bf16 vs f32 top-1 agreement (random HF model): {agreement:.4f} over {n} positions")
  assert agreement >= 0.95


def test_bfloat16_params_and_cache(v10):
  cfg, params = t5_hf.from_pretrained(
    v10.ckpt_dir, dtype=jnp.bfloat16, param_dtype=jnp.bfloat16, beam_layout="addressed"
  )
  assert {leaf.dtype for leaf in jax.tree.leaves(params)} == {jnp.dtype(jnp.bfloat16)}
  model = T5(cfg)

  @jax.jit
  def first_step(variables, batch):
    encoded = model.apply(variables, batch, method=T5.encode)
    cache = model.apply(variables, encoded, 4, 2, method=T5.init_cache)
    tokens = jnp.zeros((2 * BATCH,), jnp.int32)
    return model.apply(variables, encoded, cache, tokens, 0, 2, method=T5.decode_step)

  logits, cache = first_step({"params": params}, source_only(random_batch(11)))
  kv = {k: v for k, v in cache.items() if k != "beams"}  # beams: the int32 origin rows
  assert {leaf.dtype for leaf in jax.tree.leaves(kv)} == {jnp.dtype(jnp.bfloat16)}
  assert cache["beams"]["origin"].dtype == jnp.int32
  assert logits.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(logits)))


def test_dropout_only_when_not_deterministic(v10):
  cfg, variables = v10.configs[False], v10.variables[False]
  assert cfg.dropout_rate == pytest.approx(0.1)
  model = T5(cfg)
  batch = random_batch(12)
  key = jax.random.PRNGKey
  ref = logits_of(model, variables, batch)
  again = forward(model, variables, batch, key(5))[0]  # the same program, another key: unused
  assert max_abs(ref, again) == 0.0
  no_drop_model = T5(dataclasses.replace(cfg, dropout_rate=0.0))

  @jax.jit
  def not_deterministic(variables, batch):
    run = lambda m, k: m.apply(variables, batch, deterministic=False, rngs={"dropout": k})
    drops = jax.vmap(functools.partial(run, model))(jnp.stack([key(1), key(2)]))
    return drops, run(no_drop_model, key(1))

  (drop_a, drop_b), no_drop = not_deterministic(variables, batch)
  assert max_abs(drop_a, ref) > 1e-3 and max_abs(drop_a, drop_b) > 1e-3
  assert max_abs(no_drop, ref) < 1e-6  # rate 0 with deterministic=False: the deterministic model


def test_param_shapes_and_config_round_trip():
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
  shapes = param_shapes(cfg)
  assert shapes["encoder"]["layers"]["mlp"]["wi_0"]["kernel"].shape == (2, 32, 48)
  assert shapes["decoder"]["layers"]["mlp"]["wo"]["kernel"].shape == (1, 48, 32)
  assert shapes["lm_head"]["kernel"].shape == (32, 50)
  # The CPU kernels keep the parameter tree (checkpoints are interchangeable).
  cpu_shapes = param_shapes(cfg.with_kernels("cpu"))
  assert jax.tree.map(lambda s: s.shape, cpu_shapes) == jax.tree.map(lambda s: s.shape, shapes)
  back = t5_hf.config_from_hf(t5_hf.config_to_hf(cfg), scan_layers=True)
  assert back == cfg
  hf_back = transformers.T5Config.from_dict(t5_hf.config_to_hf(cfg))
  assert hf_back.scale_decoder_outputs is False and hf_back.dense_act_fn == "gelu_new"
  assert hf_back.num_decoder_layers == 1 and hf_back.is_gated_act
  with pytest.raises(ValueError, match="feed_forward_proj"):
    T5Config(feed_forward_proj="gated-gelu-tanh")
  with pytest.raises(ValueError, match="kernels"):
    cfg.with_kernels("gpu")
  assert cfg.with_kernels("cpu").with_kernels("xla") == cfg
  assert T5(cfg).vocab_size == 50


def test_pretrained_config_reads_the_shape_without_loading_the_weights(family, tmp_path):
  # transformers 5.x writes tie_word_embeddings=true also for an untied v1.1; the stored tensors
  # (a distinct lm_head) decide, as from_pretrained does.
  cfg = t5_hf.pretrained_config(family.ckpt_dir, scan_layers=True)
  assert cfg == family.configs[True]
  with pytest.raises(FileNotFoundError, match="not a readable T5 config.json"):
    t5_hf.pretrained_config(tmp_path)


# -------------------------------------------------------------------- registry


def _t5_block(**fields):
  block = config_lib.base_config().model.t5
  block.update(fields)
  return block


def test_registry_t5_config():
  t5_config = registry.t5_config
  # A named size, with the kernels of the platform.
  cfg = t5_config(_t5_block(size="tiny"), 300, None, "xla")
  assert cfg == T5Config.from_size("tiny", vocab_size=300, dropout_rate=0.1)
  cpu = t5_config(_t5_block(size="tiny"), 300, None, "cpu")
  assert cpu == cfg.with_kernels("cpu") and cpu.beam_layout == "addressed"
  # Field overrides win over the size's, booleans (False) included.
  cfg = t5_config(
    _t5_block(size="tiny", num_layers=3, tie_word_embeddings=False, scan_layers=True),
    300,
    None,
    "xla",
  )
  assert (cfg.num_layers, cfg.num_decoder_layers, cfg.d_model) == (3, 3, 64)
  assert not cfg.tie_word_embeddings and cfg.scan_layers
  # A pretrained checkpoint: its shapes, the config's numerics.
  pretrained = T5Config.from_size("small", vocab_size=32128, dropout_rate=0.0)
  for block in (_t5_block(size="pretrained"), _t5_block(size="small", d_model=512)):
    cfg = t5_config(block, 300, pretrained, "xla")
    assert cfg == dataclasses.replace(pretrained, dropout_rate=0.1)
  with pytest.raises(
    registry.ConfigMismatchError, match=r"model\.t5\.d_model=256 \(checkpoint: 512\)"
  ):
    t5_config(_t5_block(size="pretrained", d_model=256), 300, pretrained, "xla")
  with pytest.raises(registry.ConfigMismatchError, match=r"model\.t5\.d_model=768") as err:
    t5_config(_t5_block(size="base"), 300, pretrained, "xla")
  assert "num_layers" in str(err.value)
  with pytest.raises(registry.ConfigMismatchError, match="needs init_from"):
    t5_config(_t5_block(size="pretrained"), 300, None, "xla")
  # A config saved before sizes were named: 'preset' and zeros for the unset sizes.
  legacy = ml_collections.ConfigDict(support.legacy_t5_block())
  assert t5_config(legacy, 300, None, "xla") == T5Config.from_size("tiny", vocab_size=300)


def test_registry_families_build_and_count_flops():
  config = config_lib.base_config()
  config.model.t5.size = "tiny"
  fam = registry.family("t5")
  assert fam.reads_text and not fam.reads_frames and fam.uses_t5
  model = fam.build(config, 300, 300, None, "cpu")
  assert isinstance(model, T5) and model.config.vocab_size == 300
  assert model.beam_layout is BeamLayout.ADDRESSED
  shapes = {"encoder_input_tokens": (8, 32), "decoder_input_tokens": (8, 16)}
  want = 3 * forward_flops(model.config, 8, 32, 16)
  assert registry.train_step_flops(fam, model, shapes) == want > 0
  with pytest.raises(ValueError, match="model.name"):
    registry.family("t6")
