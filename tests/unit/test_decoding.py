"""Greedy / beam search on toy step functions, checked against numpy references.

Beam search takes its state laid out for the B*K rows: the generic-search tests
tile it themselves (``D.tile_beams``). ``decode_batch`` runs on toy flax models
of the model interface in the TILED and SHARED layouts.
"""

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from alfsum_jax import decoding as D
from alfsum_jax.models.interface import BeamLayout

EOS = 1
PRIME = 101  # size of the toy model's hashed-prefix table


# ------------------------------------------------------------------ toy models
#
# A prefix-hash language model: the state is one int per row, updated from
# every fed token, and the next-token logits are a random table row indexed by
# the state. The logits therefore depend on the whole prefix *through the
# state*, so beam search only matches exhaustive search if the state is really
# gathered by parent beam.


def _hash(h, token):
  return (h * 31 + token + 7) % PRIME


def make_hash_model(vocab_size, seed=0, eos_bias=0.0, pad_bias=0.0, scale=2.0):
  table = np.random.default_rng(seed).normal(size=(PRIME, vocab_size)) * scale
  table[:, EOS] += eos_bias
  table[:, 0] += pad_bias
  table = table.astype(np.float32)
  table_j = jnp.asarray(table)

  def step_fn(tokens_B, state, step):
    h_B = _hash(state["h"], tokens_B)
    return table_j[h_B], {"h": h_B, "steps": state["steps"] + 1}

  return table, step_fn


def init_state(h0):
  h0 = jnp.asarray(h0, jnp.int32)
  return {"h": h0, "steps": jnp.zeros_like(h0)}


def log_softmax_np(x):
  x = x - x.max(-1, keepdims=True)
  return x - np.log(np.exp(x).sum(-1, keepdims=True))


def np_greedy(table, h0, max_len):
  out = np.zeros((len(h0), max_len), np.int32)
  for b, h in enumerate(h0):
    token = 0
    for t in range(max_len):
      h = _hash(h, token)
      token = int(np.argmax(table[h]))
      out[b, t] = token
      if token == EOS:
        break
  return out


def gnmt_lp(length, alpha):
  return ((5.0 + length) / 6.0) ** alpha


def exhaustive(table, h, vocab_size, max_len, alpha):
  """All sequences (EOS-terminated, or max_len long without EOS) with scores, best first."""
  results = []

  def walk(h, token, prefix, logp):
    h = _hash(h, token)
    logp_V = log_softmax_np(table[h].astype(np.float64))
    for v in range(vocab_size):
      seq, total = prefix + [v], logp + logp_V[v]
      if v == EOS or len(seq) == max_len:
        results.append((total / gnmt_lp(len(seq), alpha), seq))
      else:
        walk(h, v, seq, total)

  walk(h, 0, [], 0.0)
  return sorted(results, key=lambda r: -r[0])


def padded(seq, max_len):
  return seq + [0] * (max_len - len(seq))


def run_greedy(step_fn, state, **kwargs):
  """``D.greedy_decode`` as one compiled program (run eagerly, every op around the loop is one)."""
  return jax.jit(lambda s: D.greedy_decode(step_fn, s, **kwargs))(state)


def run_beam_search(step_fn, state, **kwargs):
  """``D.beam_search`` as one compiled program."""
  return jax.jit(lambda s: D.beam_search(step_fn, s, **kwargs))(state)


# ---------------------------------------------------------------------- greedy


def test_greedy_matches_numpy_loop_and_pads_after_eos():
  table, step_fn = make_hash_model(vocab_size=6, seed=1, eos_bias=1.0)
  h0 = np.arange(12) * 7
  tokens = run_greedy(step_fn, init_state(h0), batch_size=12, max_len=8)
  expected = np_greedy(table, h0, 8)
  np.testing.assert_array_equal(np.asarray(tokens), expected)
  assert tokens.dtype == jnp.int32 and tokens.shape == (12, 8)
  eos_positions = [list(r).index(EOS) if EOS in r else None for r in expected]
  assert len(set(eos_positions)) > 2, "rows should finish at different steps"
  for row, pos in zip(expected, eos_positions):
    if pos is not None:
      assert (row[pos + 1 :] == 0).all()


def test_greedy_respects_max_len_without_eos():
  _, step_fn = make_hash_model(vocab_size=5, seed=2, eos_bias=-100.0, pad_bias=-100.0)
  tokens = np.asarray(run_greedy(step_fn, init_state([3, 4]), batch_size=2, max_len=5))
  assert tokens.shape == (2, 5)
  assert (tokens != EOS).all() and (tokens != 0).all()


def count_calls(step_fn, calls):
  def counted(tokens_B, state, step):
    jax.debug.callback(lambda s: calls.append(int(s)), step)
    return step_fn(tokens_B, state, step)

  return counted


