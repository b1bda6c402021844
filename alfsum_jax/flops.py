"""Analytic FLOP counts of a train step (matmul FLOPs, 2 per multiply-add).

Training costs 3x the forward pass (forward + two matmuls per weight in the
backward). Padding tokens are counted: they are computed. Element-wise work
(norms, softmax, GRU gates) is left out, as MaxText and the PaLM MFU
convention do, so MFU is a matmul-utilisation figure.
"""

from __future__ import annotations

from collections.abc import Mapping
import functools

TRAIN_MULTIPLIER = 3


def t5_forward_flops(cfg, batch: int, src: int, tgt: int) -> float:
  d, h, k, f = cfg.d_model, cfg.num_heads, cfg.d_kv, cfg.d_ff
  inner = h * k
  ffn = (3 if cfg.is_gated else 2) * d * f
  enc_layer = src * (4 * d * inner + ffn) + 2 * src * src * inner  # q,k,v,o + mlp; QK^T and AV
  dec_layer = (
    tgt * (4 * d * inner + 2 * d * inner + ffn)
    + 2 * src * d * inner  # self + cross q,o + mlp; cross k,v
    + 2 * tgt * tgt * inner
    + 2 * tgt * src * inner
  )
  head = tgt * d * cfg.vocab_size
  return 2.0 * batch * (cfg.num_layers * enc_layer + cfg.num_decoder_layers * dec_layer + head)


def _gru_stack(steps: int, input_dim: int, hidden: int, layers: int, directions: int = 2) -> float:
  total, dim = 0.0, input_dim
  for _ in range(layers):
    total += directions * steps * 3 * hidden * (dim + hidden)
    dim = directions * hidden
  return total


def rnn_forward_flops(
  cfg, batch: int, src: int, tgt: int, frames: int, text: bool, image: bool
) -> float:
  h = cfg.hidden
  total = 0.0
  if image:
    c_in, spatial = 512, 49
    for c in cfg.conv_channels:
      total += frames * spatial * c_in * c
      c_in = c
    total += _gru_stack(frames, c_in * spatial, h, cfg.num_layers)
  if text:
    total += _gru_stack(src, cfg.embed_dim, h, cfg.num_layers)
  memory = frames if image else src
  fuse_in = cfg.embed_dim + 2 * h * (2 if text and image else 1)
  per_step = (
    fuse_in * cfg.decoder_input_dim
    + 3 * h * (cfg.decoder_input_dim + h)
    + 2 * memory * 2 * h
    + (h + cfg.decoder_input_dim) * cfg.vocab_size
  )
  total += memory * 2 * h * h + tgt * per_step  # attention keys once, then each decoder step
  return 2.0 * batch * total


@functools.lru_cache(maxsize=64)
def _train_flops(module, shapes: tuple) -> float:
  shape = dict(shapes)
  batch, tgt = shape["decoder_input_tokens"]
  src = shape.get("encoder_input_tokens", (batch, 0))[1]
  frames = shape.get("encoder_features", (batch, 0))[1]
  name = type(module).__name__
  cfg = module.config
  if name == "T5":
    fwd = t5_forward_flops(cfg, batch, src, tgt)
  elif name == "T5Multimodal":
    fwd = t5_forward_flops(cfg.t5, batch, src + frames, tgt)
  else:
    fwd = rnn_forward_flops(cfg, batch, src, tgt, frames, text=src > 0, image=frames > 0)
  return TRAIN_MULTIPLIER * fwd


def train_step_flops(module, shapes: Mapping[str, tuple]) -> float:
  """FLOPs of one train step on a (global) batch with these array shapes."""
  return _train_flops(module, tuple(sorted((k, tuple(v)) for k, v in shapes.items())))
