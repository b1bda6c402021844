"""Hugging Face checkpoints in and out: formats, strict key accounting, export.

Our logits come from one jitted forward per model configuration (all batches
have the same shapes); random parameters are drawn with numpy on
``param_shapes`` (no compiled initialiser). Tokenizer checks live with the
data layer (alfsum_jax/data/tokenizers.py).
"""

import functools
import json
import os
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
from safetensors.torch import load_file as torch_load_safetensors  # noqa: E402
from safetensors.torch import save_file as torch_save_safetensors  # noqa: E402

from alfsum_jax.models import t5_hf  # noqa: E402
from alfsum_jax.models.t5 import T5, T5Config, param_shapes  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

TOL = 1e-5
VOCAB = 80
FAMILIES = {
  "v1.0": dict(feed_forward_proj="relu", num_layers=2, num_decoder_layers=3),
  "v1.1": dict(feed_forward_proj="gated-gelu", tie_word_embeddings=False, num_layers=2),
}


def hf_model(family, seed=0):
  """A tiny random HF T5; v1.1 gets a distinct lm_head (what unties it in 5.x)."""
  torch.manual_seed(seed)
  config = transformers.T5Config(
    vocab_size=VOCAB,
    d_model=64,
    d_kv=32,
    d_ff=96,
    num_heads=4,
    decoder_start_token_id=0,
    **FAMILIES[family],
  )
  model = transformers.T5ForConditionalGeneration(config)
  if family == "v1.1":
    model.lm_head.weight = torch.nn.Parameter(torch.randn(VOCAB, 64) * 64**-0.5)
  return model.eval()


def write_checkpoint(out_dir, model, state=None, *, fmt="safetensors"):
  """config.json + weights; ``state`` (name -> tensor) replaces the model's tensors."""
  model.save_pretrained(out_dir)
  if state is None:
    return out_dir
  os.remove(out_dir / "model.safetensors")
  if fmt == "safetensors":
    torch_save_safetensors(
      {k: v.contiguous() for k, v in state.items()}, str(out_dir / "model.safetensors")
    )
  else:
    torch.save(state, out_dir / "pytorch_model.bin")
  return out_dir


def stored_state(ckpt_dir):
  return torch_load_safetensors(str(ckpt_dir / "model.safetensors"))


def batch(seed=0, b=3, src=11, tgt=7):
  rng = np.random.default_rng(seed)
  enc = rng.integers(2, VOCAB, (b, src)).astype(np.int32)
  enc[0, 7:] = 0
  enc[1, 3] = 0
  dec = rng.integers(1, VOCAB, (b, tgt)).astype(np.int32)
  dec[:, 0] = 0
  return {"encoder_input_tokens": enc, "decoder_input_tokens": dec}


def torch_logits(model, b):
  src = torch.from_numpy(b["encoder_input_tokens"]).long()
  with torch.no_grad():
    return model(
      input_ids=src,
      attention_mask=(src != 0).long(),
      decoder_input_ids=torch.from_numpy(b["decoder_input_tokens"]).long(),
    ).logits.numpy()


@functools.partial(jax.jit, static_argnums=0)
def _forward(model, variables, b):
  return model.apply(variables, b, deterministic=True)


def our_logits(cfg, params, b):
  return np.asarray(_forward(T5(cfg), {"params": params}, b))


def max_abs(a, b):
  return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


def assert_trees_equal(a, b):
  assert jax.tree.structure(a) == jax.tree.structure(b)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module", params=sorted(FAMILIES))
def ckpt(request, tmp_path_factory):
  out_dir = tmp_path_factory.mktemp(f"hf_{request.param}")
  model = hf_model(request.param)
  write_checkpoint(out_dir, model)
  return request.param, model, out_dir


# ----------------------------------------------------------------- loading


def test_scan_layout_is_the_stacked_loop_layout(ckpt):
  _, _, ckpt_dir = ckpt
  cfg, loop = t5_hf.from_pretrained(ckpt_dir)
  scan_cfg, scan = t5_hf.from_pretrained(ckpt_dir, scan_layers=True)
  for stack, n in (("encoder", cfg.num_layers), ("decoder", cfg.num_decoder_layers)):
    stacked = jax.tree.map(
      lambda *xs: jnp.stack(xs), *[loop[stack][f"layers_{i}"] for i in range(n)]
    )
    assert_trees_equal(stacked, scan[stack]["layers"])
  assert_trees_equal(t5_hf.params_to_hf(cfg, loop), t5_hf.params_to_hf(scan_cfg, scan))


