"""Inference-time levers on a trained run (checkpoint averaging, MBR decoding) and the
truncation counts of train and eval, end to end.

A tiny T5 (``configs/t5.py:smoke``) trains 6 steps on the session's synthetic
dataset, keeping the checkpoints of steps 2, 4 and 6; eval then averages them
or decodes with minimum-Bayes-risk selection.
"""

from __future__ import annotations

import contextlib
import io
import json
import os

import jax
import ml_collections
import numpy as np
import pytest

from alfsum_jax import averaging, checkpointing, config_lib, experiment, retrieval, runner, train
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