def test_greedy_stops_when_all_rows_finished_and_invalid_rows_do_not_delay():
  # EOS dominates everywhere: valid rows finish at step 0. The invalid row's
  # logits would never pick EOS, yet it must not keep the loop running.
  def step_fn(tokens_B, state, step):
    logits = jnp.where(jnp.arange(4)[None, :] == EOS, 10.0, 0.0)
    logits = jnp.where(state["never_eos"][:, None] & (jnp.arange(4) == EOS), -10.0, logits)
    logits = logits + jnp.where(jnp.arange(4) == 3, 5.0, 0.0)
    return logits, state

  calls = []
  valid = jnp.array([True, False, True])
  state = {"never_eos": jnp.array([False, True, False])}
  tokens = run_greedy(count_calls(step_fn, calls), state, batch_size=3, max_len=6, valid_B=valid)
  tokens = np.asarray(jax.block_until_ready(tokens))
  np.testing.assert_array_equal(tokens, [[1, 0, 0, 0, 0, 0], [0] * 6, [1, 0, 0, 0, 0, 0]])
  assert calls == [0]


def test_greedy_jits():
  table, step_fn = make_hash_model(vocab_size=6, seed=3, eos_bias=1.0)
  fn = jax.jit(lambda s: D.greedy_decode(step_fn, s, batch_size=4, max_len=7))
  np.testing.assert_array_equal(
    np.asarray(fn(init_state([1, 2, 3, 4]))), np_greedy(table, [1, 2, 3, 4], 7)
  )


# ----------------------------------------------------------------- beam search


def test_tile_and_gather_beams():
  tree = {"a": jnp.array([[10], [20]]), "b": jnp.array([1, 2])}
  tiled = D.tile_beams(tree, 3)
  np.testing.assert_array_equal(tiled["b"], [1, 1, 1, 2, 2, 2])
  np.testing.assert_array_equal(tiled["a"][:, 0], [10, 10, 10, 20, 20, 20])
  tree = {"x": jnp.arange(6) * 10, "y": jnp.arange(12).reshape(6, 2)}  # B=2, K=3
  # beam k of example b takes parent row offsets[b] + parent: flat indices into the B*K rows
  gathered = D.gather_beams(tree, jnp.array([2, 0, 0, 4, 4, 5]))
  np.testing.assert_array_equal(gathered["x"], [20, 0, 0, 40, 40, 50])
  np.testing.assert_array_equal(gathered["y"][:, 0], [4, 0, 0, 8, 8, 10])


# 9: top_k itself (too few chunks); 2048: whole chunks; 4 * 32128 + 5: a padded last chunk.
@pytest.mark.parametrize("width", [9, 2048, 4 * 32128 + 5])
@pytest.mark.parametrize("k", [1, 2, 8])
def test_top_k_last_equals_lax_top_k_ties_included(width, k):
  rng = np.random.default_rng(width + k)
  fn = jax.jit(functools.partial(D.top_k_last, k=k))
  for x in (
    rng.normal(size=(3, width)),  # distinct values
    rng.integers(0, 4, size=(3, width)),  # many ties: the lower index must win
    np.full((3, width), -1e9),
  ):  # all equal (NEG_INF rows of beam search)
    x = jnp.asarray(x, jnp.float32)
    want_v, want_i = jax.lax.top_k(x, k)
    got_v, got_i = fn(x)
    np.testing.assert_array_equal(got_v, want_v)
    np.testing.assert_array_equal(got_i, want_i)


@pytest.mark.parametrize("width", [5, 32128])
def test_argmax_last_equals_argmax_first_index(width):
  rng = np.random.default_rng(width)
  for x in (rng.normal(size=(4, width)), rng.integers(0, 3, size=(4, width)), np.zeros((4, width))):
    x = jnp.asarray(x, jnp.float32)
    got = jax.jit(D.argmax_last)(x)
    assert got.dtype == jnp.int32
    np.testing.assert_array_equal(got, np.argmax(np.asarray(x), axis=-1))


def test_length_penalty_is_gnmt():
  assert float(D.length_penalty_factor(3, 0.6)) == pytest.approx((8 / 6) ** 0.6)
  assert float(D.length_penalty_factor(7, 0.0)) == 1.0


