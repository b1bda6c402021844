"""Span-corruption pretraining -> save_pretrained -> fine-tuning through init_from (issue 18).

On the synthetic dataset: the pretraining run reads its corpus and learns (its loss falls),
its export is a T5 that transformers scores as we do, and a fine-tuning run that names the
export starts from exactly its weights, with a fresh optimizer.
"""

from __future__ import annotations

import contextlib
import io
import json
import os

import jax
import numpy as np
import pytest
import torch
from transformers import T5ForConditionalGeneration

from alfsum_jax import config_lib, experiment, metric_writers, runner, train
from alfsum_jax.data import pipeline, pretrain, tokenizers


def _config(arg: str, data_dir: str, **overrides):
  c = config_lib.load_config_file(f"{arg},data_dir={data_dir}")
  c.progress_bar = False
  c.log_every = 1
  c.update_from_flattened_dict(overrides)
  return c


@pytest.fixture(scope="module")
def pretrained(synthetic_data, tmp_path_factory):
  """A tiny T5 pretrained 30 steps on the synthetic corpus, and its Hugging Face export."""
  workdir = str(tmp_path_factory.mktemp("pretrain"))
  config = _config(
    "configs/pretrain.py:smoke", synthetic_data.data_dir, num_train_steps=30, checkpoint_every=30,
    **{"optimizer.learning_rate": 3e-3},
  )  # fmt: skip
  with contextlib.redirect_stdout(io.StringIO()):
    train.train_and_evaluate(config, workdir)
  config.export_dir = os.path.join(workdir, "hf")
  runner.run("export", config, workdir)
  return config, workdir


def test_pretraining_reads_its_corpus_and_learns(pretrained, synthetic_data):
  config, workdir = pretrained
  with open(os.path.join(workdir, train.TRUNCATION_FILE)) as f:
    truncation = json.load(f)
  assert list(truncation) == ["train"]  # no eval split: the targets are dropped spans
  corpus = pretrain.TextSource(synthetic_data.data_dir, "train")
  assert truncation["train"]["examples"] == len(corpus)
  losses = [r["train/loss"] for r in metric_writers.read_metrics(workdir) if "train/loss" in r]
  assert len(losses) == 30 and np.mean(losses[-5:]) < np.mean(losses[:5]) - 0.5


def test_the_export_scores_span_corruption_as_the_run_does(pretrained, synthetic_data):
  config, workdir = pretrained
  exp, variables, _ = experiment.load_for_inference(config, workdir)
  tok = tokenizers.load_tokenizer("words:all", synthetic_data.data_dir)
  batch = next(iter(pipeline.train_dataset(synthetic_data.data_dir, exp.spec, tok, tok, seed=1)))
  inputs = {k: batch[k] for k in ("encoder_input_tokens", "decoder_input_tokens")}
  ours = exp.module.apply(variables, inputs, deterministic=True)
  hf = T5ForConditionalGeneration.from_pretrained(config.export_dir).eval()
  with torch.no_grad():
    theirs = hf(
      input_ids=torch.tensor(batch["encoder_input_tokens"], dtype=torch.long),
      attention_mask=torch.tensor(batch["encoder_input_tokens"] > 0),
      decoder_input_ids=torch.tensor(batch["decoder_input_tokens"], dtype=torch.long),
    ).logits.numpy()
  mask = batch["decoder_loss_weights"] > 0
  np.testing.assert_allclose(np.asarray(ours)[mask], theirs[mask], atol=2e-4, rtol=1e-4)


def test_finetuning_through_init_from_starts_from_the_pretrained_weights(
  pretrained, synthetic_data, tmp_path
):
  config, workdir = pretrained
  _, variables, _ = experiment.load_for_inference(config, workdir)
  fine = _config(
    f"configs/t5.py:input=pddl,target=summary,init_from={config.export_dir},"
    "tokenizer=words:all,smoke",
    synthetic_data.data_dir, num_train_steps=2, checkpoint_every=2,
  )  # fmt: skip
  fine.evals = {}
  captured = {}
  initial_state = train._initial_state

  def capture(*args):
    state, origin = initial_state(*args)
    captured["state"], captured["origin"] = jax.device_get(state), origin
    return state, origin

  with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(io.StringIO()):
    mp.setattr(train, "_initial_state", capture)
    train.train_and_evaluate(fine, str(tmp_path / "fine"))
  assert captured["origin"] == f"init_from {config.export_dir} (Hugging Face T5)"
  start = captured["state"]
  assert int(start.step) == 0
  got = jax.tree_util.tree_leaves_with_path(start.params)
  want = dict(
    (jax.tree_util.keystr(p), np.asarray(x))
    for p, x in jax.tree_util.tree_leaves_with_path(jax.device_get(variables["params"]))
  )
  assert {jax.tree_util.keystr(p) for p, _ in got} == set(want)
  differ = [k for k, x in ((jax.tree_util.keystr(p), x) for p, x in got) if not (
    np.array_equal(x, want[k])
  )]  # fmt: skip
  assert not differ, f"{len(differ)} of {len(got)} arrays differ from the pretrained run"
