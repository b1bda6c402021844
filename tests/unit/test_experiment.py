"""Building an experiment from a config: sizes, kernels, decode settings, init_from, old configs."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from alfsum_jax import backends, checkpointing, config_lib, experiment, runner, steps
from alfsum_jax.contract import EOS_ID
from alfsum_jax.data import tokenizers
from alfsum_jax.models import registry, t5, t5_hf


def load(arg: str = "", path: str = "configs/t5.py") -> ml_collections.ConfigDict:
  return config_lib.load_config_file(f"{path}:{arg}" if arg else path)


def n_params(exp: experiment.Experiment) -> int:
  _, abstract, _ = exp.state_setup(exp.optimizer()[0], jax.random.PRNGKey(0))
  return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(abstract.params))


# ----------------------------------------------------------------------------- config files


@pytest.mark.parametrize("source", ["pddl", "actions"])
@pytest.mark.parametrize("target", ["summary", "instructions"])
def test_t5_config_rows_build_t5_small(source, target):
  config = load(f"input={source},target={target}")
  assert (config.data.source_view, config.data.target_view) == (source, target)
  assert config.model.name == "t5" and config.model.t5.size == "small"
  assert max(config.data.source_buckets) == (768 if source == "actions" else 128)
  assert max(config.data.target_buckets) == (192 if target == "instructions" else 48)
  exp = experiment.build(config, load_tokenizers=False)
  assert 60_000_000 < n_params(exp) < 61_000_000  # t5-small: 60.5M
  smoke = load(f"input={source},target={target},smoke")
  assert smoke.model.t5.size == "tiny" and smoke.num_train_steps < 10


def test_config_arguments_are_checked():
  assert load("", "configs/quickstart.py").data.data_dir == "data/synthetic"
  with pytest.raises(KeyError, match="'inptu' unknown"):
    load("inptu=pddl")
  with pytest.raises(KeyError, match="unknown text view 'pdl'"):
    load("input=pdl")
  with pytest.raises(ValueError, match=r"smoke='ture'"):
    load("smoke=ture")


def test_named_sizes_and_overrides():
  base = experiment.build(load("size=base"), load_tokenizers=False)
  assert (base.module.config.d_model, base.module.config.num_layers) == (768, 12)
  assert 222_000_000 < n_params(base) < 224_000_000  # t5-base: 223M
  config = load("size=tiny")
  config.model.t5.num_heads = 2
  tiny = experiment.build(config, load_tokenizers=False).module.config
  assert (tiny.d_model, tiny.num_heads) == (t5.SIZES["tiny"]["d_model"], 2)
  xl = experiment.build(load("size=xl"), load_tokenizers=False).module.config
  assert xl.is_gated and not xl.tie_word_embeddings and xl.d_model == 2048
  # the accelerator sizes bring their settings (docs/SCALING.md): bf16, scan, FSDP
  for size in ("base", "large", "xl"):
    c = load(f"size={size}")
    assert (c.model.t5.dtype, c.model.t5.scan_layers, c.mesh.fsdp) == ("bfloat16", True, -1)
    assert not c.model.t5.remat
  assert load("size=small").model.t5.dtype == "float32"


def test_a_config_saved_before_sizes_had_names_still_builds():
  """Runs saved before 2026-12-16 store model.t5.preset and zeros for 'the preset's value'."""
  legacy = load("smoke").to_dict()
  t5_block = legacy["model"]["t5"]
  del t5_block["size"], t5_block["scale_decoder_outputs"]
  t5_block.update(
    preset="tiny", d_model=0, d_kv=0, d_ff=0, num_layers=0, num_decoder_layers=0, num_heads=0
  )
  t5_block.update(feed_forward_proj="relu", tie_word_embeddings=True)
  del legacy["model"]["kernels"]
  old = experiment.build(ml_collections.ConfigDict(legacy), load_tokenizers=False)
  new = experiment.build(load("smoke"), load_tokenizers=False)
  assert old.module.config == new.module.config


