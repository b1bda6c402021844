"""Greedy and beam-search decoding as ``jax.lax.while_loop``s, for any model.

Both searches drive a generic

    step_fn(tokens_B, state, step) -> (logits_BxV, state)

where ``tokens_B`` is the previous token of each row (the start token at step
0), ``step`` the traced int32 position of that token, and ``state`` any pytree
whose leaves are batch-leading (for models: the encoder output and the decoder
cache, see :func:`decode_batch`). Being loops with a static output buffer, they
jit once per (batch, max_len, beam) shape and stop as soon as every row is done.

Repetition blocking (both): with ``no_repeat_ngram > 0`` a token that would
complete an n-gram already present in the row's (hypothesis's) generated
tokens gets log-prob -inf, as transformers' ``no_repeat_ngram_size``
(whose n-grams also include the start token; here only generated tokens).

Output convention (both): the generated tokens *excluding* the start token, EOS
kept, ``pad_id`` after EOS; rows that never emit EOS are cut at ``max_len``.

Padding rows of an eval batch (``valid_B`` False) count as finished before the
first step, i.e. as if they had emitted EOS at once: they never keep the loop
running and their output is all ``pad_id`` (beam scores 0).

Beam search scoring (GNMT / T5 / t5x length penalty)
    score = sum of token log-probs / ((5 + length) / 6) ** alpha
    with ``length`` counting the generated tokens including EOS. A hypothesis is
    finished when it emits EOS or reaches ``max_len`` tokens (then scored with
    length ``max_len``, no EOS). Finished hypotheses are kept in their own
    top-K set, separate from the K alive beams. As in fairseq (t5x admits the
    best 2K instead), an EOS extension can finish only if it ranks among the K
    best extensions of its step, i.e. only if it would have been kept as a beam;
    with K = 1 and alpha = 0 beam search is then exactly greedy decoding.

    Early stopping: a row is done when its K-th best finished score is at least
    the best score any alive beam can still reach. Log-probs only fall as a
    beam grows, and for alpha >= 0 the penalty is largest at ``max_len``, so
    that bound is ``best_alive_logprob / lp(max_len)`` (for alpha < 0 the
    current length's penalty is the larger one; we use the max of the two).
    The rule is exact: stopping never changes the result.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from alfsum_jax.models.interface import DECODER_START_ID, EOS_ID, PAD_ID

StepFn = Callable[[jax.Array, Any, jax.Array], tuple[jax.Array, Any]]

NEG_INF = -1.0e9  # finite, so sums and comparisons never produce NaN


def _valid_or_all(valid_B: jax.Array | None, batch_size: int) -> jax.Array:
  if valid_B is None:
    return jnp.ones((batch_size,), dtype=bool)
  return jnp.asarray(valid_B).astype(bool)


# ------------------------------------------------------------------------ repetition


def repeated_ngram_mask(seq_NxT: jax.Array, step: jax.Array, n: int, vocab_size: int) -> jax.Array:
  """bool [N, V]: tokens that would repeat an n-gram of ``seq_NxT[:, :step]`` if put at ``step``."""
  rows, max_len = seq_NxT.shape
  starts = max_len - n + 1
  if n <= 0 or starts <= 0:
    return jnp.zeros((rows, vocab_size), dtype=bool)
  windows_NxJxn = jnp.stack([seq_NxT[:, i : i + starts] for i in range(n)], axis=-1)
  # the n-1 newest tokens (clamped slice; the validity test below covers step < n - 1)
  last_Nxm = jax.lax.dynamic_slice_in_dim(seq_NxT, jnp.maximum(step - (n - 1), 0), n - 1, axis=1)
  complete_J = jnp.arange(starts) <= step - n  # n-grams that end before ``step``
  match_NxJ = (
    jnp.all(windows_NxJxn[..., : n - 1] == last_Nxm[:, None, :], axis=-1) & complete_J[None, :]
  )
  banned_NxJ = windows_NxJxn[..., n - 1]
  return (
    jnp.zeros((rows, vocab_size), dtype=bool)
    .at[jnp.arange(rows)[:, None], banned_NxJ]
    .max(match_NxJ)
  )


# --------------------------------------------------------------- exact selections


def argmax_last(x_NxV: jax.Array) -> jax.Array:
  """``jnp.argmax(x, -1)`` (int32, the first index of the maximum) as two plain reductions.

  XLA:CPU runs argmax as one (value, index) variadic reduction, ~1.8x slower
  here than a max followed by a min over the indices where it is reached.
  A row with NaN (no index reaches the max) gives the last index.
  """
  vocab = x_NxV.shape[-1]
  max_Nx1 = jnp.max(x_NxV, axis=-1, keepdims=True)
  idx_NxV = jnp.where(x_NxV == max_Nx1, jnp.arange(vocab, dtype=jnp.int32), vocab - 1)
  return jnp.min(idx_NxV, axis=-1)


def top_k_last(x_NxM: jax.Array, k: int, chunk: int = 256) -> tuple[jax.Array, jax.Array]:
  """``jax.lax.top_k(x, k)`` along the last axis, exactly, via chunk maxima.

  The row is cut into chunks of ``chunk`` elements. Order the elements by
  (value descending, index ascending), as top_k does; the best element of
  a chunk is at least as good as every other element of the chunk, so the
  chunks holding the k best elements are among the k chunks with the best
  maxima (chunk order = order of their best elements, ties to the lower
  chunk). top_k over those k chunks, kept in index order, then gives the
  same values and indices as top_k over the row, ties included. On beam
  search's [B, K*V] candidates (B=32, K=4, V=32128) this took 1.6 ms
  against 11 ms for XLA:CPU's TopK over the whole rows.
  """
  rows, width = x_NxM.shape
  num_chunks = -(-width // chunk)
  if num_chunks <= 2 * k:
    return jax.lax.top_k(x_NxM, k)
  pad = num_chunks * chunk - width
  if pad:  # -inf after the row: worse than any real element, ties go to the lower index
    x_NxM = jnp.pad(x_NxM, ((0, 0), (0, pad)), constant_values=-jnp.inf)
  x_NxCxS = x_NxM.reshape(rows, num_chunks, chunk)
  _, chunk_idx_Nxk = jax.lax.top_k(jnp.max(x_NxCxS, axis=-1), k)
  chunk_idx_Nxk = jnp.sort(chunk_idx_Nxk, axis=-1)
  picked_NxkxS = jnp.take_along_axis(x_NxCxS, chunk_idx_Nxk[:, :, None], axis=1)
  values_Nxk, pos_Nxk = jax.lax.top_k(picked_NxkxS.reshape(rows, k * chunk), k)
  idx_Nxk = jnp.take_along_axis(chunk_idx_Nxk, pos_Nxk // chunk, axis=1) * chunk + pos_Nxk % chunk
  return values_Nxk, idx_Nxk.astype(jnp.int32)


# ------------------------------------------------------------------------ greedy


def greedy_decode(
  step_fn: StepFn,
  state: Any,
  *,
  batch_size: int,
  max_len: int,
  eos_id: int = EOS_ID,
  start_id: int = DECODER_START_ID,
  pad_id: int = PAD_ID,
  valid_B: jax.Array | None = None,
  no_repeat_ngram: int = 0,
) -> jax.Array:
  """Argmax decoding; returns tokens_BxT (int32, T = max_len)."""
  tokens_BxT = jnp.full((batch_size, max_len), pad_id, dtype=jnp.int32)
  prev_B = jnp.full((batch_size,), start_id, dtype=jnp.int32)
  finished_B = ~_valid_or_all(valid_B, batch_size)

  def cond(carry):
    step, _, _, finished_B, _ = carry
    return (step < max_len) & ~jnp.all(finished_B)

  def body(carry):
    step, tokens_BxT, prev_B, finished_B, state = carry
    logits_BxV, state = step_fn(prev_B, state, step)
    if no_repeat_ngram:
      banned_BxV = repeated_ngram_mask(tokens_BxT, step, no_repeat_ngram, logits_BxV.shape[-1])
      logits_BxV = jnp.where(banned_BxV, NEG_INF, logits_BxV)
    next_B = argmax_last(logits_BxV)
    next_B = jnp.where(finished_B, pad_id, next_B)
    tokens_BxT = tokens_BxT.at[:, step].set(next_B)
    finished_B = finished_B | (next_B == eos_id)
    return step + 1, tokens_BxT, next_B, finished_B, state

  carry = (jnp.int32(0), tokens_BxT, prev_B, finished_B, state)
  return jax.lax.while_loop(cond, body, carry)[1]


# ------------------------------------------------------------------- beam search


def length_penalty_factor(length: jax.Array | int, alpha: float) -> jax.Array:
  """GNMT length penalty ((5 + length) / 6) ** alpha, as used by T5 / t5x."""
  return ((5.0 + jnp.asarray(length, jnp.float32)) / 6.0) ** alpha


def tile_beams(tree: Any, beam_size: int, keep: Callable[[tuple], bool] | None = None) -> Any:
  """[B, ...] leaves -> [B*K, ...], row b*K + k being beam k of example b.

  Leaves whose key path satisfies ``keep`` stay [B, ...] (state the model
  shares across an example's beams, see models.interface).
  """

  def tile(path, x):
    if keep is not None and keep(path):
      return x
    return jnp.repeat(x, beam_size, axis=0)

  return jax.tree_util.tree_map_with_path(tile, tree)


def gather_beams(
  tree: Any, beam_idx_BxK: jax.Array, invariant: Callable[[tuple], bool] | None = None
) -> Any:
  """Reorder [B*K, ...] leaves so that beam k of example b is old beam beam_idx[b, k].

  Leaves whose key path satisfies ``invariant`` are returned as they are:
  for state that is the same for every beam of an example (the encoder
  output, cross-attention keys and values) the gather, which only moves
  rows within an example, would copy it to itself.
  """
  batch_size, beam_size = beam_idx_BxK.shape
  offsets_Bx1 = jnp.arange(batch_size, dtype=jnp.int32)[:, None] * beam_size
  flat_idx = (offsets_Bx1 + beam_idx_BxK).reshape(-1)

  def gather(path, x):
    if invariant is not None and invariant(path):
      return x
    # In bounds by construction; the default mode='fill' adds a select over every element.
    return x.at[flat_idx].get(mode="promise_in_bounds")

  return jax.tree_util.tree_map_with_path(gather, tree)


def cache_keys_state(module, attribute: str) -> Callable[[tuple], bool]:
  """A key-path predicate: cache leaves under the keys the model lists in ``attribute``."""
  cache_keys = frozenset(getattr(module, attribute, ()))

  def under(path: tuple) -> bool:
    keys = [getattr(p, "key", None) for p in path]
    return keys[:1] == ["cache"] and any(k in cache_keys for k in keys)

  return under


def beam_invariant_state(module) -> Callable[[tuple], bool]:
  """``invariant`` for decode_batch's {'encoded', 'cache'} state (see gather_beams).

  ``encoded`` never changes while decoding; in ``cache``, the leaves under the
  keys the model lists in ``beam_invariant_cache_keys`` (models.interface).
  """
  in_cache = cache_keys_state(module, "beam_invariant_cache_keys")

  def invariant(path: tuple) -> bool:
    return getattr(path[0], "key", None) == "encoded" or in_cache(path)

  return invariant


def _take_BxK(x_BxN: jax.Array, idx_BxK: jax.Array) -> jax.Array:
  """Gather along axis 1 of a [B, N, ...] array."""
  idx = idx_BxK.reshape(idx_BxK.shape + (1,) * (x_BxN.ndim - 2))
  return jnp.take_along_axis(x_BxN, idx, axis=1)


def _expand(alive_logp_BxK, alive_seq_BxKxT, logits_BKxV, step, no_repeat_ngram=0):
  """All K*V one-token extensions, cut to the best 2K by log-prob.

  2K suffices: at most K of them (one per beam) end in EOS, so at least K
  non-EOS candidates remain to refill the alive set.
  """
  batch_size, beam_size, _ = alive_seq_BxKxT.shape
  logp_BKxV = jax.nn.log_softmax(logits_BKxV.astype(jnp.float32), axis=-1)
  vocab_size = logp_BKxV.shape[-1]
  if no_repeat_ngram:
    banned_BKxV = repeated_ngram_mask(
      alive_seq_BxKxT.reshape(batch_size * beam_size, -1), step, no_repeat_ngram, vocab_size
    )
    logp_BKxV = jnp.where(banned_BKxV, NEG_INF, logp_BKxV)
  cand_BxKV = (
    alive_logp_BxK[:, :, None] + logp_BKxV.reshape(batch_size, beam_size, vocab_size)
  ).reshape(batch_size, beam_size * vocab_size)
  num_cand = min(2 * beam_size, beam_size * vocab_size)
  cand_logp_BxC, flat_idx_BxC = top_k_last(cand_BxKV, num_cand)
  cand_beam_BxC = (flat_idx_BxC // vocab_size).astype(jnp.int32)
  cand_tok_BxC = (flat_idx_BxC % vocab_size).astype(jnp.int32)
  cand_seq_BxCxT = _take_BxK(alive_seq_BxKxT, cand_beam_BxC)
  cand_seq_BxCxT = jax.lax.dynamic_update_slice_in_dim(
    cand_seq_BxCxT, cand_tok_BxC[:, :, None], step, axis=2
  )
  return cand_logp_BxC, cand_beam_BxC, cand_tok_BxC, cand_seq_BxCxT


def _top_k_merge(scores_BxN, seq_BxNxT, k):
  top_scores_BxK, idx_BxK = jax.lax.top_k(scores_BxN, k)
  return top_scores_BxK, _take_BxK(seq_BxNxT, idx_BxK), idx_BxK


def beam_search(
  step_fn: StepFn,
  state: Any,
  *,
  batch_size: int,
  beam_size: int,
  max_len: int,
  eos_id: int = EOS_ID,
  start_id: int = DECODER_START_ID,
  pad_id: int = PAD_ID,
  length_penalty: float = 0.6,
  valid_B: jax.Array | None = None,
  invariant: Callable[[tuple], bool] | None = None,
  share_invariant: bool = False,
  addressed: Callable[[tuple], bool] | None = None,
  no_repeat_ngram: int = 0,
) -> tuple[jax.Array, jax.Array]:
  """Beam search; returns (tokens_BxKxT int32, scores_BxK float32), best first.

  ``state`` leaves are [B, ...]; they are tiled to [B*K, ...] and gathered by
  parent beam after every step. Scores are length-penalised log-probs (see
  module doc) with alpha = ``length_penalty``; ``invariant`` marks state leaves
  that are the same for all beams of an example (not gathered, see
  :func:`gather_beams`), and with ``share_invariant`` those are not tiled
  either (``step_fn`` gets them as [B, ...]); leaves that satisfy
  ``addressed`` (only with sharing) are tiled but never reordered, the
  model reading them through state it reorders itself (models.interface;
  a model that declares such leaves reads them that way whenever its
  state is shared, so sharing without passing them here is wrong for it:
  ``decode_batch`` passes both from the model's declarations);
  slots with no real hypothesis
  (K larger than the number of possible sequences) get a score near NEG_INF.
  """
  K, T = beam_size, max_len
  valid_B = _valid_or_all(valid_B, batch_size)
  lp_max = jnp.maximum(
    length_penalty_factor(1, length_penalty), length_penalty_factor(T, length_penalty)
  )

  # Only beam 0 is live at the start, so the K identical copies do not
  # produce K duplicate hypotheses.
  first_beam_1xK = jnp.where(jnp.arange(K) == 0, 0.0, NEG_INF)[None, :]
  alive_logp_BxK = jnp.where(valid_B[:, None], first_beam_1xK, NEG_INF).astype(jnp.float32)
  alive_seq_BxKxT = jnp.full((batch_size, K, T), pad_id, dtype=jnp.int32)
  # Padding rows start with K finished empty hypotheses of score 0, which no
  # real candidate (score < 0) can beat, so they are done from the start.
  fin_score_BxK = jnp.broadcast_to(
    jnp.where(valid_B[:, None], NEG_INF, 0.0), (batch_size, K)
  ).astype(jnp.float32)
  fin_seq_BxKxT = jnp.full((batch_size, K, T), pad_id, dtype=jnp.int32)
  prev_BK = jnp.full((batch_size * K,), start_id, dtype=jnp.int32)
  if share_invariant and invariant is None:
    raise ValueError("share_invariant needs `invariant` to say which state leaves are shared")
  if addressed is not None and not share_invariant:
    raise ValueError("`addressed` state is only read correctly with share_invariant=True")
  state = tile_beams(state, K, invariant if share_invariant else None)
  not_gathered = invariant
  if addressed is not None:
    not_gathered = lambda path: invariant(path) or addressed(path)

  def row_done(alive_logp_BxK, fin_score_BxK):
    best_reachable_B = jnp.max(alive_logp_BxK, axis=1) / lp_max
    return (fin_score_BxK[:, -1] >= best_reachable_B) | ~valid_B

  def cond(carry):
    step, alive_logp_BxK, _, fin_score_BxK, _, _, _ = carry
    return (step < T) & ~jnp.all(row_done(alive_logp_BxK, fin_score_BxK))

  def body(carry):
    step, alive_logp_BxK, alive_seq_BxKxT, fin_score_BxK, fin_seq_BxKxT, prev_BK, state = carry
    logits_BKxV, state = step_fn(prev_BK, state, step)
    cand_logp_BxC, cand_beam_BxC, cand_tok_BxC, cand_seq_BxCxT = _expand(
      alive_logp_BxK, alive_seq_BxKxT, logits_BKxV, step, no_repeat_ngram
    )

    # Finished set: EOS candidates among the K best (or any candidate at the
    # last step), length-penalised, merged with the previous finished top-K.
    in_top_k_1xC = (jnp.arange(cand_tok_BxC.shape[1]) < K)[None, :]
    ends_BxC = ((cand_tok_BxC == eos_id) & in_top_k_1xC) | (step == T - 1)
    new_fin_BxC = jnp.where(
      ends_BxC, cand_logp_BxC / length_penalty_factor(step + 1, length_penalty), NEG_INF
    )
    fin_score_BxK, fin_seq_BxKxT, _ = _top_k_merge(
      jnp.concatenate([fin_score_BxK, new_fin_BxC], axis=1),
      jnp.concatenate([fin_seq_BxKxT, cand_seq_BxCxT], axis=1),
      K,
    )

    # Alive set: the best K non-EOS candidates; the state follows its parents.
    alive_cand_BxC = jnp.where(cand_tok_BxC == eos_id, NEG_INF, cand_logp_BxC)
    alive_logp_BxK, alive_seq_BxKxT, pick_BxK = _top_k_merge(alive_cand_BxC, cand_seq_BxCxT, K)
    state = gather_beams(state, _take_BxK(cand_beam_BxC, pick_BxK), not_gathered)
    prev_BK = _take_BxK(cand_tok_BxC, pick_BxK).reshape(-1)
    return (step + 1, alive_logp_BxK, alive_seq_BxKxT, fin_score_BxK, fin_seq_BxKxT, prev_BK, state)

  carry = (
    jnp.int32(0),
    alive_logp_BxK,
    alive_seq_BxKxT,
    fin_score_BxK,
    fin_seq_BxKxT,
    prev_BK,
    state,
  )
  carry = jax.lax.while_loop(cond, body, carry)
  fin_score_BxK, fin_seq_BxKxT = carry[3], carry[4]
  fin_seq_BxKxT = jnp.where(valid_B[:, None, None], fin_seq_BxKxT, pad_id)
  return fin_seq_BxKxT, fin_score_BxK


# ----------------------------------------------------------------------- models


def decode_batch(
  module,
  variables,
  batch: dict,
  *,
  max_len: int,
  beam_size: int = 1,
  length_penalty: float = 0.6,
  no_repeat_ngram: int = 0,
) -> jax.Array:
  """Decode a batch with a model implementing ``models.interface``.

  Encodes once, then drives ``decode_step`` with state = {'encoded', 'cache'}.
  ``beam_size == 1`` is greedy; otherwise the best beam is returned. Padding
  rows (``batch['example_valid']`` False) come back all PAD. Returns
  tokens_BxT (int32, T = max_len). Jit with ``module``, ``max_len`` and
  ``beam_size`` bound (e.g. by functools.partial).
  """
  encoded = module.apply(variables, batch, method=module.encode)
  cache = module.apply(variables, encoded, max_len, method=module.init_cache)
  batch_size = jax.tree_util.tree_leaves(encoded)[0].shape[0]
  valid_B = batch.get("example_valid")

  def step_fn(tokens_B, state, step):
    logits_BxV, cache = module.apply(
      variables, state["encoded"], state["cache"], tokens_B, step, method=module.decode_step
    )
    return logits_BxV, {"encoded": state["encoded"], "cache": cache}

  state = {"encoded": encoded, "cache": cache}
  if beam_size == 1:
    return greedy_decode(
      step_fn,
      state,
      batch_size=batch_size,
      max_len=max_len,
      valid_B=valid_B,
      no_repeat_ngram=no_repeat_ngram,
    )
  share = bool(getattr(module, "beam_shares_invariant_state", False))
  tokens_BxKxT, _ = beam_search(
    step_fn,
    state,
    batch_size=batch_size,
    beam_size=beam_size,
    max_len=max_len,
    length_penalty=length_penalty,
    valid_B=valid_B,
    invariant=beam_invariant_state(module),
    share_invariant=share,
    addressed=cache_keys_state(module, "beam_addressed_cache_keys") if share else None,
    no_repeat_ngram=no_repeat_ngram,
  )
  return tokens_BxKxT[:, 0]