@pytest.mark.parametrize("alpha", [0.0, 0.6, 2.0])
def test_large_beam_equals_exhaustive_search(alpha):
  vocab_size, max_len, beam = 4, 3, 32  # 40 sequences in all; nothing pruned
  table, step_fn = make_hash_model(vocab_size, seed=4)
  h0 = [5, 17]
  tokens, scores = run_beam_search(
    step_fn,
    D.tile_beams(init_state(h0), beam),
    batch_size=2,
    beam_size=beam,
    max_len=max_len,
    length_penalty=alpha,
  )
  tokens, scores = np.asarray(tokens), np.asarray(scores)
  assert tokens.shape == (2, beam, max_len) and scores.shape == (2, beam)
  for b, h in enumerate(h0):
    ref = exhaustive(table, h, vocab_size, max_len, alpha)[:beam]
    np.testing.assert_allclose(scores[b], [s for s, _ in ref], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(tokens[b], [padded(seq, max_len) for _, seq in ref])


def test_small_beam_scores_are_consistent_with_model():
  """Every returned hypothesis' score is recomputed from its tokens (needs correct gathers)."""
  vocab_size, max_len, beam, alpha = 7, 6, 3, 0.6
  table, step_fn = make_hash_model(vocab_size, seed=5, eos_bias=1.0)
  h0 = [3, 8, 40]
  tokens, scores = run_beam_search(
    step_fn,
    D.tile_beams(init_state(h0), beam),
    batch_size=3,
    beam_size=beam,
    max_len=max_len,
    length_penalty=alpha,
  )
  tokens, scores = np.asarray(tokens), np.asarray(scores)
  for b, h0_b in enumerate(h0):
    assert (np.diff(scores[b]) <= 1e-6).all(), "best first"
    assert len({tuple(t) for t in tokens[b]}) == beam, "distinct hypotheses"
    for k in range(beam):
      h, prev, logp, length = h0_b, 0, 0.0, 0
      for t in range(max_len):
        h = _hash(h, prev)
        tok = int(tokens[b, k, t])
        logp += log_softmax_np(table[h].astype(np.float64))[tok]
        length, prev = t + 1, tok
        if tok == EOS:
          assert (tokens[b, k, t + 1 :] == 0).all()
          break
      assert scores[b, k] == pytest.approx(logp / gnmt_lp(length, alpha), abs=1e-4)


def test_beam_size_one_without_length_penalty_equals_greedy():
  # K=1: a finished EOS hypothesis must have been the step's best extension
  # (greedy's choice), and with alpha=0 no worse alive beam can overtake it.
  table, step_fn = make_hash_model(vocab_size=6, seed=6, eos_bias=1.0)
  h0 = np.arange(16) * 5
  tokens, _ = run_beam_search(
    step_fn,
    D.tile_beams(init_state(h0), 1),
    batch_size=16,
    beam_size=1,
    max_len=7,
    length_penalty=0.0,
  )
  expected = np_greedy(table, h0, 7)
  assert (expected == EOS).any(axis=1).sum() >= 4, "most rows should end with EOS"
  np.testing.assert_array_equal(np.asarray(tokens)[:, 0], expected)


def test_beam_early_stop_and_invalid_rows():
  # EOS is ~certain at every step, token 3 the runner-up (log-prob ~ -10):
  # after step 1 the finished set is {[EOS], [3, EOS]} (scores ~0 and
  # -10 / lp(2) = -9.1) and the best alive beam [3, 3] (~ -20) can reach at
  # most -20 / lp(10) = -11.5, so the loop stops after 2 of 10 steps.
  def step_fn(tokens_B, state, step):
    logits = jnp.where(jnp.arange(5) == EOS, 20.0, jnp.where(jnp.arange(5) == 3, 10.0, 0.0))
    return jnp.broadcast_to(logits, (tokens_B.shape[0], 5)), state

  calls = []
  tokens, scores = run_beam_search(
    count_calls(step_fn, calls),
    {"x": jnp.zeros((2 * 2, 3))},
    batch_size=2,
    beam_size=2,
    max_len=10,
    valid_B=jnp.array([True, False]),
  )
  tokens, scores = np.asarray(jax.block_until_ready(tokens)), np.asarray(scores)
  assert calls == [0, 1]
  np.testing.assert_array_equal(tokens[0, 0], [EOS] + [0] * 9)
  np.testing.assert_array_equal(tokens[0, 1], [3, EOS] + [0] * 8)
  assert (tokens[1] == 0).all()
  assert scores[1].tolist() == [0.0, 0.0]


def test_beam_respects_max_len_and_jits():
  table, step_fn = make_hash_model(vocab_size=5, seed=7, eos_bias=-100.0, pad_bias=-100.0)
  # only tokens 2, 3, 4 are plausible: K = 3**3 keeps every plausible prefix
  fn = jax.jit(
    lambda s: D.beam_search(step_fn, D.tile_beams(s, 27), batch_size=2, beam_size=27, max_len=4)
  )
  tokens, scores = fn(init_state([2, 9]))
  tokens = np.asarray(tokens)[:, :3]
  assert tokens.shape == (2, 3, 4)
  assert (tokens != EOS).all() and (tokens != 0).all()
  for b, h in enumerate([2, 9]):
    ref = exhaustive(table, h, 5, 4, 0.6)[:3]
    np.testing.assert_array_equal(tokens[b], [seq for _, seq in ref])


# ---------------------------------------------------------- interface end to end


class TinyGRU(nn.Module):
  """Embedding + GRU decoder implementing models.interface in the TILED layout (for tests).

  The source summary ``h0`` starts the state; its projection ``ctx`` (source-only state, like
  T5's cross-attention keys and values) is added to every step's output.
  """

  vocab_size: int = 9
  hidden: int = 16

  def setup(self):
    self.embed = nn.Embed(self.vocab_size, self.hidden)
    self.cell = nn.GRUCell(features=self.hidden)
    self.ctx = nn.Dense(self.hidden)
    self.out = nn.Dense(self.vocab_size)

  def encode(self, batch):
    tokens_BxL = batch["encoder_input_tokens"]
    mask_BxLx1 = (tokens_BxL > 0)[..., None]
    summed_BxH = (self.embed(tokens_BxL) * mask_BxLx1).sum(1)
    return {"h0": jnp.tanh(summed_BxH / jnp.maximum(mask_BxLx1.sum(1), 1))}

  def step(self, h_NxH, ctx_NxH, tokens_N):
    h_NxH, y_NxH = self.cell(h_NxH, self.embed(tokens_N))
    return h_NxH, self.out(y_NxH + ctx_NxH).astype(jnp.float32)

  def init_cache(self, encoded, max_decode_len, num_beams=1):
    del max_decode_len, num_beams  # one row per hypothesis: beam search tiles it
    return {"h": encoded["h0"], "ctx": self.ctx(encoded["h0"])}

  def decode_step(self, encoded, cache, tokens_N, step, num_beams=1):
    del encoded, step, num_beams
    h_NxH, logits_NxV = self.step(cache["h"], cache["ctx"], tokens_N)
    return logits_NxV, {"h": h_NxH, "ctx": cache["ctx"]}

  def __call__(self, batch, *, deterministic=True):
    h_BxH = self.encode(batch)["h0"]
    ctx_BxH = self.ctx(h_BxH)
    logits = []
    for t in range(batch["decoder_input_tokens"].shape[1]):
      h_BxH, logits_BxV = self.step(h_BxH, ctx_BxH, batch["decoder_input_tokens"][:, t])
      logits.append(logits_BxV)
    return jnp.stack(logits, axis=1)


class SharedTinyGRU(TinyGRU):
  """The same model (same parameters) in the SHARED layout: ``ctx`` once per example."""

  beam_layout = BeamLayout.SHARED

  def init_cache(self, encoded, max_decode_len, num_beams=1):
    del max_decode_len
    return {
      "shared": {"ctx": self.ctx(encoded["h0"])},
      "beams": {"h": jnp.repeat(encoded["h0"], num_beams, axis=0)},
    }

  def decode_step(self, encoded, cache, tokens_N, step, num_beams=1):
    del encoded, step
    ctx_NxH = jnp.repeat(cache["shared"]["ctx"], num_beams, axis=0)
    h_NxH, logits_NxV = self.step(cache["beams"]["h"], ctx_NxH, tokens_N)
    return logits_NxV, {"shared": cache["shared"], "beams": {"h": h_NxH}}


class MislaidTinyGRU(TinyGRU):
  """Declares SHARED but returns the TILED cache."""

  beam_layout = BeamLayout.SHARED


class HalfAddressedTinyGRU(SharedTinyGRU):
  """Declares ADDRESSED but has no cache['addressed']."""

  beam_layout = BeamLayout.ADDRESSED


decode = jax.jit(D.decode_batch, static_argnums=(0, 3))


@functools.partial(jax.jit, static_argnums=0)
def decode_cases(cases, variables, batch):
  """``decode_batch`` of every (module, settings) in ``cases``, as one program."""
  return [D.decode_batch(m, variables, batch, settings) for m, settings in cases]


def _tiny_batch(vocab_size, rows=6):
  rng = np.random.default_rng(0)
  return {
    "encoder_input_tokens": jnp.asarray(rng.integers(2, vocab_size, size=(rows, 5)), jnp.int32),
    "decoder_input_tokens": jnp.zeros((rows, 8), jnp.int32),
    "example_valid": jnp.array([True] * (rows - 1) + [False]),
  }


def _tiny_variables(module, batch, seed=1, eos_bias=0.3):
  variables = jax.jit(lambda b: module.init(jax.random.PRNGKey(seed), b))(batch)
  # push EOS up a little so some rows stop before max_len (tree_map copies the dicts)
  variables = jax.tree_util.tree_map(lambda x: x, variables)
  bias = variables["params"]["out"]["bias"]
  variables["params"]["out"]["bias"] = bias.at[EOS].add(eos_bias)
  return variables


@pytest.fixture(scope="module")
def tiny_model():
  module = TinyGRU()
  batch = _tiny_batch(module.vocab_size)
  return module, _tiny_variables(module, batch), batch


def test_decode_batch_greedy_equals_teacher_forced_argmax(tiny_model):
  module, variables, batch = tiny_model
  max_len = 8
  tokens = np.asarray(decode(module, variables, batch, D.DecodeSettings(max_len=max_len)))
  assert tokens.shape == (6, max_len) and (tokens[5] == 0).all()
  # feed greedy's own outputs back, shifted right behind the start token
  fed = dict(
    batch,
    decoder_input_tokens=jnp.asarray(
      np.concatenate([np.zeros((6, 1), np.int32), tokens[:, :-1]], axis=1)
    ),
  )
  argmax = np.asarray(jax.jit(lambda v, b: module.apply(v, b).argmax(-1))(variables, fed))
  ends = []
  for row in range(5):
    end = list(tokens[row]).index(EOS) + 1 if EOS in tokens[row] else max_len
    np.testing.assert_array_equal(tokens[row, :end], argmax[row, :end])
    assert (tokens[row, end:] == 0).all()
    ends.append(end)
  assert min(ends) < max_len == max(ends), "some rows stop at EOS, some run to max_len"
  assert len(np.unique(tokens[:5])) > 4, "degenerate output"


def test_decode_batch_shared_layout_equals_tiled(tiny_model):
  """SHARED keeps the source state once per example and reorders only cache['beams']:
  the same greedy and beam-search tokens as tiling and reordering everything."""
  module, _, batch = tiny_model
  # Weights whose best beams are long and varied (with the louder EOS of the other tests
  # they are mostly [x, EOS], which a missing reorder would not change).
  variables = _tiny_variables(module, batch, seed=3, eos_bias=0.0)
  shared = SharedTinyGRU()
  assert D.beam_layout(module) is BeamLayout.TILED  # declares none
  assert D.beam_layout(shared) is BeamLayout.SHARED
  greedy_settings, beam_settings = D.DecodeSettings(max_len=8), D.DecodeSettings(8, beam_size=3)
  cases = tuple((m, st) for m in (module, shared) for st in (greedy_settings, beam_settings))
  tiled_greedy, tiled_beam, shared_greedy, shared_beam = decode_cases(cases, variables, batch)
  for want, got in ((tiled_greedy, shared_greedy), (tiled_beam, shared_beam)):
    want = np.asarray(want)
    assert want.shape == (6, 8) and want.dtype == np.int32 and (want[5] == 0).all()
    np.testing.assert_array_equal(np.asarray(got), want)
  assert (np.asarray(tiled_beam) != np.asarray(tiled_greedy)).any()  # a different search
  assert len(np.unique(np.asarray(tiled_beam)[:5])) > 4, "degenerate beams"


@pytest.mark.parametrize(
  "module", [MislaidTinyGRU(), HalfAddressedTinyGRU()], ids=["shared", "addressed"]
)
def test_decode_batch_rejects_a_cache_unlike_its_declared_layout(tiny_model, module):
  _, variables, batch = tiny_model
  layout = module.beam_layout
  with pytest.raises(ValueError, match=f"declares beam layout {layout.name}") as err:
    decode(module, variables, batch, D.DecodeSettings(max_len=8, beam_size=2))
  assert str(sorted(layout.cache_keys)) in str(err.value)  # the keys it needs
  found = "['ctx', 'h']" if layout is BeamLayout.SHARED else "['beams', 'shared']"
  assert f"returned {found}" in str(err.value)  # and what it got


def test_cpu_and_xla_kernels_decode_the_same_tokens():
  """Beam search with top_k_last (its chunked path: K * V = 2800 > 2K chunks of 256) and with
  lax.top_k picks the same tokens. (Greedy: argmax_last is exact against np.argmax above; the
  'xla' greedy is test_decode_batch_greedy_equals_teacher_forced_argmax, the 'cpu' one
  test_t5.py's test_greedy_matches_generate.)"""
  module = TinyGRU(vocab_size=700)
  batch = _tiny_batch(module.vocab_size)
  variables = _tiny_variables(module, batch)
  cases = tuple((module, D.DecodeSettings(8, 4, kernels=k)) for k in ("cpu", "tpu", "xla"))
  cpu, tpu, xla = (np.asarray(x) for x in decode_cases(cases, variables, batch))
  np.testing.assert_array_equal(cpu, xla)
  np.testing.assert_array_equal(tpu, xla)
  assert len(np.unique(cpu[:5])) > 5, "degenerate output"


def test_decode_settings_from_config():
  block = ml_collections.ConfigDict(
    dict(beam_size=1, length_penalty=0.6, max_len=0, no_repeat_ngram=0)
  )
  # max_len 0: the largest target bucket
  assert D.DecodeSettings.from_config(block, (16, 48, 32), "cpu") == D.DecodeSettings(
    max_len=48, beam_size=1, length_penalty=0.6, no_repeat_ngram=0, kernels="cpu"
  )
  block.update(dict(max_len=20, beam_size=4, length_penalty=1.0, no_repeat_ngram=3))
  settings = D.DecodeSettings.from_config(block, (16, 48), "xla")
  assert settings.as_dict() == dict(
    max_len=20, beam_size=4, length_penalty=1.0, no_repeat_ngram=3, kernels="xla",
    mbr_samples=0, epsilon=0.02, temperature=1.0, mbr_utility="rougeL", retrieved=0,
    mbr_references="samples", mbr_sample_weight=0.5, retrieval="", retrieved_sharpness=0.0,
    mbr_likelihood=0.0, mbr_likelihood_alpha=0.5, seed=0,
  )  # fmt: skip
  block.update(dict(mbr_samples=8, epsilon=0.05, seed=3))
  mbr = D.DecodeSettings.from_config(block, (16, 48), "xla")
  assert (mbr.mbr_samples, mbr.epsilon, mbr.seed) == (8, 0.05, 3)
  assert mbr.tag == "beam4_lp1_norep3_mbr8_eps0.05_seed3"
  block.update(dict(retrieved=5, mbr_references="retrieved"))
  retrieved = D.DecodeSettings.from_config(block, (16, 48), "xla")
  assert (retrieved.retrieved, retrieved.mbr_references) == (5, "retrieved")
  assert retrieved.tag == "beam4_lp1_norep3_mbr8_eps0.05_ret5_vsretrieved_seed3"
  # retrieved hypotheses are MBR candidates: no MBR, no retrieval; no retrieval, no references
  with pytest.raises(ValueError, match=r"decode.retrieved 3: .* got mbr_samples 0"):
    D.DecodeSettings(max_len=8, retrieved=3)
  with pytest.raises(ValueError, match=r"decode.retrieved -1"):
    D.DecodeSettings(max_len=8, mbr_samples=4, retrieved=-1)
  with pytest.raises(ValueError, match=r"mbr_references 'both'.*need decode.retrieved > 0"):
    D.DecodeSettings(max_len=8, mbr_samples=4, mbr_references="both")
  with pytest.raises(ValueError, match=r"mbr_references 'people': expected one of"):
    D.DecodeSettings(max_len=8, mbr_samples=4, retrieved=2, mbr_references="people")
  with pytest.raises(ValueError, match="mbr_utility 'bleu'"):
    D.DecodeSettings(max_len=8, mbr_samples=4, mbr_utility="bleu")
  with pytest.raises(ValueError, match="epsilon 1.0"):
    D.DecodeSettings(max_len=8, mbr_samples=4, epsilon=1.0)
  # overrides win; None leaves the config's value
  settings = D.DecodeSettings.from_config(block, (16, 48), "xla", beam_size=2, max_len=None)
  assert (settings.beam_size, settings.max_len) == (2, 20)
  # a block that sets nothing: the defaults
  assert D.DecodeSettings.from_config(ml_collections.ConfigDict(), (8,), "xla") == (
    D.DecodeSettings(max_len=8)
  )
  with pytest.raises(ValueError, match="kernels: expected one of"):
    D.DecodeSettings.from_config(block, (16,), "gpu")
  with pytest.raises(ValueError, match="out of range"):
    D.DecodeSettings(max_len=8, beam_size=0)


# ----------------------------------------------------------------- repeated n-grams


def _ngrams(seq, n):
  return [tuple(seq[i : i + n]) for i in range(len(seq) - n + 1)]


def test_repeated_ngram_mask_matches_a_python_reference():
  ngram_mask = jax.jit(D.repeated_ngram_mask, static_argnums=(2, 3))
  rng = np.random.default_rng(0)
  for n in (1, 2, 3):
    seq = rng.integers(3, 7, (5, 12)).astype(np.int32)
    for step in range(12):
      mask = np.asarray(ngram_mask(jnp.asarray(seq), jnp.int32(step), n, 9))
      for r in range(5):
        done = seq[r, :step].tolist()
        expected = set()
        if len(done) >= n - 1:
          prefix = tuple(done[len(done) - (n - 1) :]) if n > 1 else ()
          expected = {g[-1] for g in _ngrams(done, n) if g[:-1] == prefix}
        assert set(np.flatnonzero(mask[r]).tolist()) == expected, (n, step, r)


def _looping_step_fn(vocab=8):
  """A 'model' that always prefers 3, then 4, then 5, ...: greedy output would be 3 3 3 ..."""
  prefs = jnp.concatenate(
    [jnp.full((3,), -10.0), jnp.arange(vocab, 3, -1, dtype=jnp.float32)]
  )  # PAD/EOS/UNK last

  def step_fn(tokens_B, state, step):
    return jnp.broadcast_to(prefs, (tokens_B.shape[0], vocab)), state

  return step_fn


@pytest.mark.parametrize("n", [1, 2, 3])
def test_no_repeat_ngram_greedy_and_beam_never_repeat(n):
  step_fn = _looping_step_fn()
  plain = run_greedy(step_fn, {}, batch_size=2, max_len=9)
  assert np.all(np.asarray(plain) == 3)  # the loop the option exists for
  for out in (
    run_greedy(step_fn, {}, batch_size=2, max_len=9, no_repeat_ngram=n),
    run_beam_search(step_fn, {}, batch_size=2, beam_size=3, max_len=9, no_repeat_ngram=n)[0][:, 0],
  ):
    for row in np.asarray(out).tolist():
      grams = _ngrams([t for t in row if t > 2], n)
      assert len(grams) == len(set(grams)), (n, row)


# ----------------------------------------------------------------- sampling and MBR


def run_sampling(step_fn, state, keys, **kwargs):
  return jax.jit(lambda s, k: D.sample_decode(step_fn, s, k, **kwargs))(state, keys)


def test_sampling_with_a_high_epsilon_is_greedy():
  _, step_fn = make_hash_model(vocab_size=12, eos_bias=1.0)
  state = init_state(np.arange(5))
  keys = jax.random.split(jax.random.PRNGKey(0), 5)
  greedy = np.asarray(run_greedy(step_fn, state, batch_size=5, max_len=9))
  # only the most likely token is ever above epsilon = 0.999 (or allowed as the best)
  sampled = np.asarray(run_sampling(step_fn, state, keys, max_len=9, epsilon=0.999))
  np.testing.assert_array_equal(sampled, greedy)
  cold = np.asarray(run_sampling(step_fn, state, keys, max_len=9, temperature=1e-4))
  np.testing.assert_array_equal(cold, greedy)


@pytest.mark.parametrize("epsilon", [0.0, 0.1])
def test_sampling_draws_from_the_softmax_and_never_below_epsilon(epsilon):
  table, step_fn = make_hash_model(vocab_size=6, scale=1.0)
  rows = 6000
  state = init_state(np.zeros(rows, np.int64))
  keys = jax.random.split(jax.random.PRNGKey(1), rows)
  first = np.asarray(run_sampling(step_fn, state, keys, max_len=1, epsilon=epsilon))[:, 0]
  probs = np.exp(log_softmax_np(table[_hash(0, 0)].astype(np.float64)))
  allowed = (probs >= epsilon) | (probs == probs.max())
  want = np.where(allowed, probs, 0.0) / np.where(allowed, probs, 0.0).sum()
  freq = np.bincount(first, minlength=6) / rows
  assert (freq[~allowed] == 0).all()
  np.testing.assert_allclose(freq, want, atol=0.025)
  if epsilon:
    assert (~allowed).any(), "the test needs a token below epsilon"


def test_sampling_rows_follow_their_own_keys_and_stop_at_eos():
  _, step_fn = make_hash_model(vocab_size=10, eos_bias=1.5)
  state = init_state(np.zeros(4, np.int64))
  keys = jax.random.split(jax.random.PRNGKey(2), 4)
  out = np.asarray(run_sampling(step_fn, state, keys, max_len=12, valid_N=jnp.array([1, 1, 1, 0])))
  again = np.asarray(run_sampling(step_fn, state, keys[::-1], max_len=12))
  np.testing.assert_array_equal(again[::-1][:3], out[:3])  # a row's stream is its key's
  assert (out[3] == 0).all()
  for row in out[:3]:
    if EOS in row:
      assert (row[list(row).index(EOS) + 1 :] == 0).all()


def test_decode_candidates_mode_first_then_samples_that_depend_on_the_row_only(tiny_model):
  module, _, batch = tiny_model
  variables = _tiny_variables(module, batch, seed=3, eos_bias=0.0)
  settings = D.DecodeSettings(max_len=8, mbr_samples=5, epsilon=0.0)
  fn = jax.jit(D.batch_decoder(module, settings))
  cands = np.asarray(fn(variables, batch))
  assert cands.shape == (6, 6, 8)
  greedy = np.asarray(decode(module, variables, batch, D.DecodeSettings(max_len=8)))
  np.testing.assert_array_equal(cands[:, 0], greedy)
  assert (cands[5] == 0).all()  # the padding row
  assert len({tuple(r) for r in cands[0, 1:]}) > 1, "samples should differ"
  # the same examples in another order (the padding row last): the same samples each
  order = np.array([3, 1, 4, 0, 2, 5])
  swapped = np.asarray(fn(variables, jax.tree.map(lambda x: x[order], batch)))
  np.testing.assert_array_equal(swapped, cands[order])
  other_seed = jax.jit(D.batch_decoder(module, dataclasses.replace(settings, seed=1)))
  assert (np.asarray(other_seed(variables, batch))[:5, 1:] != cands[:5, 1:]).any()
  with pytest.raises(ValueError, match="mbr_samples >= 1"):
    D.decode_candidates(module, variables, batch, D.DecodeSettings(max_len=8))


# ------------------------------------------------------------------------- ensembles


def test_an_ensemble_decodes_the_argmax_of_its_members_mean_probability(tiny_model):
  """Greedy over a tuple of variables follows the mean of the members' softmaxes at every
  step (checked against each member's teacher-forced logits on the ensemble's output)."""
  module, first, batch = tiny_model
  second = _tiny_variables(module, batch, seed=3, eos_bias=0.0)
  max_len = 8
  settings = D.DecodeSettings(max_len=max_len)
  tokens = np.asarray(decode(module, (first, second), batch, settings))
  fed = dict(
    batch,
    decoder_input_tokens=jnp.asarray(
      np.concatenate([np.zeros((6, 1), np.int32), tokens[:, :-1]], axis=1)
    ),
  )
  probs = [np.asarray(jax.nn.softmax(module.apply(v, fed), axis=-1)) for v in (first, second)]
  mean_argmax = ((probs[0] + probs[1]) / 2).argmax(-1)
  for row in range(5):
    end = list(tokens[row]).index(EOS) + 1 if EOS in tokens[row] else max_len
    np.testing.assert_array_equal(tokens[row, :end], mean_argmax[row, :end])
  assert (tokens[5] == 0).all()  # the padding row
  singles = [np.asarray(decode(module, v, batch, settings)) for v in (first, second)]
  assert all((tokens[:5] != s[:5]).any() for s in singles), "the mean is neither member"


def test_an_ensemble_of_one_model_twice_is_that_model_in_every_search(tiny_model):
  """Greedy, beam search (TILED and SHARED: each member's cache follows its beams) and MBR
  candidates of (v, v) are those of v."""
  module, _, batch = tiny_model
  variables = _tiny_variables(module, batch, seed=3, eos_bias=0.0)
  greedy, beam = D.DecodeSettings(max_len=8), D.DecodeSettings(8, beam_size=3)
  cases = tuple((m, st) for m in (module, SharedTinyGRU()) for st in (greedy, beam))
  alone = decode_cases(cases, variables, batch)
  twice = decode_cases(cases, (variables, variables), batch)
  for want, got in zip(alone, twice):
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
  settings = D.DecodeSettings(max_len=8, mbr_samples=4, epsilon=0.0)
  fn = jax.jit(D.batch_decoder(module, settings))
  np.testing.assert_array_equal(
    np.asarray(fn((variables, variables), batch)), np.asarray(fn(variables, batch))
  )


def _teacher_forced_log_probs(module, variables, batch, candidates_BxCxT):
  """Each candidate's summed log-probability by module.apply, one candidate at a time."""
  batch_size, num, length = candidates_BxCxT.shape
  out = np.zeros((batch_size, num))
  for c in range(num):
    targets = candidates_BxCxT[:, c]
    fed = dict(
      batch,
      decoder_input_tokens=jnp.asarray(
        np.concatenate([np.zeros((batch_size, 1), np.int32), targets[:, :-1]], axis=1)
      ),
    )
    members = variables if isinstance(variables, tuple) else (variables,)
    probs = np.mean([np.asarray(jax.nn.softmax(module.apply(v, fed), -1)) for v in members], 0)
    for b in range(batch_size):
      row = list(targets[b])
      end = row.index(EOS) + 1 if EOS in row else (row.index(0) if 0 in row else length)
      out[b, c] = np.log(probs[b, np.arange(end), targets[b, :end]]).sum()
  return out


def _pool(vocab_size, batch_size=6, num=5, length=8):
  """Candidates per example: one ending early, one never ending, one all PAD, random others."""
  rng = np.random.default_rng(4)
  pool = rng.integers(2, vocab_size, size=(batch_size, num, length)).astype(np.int32)
  pool[:, 0, 3], pool[:, 0, 4:] = EOS, 0  # 4 tokens, EOS last
  pool[:, 2] = 0  # a filler: nothing to score
  pool[:, 3, 5] = EOS  # EOS, then tokens after it that are not scored
  return pool


@pytest.mark.parametrize("layout", ["tiled", "shared"])
def test_candidate_log_probs_equal_teacher_forced_sums(tiny_model, layout):
  module, variables, batch = tiny_model
  pool = _pool(module.vocab_size)
  scorer = SharedTinyGRU() if layout == "shared" else module
  fn = jax.jit(functools.partial(D.candidate_log_probs, scorer))
  log_prob, length = (np.asarray(x) for x in fn(variables, batch, jnp.asarray(pool)))
  np.testing.assert_allclose(
    log_prob, _teacher_forced_log_probs(module, variables, batch, pool), rtol=1e-5, atol=1e-5
  )
  np.testing.assert_array_equal(length[0], [4, 8, 0, 6, 8])
  assert (log_prob[:, 2] == 0).all() and (log_prob[:, [0, 1, 3, 4]] < 0).all()
  # an ensemble: the log of its members' mean probability, token by token
  second = _tiny_variables(module, batch, seed=3, eos_bias=0.0)
  both, _ = fn((variables, second), batch, jnp.asarray(pool))
  np.testing.assert_allclose(
    np.asarray(both),
    _teacher_forced_log_probs(module, (variables, second), batch, pool),
    rtol=1e-5,
    atol=1e-5,
  )


def test_likelihood_bonus_and_its_settings():
  settings = D.DecodeSettings(max_len=8, mbr_samples=4, mbr_likelihood=0.5)
  np.testing.assert_allclose(
    D.likelihood_bonus([-4.0, -4.0, 0.0], [4, 16, 0], settings), [-1.0, -0.5, 0.0]
  )
  alpha = D.DecodeSettings(max_len=8, mbr_samples=4, mbr_likelihood=0.5, mbr_likelihood_alpha=1)
  np.testing.assert_allclose(D.likelihood_bonus([-4.0], [4], alpha), [-0.5])
  assert settings.tag == "greedy_mbr4_eps0.02_lik0.5" and alpha.tag.endswith("_lik0.5_la1")
  with pytest.raises(ValueError, match="mbr_likelihood 0.5: expected 0, or a weight > 0 with"):
    D.DecodeSettings(max_len=8, mbr_likelihood=0.5)
  with pytest.raises(ValueError, match="mbr_likelihood -1.0"):
    D.DecodeSettings(max_len=8, mbr_samples=4, mbr_likelihood=-1.0)
  with pytest.raises(ValueError, match="mbr_likelihood_alpha 3.0: expected a length exponent"):
    D.DecodeSettings(max_len=8, mbr_samples=4, mbr_likelihood=0.5, mbr_likelihood_alpha=3.0)
  with pytest.raises(ValueError, match="mbr_likelihood_alpha 1.0: .* read only with"):
    D.DecodeSettings(max_len=8, mbr_samples=4, mbr_likelihood_alpha=1.0)