# ----------------------------------------------------------------------------- kernels


def test_kernels_follow_the_platform_unless_set():
  exp = experiment.build(load("smoke"), load_tokenizers=False)
  assert exp.kernels == "cpu" and exp.decode.kernels == "cpu"
  assert exp.module.config.fast_matmul and exp.module.config.beam_layout == "addressed"
  config = load("smoke")
  config.model.kernels = "xla"
  exp = experiment.build(config, load_tokenizers=False)
  assert exp.kernels == "xla" and not exp.module.config.fast_matmul
  assert exp.module.config.beam_layout == "tiled"
  assert backends.resolve_kernels("auto", "tpu") == "tpu"
  assert backends.resolve_kernels("auto", "gpu") == "xla"  # nothing measured there: plain forms
  tpu = t5.T5Config().with_kernels("tpu")
  assert not tpu.fast_matmul and tpu.fast_dropout and tpu.beam_layout == "addressed"
  config.model.kernels = "fast"
  with pytest.raises(experiment.ConfigError, match=r"config.model.kernels='fast'"):
    experiment.build(config, load_tokenizers=False)


# ----------------------------------------------------------------------------- decode settings


def test_one_decode_rule_for_every_mode():
  inst = experiment.build(load("target=instructions"), load_tokenizers=False)
  assert inst.decode.max_len == 192  # the largest target bucket
  summary = experiment.build(load("target=summary"), load_tokenizers=False)
  assert summary.decode.max_len == 48
  config = load("target=instructions")
  config.decode.update(dict(max_len=100, beam_size=4, length_penalty=1.0, no_repeat_ngram=3))
  d = experiment.build(config, load_tokenizers=False).decode
  assert (d.max_len, d.beam_size, d.length_penalty, d.no_repeat_ngram) == (100, 4, 1.0, 3)
  assert d == d.__class__(**d.as_dict())
  assert inst.decode_settings(beam_size=4, max_len=None).max_len == 192


def _never_ending_t5_params(exp):
  """Tiny-T5 params whose greedy output never contains EOS.

  The LM head is tied to the embedding (v1.0): the EOS row is zeroed, so its
  logit is 0, and token 5's row is minus token 4's, so one of them always has a
  logit >= 0 and argmax (first index on ties aside) never picks EOS.
  """
  params = steps.init_state(
    exp.module, exp.optimizer()[0], exp.dummy_batch(1), jax.random.PRNGKey(0)
  ).params
  emb = np.array(params["shared"]["embedding"])
  emb[EOS_ID] = 0.0
  emb[5] = -emb[4]
  return {**params, "shared": {"embedding": jnp.asarray(emb)}}


def test_predict_mode_decodes_as_far_as_eval_does(synthetic_data, tmp_path):
  """Regression: predict and pipeline modes cut outputs at 64 tokens, eval at the largest bucket."""
  config = load(f"target=instructions,size=tiny,data_dir={synthetic_data.data_dir}")
  config.data.batch_size = 2
  exp = experiment.build(config)
  state = steps.init_state(
    exp.module, exp.optimizer()[0], exp.dummy_batch(1), jax.random.PRNGKey(0)
  )
  state = state.replace(params=_never_ending_t5_params(exp))
  workdir = str(tmp_path / "run")
  manager = checkpointing.make_manager(workdir, async_save=False)
  checkpointing.save(manager, 1, state, {}, checkpointing.config_to_json(config), force=True)
  manager.wait_until_finished()
  config.predict_input = "GotoLocation desk, PickupObject pen"
  result = runner.run_predict(config, workdir)
  assert result["num_tokens"] == 192 > 64


# ----------------------------------------------------------------------------- init_from


