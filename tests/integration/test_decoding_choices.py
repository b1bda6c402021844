"""Inference-time levers on a trained run (checkpoint averaging, MBR decoding) and the
truncation counts of train and eval, end to end.

A tiny T5 (``configs/t5.py:smoke``) trains 6 steps on the session's synthetic
dataset, keeping the checkpoints of steps 2, 4 and 6; eval then averages them
or decodes with minimum-Bayes-risk selection.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import json
import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from alfsum_jax import (
  averaging,
  checkpointing,
  config_lib,
  decoding,
  evaluation,
  experiment,
  mbr_tune,
  predict,
  retrieval,
  runner,
  train,
)
from alfsum_jax.contract import EOS_ID
from alfsum_jax.data import pipeline


@pytest.fixture(scope="module")
def trained(synthetic_data, tmp_path_factory):
  config = config_lib.load_config_file(f"configs/t5.py:smoke,data_dir={synthetic_data.data_dir}")
  config.progress_bar = False
  config.evals = ml_collections.ConfigDict()
  config.num_train_steps = 6
  config.checkpoint_every = 2
  config.keep_checkpoints = 3
  config.async_checkpoints = False
  config.data.source_buckets = (4, 8)  # shorter than every synthetic plan: the run must say so
  workdir = str(tmp_path_factory.mktemp("levers") / "run")
  with contextlib.redirect_stdout(io.StringIO()) as out:
    train.train_and_evaluate(config, workdir)
  return config, workdir, out.getvalue()


def _params_at(config, workdir, step):
  exp, variables, _ = experiment.load_for_inference(config, workdir, step=step)
  return jax.device_get(variables["params"])


def test_average_checkpoints_is_the_mean_of_the_newest_params(trained):
  config, workdir, _ = trained
  assert averaging.newest_steps(workdir, 2) == [4, 6]
  averaged = config.copy_and_resolve_references()
  averaged.average_checkpoints = 2
  _, variables, step = experiment.load_for_inference(averaged, workdir)
  assert step == 6
  got = jax.device_get(variables["params"])
  p4, p6 = _params_at(config, workdir, 4), _params_at(config, workdir, 6)
  want = jax.tree.map(lambda a, b: ((a.astype(np.float32) + b) / 2).astype(a.dtype), p4, p6)
  jax.tree.map(lambda g, w: np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-7), got, want)
  assert any((a != b).any() for a, b in zip(jax.tree.leaves(p4), jax.tree.leaves(p6)))
  averaged.average_checkpoints = 4
  with pytest.raises(
    checkpointing.CheckpointError, match=r"kept 3 checkpoint\(s\) \(steps \[2, 4, 6\]\)"
  ):
    experiment.load_for_inference(averaged, workdir)


def test_eval_with_averaging_and_mbr_writes_its_own_files(trained):
  config, workdir, _ = trained
  c = config.copy_and_resolve_references()
  c.average_checkpoints = 3
  c.decode.mbr_samples = 4
  with contextlib.redirect_stdout(io.StringIO()) as out:
    result = runner.run_eval(c, workdir)
  tag = "greedy_mbr4_eps0.02_avg3"
  path = os.path.join(workdir, "eval", f"metrics_valid_seen_dedup_{tag}.json")
  with open(path) as f:
    written = json.load(f)
  assert written["decode_tag"] == "greedy_mbr4_eps0.02" and written["mbr_samples"] == 4
  assert written["average_checkpoints"] == 3 and written["decode_seconds_per_example"] > 0
  for key in ("rouge1_recall", "rouge2_recall", "rougeL_f1", "bleu", "bleu1_precision"):
    assert 0.0 <= written[f"paper/{key}"] <= 1.0
  assert written["num_examples"] == result["num_examples"] > 0
  assert "averaged over checkpoints [2, 4, 6]" in out.getvalue()


def test_eval_with_retrieved_hypotheses_keeps_train_annotations_of_similar_plans(trained):
  config, workdir, _ = trained
  c = config.copy_and_resolve_references()
  c.decode.update(dict(mbr_samples=4, retrieved=2, mbr_references="retrieved"))
  with contextlib.redirect_stdout(io.StringIO()):
    result = runner.run_eval(c, workdir)
  tag = "greedy_mbr4_eps0.02_ret2_vsretrieved"
  assert result["decode_tag"] == tag and result["retrieved"] == 2
  kept = [result[f"mbr_kept_{k}"] for k in ("output", "sample", "retrieved")]
  assert sum(kept) == pytest.approx(1.0)
  with open(os.path.join(workdir, "eval", f"predictions_valid_seen_dedup_{tag}.jsonl")) as f:
    rows = [json.loads(line) for line in f]
  assert len(rows) == result["num_examples"]
  assert sum(r["mbr_kept"] == "retrieved" for r in rows) == round(kept[2] * len(rows))
  # what was kept from retrieval is an annotation of one of the two nearest train trajectories
  exp = experiment.build(c)
  index = retrieval.TrainIndex.open(c.data.data_dir, "pddl", "summary")
  for row in rows:
    if row["mbr_kept"] == "retrieved":
      targets = index.targets(row["input"], 2)
      assert row["prediction"] in {exp.target_tok.decode(exp.target_tok.encode(t)) for t in targets}
  # against the retrieved annotations alone, a tiny 6-step model's own outputs rarely win
  assert kept[2] > 0


def test_truncation_is_counted_at_train_start_and_in_every_eval(trained):
  config, workdir, output = trained
  exp = experiment.build(config)
  with open(os.path.join(workdir, train.TRUNCATION_FILE)) as f:
    written = json.load(f)
  assert set(written) == {"train"}  # the fixture's config has no periodic eval
  want = pipeline.truncation_stats(
    config.data.data_dir, exp.spec, exp.source_tok, exp.target_tok, split="train"
  )
  assert written["train"] == want.to_json()
  assert want.source_truncated > 0.01 * want.examples
  assert f"warning: train: {want.source_truncated} of {want.examples} examples" in output
  with contextlib.redirect_stdout(io.StringIO()):
    result = runner.run_eval(config, workdir)
  valid = pipeline.truncation_stats(
    config.data.data_dir, exp.spec, exp.source_tok, exp.target_tok, split="valid_seen", dedup=True
  )
  assert (result["source_truncated"], result["target_truncated"]) == (
    valid.source_truncated,
    valid.target_truncated,
  )
  assert valid.examples == result["num_examples"]


def test_candidate_log_probs_of_t5_equal_its_teacher_forced_log_softmax(trained):
  """T5's cached decoder (its configured beam layout, and each other one) scores MBR's
  candidates as the full teacher-forced forward pass does."""
  config, workdir, _ = trained
  exp, variables, _ = experiment.load_for_inference(config, workdir)
  rng = np.random.default_rng(0)
  vocab = exp.module.vocab_size
  encoder = rng.integers(3, vocab, size=(2, 8)).astype(np.int32)
  pool = rng.integers(3, vocab, size=(2, 4, 6)).astype(np.int32)
  pool[:, 0, 2], pool[:, 0, 3:] = EOS_ID, 0  # 3 tokens, EOS last; candidate 1 never ends
  pool[:, 3] = 0  # a filler
  batch = {"encoder_input_tokens": jnp.asarray(encoder)}
  want = np.zeros((2, 4))
  for c in range(4):
    shifted = np.concatenate([np.zeros((2, 1), np.int32), pool[:, c, :-1]], axis=1)
    fed = dict(batch, decoder_input_tokens=jnp.asarray(shifted))
    logp = np.asarray(jax.nn.log_softmax(exp.module.apply(variables, fed, deterministic=True), -1))
    for b in range(2):
      end = {0: 3, 1: 6, 2: 6, 3: 0}[c]
      want[b, c] = logp[b, np.arange(end), pool[b, c, :end]].sum()
  for layout in ("tiled", "shared", "addressed"):
    module = exp.module.clone(config=dataclasses.replace(exp.module.config, beam_layout=layout))
    got, length = decoding.candidate_log_probs(module, variables, batch, jnp.asarray(pool))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-4, err_msg=layout)
    np.testing.assert_array_equal(np.asarray(length)[0], [3, 6, 6, 0])


def test_eval_with_the_model_judging_mbr_candidates_keeps_its_likeliest(trained):
  """With a weight that drowns the utilities, MBR keeps the candidate the model finds likeliest
  per token, so nothing it kept is less likely than the greedy output, which is a candidate."""
  config, workdir, _ = trained
  c = config.copy_and_resolve_references()
  c.decode.update(dict(mbr_samples=4, mbr_likelihood=1e3, mbr_likelihood_alpha=1.0))
  with contextlib.redirect_stdout(io.StringIO()):
    result = runner.run_eval(c, workdir)
  tag = "greedy_mbr4_eps0.02_lik1000_la1"
  assert result["decode_tag"] == tag and result["mbr_likelihood"] == 1e3
  with open(os.path.join(workdir, "eval", f"predictions_valid_seen_dedup_{tag}.jsonl")) as f:
    rows = [json.loads(line) for line in f]
  with contextlib.redirect_stdout(io.StringIO()):
    greedy = runner.run_eval(config, workdir)
  with open(
    os.path.join(workdir, "eval", f"predictions_valid_seen_dedup_{greedy['decode_tag']}.jsonl")
  ) as f:
    greedy_rows = [json.loads(line) for line in f]
  assert [r["example_id"] for r in greedy_rows] == [r["example_id"] for r in rows]
  exp, variables, _ = experiment.load_for_inference(config, workdir)
  pairs = [(r["prediction"], g["prediction"]) for r, g in zip(rows, greedy_rows)]
  per_token = _per_token_log_probs(exp, variables, [r["input"] for r in rows], pairs)
  assert (per_token[:, 0] >= per_token[:, 1] - 1e-4).all()
  # --mode=predict's path (decode_sources) judges the same way
  inputs = [r["input"] for r in greedy_rows[:4]]
  settings = exp.decode_settings(mbr_samples=4, mbr_likelihood=1e3, mbr_likelihood_alpha=1.0)
  judged = predict.predict_texts(exp, variables, inputs, settings)
  pairs = [(text, g["prediction"]) for text, g in zip(judged, greedy_rows)]
  per_token = _per_token_log_probs(exp, variables, inputs, pairs)
  assert (per_token[:, 0] >= per_token[:, 1] - 1e-4).all()


def _per_token_log_probs(exp, variables, source_texts, candidates):
  """[B, C] log p / tokens of each source's candidate texts, in one scorer call."""
  sources = [ids for ids, _ in predict.encode_sources(exp, source_texts)]
  ids = [[[*exp.target_tok.encode(t), EOS_ID] for t in texts] for texts in candidates]
  encoder = np.zeros((len(sources), max(map(len, sources))), np.int32)
  for b, source in enumerate(sources):
    encoder[b, : len(source)] = source
  pool = np.zeros((len(ids), len(ids[0]), max(len(x) for row in ids for x in row)), np.int32)
  for b, row in enumerate(ids):
    for c, x in enumerate(row):
      pool[b, c, : len(x)] = x
  score = jax.jit(functools.partial(decoding.candidate_log_probs, exp.module))
  logp, n = score(variables, {"encoder_input_tokens": jnp.asarray(encoder)}, jnp.asarray(pool))
  return np.asarray(logp) / np.asarray(n)


