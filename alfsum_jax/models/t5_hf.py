"""Hugging Face T5 checkpoints in and out of :mod:`alfsum_jax.models.t5`: config and weight names.

``from_pretrained`` reads a directory (or a hub id, resolved as transformers
does) holding ``config.json`` and ``model.safetensors`` (single or sharded) or
``pytorch_model.bin`` (``torch.load(weights_only=True)``: no pickle runs code).
Every stored tensor must be used or be a known duplicate, and every parameter
filled with the right shape; otherwise one error lists all offenders.
``save_pretrained`` writes what ``T5ForConditionalGeneration.from_pretrained``
loads with the same outputs.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from alfsum_jax import config_lib
from alfsum_jax.contract import DECODER_START_ID, EOS_ID, PAD_ID
from alfsum_jax.models.t5 import T5Config, param_shapes

SAFETENSORS = "model.safetensors"
SAFETENSORS_INDEX = "model.safetensors.index.json"
TORCH_BIN = "pytorch_model.bin"
TORCH_BIN_INDEX = "pytorch_model.bin.index.json"
CONFIG = "config.json"

# Stored by some exporters, never used by T5ForConditionalGeneration.
_IGNORED = frozenset({"decoder.block.0.layer.1.EncDecAttention.relative_attention_bias.weight"})
# Copies of shared.weight (older exports store the tied tensors separately).
_EMBED_DUPLICATES = ("encoder.embed_tokens.weight", "decoder.embed_tokens.weight")
_SHARED = "shared.weight"
_LM_HEAD = "lm_head.weight"

_SNAPSHOT_PATTERNS = ["*.json", "*.safetensors", "*.model", "*.txt"]


class CheckpointMismatchError(ValueError):
  """The checkpoint's tensors do not match the model's parameters."""


# --------------------------------------------------------------------------
# config.json <-> T5Config
# --------------------------------------------------------------------------

_HF_FIELDS = (
  "vocab_size", "d_model", "d_kv", "d_ff", "num_layers", "num_heads",
  "relative_attention_num_buckets", "relative_attention_max_distance",
  "dropout_rate", "layer_norm_epsilon", "feed_forward_proj",
)  # fmt: skip


def config_from_hf(hf: Mapping[str, Any], **overrides) -> T5Config:
  """A :class:`T5Config` from a Hugging Face ``config.json`` dict (``overrides`` win).

  ``scale_decoder_outputs`` follows transformers 5.x: the stored key wins,
  otherwise it is ``tie_word_embeddings is not False`` (older configs used
  ``tie_word_embeddings: false`` to mark v1.1). ``tie_word_embeddings`` is
  the config's word only; :func:`from_pretrained` overrides it with what the
  weights say.
  """
  defaults = T5Config()
  if "scale_decoder_outputs" in hf:
    scale = bool(hf["scale_decoder_outputs"])
  else:
    scale = hf.get("tie_word_embeddings", None) is not False
  kwargs = {name: hf.get(name, getattr(defaults, name)) for name in _HF_FIELDS}
  kwargs["num_decoder_layers"] = hf.get("num_decoder_layers") or kwargs["num_layers"]
  kwargs["tie_word_embeddings"] = bool(hf.get("tie_word_embeddings", True))
  kwargs["scale_decoder_outputs"] = scale
  kwargs.update(overrides)
  return T5Config(**kwargs)


def config_to_hf(cfg: T5Config) -> dict[str, Any]:
  """The ``config.json`` dict transformers (4.x and 5.x) reads back the same way."""
  return {
    "architectures": ["T5ForConditionalGeneration"],
    "model_type": "t5",
    **{name: getattr(cfg, name) for name in _HF_FIELDS},
    "num_decoder_layers": cfg.num_decoder_layers,
    "initializer_factor": 1.0,
    "dense_act_fn": cfg.dense_act_fn,
    "is_gated_act": cfg.is_gated,
    "tie_word_embeddings": cfg.tie_word_embeddings,
    "scale_decoder_outputs": cfg.scale_decoder_outputs,
    "is_encoder_decoder": True,
    "use_cache": True,
    "pad_token_id": PAD_ID,
    "eos_token_id": EOS_ID,
    "decoder_start_token_id": DECODER_START_ID,
    "dtype": jnp.dtype(cfg.param_dtype).name,
  }


# --------------------------------------------------------------------------
# Locating and reading checkpoints
# --------------------------------------------------------------------------


def resolve_checkpoint_dir(path_or_hub_id: str | os.PathLike) -> Path:
  """A local directory as it is; anything else is a hub id (``t5-base``, ``google/flan-t5-base``).

  Hub ids go through ``huggingface_hub.snapshot_download`` (its cache), as
  transformers resolves them; offline (``HF_HUB_OFFLINE=1``) only an already
  cached snapshot is used. Nothing is created under the given name.
  """
  path = Path(path_or_hub_id).expanduser()
  if path.is_dir():
    return path
  if path.exists():
    raise FileNotFoundError(f"{path} is not a checkpoint directory")
  return _download(str(path_or_hub_id))


def _download(repo_id: str) -> Path:
  import huggingface_hub

  offline = config_lib.hub_offline()
  try:
    return Path(
      huggingface_hub.snapshot_download(
        repo_id, allow_patterns=_SNAPSHOT_PATTERNS, local_files_only=offline
      )
    )
  except Exception as err:  # offline, no network, unknown repo, invalid id, ...
    why = (
      "HF_HUB_OFFLINE is set" if offline else "the hub could not be reached or has no such model"
    )
    raise OSError(
      f"{repo_id!r} is neither a local directory nor a Hugging Face hub id that could be reached "
      f"({why}: {type(err).__name__}). Copy the checkpoint directory (config.json, "
      f"model.safetensors or pytorch_model.bin, spiece.model) to this machine and pass its path."
    ) from err


def pretrained_config(path_or_hub_id: str | os.PathLike, **overrides) -> T5Config:
  """The :class:`T5Config` of a checkpoint without loading its weights.

  ``config.json`` gives the shape; tying follows the weights as in
  :func:`from_pretrained` (transformers 5.x writes ``tie_word_embeddings: true``
  also for an untied v1.1): safetensors headers tell whether an ``lm_head`` is
  stored, and only then are it and the embedding read to compare them.
  """
  ckpt_dir = resolve_checkpoint_dir(path_or_hub_id)
  try:
    hf_config = json.loads((ckpt_dir / CONFIG).read_text())
  except (OSError, ValueError) as err:
    raise FileNotFoundError(f"{ckpt_dir / CONFIG}: not a readable T5 config.json ({err})") from None
  tied = _safetensors_tied(ckpt_dir)
  if tied is not None:
    overrides = {"tie_word_embeddings": tied, **overrides}
  return config_from_hf(hf_config, **overrides)


def _safetensors_tied(ckpt_dir: Path) -> bool | None:
  """Whether a safetensors checkpoint is tied (no distinct ``lm_head``); None for other formats."""
  from safetensors import safe_open

  if (ckpt_dir / SAFETENSORS).exists():
    files = [ckpt_dir / SAFETENSORS]
  elif (ckpt_dir / SAFETENSORS_INDEX).exists():
    files = _index_shards(ckpt_dir, SAFETENSORS_INDEX)
  else:
    return None
  where = {}
  for file in files:
    with safe_open(str(file), "flax") as f:
      where.update({name: file for name in f.keys()})
  if _LM_HEAD not in where:
    return True
  shared = next((n for n in (_SHARED,) + _EMBED_DUPLICATES if n in where), None)
  if shared is None:
    return False

  def read(name):
    with safe_open(str(where[name]), "flax") as f:
      return np.asarray(f.get_tensor(name))

  a, b = read(shared), read(_LM_HEAD)
  return a.shape == b.shape and np.array_equal(a, b)


def load_state_dict(ckpt_dir: str | os.PathLike) -> dict[str, np.ndarray]:
  """All tensors of a checkpoint directory as numpy arrays, keyed by HF name."""
  ckpt_dir = Path(ckpt_dir)
  if (ckpt_dir / SAFETENSORS).exists():
    return _read_safetensors([ckpt_dir / SAFETENSORS])
  if (ckpt_dir / SAFETENSORS_INDEX).exists():
    return _read_safetensors(_index_shards(ckpt_dir, SAFETENSORS_INDEX))
  if (ckpt_dir / TORCH_BIN).exists():
    return _read_torch_bins([ckpt_dir / TORCH_BIN])
  if (ckpt_dir / TORCH_BIN_INDEX).exists():
    return _read_torch_bins(_index_shards(ckpt_dir, TORCH_BIN_INDEX))
  raise FileNotFoundError(
    f"No weights in {ckpt_dir}: expected {SAFETENSORS}, {SAFETENSORS_INDEX}, {TORCH_BIN} or {TORCH_BIN_INDEX}"
  )


def _index_shards(ckpt_dir: Path, index_name: str) -> list[Path]:
  weight_map = json.loads((ckpt_dir / index_name).read_text())["weight_map"]
  return [ckpt_dir / name for name in sorted(set(weight_map.values()))]


def _read_safetensors(files: list[Path]) -> dict[str, np.ndarray]:
  # The flax reader handles bfloat16 (numpy's does not); we keep numpy arrays.
  from safetensors.flax import load_file

  tensors = {}
  for file in files:
    tensors.update({k: np.asarray(v) for k, v in load_file(str(file)).items()})
  return tensors


def _read_torch_bins(files: list[Path]) -> dict[str, np.ndarray]:
  try:
    import torch
  except ImportError as err:
    raise ImportError(
      "Reading pytorch_model.bin needs torch (optional extra 'features'); "
      "or convert the checkpoint to model.safetensors"
    ) from err
  tensors = {}
  for file in files:
    # weights_only=True: an unpickler that refuses arbitrary callables (no code runs).
    state = torch.load(file, map_location="cpu", weights_only=True)
    for name, tensor in state.items():
      tensor = tensor.detach()
      if tensor.dtype == torch.bfloat16:
        tensor = tensor.float()
      tensors[name] = tensor.numpy()
  return tensors


# --------------------------------------------------------------------------
# Name mapping
# --------------------------------------------------------------------------


def _layer_names(stack: str, i: int, cfg: T5Config) -> Iterator[tuple[str, tuple[str, ...], bool]]:
  """(HF name, path inside one layer, transpose?) for block ``i`` of a stack."""
  prefix = f"{stack}.block.{i}.layer"
  attentions = [("0.SelfAttention", "self_attention", "pre_self_attention_norm")]
  if stack == "decoder":
    attentions.append(("1.EncDecAttention", "cross_attention", "pre_cross_attention_norm"))
  for hf_sub, ours, norm in attentions:
    for proj in ("q", "k", "v", "o"):
      yield f"{prefix}.{hf_sub}.{proj}.weight", (ours, proj, "kernel"), True
    yield f"{prefix}.{hf_sub.split('.')[0]}.layer_norm.weight", (norm, "scale"), False
  ff = len(attentions)
  for proj in ("wi_0", "wi_1", "wo") if cfg.is_gated else ("wi", "wo"):
    yield f"{prefix}.{ff}.DenseReluDense.{proj}.weight", ("mlp", proj, "kernel"), True
  yield f"{prefix}.{ff}.layer_norm.weight", ("pre_mlp_norm", "scale"), False


def _global_names(cfg: T5Config) -> Iterator[tuple[str, tuple[str, ...], bool]]:
  yield _SHARED, ("shared", "embedding"), False
  for stack in ("encoder", "decoder"):
    bias = f"{stack}.block.0.layer.0.SelfAttention.relative_attention_bias.weight"
    yield bias, (stack, "relative_attention_bias", "embedding"), False
    yield f"{stack}.final_layer_norm.weight", (stack, "final_norm", "scale"), False
  if not cfg.tie_word_embeddings:
    yield _LM_HEAD, ("lm_head", "kernel"), True


def _stack_layers(cfg: T5Config) -> list[tuple[str, int]]:
  return [("encoder", cfg.num_layers), ("decoder", cfg.num_decoder_layers)]


def _set(tree: dict, path: tuple[str, ...], value) -> None:
  for key in path[:-1]:
    tree = tree.setdefault(key, {})
  tree[path[-1]] = value


def _get(tree: Mapping, path: tuple[str, ...]):
  for key in path:
    tree = tree[key]
  return tree


# --------------------------------------------------------------------------
# HF state dict -> params
# --------------------------------------------------------------------------


def checkpoint_is_tied(tensors: Mapping[str, np.ndarray]) -> bool:
  """transformers 5.x's rule: untied only if a distinct ``lm_head.weight`` is stored."""
  if _LM_HEAD not in tensors:
    return True
  shared = _shared_tensor(tensors)
  return (
    shared is not None
    and shared.shape == tensors[_LM_HEAD].shape
    and np.array_equal(shared, tensors[_LM_HEAD])
  )