def test_init_from_kinds(tmp_path):
  run = tmp_path / "run"
  (run / "checkpoints").mkdir(parents=True)
  hf = tmp_path / "hf"
  hf.mkdir()
  (hf / "config.json").write_text("{}")
  assert experiment.init_from_kind("") == ""
  assert experiment.init_from_kind(str(run)) == "run"
  assert experiment.init_from_kind(str(hf)) == "hf"
  assert experiment.init_from_kind("t5-base") == experiment.init_from_kind("google/flan-t5-base")
  assert experiment.init_from_kind("t5-base") == "hf"
  with pytest.raises(FileNotFoundError, match="neither checkpoints/"):
    experiment.init_from_kind(str(tmp_path))


def test_an_unreachable_hub_id_fails_clearly_and_creates_nothing(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  monkeypatch.setenv("HF_HUB_OFFLINE", "1")
  monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))  # an empty hub cache
  config = load("init_from=t5-base")
  assert (
    config.model.t5.size == registry.PRETRAINED and config.data.target_tokenizer == "hf:t5-base"
  )
  with pytest.raises(OSError, match=r"'t5-base' is neither a local directory nor a Hugging Face"):
    experiment.build(config, load_tokenizers=False)
  assert not (tmp_path / "t5-base").exists()


@pytest.fixture(scope="module")
def tiny_hf_t5(tmp_path_factory):
  """A transformers T5 (t5-base's layout at a tiny size) saved with ``save_pretrained``."""
  transformers = pytest.importorskip("transformers")
  torch = pytest.importorskip("torch")
  torch.manual_seed(0)
  cfg = transformers.T5Config(
    vocab_size=320, d_model=32, d_kv=8, d_ff=64, num_layers=2, num_heads=4,
    feed_forward_proj="relu", tie_word_embeddings=True,
  )  # fmt: skip
  out = tmp_path_factory.mktemp("tiny_hf_t5")
  transformers.T5ForConditionalGeneration(cfg).save_pretrained(out)
  return str(out)


def test_init_from_a_hugging_face_t5_takes_its_shape(tiny_hf_t5):
  config = load(f"init_from={tiny_hf_t5},tokenizer=spm")
  exp = experiment.build(config, load_tokenizers=False)
  got = exp.module.config
  assert (got.d_model, got.num_layers, got.vocab_size) == (32, 2, 320)
  assert exp.init_from == "hf" and exp.pretrained_params is not None
  want = t5_hf.from_pretrained(tiny_hf_t5)[1]
  np.testing.assert_array_equal(
    np.asarray(exp.pretrained_params["shared"]["embedding"]),
    np.asarray(want["shared"]["embedding"]),
  )
  shapes_only = experiment.build(config, load_tokenizers=False, load_weights=False)
  assert shapes_only.pretrained_params is None and shapes_only.module.config == got


def test_a_pretrained_t5_is_loaded_in_the_layout_the_config_asks_for(tiny_hf_t5):
  config = load(f"init_from={tiny_hf_t5},tokenizer=spm")
  config.model.t5.update(dict(scan_layers=True, param_dtype="bfloat16"))
  exp = experiment.build(config, load_tokenizers=False)
  _, abstract, _ = exp.state_setup(exp.optimizer()[0], jax.random.PRNGKey(0))
  want = jax.tree.map(lambda x: (x.shape, x.dtype), abstract.params)
  assert jax.tree.map(lambda x: (x.shape, x.dtype), exp.pretrained_params) == want
  assert exp.pretrained_params["encoder"]["layers"]["mlp"]["wi"]["kernel"].shape[0] == 2  # stacked


def test_a_pretrained_t5_refuses_a_tokenizer_of_another_vocabulary(tiny_hf_t5, synthetic_data):
  config = load(f"init_from={tiny_hf_t5},tokenizer=spm,data_dir={synthetic_data.data_dir}")
  size = tokenizers.load_tokenizer("spm", synthetic_data.data_dir).vocab_size
  assert size != 320
  with pytest.raises(
    experiment.ConfigError, match=rf"vocabulary of 320, but .*'spm' has {size} pieces: use .*'hf:"
  ):
    experiment.build(config, load_weights=False)
  config.data.check_vocab = False  # a stand-in: ids the tokenizer lacks decode as <unk>
  exp = experiment.build(config, load_weights=False)
  assert exp.module.config.vocab_size == 320
  assert exp.target_tok.decode([319, 5, EOS_ID]) == exp.target_tok.decode([2, 5])


