r"""Greedy and beam-search decoding as ``jax.lax.while_loop``\ s, for any model.

Both searches drive ``step_fn(tokens_N, state, step) -> (logits_NxV, state)``:
``tokens_N`` is each row's previous token (the start token at step 0), ``step``
its traced int32 position, ``state`` any pytree. :func:`decode_batch` builds
``step_fn`` and ``state`` from a model (:mod:`alfsum_jax.models.interface`) and
lays the state out as the model's :class:`~alfsum_jax.models.interface.BeamLayout`
says. With a static output buffer the loops jit once per shape and stop as soon
as every row is done.

Outputs are the generated tokens without the start token, EOS kept, ``pad_id``
after it; rows that never emit EOS are cut at ``max_len``. Eval padding rows
(``valid_B`` False) count as finished before the first step: they never keep the
loop running and come back all ``pad_id``. ``no_repeat_ngram = n > 0`` gives a
token that would repeat an n-gram of the generated tokens log-prob -inf (as
transformers' ``no_repeat_ngram_size``, whose n-grams also include the start
token).

Beam search scores a hypothesis as ``sum log p / ((5 + length) / 6) ** alpha``
(GNMT / t5x), ``length`` counting EOS. Finished hypotheses are a top-K set apart
from the K alive beams; as in fairseq, an EOS extension finishes only if it is
among the K best extensions of its step, so K = 1 with alpha = 0 is exactly
greedy. A row stops when its K-th finished score reaches the best score an alive
beam can still get (log-probs only fall, so the bound is exact).

Minimum-Bayes-risk decoding (``mbr_samples = N > 0``): :func:`decode_candidates`
returns, per example, the usual output (greedy or the best beam) followed by N
ancestral samples (epsilon sampling: tokens of probability below ``epsilon`` are
never drawn, the most likely one always may be). The caller keeps the candidate
with the highest expected utility against the samples
(:func:`alfsum_jax.metrics.mbr_choose`); with ``retrieved = K`` the train
annotations of the K trajectories nearest in input words are hypotheses too
(:mod:`alfsum_jax.retrieval`), judged against the samples, against those
annotations (``mbr_references = 'retrieved'``: people's phrasings of similar
plans) or against both (``mbr_sample_weight`` of the expectation over the
samples, the rest over the annotations). Each row's random stream is a function
of ``seed`` and of that row's inputs alone, so an example gets the same samples
in any batch, at any position. With ``mbr_likelihood = lam > 0`` the model also
judges every candidate, its own and the retrieved ones alike: each candidate's
expected utility gains ``lam * log p(candidate | input) / length ** alpha``
(``mbr_likelihood_alpha``; :func:`candidate_log_probs` gives the log-probabilities,
teacher-forced, without the sampler's epsilon cut).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from alfsum_jax import backends
from alfsum_jax.contract import DECODER_START_ID, EOS_ID, PAD_ID
from alfsum_jax.data.views import RETRIEVALS
from alfsum_jax.models import interface
from alfsum_jax.models.interface import BeamLayout, beam_layout

StepFn = Callable[[jax.Array, Any, jax.Array], tuple[jax.Array, Any]]
TopK = Callable[[jax.Array, int], tuple[jax.Array, jax.Array]]

NEG_INF = -1.0e9  # finite, so sums and comparisons never produce NaN
_DEFAULT_SAMPLE_WEIGHT = 0.5  # DecodeSettings.mbr_sample_weight's default: an even split
_DEFAULT_LIKELIHOOD_ALPHA = 0.5  # DecodeSettings.mbr_likelihood_alpha's default


@dataclasses.dataclass(frozen=True)
class DecodeSettings:
  """How to decode: the one definition that eval, predict and pipeline read.

  ``kernels`` names a kernel set (:data:`alfsum_jax.backends.KERNEL_SETS`): it
  picks :func:`top_k_last` or ``lax.top_k``, :func:`argmax_last` or
  ``jnp.argmax``; all give the same tokens.
  """

  max_len: int
  beam_size: int = 1
  length_penalty: float = 0.6
  no_repeat_ngram: int = 0
  kernels: str = "xla"
  mbr_samples: int = 0
  epsilon: float = 0.02
  temperature: float = 1.0
  mbr_utility: str = "rougeL"
  retrieved: int = 0
  mbr_references: str = "samples"
  mbr_sample_weight: float = _DEFAULT_SAMPLE_WEIGHT
  # how the retrieved references are found ('': as the run's data.retrieval; views.RETRIEVALS)
  # and weighed: each by its trajectory's overlap to this power (0: all alike)
  retrieval: str = ""
  retrieved_sharpness: float = 0.0
  # the model's own judgement in MBR's choice: lam * log p(candidate) / length ** alpha
  # joins each candidate's expected utility (0: the expected utility alone)
  mbr_likelihood: float = 0.0
  mbr_likelihood_alpha: float = _DEFAULT_LIKELIHOOD_ALPHA
  seed: int = 0

  def __post_init__(self):
    if self.max_len < 1 or self.beam_size < 1 or self.no_repeat_ngram < 0:
      raise ValueError(f"decode settings out of range: {self}")
    if self.mbr_samples < 0 or not 0.0 <= self.epsilon < 1.0 or not self.temperature > 0.0:
      raise ValueError(
        f"decode settings out of range: mbr_samples {self.mbr_samples} (>= 0), epsilon "
        f"{self.epsilon} (in [0, 1)), temperature {self.temperature} (> 0)"
      )
    if self.retrieved < 0 or (self.retrieved and not self.mbr_samples):
      raise ValueError(
        f"decode.retrieved {self.retrieved}: expected 0, or K > 0 with decode.mbr_samples > 0 "
        f"(retrieved hypotheses join the candidates of MBR decoding; got mbr_samples "
        f"{self.mbr_samples})"
      )
    if self.mbr_references not in MBR_REFERENCES or (
      self.mbr_references != "samples" and not self.retrieved
    ):
      raise ValueError(
        f"decode.mbr_references {self.mbr_references!r}: expected one of {list(MBR_REFERENCES)}"
        f" ('retrieved' and 'both' need decode.retrieved > 0, got {self.retrieved})"
      )
    if not 0.0 <= self.mbr_sample_weight <= 1.0:
      raise ValueError(
        f"decode.mbr_sample_weight {self.mbr_sample_weight}: expected a share in [0, 1] (how much"
        f" of the expectation, with mbr_references 'both', is over the model's samples)"
      )
    if self.mbr_sample_weight != _DEFAULT_SAMPLE_WEIGHT and self.mbr_references != "both":
      raise ValueError(
        f"decode.mbr_sample_weight {self.mbr_sample_weight} is read only with decode."
        f"mbr_references 'both' (got {self.mbr_references!r}): set mbr_references=both, or "
        f"leave the weight at {_DEFAULT_SAMPLE_WEIGHT}"
      )
    if self.retrieval not in ("", *RETRIEVALS):
      raise ValueError(
        f"decode.retrieval {self.retrieval!r}: expected '' (the run's data.retrieval) or one of "
        f"{list(RETRIEVALS)}"
      )
    if self.retrieved_sharpness < 0 or (
      self.retrieved_sharpness and self.mbr_references not in ("retrieved", "both")
    ):
      raise ValueError(
        f"decode.retrieved_sharpness {self.retrieved_sharpness}: expected 0, or a power > 0 "
        f"with decode.mbr_references 'retrieved' or 'both' (it weighs the retrieved references;"
        f" got {self.mbr_references!r})"
      )
    if self.mbr_likelihood < 0 or (self.mbr_likelihood and not self.mbr_samples):
      raise ValueError(
        f"decode.mbr_likelihood {self.mbr_likelihood}: expected 0, or a weight > 0 with "
        f"decode.mbr_samples > 0 (it adds the model's log-probability of each MBR candidate to "
        f"its expected utility; got mbr_samples {self.mbr_samples})"
      )
    if not 0.0 <= self.mbr_likelihood_alpha <= 2.0 or (
      self.mbr_likelihood_alpha != _DEFAULT_LIKELIHOOD_ALPHA and not self.mbr_likelihood
    ):
      raise ValueError(
        f"decode.mbr_likelihood_alpha {self.mbr_likelihood_alpha}: expected a length exponent "
        f"in [0, 2], read only with decode.mbr_likelihood > 0 (got {self.mbr_likelihood}); "
        f"leave it at {_DEFAULT_LIKELIHOOD_ALPHA} otherwise"
      )
    if self.mbr_utility not in MBR_UTILITIES:
      raise ValueError(
        f"decode.mbr_utility {self.mbr_utility!r}: expected one of {list(MBR_UTILITIES)}"
      )
    backends.kernel_set(self.kernels)  # validates

  @classmethod
  def from_config(
    cls, decode: ml_collections.ConfigDict, target_buckets, kernels: str, **overrides
  ) -> DecodeSettings:
    """The config's ``decode`` block; ``max_len`` 0 means the largest target bucket.

    ``overrides`` with a value of None are ignored (an eval entry that does not
    set a field keeps the run's setting).
    """
    values = {
      "max_len": decode.get("max_len") or max(target_buckets),
      "beam_size": decode.get("beam_size", 1),
      "length_penalty": decode.get("length_penalty", 0.6),
      "no_repeat_ngram": decode.get("no_repeat_ngram", 0),
      "kernels": kernels,
      **{k: decode[k] for k in _MBR_FIELDS if k in decode},
    }
    values.update({k: v for k, v in overrides.items() if v is not None})
    return cls(**values)

  def as_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @property
  def tag(self) -> str:
    """A file-name part that tells decodes apart: ``greedy``, ``beam4_lp0.6``, ``..._norep3``."""
    tag = "greedy" if self.beam_size == 1 else f"beam{self.beam_size}_lp{self.length_penalty:g}"
    tag += f"_norep{self.no_repeat_ngram}" if self.no_repeat_ngram else ""
    if self.mbr_samples:
      tag += f"_mbr{self.mbr_samples}_eps{self.epsilon:g}"
      tag += f"_t{self.temperature:g}" if self.temperature != 1.0 else ""
      tag += f"_{self.mbr_utility}" if self.mbr_utility != "rougeL" else ""
      tag += f"_ret{self.retrieved}" if self.retrieved else ""
      tag += f"_vs{self.mbr_references}" if self.mbr_references != "samples" else ""
      if self.mbr_references == "both" and self.mbr_sample_weight != 0.5:
        tag += f"_sw{self.mbr_sample_weight:g}"
      tag += f"_by{self.retrieval}" if self.retrieval and self.retrieved else ""
      tag += f"_sh{self.retrieved_sharpness:g}" if self.retrieved_sharpness else ""
      tag += f"_lik{self.mbr_likelihood:g}" if self.mbr_likelihood else ""
      if self.mbr_likelihood and self.mbr_likelihood_alpha != _DEFAULT_LIKELIHOOD_ALPHA:
        tag += f"_la{self.mbr_likelihood_alpha:g}"
      tag += f"_seed{self.seed}" if self.seed else ""
    return tag


# Utilities MBR can maximise (alfsum_jax.metrics.mbr_choose computes them).
MBR_UTILITIES = ("rougeL", "rouge1", "rouge2")
# What MBR's expectation is over: the model's samples, the retrieved train annotations, or both.
MBR_REFERENCES = ("samples", "retrieved", "both")
_MBR_FIELDS = (
  "mbr_samples", "epsilon", "temperature", "mbr_utility", "retrieved", "mbr_references",
  "mbr_sample_weight", "retrieval", "retrieved_sharpness", "mbr_likelihood",
  "mbr_likelihood_alpha", "seed",
)  # fmt: skip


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

  The CPU kernel choice: XLA:CPU runs ``argmax`` as one variadic (value,
  index) reduction, slower than two plain ones (docs/PERFORMANCE.md).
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
  same values and indices as top_k over the row, ties included. The CPU
  kernel choice for beam search's [B, K*V] candidates (docs/PERFORMANCE.md).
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


# ------------------------------------------------------------------- greedy and sampling


def _token_loop(
  step_fn: StepFn,
  state: Any,
  choose: Callable[[jax.Array, jax.Array], jax.Array],
  *,
  num_rows: int,
  max_len: int,
  eos_id: int,
  start_id: int,
  pad_id: int,
  valid_N: jax.Array | None,
  no_repeat_ngram: int,
) -> jax.Array:
  """One token per row and step, ``choose(logits_NxV, step)``, until every row has EOS -> tokens_NxT.

  Repeated n-grams are banned before ``choose`` sees the logits; finished rows get ``pad_id``.
  """
  tokens_NxT = jnp.full((num_rows, max_len), pad_id, dtype=jnp.int32)
  prev_N = jnp.full((num_rows,), start_id, dtype=jnp.int32)
  finished_N = ~_valid_or_all(valid_N, num_rows)

  def cond(carry):
    step, _, _, finished_N, _ = carry
    return (step < max_len) & ~jnp.all(finished_N)

  def body(carry):
    step, tokens_NxT, prev_N, finished_N, state = carry
    logits_NxV, state = step_fn(prev_N, state, step)
    if no_repeat_ngram:
      banned_NxV = repeated_ngram_mask(tokens_NxT, step, no_repeat_ngram, logits_NxV.shape[-1])
      logits_NxV = jnp.where(banned_NxV, NEG_INF, logits_NxV)
    next_N = choose(logits_NxV, step).astype(jnp.int32)
    next_N = jnp.where(finished_N, pad_id, next_N)
    tokens_NxT = tokens_NxT.at[:, step].set(next_N)
    finished_N = finished_N | (next_N == eos_id)
    return step + 1, tokens_NxT, next_N, finished_N, state

  carry = (jnp.int32(0), tokens_NxT, prev_N, finished_N, state)
  return jax.lax.while_loop(cond, body, carry)[1]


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
  argmax: Callable[[jax.Array], jax.Array] = argmax_last,
) -> jax.Array:
  """Argmax decoding; returns tokens_BxT (int32, T = max_len)."""
  return _token_loop(
    step_fn, state, lambda logits_BxV, _: argmax(logits_BxV), num_rows=batch_size,
    max_len=max_len, eos_id=eos_id, start_id=start_id, pad_id=pad_id, valid_N=valid_B,
    no_repeat_ngram=no_repeat_ngram,
  )  # fmt: skip


def sample_decode(
  step_fn: StepFn,
  state: Any,
  keys_N: jax.Array,
  *,
  max_len: int,
  temperature: float = 1.0,
  epsilon: float = 0.0,
  eos_id: int = EOS_ID,
  start_id: int = DECODER_START_ID,
  pad_id: int = PAD_ID,
  valid_N: jax.Array | None = None,
  no_repeat_ngram: int = 0,
) -> jax.Array:
  """Ancestral sampling, one stream per row (``keys_N``: one PRNG key each) -> tokens_NxT.

  ``epsilon > 0`` truncates: a token whose probability is below it is never
  drawn (the most likely token stays allowed, so no row is left without one).
  """
  draw = jax.vmap(jax.random.categorical)
  fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))

  def choose(logits_NxV, step):
    logits_NxV = logits_NxV.astype(jnp.float32) / temperature
    if epsilon > 0.0:
      logp_NxV = jax.nn.log_softmax(logits_NxV, axis=-1)
      best_NxV = logits_NxV >= jnp.max(logits_NxV, axis=-1, keepdims=True)
      keep_NxV = (logp_NxV >= jnp.log(epsilon)) | best_NxV
      logits_NxV = jnp.where(keep_NxV, logits_NxV, NEG_INF)
    return draw(fold(keys_N, step), logits_NxV)

  return _token_loop(
    step_fn, state, choose, num_rows=keys_N.shape[0], max_len=max_len, eos_id=eos_id,
    start_id=start_id, pad_id=pad_id, valid_N=valid_N, no_repeat_ngram=no_repeat_ngram,
  )  # fmt: skip


def row_fingerprints(batch: Mapping[str, Any]) -> jax.Array:
  """One int32 per row that depends only on that row's values (its own inputs)."""
  leaves = [x for x in jax.tree.leaves(dict(batch)) if jnp.ndim(x) >= 1]
  fingerprint_B = jnp.zeros((leaves[0].shape[0],), jnp.uint32)
  for x in leaves:
    x = jnp.asarray(x)
    x = x.reshape(x.shape[0], -1)
    if jnp.issubdtype(x.dtype, jnp.floating):
      x = jax.lax.bitcast_convert_type(x.astype(jnp.float32), jnp.uint32)
    weights = jnp.arange(1, x.shape[1] + 1, dtype=jnp.uint32) * jnp.uint32(2654435761)
    fingerprint_B = fingerprint_B * jnp.uint32(31) + jnp.sum(x.astype(jnp.uint32) * weights, 1)
  return jax.lax.bitcast_convert_type(fingerprint_B, jnp.int32)


# ------------------------------------------------------------------- beam search


def length_penalty_factor(length: jax.Array | int, alpha: float) -> jax.Array:
  """GNMT length penalty ((5 + length) / 6) ** alpha, as used by T5 / t5x."""
  return ((5.0 + jnp.asarray(length, jnp.float32)) / 6.0) ** alpha


def tile_beams(tree: Any, beam_size: int) -> Any:
  """[B, ...] leaves -> [B*K, ...], row b*K + k being beam k of example b."""
  return jax.tree.map(lambda x: jnp.repeat(x, beam_size, axis=0), tree)


def gather_beams(tree: Any, flat_idx_N: jax.Array) -> Any:
  """Rows ``flat_idx_N`` of every [B*K, ...] leaf (a beam takes its parent's state)."""
  # In bounds by construction; the default mode='fill' adds a select over every element.
  return jax.tree.map(lambda x: x.at[flat_idx_N].get(mode="promise_in_bounds"), tree)


def _take_BxK(x_BxN: jax.Array, idx_BxK: jax.Array) -> jax.Array:
  """Gather along axis 1 of a [B, N, ...] array."""
  idx = idx_BxK.reshape(idx_BxK.shape + (1,) * (x_BxN.ndim - 2))
  return jnp.take_along_axis(x_BxN, idx, axis=1)


def _expand(alive_logp_BxK, alive_seq_BxKxT, logits_BKxV, step, no_repeat_ngram, top_k):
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
  cand_logp_BxC, flat_idx_BxC = top_k(cand_BxKV, num_cand)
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
  reorder: Callable[[Any, jax.Array], Any] = gather_beams,
  no_repeat_ngram: int = 0,
  top_k: TopK = top_k_last,
) -> tuple[jax.Array, jax.Array]:
  """Beam search; returns (tokens_BxKxT int32, scores_BxK float32), best first.

  ``state`` already holds what ``step_fn`` reads for the B*K rows (row
  ``b * K + k`` is beam ``k`` of example ``b``); after every step
  ``reorder(state, flat_idx_N)`` gives each beam its parent's state (default:
  every leaf gathered by row). Slots with no real hypothesis (K larger than
  the number of possible sequences) score near NEG_INF.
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
  offsets_Bx1 = jnp.arange(batch_size, dtype=jnp.int32)[:, None] * K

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
      alive_logp_BxK, alive_seq_BxKxT, logits_BKxV, step, no_repeat_ngram, top_k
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
    parent_BxK = _take_BxK(cand_beam_BxC, pick_BxK)
    state = reorder(state, (offsets_Bx1 + parent_BxK).reshape(-1))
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


def _check_layout(layout: BeamLayout, cache: Any, module) -> None:
  keys = layout.cache_keys
  if keys is not None and (not isinstance(cache, Mapping) or set(cache) != keys):
    found = sorted(cache) if isinstance(cache, Mapping) else type(cache).__name__
    raise ValueError(
      f"{type(module).__name__} declares beam layout {layout.name}, whose cache has the keys "
      f"{sorted(keys)}; its init_cache returned {found}"
    )


def _reorder_beams_part(state: dict, flat_idx_N: jax.Array) -> dict:
  """Reorders only each member's ``cache['beams']`` (SHARED / ADDRESSED layouts)."""
  caches = tuple(dict(c, beams=gather_beams(c["beams"], flat_idx_N)) for c in state["cache"])
  return {"encoded": state["encoded"], "cache": caches}