def _shared_tensor(tensors: Mapping[str, np.ndarray]) -> np.ndarray | None:
  for name in (_SHARED,) + _EMBED_DUPLICATES:
    if name in tensors:
      return tensors[name]
  return None


def hf_to_params(tensors: Mapping[str, np.ndarray], cfg: T5Config) -> dict:
  """Maps an HF T5 state dict onto our params pytree (layout per ``cfg.scan_layers``).

  Raises ``CheckpointMismatchError`` listing missing, unexpected and
  wrongly-shaped tensors together.
  """
  tensors = dict(tensors)
  problems: list[str] = []
  used: set[str] = set(_IGNORED & tensors.keys())
  shared = _shared_tensor(tensors)
  if shared is not None:
    tensors.setdefault(_SHARED, shared)
    used |= _check_duplicates(tensors, cfg, problems)
  expected = param_shapes(cfg)
  params: dict = {}

  def take(hf_name: str, transpose: bool, want_shape: tuple[int, ...]):
    if hf_name not in tensors:
      problems.append(f"missing: {hf_name} (expected shape {want_shape})")
      return None
    used.add(hf_name)
    value = tensors[hf_name].T if transpose else tensors[hf_name]
    if value.shape != want_shape:
      found = tensors[hf_name].shape
      problems.append(f"shape: {hf_name} expected {_hf_shape(want_shape, transpose)} found {found}")
      return None
    return value

  for hf_name, path, transpose in _global_names(cfg):
    value = take(hf_name, transpose, tuple(_get(expected, path).shape))
    _set(params, path, value)
  for stack, n in _stack_layers(cfg):
    for i in range(n):
      for hf_name, sub, transpose in _layer_names(stack, i, cfg):
        layer_key = "layers" if cfg.scan_layers else f"layers_{i}"
        want = tuple(_get(expected, (stack, layer_key) + sub).shape)
        want = want[1:] if cfg.scan_layers else want
        value = take(hf_name, transpose, want)
        if cfg.scan_layers:
          _get_or_list(params, (stack, "layers") + sub).append(value)
        else:
          _set(params, (stack, layer_key) + sub, value)

  problems += [
    f"unexpected: {name} {tensors[name].shape}" for name in sorted(tensors.keys() - used)
  ]
  if problems:
    raise CheckpointMismatchError(
      f"T5 checkpoint does not match the model ({len(problems)} problems):\n  "
      + "\n  ".join(problems)
    )
  if cfg.scan_layers:
    params = _stack_lists(params)
  return jax.tree.map(lambda v, want: jnp.asarray(v, dtype=want.dtype), params, expected)