def test_configured_sizes_must_match_a_pretrained_checkpoint(tiny_hf_t5):
  config = load(f"init_from={tiny_hf_t5},tokenizer=spm,size=small")
  with pytest.raises(
    registry.ConfigMismatchError, match=r"model.t5.d_model=512 \(checkpoint: 32\)"
  ):
    experiment.build(config, load_tokenizers=False, load_weights=False)
  config = load(f"init_from={tiny_hf_t5},tokenizer=spm")
  config.model.t5.d_ff = 64  # the checkpoint's own value: fine
  experiment.build(config, load_tokenizers=False, load_weights=False)


def test_load_for_inference_needs_a_run_and_writes_nothing(tmp_path):
  config = load("smoke")
  with pytest.raises(checkpointing.CheckpointError, match="not_a_run: no such folder"):
    experiment.load_for_inference(config, str(tmp_path / "not_a_run"))
  assert not (tmp_path / "not_a_run").exists()
  assert (
    json.loads(json.dumps(checkpointing.config_to_json(config)))["model"]["t5"]["size"] == "tiny"
  )
  assert not os.listdir(tmp_path)


# ----------------------------------------------------------------------------- ensembles


def _save_untrained_run(config, workdir: str, seed: int) -> None:
  exp = experiment.build(config)
  state = steps.init_state(
    exp.module, exp.optimizer()[0], exp.dummy_batch(1), jax.random.PRNGKey(seed)
  )
  manager = checkpointing.make_manager(workdir, async_save=False)
  checkpointing.save(manager, 1, state, {}, checkpointing.config_to_json(config), force=True)
  manager.wait_until_finished()
  with open(os.path.join(workdir, experiment.RUN_CONFIG), "w") as f:  # as training writes it
    json.dump(checkpointing.config_to_json(config), f)


def test_an_ensemble_of_runs_evaluates_as_one_and_refuses_a_run_of_another_model(
  synthetic_data, tmp_path
):
  config = load(f"size=tiny,data_dir={synthetic_data.data_dir}")
  config.data.batch_size = 4
  config.progress_bar = False
  first, second, wider = (str(tmp_path / name) for name in ("first", "second", "wider"))
  _save_untrained_run(config, first, seed=0)
  _save_untrained_run(config, second, seed=1)
  other = ml_collections.ConfigDict(config.to_dict())
  other.model.t5.d_ff = 2 * experiment.build(config).module.config.d_ff
  _save_untrained_run(other, wider, seed=2)
  alone = [runner.run_eval(config, run)["loss"] for run in (first, second)]

  config.ensemble = second
  result = runner.run_eval(config, first)
  assert result["ensemble"] == [first, second]
  # the cross-entropy of the mean probability: below the members' mean loss, unlike either
  assert result["loss"] <= sum(alone) / 2 and not np.isclose(result["loss"], alone[0])
  names = os.listdir(os.path.join(first, "eval"))
  assert any(n.startswith("metrics_") and n.endswith("_ens2.json") for n in names), names

  config.ensemble = wider
  with pytest.raises(experiment.ConfigError, match="wider is not a run of the same model") as e:
    runner.run_eval(config, first)
  assert "config.model.t5.d_ff" in str(e.value)
  config.ensemble = f"{second},{second}"
  with pytest.raises(experiment.ConfigError, match="named twice"):
    runner.run_eval(config, first)
  config.ensemble = second
  with pytest.raises(ValueError, match="--mode=eval and --mode=predict only, not --mode=export"):
    runner.run("export", config, first)