def _start(module, variables, batch, max_len: int, num_beams: int) -> tuple[StepFn, dict]:
  """``(step_fn, state)`` of one model or of an ensemble (a tuple of one module's variables).

  The state holds each member's encoding and cache (tuples, one entry per member); the
  ensemble's logits are the log of its members' mean probabilities
  (:func:`alfsum_jax.models.interface.mix_log_probs`), one model's are its own.
  """
  models = interface.members(variables)
  encoded = tuple(module.apply(v, batch, method=module.encode) for v in models)
  cache = tuple(
    module.apply(v, e, max_len, num_beams, method=module.init_cache)
    for v, e in zip(models, encoded)
  )

  def step_fn(tokens_N, state, step):
    outs = [
      module.apply(v, e, c, tokens_N, step, num_beams, method=module.decode_step)
      for v, e, c in zip(models, state["encoded"], state["cache"])
    ]
    logits_NxV = interface.mix_log_probs([logits for logits, _ in outs])
    return logits_NxV, {"encoded": state["encoded"], "cache": tuple(c for _, c in outs)}

  return step_fn, {"encoded": encoded, "cache": cache}


def decode_batch(
  module, variables, batch: Mapping[str, Any], settings: DecodeSettings
) -> jax.Array:
  """Decodes a batch with a model of :mod:`alfsum_jax.models.interface` -> tokens_BxT.

  Encodes once, lays the decoder state out as the model's ``beam_layout``
  says, and runs greedy search (``beam_size`` 1) or beam search (the best
  beam). Padding rows (``batch['example_valid']`` False) come back all PAD.
  ``variables``: one model's, or an ensemble's tuple of several models of ``module``
  (each step then follows the mean of their next-token probabilities).
  Jit it with ``module`` and ``settings`` bound (``functools.partial``).
  """
  layout = beam_layout(module)
  beams = settings.beam_size
  chosen = backends.kernel_set(settings.kernels)
  num_beams = 1 if layout is BeamLayout.TILED else beams
  step_fn, state = _start(module, variables, batch, settings.max_len, num_beams)
  batch_size = jax.tree.leaves(state["encoded"])[0].shape[0]
  for cache in state["cache"]:
    _check_layout(layout, cache, module)
  valid_B = batch.get("example_valid")
  if beams == 1:
    return greedy_decode(
      step_fn,
      state,
      batch_size=batch_size,
      max_len=settings.max_len,
      valid_B=valid_B,
      no_repeat_ngram=settings.no_repeat_ngram,
      argmax=argmax_last if chosen["two_pass_argmax"] else functools.partial(jnp.argmax, axis=-1),
    )
  if layout is BeamLayout.TILED:
    state, reorder = tile_beams(state, beams), gather_beams
  else:
    reorder = _reorder_beams_part
  tokens_BxKxT, _ = beam_search(
    step_fn,
    state,
    batch_size=batch_size,
    beam_size=beams,
    max_len=settings.max_len,
    length_penalty=settings.length_penalty,
    valid_B=valid_B,
    reorder=reorder,
    no_repeat_ngram=settings.no_repeat_ngram,
    top_k=top_k_last if chosen["chunked_top_k"] else jax.lax.top_k,
  )
  return tokens_BxKxT[:, 0]


