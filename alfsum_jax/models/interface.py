"""The one interface every alfsum_jax model implements.

The shared train/eval steps (``alfsum_jax.steps``) and the decoding module
(``alfsum_jax.decoding``) know models only through this interface, so T5, the
conv + BiGRU seq2seq and the multimodal models are trained and decoded by the
same jitted functions.

Batches are dicts of arrays (names follow t5x's feature converters):

  encoder_input_tokens   int32 [B, L]       text source tokens, 0 = padding
  encoder_features       float [B, F, 7, 7, 512]  frame features (NHWC per frame)
  encoder_feature_mask   bool/int [B, F]    1 for a real frame
  decoder_input_tokens   int32 [B, T]       targets shifted right, starting with 0
  decoder_target_tokens  int32 [B, T]       targets, ending with EOS (1), 0 = padding
  decoder_loss_weights   float [B, T]       1.0 on real target tokens
  example_valid          bool  [B]          False on eval padding rows (optional)

Text-only models ignore the feature keys; frame-only models ignore the text
source. Token id conventions for every vocabulary: PAD = 0 (also the decoder
start token), EOS = 1, UNK = 2.

A model is a ``flax.linen.Module`` with these methods (called through
``module.apply(variables, ..., method=...)``):

``__call__(batch, *, deterministic: bool) -> logits_BxTxV`` (float32)
    Teacher-forced logits for ``batch['decoder_input_tokens']``. Dropout RNG
    is the ``'dropout'`` collection when ``deterministic`` is False.

``encode(batch) -> encoded``
    Runs the encoder(s) once (deterministic). ``encoded`` is a pytree whose
    leaves all have the batch as their leading axis (beam search tiles and
    gathers along axis 0).

``init_cache(encoded, max_decode_len: int) -> cache``
    A pytree of arrays, batch-leading, holding whatever incremental decoding
    needs (key/value caches, RNN hidden states). Pure: no mutable collections.

``decode_step(encoded, cache, tokens_B, step) -> (logits_BxV, cache)``
    Feeds one decoder input token per row (``step`` is the 0-based position of
    that token, a traced int32 scalar) and returns float32 logits for the next
    token plus the updated cache. A step of cached decoding must equal the
    same position of the teacher-forced ``__call__``.

Optional: ``beam_invariant_cache_keys`` (a class attribute, a set of cache
dict keys). Cache leaves under one of these keys depend only on the encoder
input, so every beam of an example holds the same values and beam search does
not reorder them (T5: the cross-attention keys and values). Default: none.
``encoded`` is never reordered: ``decode_step`` cannot change it.

Optional: ``beam_shares_invariant_state = True`` (a class attribute). Beam
search then does not tile ``encoded`` and the beam-invariant cache leaves K
times either: ``decode_step`` gets them with one row per example ([B, ...])
while ``tokens_B`` and the other cache leaves have one row per beam
([B*K, ...], rows b*K .. b*K+K-1 being example b's beams), and broadcasts
them itself. Default False (everything tiled to B*K rows).

Optional, with sharing only: ``beam_addressed_cache_keys`` (a set of cache dict
keys). Leaves under these keys have one row per beam but beam search never
reorders them: the model keeps, in other (reordered) cache leaves, which row
holds each position of a beam's history, and reads them through that (T5:
the self-attention K/V, addressed by ``cache['origin']``). Default: none.

Every vocabulary's size is exposed as the module attribute or config value
``vocab_size`` so the loss knows the logits width.
"""

PAD_ID = 0
EOS_ID = 1
UNK_ID = 2
DECODER_START_ID = PAD_ID
