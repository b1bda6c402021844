"""Hugging Face T5 checkpoints in and out of ``alfsum_jax.models.t5``.

``from_pretrained`` reads a directory with ``config.json`` and
``model.safetensors`` (single or sharded via ``model.safetensors.index.json``)
or ``pytorch_model.bin`` (read with ``torch.load(weights_only=True)``, so a
pickle cannot run code). Key accounting is strict: every stored tensor must
be used or be a known duplicate, and every parameter must be filled with the
right shape; otherwise one error lists all offending names.

``save_pretrained`` writes ``config.json`` + ``model.safetensors`` that
``transformers.T5ForConditionalGeneration.from_pretrained`` loads with the
same outputs. ``load_tokenizer`` / ``check_tokenizer`` guard against the tiny
placeholder vocabulary an offline ``from_pretrained('t5-small')`` can return.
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
# Locating and reading checkpoints
# --------------------------------------------------------------------------


def resolve_checkpoint_dir(path_or_hub_id: str | os.PathLike) -> Path:
  """A local directory as is; a hub id via ``huggingface_hub.snapshot_download``.

  Offline (``HF_HUB_OFFLINE=1`` or no network) only an already-cached
  snapshot is used; otherwise this fails with what to do instead.
  """
  path = Path(path_or_hub_id).expanduser()
  if path.is_dir():
    return path
  if path.exists() or str(path_or_hub_id).startswith((".", "/", "~")):
    raise FileNotFoundError(f"{path} is not a checkpoint directory")
  return _download(str(path_or_hub_id))


def _download(repo_id: str) -> Path:
  import huggingface_hub

  offline = os.environ.get("HF_HUB_OFFLINE", "0").lower() in ("1", "true", "yes", "on")
  try:
    return Path(
      huggingface_hub.snapshot_download(
        repo_id, allow_patterns=_SNAPSHOT_PATTERNS, local_files_only=offline
      )
    )
  except Exception as err:  # offline, no network, unknown repo, ...
    why = "HF_HUB_OFFLINE is set" if offline else "the hub could not be reached"
    raise OSError(
      f"Cannot fetch {repo_id!r} from the Hugging Face hub ({why}: {type(err).__name__}: {err}). "
      f"Copy the checkpoint directory (config.json, model.safetensors or pytorch_model.bin, "
      f"spiece.model / tokenizer.json) to this machine and pass its local path instead."
    ) from err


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
  cfg = T5Config.from_hf_dict(hf_config, **overrides)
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
  hf_config = dict(cfg.to_hf_dict(), dtype="float32")
  (out_dir / CONFIG).write_text(json.dumps(hf_config, indent=2, sort_keys=True) + "\n")
  save_file(params_to_hf(cfg, params), str(out_dir / SAFETENSORS), metadata={"format": "pt"})
  return out_dir


# --------------------------------------------------------------------------
# Tokenizer
# --------------------------------------------------------------------------


def check_tokenizer(tokenizer, path, expected_vocab: int | None = None, **kwargs):
  """See :func:`alfsum_jax.data.tokenizers.check_tokenizer` (the one implementation)."""
  from alfsum_jax.data import tokenizers  # tokenizers are the data layer's; imported lazily

  return tokenizers.check_tokenizer(tokenizer, path, expected_vocab, **kwargs)


def load_tokenizer(path: str | os.PathLike, expected_vocab: int | None = None, **kwargs):
  """The checkpoint's own tokenizer (``spiece.model`` or ``tokenizer.json``), local files only."""
  from transformers import AutoTokenizer

  ckpt_dir = resolve_checkpoint_dir(path)
  if not any((ckpt_dir / name).exists() for name in ("spiece.model", "tokenizer.json")):
    raise FileNotFoundError(f"No spiece.model or tokenizer.json in {ckpt_dir}")
  tokenizer = AutoTokenizer.from_pretrained(str(ckpt_dir), local_files_only=True, **kwargs)
  return check_tokenizer(tokenizer, ckpt_dir, expected_vocab)