def test_known_ignorable_tensors_are_accepted(ckpt, tmp_path):
  name, model, ckpt_dir = ckpt
  state = stored_state(ckpt_dir)
  state["encoder.embed_tokens.weight"] = state["shared.weight"].clone()
  state["decoder.embed_tokens.weight"] = state["shared.weight"].clone()
  state["decoder.block.0.layer.1.EncDecAttention.relative_attention_bias.weight"] = torch.zeros(
    32, 4
  )
  if name == "v1.0":  # .bin-style exports store the tied head explicitly
    state["lm_head.weight"] = state["shared.weight"].clone()
  cfg, params = t5_hf.from_pretrained(write_checkpoint(tmp_path, model, state))
  assert cfg.tie_word_embeddings == (name == "v1.0")
  assert_trees_equal(params, t5_hf.from_pretrained(ckpt_dir)[1])


def test_missing_and_unexpected_tensors_are_listed(ckpt, tmp_path):
  _, model, ckpt_dir = ckpt
  state = stored_state(ckpt_dir)
  del state["decoder.block.1.layer.2.layer_norm.weight"]
  state["encoder.block.0.layer.0.SelfAttention.q.bias"] = torch.zeros(128)
  state["encoder.block.1.layer.1.DenseReluDense.wo.weight"] = torch.zeros(64, 7)
  write_checkpoint(tmp_path, model, state)
  with pytest.raises(t5_hf.CheckpointMismatchError) as err:
    t5_hf.from_pretrained(tmp_path)
  message = str(err.value)
  assert "missing: decoder.block.1.layer.2.layer_norm.weight" in message
  assert "unexpected: encoder.block.0.layer.0.SelfAttention.q.bias" in message
  assert (
    "encoder.block.1.layer.1.DenseReluDense.wo.weight expected (64, 96) found (64, 7)" in message
  )


def test_extra_layer_and_differing_duplicate_are_errors(ckpt, tmp_path):
  _, model, ckpt_dir = ckpt
  state = stored_state(ckpt_dir)
  state["encoder.block.5.layer.0.layer_norm.weight"] = torch.ones(64)
  state["encoder.embed_tokens.weight"] = torch.randn(VOCAB, 64)
  write_checkpoint(tmp_path, model, state)
  with pytest.raises(t5_hf.CheckpointMismatchError, match="block.5") as err:
    t5_hf.from_pretrained(tmp_path)
  assert "differs from shared.weight: encoder.embed_tokens.weight" in str(err.value)


def test_sharded_safetensors_index(ckpt, tmp_path):
  _, model, ckpt_dir = ckpt
  model.save_pretrained(tmp_path)
  state = stored_state(tmp_path)
  os.remove(tmp_path / "model.safetensors")
  names = sorted(state)
  shards = {
    "model-00001-of-00002.safetensors": names[::2],
    "model-00002-of-00002.safetensors": names[1::2],
  }
  for file, keys in shards.items():
    torch_save_safetensors({k: state[k].contiguous() for k in keys}, str(tmp_path / file))
  index = {"metadata": {}, "weight_map": {k: f for f, keys in shards.items() for k in keys}}
  (tmp_path / "model.safetensors.index.json").write_text(json.dumps(index))
  assert_trees_equal(t5_hf.from_pretrained(tmp_path)[1], t5_hf.from_pretrained(ckpt_dir)[1])


def test_pytorch_bin_loads_with_weights_only(ckpt, tmp_path):
  _, model, ckpt_dir = ckpt
  state = {k: v.clone() for k, v in model.state_dict().items()}  # incl. tied duplicates
  write_checkpoint(tmp_path, model, state, fmt="bin")
  assert not (tmp_path / "model.safetensors").exists()
  assert_trees_equal(t5_hf.from_pretrained(tmp_path)[1], t5_hf.from_pretrained(ckpt_dir)[1])


class _Exploit:
  """Unpickling this runs a shell command (if the loader allows arbitrary callables)."""

  def __init__(self, marker):
    self.marker = marker

  def __reduce__(self):
    return os.system, (f"touch {self.marker}",)


def test_malicious_pickle_is_refused(ckpt, tmp_path):
  _, model, _ = ckpt
  marker = tmp_path / "pwned"
  model.save_pretrained(tmp_path)
  os.remove(tmp_path / "model.safetensors")
  state = dict(model.state_dict(), payload=_Exploit(marker))
  torch.save(state, tmp_path / "pytorch_model.bin")
  assert not marker.exists()
  with pytest.raises(pickle.UnpicklingError):
    t5_hf.from_pretrained(tmp_path)
  assert not marker.exists(), "the pickle's payload ran"