def decode_candidates(
  module, variables, batch: Mapping[str, Any], settings: DecodeSettings
) -> jax.Array:
  """MBR candidates -> tokens_BxCxT: candidate 0 is :func:`decode_batch`'s output
  (greedy or the best beam), candidates 1..N are ``settings.mbr_samples`` samples.

  The samples come from the batch repeated N times (row ``b * N + n`` is sample
  ``n`` of example ``b``), so any model layout works unchanged. Padding rows come
  back all PAD. Jit it with ``module`` and ``settings`` bound.
  """
  num = settings.mbr_samples
  if num < 1:
    raise ValueError("decode_candidates needs settings.mbr_samples >= 1")
  mode_BxT = decode_batch(module, variables, batch, settings)
  batch_size = mode_BxT.shape[0]
  rows = jax.tree.map(lambda x: jnp.repeat(x, num, axis=0), dict(batch))
  step_fn, state = _start(module, variables, rows, settings.max_len, 1)

  base = jax.random.PRNGKey(settings.seed)
  per_example_B = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(base, row_fingerprints(batch))
  keys_BN = jax.vmap(lambda k: jax.vmap(jax.random.fold_in, in_axes=(None, 0))(k, jnp.arange(num)))(
    per_example_B
  ).reshape(batch_size * num, *per_example_B.shape[1:])
  valid_B = _valid_or_all(batch.get("example_valid"), batch_size)
  samples_NxT = sample_decode(
    step_fn,
    state,
    keys_BN,
    max_len=settings.max_len,
    temperature=settings.temperature,
    epsilon=settings.epsilon,
    valid_N=jnp.repeat(valid_B, num),
    no_repeat_ngram=settings.no_repeat_ngram,
  )
  samples_BxNxT = samples_NxT.reshape(batch_size, num, settings.max_len)
  return jnp.concatenate([mode_BxT[:, None, :], samples_BxNxT], axis=1)


