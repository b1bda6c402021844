"""The interface every alfsum_jax model implements, and its beam-cache layouts.

Models are ``flax.linen`` modules read through ``module.apply(variables, ...,
method=...)``; batches follow :mod:`alfsum_jax.contract`.

``__call__(batch, *, deterministic) -> logits_BxTxV`` (float32)
    Teacher-forced logits for ``batch['decoder_input_tokens']``; dropout draws
    from the ``'dropout'`` RNG when ``deterministic`` is False.
``encode(batch) -> encoded``
    The encoder(s), once, deterministic: a pytree of batch-leading arrays.
``init_cache(encoded, max_decode_len, num_beams) -> cache``
    The incremental-decoding state, laid out as the model's ``beam_layout``
    says (below) for ``num_beams`` hypotheses per example.
``decode_step(encoded, cache, tokens_N, step, num_beams) -> (logits_NxV, cache)``
    One decoder input token per row at position ``step`` (a traced int32);
    float32 logits for the next token and the updated cache. A cached step
    equals the same position of ``__call__``.
``beam_layout`` (attribute or property, default :attr:`BeamLayout.TILED`)
    How ``encoded`` and ``cache`` hold beams. The decoder derives everything
    else from it, so no combination of settings can be inconsistent.
``vocab_size``
    The width of the logits.
"""

from __future__ import annotations

import enum

import jax
import jax.numpy as jnp


class BeamLayout(enum.Enum):
  """Where a model keeps the state of the beams of one example.

  ``TILED``
      Rows are independent: ``init_cache`` and ``decode_step`` get
      ``num_beams=1`` and beam search repeats ``encoded`` and the cache once per
      beam and reorders all of it after every step (t5x and flax do this).
  ``SHARED``
      ``encoded`` and ``cache['shared']`` keep one row per example (state that
      depends on the source only, e.g. cross-attention keys and values);
      ``cache['beams']`` has ``num_beams`` rows per example (row ``b * K + k`` is
      beam ``k`` of example ``b``) and is reordered after every step.
  ``ADDRESSED``
      As ``SHARED``, plus ``cache['addressed']``: one row per beam that is
      never reordered. The model records in ``cache['beams']`` which row holds
      each position of a beam's history and reads through that record, so a
      step reorders a few integers instead of a key/value cache.
  """

  TILED = "tiled"
  SHARED = "shared"
  ADDRESSED = "addressed"

  @property
  def cache_keys(self) -> frozenset[str] | None:
    """The top-level keys the cache must have (None: any pytree)."""
    return {
      BeamLayout.TILED: None,
      BeamLayout.SHARED: frozenset({"shared", "beams"}),
      BeamLayout.ADDRESSED: frozenset({"shared", "beams", "addressed"}),
    }[self]


def beam_layout(module) -> BeamLayout:
  """The layout a model declares (``TILED`` when it declares none)."""
  return BeamLayout(getattr(module, "beam_layout", BeamLayout.TILED))


# ------------------------------------------------------------------- ensembles
#
# An ensemble is a tuple of variables of one module (the same architecture, trained apart):
# decoding and eval take it wherever they take one model's variables, and its next-token
# distribution is the mean of the members' probabilities (not of their logits).


def members(variables) -> tuple:
  """The variables of each model ``variables`` holds: an ensemble's tuple, or one model's."""
  return tuple(variables) if isinstance(variables, (tuple, list)) else (variables,)


def mix_log_probs(logits: list):
  """Log of the members' mean next-token probability (float32); one member: its logits.

  ``logits``: each member's logits of one shape (``..., V``). The result is normalised
  log-probabilities, so anything that applies ``log_softmax`` to it leaves it unchanged.
  """
  if len(logits) == 1:
    return logits[0]
  logp_MxV = jnp.stack([jax.nn.log_softmax(x.astype(jnp.float32), axis=-1) for x in logits])
  return jax.nn.logsumexp(logp_MxV, axis=0) - jnp.log(jnp.float32(len(logits)))