def test_bfloat16_checkpoint(ckpt, tmp_path):
  _, model, ckpt_dir = ckpt
  state = {k: v.to(torch.bfloat16) for k, v in stored_state(ckpt_dir).items()}
  write_checkpoint(tmp_path, model, state)
  cfg, params = t5_hf.from_pretrained(tmp_path, param_dtype=jnp.bfloat16)
  assert {leaf.dtype for leaf in jax.tree.leaves(params)} == {jnp.dtype(jnp.bfloat16)}
  want = {k: v.float().numpy() for k, v in state.items()}
  got = t5_hf.params_to_hf(cfg, params)
  for k in got:
    np.testing.assert_array_equal(got[k], want[k])


def test_untie_on_request_keeps_outputs(tmp_path):
  model = hf_model("v1.0")
  write_checkpoint(tmp_path, model)
  cfg, params = t5_hf.from_pretrained(tmp_path, tie_word_embeddings=False)
  assert not cfg.tie_word_embeddings and cfg.scale_decoder_outputs
  np.testing.assert_array_equal(params["lm_head"]["kernel"], params["shared"]["embedding"].T)
  assert max_abs(our_logits(cfg, params, batch()), torch_logits(model, batch())) < TOL


def test_missing_checkpoint_and_offline_hub_id(tmp_path, monkeypatch):
  with pytest.raises(FileNotFoundError, match="No weights"):
    t5_hf.load_state_dict(tmp_path)
  monkeypatch.setenv("HF_HUB_OFFLINE", "1")
  with pytest.raises(OSError, match="pass its path") as err:
    t5_hf.from_pretrained("alfsum-tests/no-such-t5-checkpoint")
  assert "HF_HUB_OFFLINE" in str(err.value)


# ------------------------------------------------------------------ export


def _random_params(family, scan_layers):
  hf = dict(FAMILIES[family])
  cfg = T5Config(
    vocab_size=VOCAB,
    d_model=64,
    d_kv=32,
    d_ff=96,
    num_heads=4,
    scan_layers=scan_layers,
    num_layers=hf["num_layers"],
    num_decoder_layers=hf.get("num_decoder_layers", hf["num_layers"]),
    feed_forward_proj=hf["feed_forward_proj"],
    tie_word_embeddings=family == "v1.0",
    scale_decoder_outputs=family == "v1.0",
  )
  rng = np.random.default_rng(3)
  return cfg, jax.tree.map(
    lambda s: jnp.asarray(rng.normal(scale=0.2, size=s.shape), s.dtype), param_shapes(cfg)
  )


# The scan layout's names are the loop's (test_scan_layout_is_the_stacked_loop_layout): one
# family with each.
@pytest.mark.parametrize(("family", "scan_layers"), [("v1.0", False), ("v1.1", True)])
def test_export_round_trip(family, scan_layers, tmp_path):
  """Our params -> save_pretrained -> transformers: same logits; and back to us: same params."""
  cfg, params = _random_params(family, scan_layers)
  t5_hf.save_pretrained(cfg, params, tmp_path)
  stored = stored_state(tmp_path)
  assert ("lm_head.weight" in stored) == (family == "v1.1")
  hf = transformers.T5ForConditionalGeneration.from_pretrained(tmp_path).eval()
  assert hf.config.scale_decoder_outputs == (family == "v1.0")
  assert (hf.lm_head.weight is hf.shared.weight) == (family == "v1.0")
  b = batch(1)
  err = max_abs(torch_logits(hf, b), our_logits(cfg, params, b))
  print(f"export {family} scan={scan_layers}: logits max abs {err:.2e}")
  assert err < TOL
  back_cfg, back = t5_hf.from_pretrained(tmp_path, scan_layers=scan_layers)
  assert back_cfg == cfg
  assert_trees_equal(back, params)


def test_save_then_load_hf_checkpoint_is_lossless(ckpt, tmp_path):
  _, model, ckpt_dir = ckpt
  cfg, params = t5_hf.from_pretrained(ckpt_dir)
  t5_hf.save_pretrained(cfg, params, tmp_path)
  original = stored_state(ckpt_dir)
  for k, v in stored_state(tmp_path).items():
    np.testing.assert_array_equal(v.numpy(), original[k].numpy())
  reloaded = transformers.T5ForConditionalGeneration.from_pretrained(tmp_path).eval()
  np.testing.assert_array_equal(torch_logits(reloaded, batch(2)), torch_logits(model, batch(2)))