def candidate_log_probs(
  module, variables, batch: Mapping[str, Any], candidates_BxCxT: jax.Array
) -> tuple[jax.Array, jax.Array]:
  """``(log_prob_BxC, length_BxC)``: each candidate's teacher-forced log-probability
  given its example's input (float32, summed over its tokens up to and including its
  first EOS) and how many tokens that sum counts (0 for an all-PAD filler candidate).

  ``candidates_BxCxT``: C token sequences per example of ``batch``, each as decoding
  returns them (EOS-ended, PAD after; one never ended counts all of its T tokens).
  Encodes each example once; a model with a teacher-forced ``decode(encoded,
  decoder_input_tokens)`` (T5) scores each example's C candidates in one pass, any
  other model of :mod:`alfsum_jax.models.interface` through its cached decoder, the
  candidates laid out as beams. An ensemble is scored on the mean of its members'
  probabilities, as it decodes. Jit it with ``module`` bound.
  """
  batch_size, num, length = candidates_BxCxT.shape
  targets_BxCxT = candidates_BxCxT.astype(jnp.int32)
  is_eos = targets_BxCxT == EOS_ID
  ended_before = (jnp.cumsum(is_eos, axis=-1) - is_eos) > 0
  weights_BxCxT = ((targets_BxCxT != PAD_ID) & ~ended_before).astype(jnp.float32)
  start = jnp.full((batch_size, num, 1), DECODER_START_ID, jnp.int32)
  inputs_BxCxT = jnp.concatenate([start, targets_BxCxT[..., :-1]], axis=-1)
  if callable(getattr(module, "decode", None)):
    logp_BxCxT = _teacher_forced(module, variables, batch, inputs_BxCxT, targets_BxCxT)
  else:
    logp_BxCxT = _stepped(module, variables, batch, inputs_BxCxT, targets_BxCxT)
  return jnp.sum(logp_BxCxT * weights_BxCxT, axis=-1), weights_BxCxT.sum(-1)