def _check_duplicates(tensors: dict, cfg: T5Config, problems: list[str]) -> set[str]:
  """Embedding duplicates (and a tied lm_head) must equal shared.weight to be ignored."""
  shared = tensors[_SHARED]
  names = [n for n in _EMBED_DUPLICATES if n in tensors]
  if cfg.tie_word_embeddings and _LM_HEAD in tensors:
    names.append(_LM_HEAD)
  for name in names:
    if tensors[name].shape != shared.shape or not np.array_equal(tensors[name], shared):
      problems.append(f"differs from {_SHARED}: {name} (a tied copy must be identical)")
  return set(names)


def _hf_shape(shape: tuple[int, ...], transpose: bool) -> tuple[int, ...]:
  return tuple(reversed(shape)) if transpose else shape


def _get_or_list(tree: dict, path: tuple[str, ...]) -> list:
  for key in path[:-1]:
    tree = tree.setdefault(key, {})
  return tree.setdefault(path[-1], [])


def _stack_lists(tree):
  if isinstance(tree, list):
    return np.stack(tree)
  if isinstance(tree, dict):
    return {k: _stack_lists(v) for k, v in tree.items()}
  return tree


def from_pretrained(
  path_or_hub_id: str | os.PathLike,
  *,
  dtype: Any = jnp.float32,
  param_dtype: Any = jnp.float32,
  **config_overrides,
) -> tuple[T5Config, dict]:
  """Loads an HF T5 checkpoint -> ``(config, params)``; use ``{'params': params}`` with ``T5.apply``.

  The variant comes from the checkpoint: ``feed_forward_proj`` and
  ``scale_decoder_outputs``/``tie_word_embeddings`` from ``config.json``,
  tying from whether a distinct ``lm_head.weight`` is stored (as in
  transformers 5.x). ``config_overrides`` set any other field, e.g.
  ``scan_layers=True``, ``remat=True``, ``dropout_rate=0.0``.
  """
  ckpt_dir = resolve_checkpoint_dir(path_or_hub_id)
  hf_config = json.loads((ckpt_dir / CONFIG).read_text())
  tensors = load_state_dict(ckpt_dir)
  tied = checkpoint_is_tied(tensors)
  overrides = {
    "tie_word_embeddings": tied,
    "dtype": dtype,
    "param_dtype": param_dtype,
    **config_overrides,
  }
  cfg = config_from_hf(hf_config, **overrides)
  if not cfg.tie_word_embeddings and _LM_HEAD not in tensors:
    # Untying a tied checkpoint on request: the head starts as the embedding.
    tensors[_LM_HEAD] = _shared_tensor(tensors)
  return cfg, hf_to_params(tensors, cfg)


