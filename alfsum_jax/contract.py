"""The batch contract: the feature names models read and the special token ids.

The data layer makes batches with these keys, every model reads them, and the
train / eval steps pass exactly :data:`MODEL_KEYS` on (host bookkeeping such as
example ids stays behind). Names follow t5x's feature converters.

==========================  ======================  ==================================
key                         dtype / shape           meaning
==========================  ======================  ==================================
``encoder_input_tokens``    int32 [B, L]            text source, ``PAD_ID`` = padding
``encoder_features``        float [B, F, 7, 7, C]   frame features (NHWC per frame)
``encoder_feature_mask``    bool [B, F]             True for a real frame
``decoder_input_tokens``    int32 [B, T]            targets shifted right, starting
                                                    with ``DECODER_START_ID``
``decoder_target_tokens``   int32 [B, T]            targets ending with ``EOS_ID``
``decoder_loss_weights``    float32 [B, T]          1.0 on real target tokens
``example_valid``           bool [B]                False on eval padding rows
==========================  ======================  ==================================

Every vocabulary (SentencePiece, word vocabularies, Hugging Face T5) uses the
same special ids.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
from jax.sharding import PartitionSpec

PAD_ID = 0
EOS_ID = 1
UNK_ID = 2
DECODER_START_ID = PAD_ID

TEXT_SOURCE_KEYS = ("encoder_input_tokens",)
FRAME_KEYS = ("encoder_features", "encoder_feature_mask")
TARGET_KEYS = ("decoder_input_tokens", "decoder_target_tokens", "decoder_loss_weights")
MODEL_KEYS = TEXT_SOURCE_KEYS + FRAME_KEYS + TARGET_KEYS + ("example_valid",)

# The mesh axes a batch (and every activation's leading axis) is split over.
BATCH_AXES = ("data", "fsdp")


def constrain_batch(x: jax.Array) -> jax.Array:
  """``x`` with its leading (batch) axis split over :data:`BATCH_AXES` of the mesh in use.

  Models call it on the activations between layers so that XLA keeps every
  device on its own rows when the weights are sharded (FSDP): without it the
  partitioner may all-gather whole-batch activations to meet a weight sharded on
  its contracting axis. The identity when traced outside a mesh with those axes
  (``sharding.under_mesh`` provides it to the jitted steps) or on one device.
  """
  mesh = jax.sharding.get_abstract_mesh()
  if mesh.empty or not set(BATCH_AXES) <= set(mesh.axis_names) or mesh.size == 1:
    return x
  return jax.lax.with_sharding_constraint(x, PartitionSpec(BATCH_AXES))


def model_inputs(batch: Mapping[str, Any]) -> dict[str, Any]:
  """The keys of ``batch`` that a model or step may read."""
  return {k: v for k, v in batch.items() if k in MODEL_KEYS}