def test_saved_mbr_pools_choose_again_as_an_eval_with_those_settings_would(trained, tmp_path):
  """An eval's saved pools, chosen from again under other settings by mbr_tune, give the
  predictions an eval with those settings makes (the same samples: the same seed), and its own
  settings give its own predictions."""
  config, workdir, _ = trained
  base = dict(
    mbr_samples=4, retrieved=3, mbr_references="both", mbr_sample_weight=0.3,
    retrieved_sharpness=2.0,
  )  # fmt: skip

  def eval_with(save=False, **changes):
    c = config.copy_and_resolve_references()
    c.decode.update({**base, **changes})
    c.eval_save_pools = save
    with contextlib.redirect_stdout(io.StringIO()) as out:
      result = runner.run_eval(c, workdir)
    path = os.path.join(
      workdir, "eval", f"predictions_valid_seen_dedup_{result['decode_tag']}.jsonl"
    )
    with open(path) as f:
      return result, [json.loads(line) for line in f], out.getvalue()

  result, rows, printed = eval_with(save=True)
  pools = os.path.join(workdir, "eval", f"pools_valid_seen_dedup_{result['decode_tag']}.json")
  assert f"wrote {pools}" in printed
  payload = evaluation.read_mbr_pools(pools)
  assert len(payload["rows"]) == len(rows) == result["num_examples"]
  assert "mbr_pool" not in rows[0]  # the predictions file is as without the pools
  pool = payload["rows"][0]["pool"]
  assert pool["origins"][:5] == ["output"] + ["sample"] * 4 and len(pool["log_prob"]) == len(
    pool["texts"]
  )
  assert {r for r, o in zip(pool["rank"], pool["origins"]) if o == "retrieved"} <= {0, 1, 2}
  # its own settings: the eval's figures
  entries = mbr_tune.tune([pools], {})
  for key in mbr_tune.HEADLINE:
    assert entries[0]["mean"][key] == pytest.approx(result[key], abs=1e-12)
  # other settings, offline and online
  for changes in (
    dict(mbr_likelihood=1e3, mbr_likelihood_alpha=1.0),
    dict(retrieved=1),
    dict(mbr_references="retrieved", retrieved_sharpness=0.0, mbr_sample_weight=0.5),
    dict(mbr_sample_weight=0.9, mbr_utility="rouge2"),
  ):
    online, online_rows, _ = eval_with(**changes)
    offline = mbr_tune.rechoose(payload, mbr_tune.variant(mbr_tune.settings_of(payload), changes))
    assert [r["prediction"] for r in offline] == [r["prediction"] for r in online_rows], changes
    assert [r["mbr_kept"] for r in offline] == [r["mbr_kept"] for r in online_rows], changes
  with pytest.raises(ValueError, match="retrieved 5: the pools hold 3"):
    mbr_tune.tune([pools], {"retrieved": [5]})
  # a pool that its settings do not choose from as its eval did is refused, by row
  payload["rows"][0]["prediction"] = "not what was chosen"
  broken = tmp_path / "pools.json"
  broken.write_text(json.dumps(payload))
  with pytest.raises(ValueError, match=r"choose otherwise than its eval did on 1 of .*rows\[0\]"):
    mbr_tune.tune([str(broken)], {})