def _teacher_forced(module, variables, batch, inputs_BxCxT, targets_BxCxT) -> jax.Array:
  """Token log-probs [B, C, T] from a model's one-pass ``decode(encoded, decoder_inputs)``,
  one example at a time (its C candidates' logits, not the whole batch's, are in memory)."""
  models = interface.members(variables)
  encoded = tuple(module.apply(v, batch, method=module.encode) for v in models)
  num = inputs_BxCxT.shape[1]

  def one(args):
    encoded_1, inputs_CxT, targets_CxT = args
    logits = [
      module.apply(v, tile_beams(jax.tree.map(lambda x: x[None], e), num), inputs_CxT,
                   method=module.decode)
      for v, e in zip(models, encoded_1)
    ]  # fmt: skip
    logp_CxTxV = jax.nn.log_softmax(interface.mix_log_probs(logits).astype(jnp.float32), axis=-1)
    return jnp.take_along_axis(logp_CxTxV, targets_CxT[..., None], axis=-1)[..., 0]

  return jax.lax.map(one, (encoded, inputs_BxCxT, targets_BxCxT))


def _stepped(module, variables, batch, inputs_BxCxT, targets_BxCxT) -> jax.Array:
  """Token log-probs [B, C, T] through the cached decoder, the candidates laid out as beam
  search lays out its beams (the model's ``beam_layout``): any model of the interface."""
  batch_size, num, length = inputs_BxCxT.shape
  layout = beam_layout(module)
  step_fn, state = _start(
    module, variables, batch, length, 1 if layout is BeamLayout.TILED else num
  )
  if layout is BeamLayout.TILED:
    state = tile_beams(state, num)  # row b * C + c: candidate c of example b

  def body(state, xs):
    tokens_N, target_N, step = xs
    logits_NxV, state = step_fn(tokens_N, state, step)
    logp_NxV = jax.nn.log_softmax(logits_NxV.astype(jnp.float32), axis=-1)
    return state, jnp.take_along_axis(logp_NxV, target_N[:, None], axis=-1)[:, 0]

  flat = [x.reshape(batch_size * num, length).T for x in (inputs_BxCxT, targets_BxCxT)]
  _, logp_TxN = jax.lax.scan(body, state, (*flat, jnp.arange(length, dtype=jnp.int32)))
  return logp_TxN.T.reshape(batch_size, num, length)


def likelihood_bonus(log_prob: Any, length: Any, settings: DecodeSettings) -> np.ndarray:
  """``mbr_likelihood * log_prob / length ** mbr_likelihood_alpha`` (length at least 1), on host."""
  scale = np.maximum(np.asarray(length, np.float64), 1.0) ** settings.mbr_likelihood_alpha
  return settings.mbr_likelihood * np.asarray(log_prob, np.float64) / scale


def batch_decoder(module, settings: DecodeSettings) -> Callable:
  """``fn(variables, batch)`` for ``settings``: tokens_BxT, or tokens_BxCxT with MBR on."""
  fn = decode_candidates if settings.mbr_samples else decode_batch
  return functools.partial(fn, module, settings=settings)
