"""T5's configuration: architecture, numerics, kernel choices, and the named sizes."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from alfsum_jax import backends
from alfsum_jax.models.interface import BeamLayout

# Hugging Face activation names (config.dense_act_fn) -> functions.
_ACTIVATIONS = {
  "relu": jax.nn.relu,
  "gelu": lambda x: jax.nn.gelu(x, approximate=False),
  "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
  "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
  "silu": jax.nn.silu,
}

_V1_0 = dict(feed_forward_proj="relu", tie_word_embeddings=True, scale_decoder_outputs=True)
_V1_1 = dict(feed_forward_proj="gated-gelu", tie_word_embeddings=False, scale_decoder_outputs=False)

# Named sizes. small / base / large are the public v1.0 checkpoints' (t5-small ... t5-large),
# xl is flan-t5-xl's; tiny and cpu_small are from-scratch sizes for tests and a 2-core CPU.
SIZES = {
  "tiny": dict(d_model=64, d_kv=16, d_ff=128, num_layers=2, num_heads=4, **_V1_0),
  "cpu_small": dict(d_model=256, d_kv=32, d_ff=1024, num_layers=3, num_heads=8, **_V1_0),
  "small": dict(d_model=512, d_kv=64, d_ff=2048, num_layers=6, num_heads=8, **_V1_0),
  "base": dict(d_model=768, d_kv=64, d_ff=3072, num_layers=12, num_heads=12, **_V1_0),
  "large": dict(d_model=1024, d_kv=64, d_ff=4096, num_layers=24, num_heads=16, **_V1_0),
  "xl": dict(d_model=2048, d_kv=64, d_ff=5120, num_layers=24, num_heads=32, **_V1_1),
}
SHAPE_FIELDS = (
  "d_model", "d_kv", "d_ff", "num_layers", "num_decoder_layers", "num_heads",
  "feed_forward_proj", "tie_word_embeddings", "scale_decoder_outputs",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class T5Config:
  """Architecture, numerics and kernel choices of a T5 (hashable: a static argument).

  ``tie_word_embeddings`` (the LM head reuses the shared embedding) and
  ``scale_decoder_outputs`` (the decoder output times ``d_model**-0.5``) are
  two facts, as in transformers 5.x. The kernel switches change speed, not
  results: ``fast_matmul`` (projections and attention matmuls through
  :mod:`~alfsum_jax.models.fast_ops`), ``fast_dropout`` (a counter-hash mask
  instead of threefry: same distribution, another random stream) and
  ``beam_layout`` (:class:`~alfsum_jax.models.interface.BeamLayout`); see
  :meth:`with_kernels`.
  """

  vocab_size: int = 32128
  d_model: int = 512
  d_kv: int = 64
  d_ff: int = 2048
  num_layers: int = 6
  num_decoder_layers: int | None = None
  num_heads: int = 8
  relative_attention_num_buckets: int = 32
  relative_attention_max_distance: int = 128
  dropout_rate: float = 0.1
  layer_norm_epsilon: float = 1e-6
  feed_forward_proj: str = "relu"
  tie_word_embeddings: bool = True
  scale_decoder_outputs: bool = True
  dtype: Any = jnp.float32
  param_dtype: Any = jnp.float32
  scan_layers: bool = False
  remat: bool = False
  fast_matmul: bool = False
  fast_dropout: bool = False
  beam_layout: str = "tiled"

  def __post_init__(self):
    if self.num_decoder_layers is None:
      object.__setattr__(self, "num_decoder_layers", self.num_layers)
    object.__setattr__(self, "dtype", jnp.dtype(self.dtype))
    object.__setattr__(self, "param_dtype", jnp.dtype(self.param_dtype))
    BeamLayout(self.beam_layout)  # validates
    _ = self.activation  # validates feed_forward_proj

  @classmethod
  def from_size(cls, size: str, **fields) -> T5Config:
    """A named size (:data:`SIZES`) with any other fields given."""
    if size not in SIZES:
      raise ValueError(f"T5 size: expected one of {sorted(SIZES)}, got {size!r}")
    return cls(**{**SIZES[size], **fields})

  def with_kernels(self, kernels: str) -> T5Config:
    """This config with a kernel set's choices (:data:`alfsum_jax.backends.KERNEL_SETS`)."""
    chosen = backends.kernel_set(kernels)
    return dataclasses.replace(
      self,
      fast_matmul=chosen["fast_matmul"],
      fast_dropout=chosen["fast_dropout"],
      beam_layout=chosen["beam_layout"],
    )

  @property
  def is_gated(self) -> bool:
    return self.feed_forward_proj.startswith("gated-")

  @property
  def dense_act_fn(self) -> str:
    """The Hugging Face activation name; 'gated-gelu' means the tanh GELU."""
    if self.feed_forward_proj == "gated-gelu":
      return "gelu_new"
    return self.feed_forward_proj.split("-")[-1]

  @property
  def activation(self):
    parts = self.feed_forward_proj.split("-")
    valid = len(parts) == 1 or (len(parts) == 2 and parts[0] == "gated")
    if not valid or self.dense_act_fn not in _ACTIVATIONS:
      raise ValueError(
        f"feed_forward_proj={self.feed_forward_proj!r} is not supported; use "
        f"'ACT' or 'gated-ACT' with ACT in {sorted(_ACTIVATIONS)}"
      )
    return _ACTIVATIONS[self.dense_act_fn]