# --------------------------------------------------------------------------
# params -> HF
# --------------------------------------------------------------------------


def params_to_hf(cfg: T5Config, params: Mapping) -> dict[str, np.ndarray]:
  """Our params (or ``{'params': params}``) -> HF T5ForConditionalGeneration state dict (float32 numpy)."""
  if "shared" not in params and "params" in params:
    params = params["params"]
  out: dict[str, np.ndarray] = {}

  def put(hf_name: str, value, transpose: bool):
    value = np.asarray(jnp.asarray(value, jnp.float32))
    out[hf_name] = np.ascontiguousarray(value.T if transpose else value)

  for hf_name, path, transpose in _global_names(cfg):
    put(hf_name, _get(params, path), transpose)
  for stack, n in _stack_layers(cfg):
    for i in range(n):
      for hf_name, sub, transpose in _layer_names(stack, i, cfg):
        if cfg.scan_layers:
          value = _get(params, (stack, "layers") + sub)[i]
        else:
          value = _get(params, (stack, f"layers_{i}") + sub)
        put(hf_name, value, transpose)
  return out


def save_pretrained(cfg: T5Config, params: Mapping, out_dir: str | os.PathLike) -> Path:
  """Writes ``config.json`` + ``model.safetensors`` loadable by transformers.

  Weights are saved in float32. A tied model stores no ``lm_head.weight``
  (transformers ties it to ``shared.weight``); an untied one stores it.
  """
  from safetensors.numpy import save_file

  out_dir = Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  hf_config = dict(config_to_hf(cfg), dtype="float32")
  (out_dir / CONFIG).write_text(json.dumps(hf_config, indent=2, sort_keys=True) + "\n")
  save_file(params_to_hf(cfg, params), str(out_dir / SAFETENSORS), metadata={"format": "pt"})
  return out_dir
