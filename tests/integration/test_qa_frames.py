"""The models that read frames and text answer questions (issue 19): configs/frames.py with
``task=qa`` trains multimodal and t5_multimodal on synthetic frame features beside the question,
and scores the answers per question type."""

from __future__ import annotations

import contextlib
import dataclasses
import io

import numpy as np
import pytest

from alfsum_jax import config_lib, experiment, metric_writers, train
from alfsum_jax.data import (
  frames,
  pipeline,
  preprocess,
  qa,
  qa_shards,
  shards,
  synthetic,
  synthetic_features,
)

RUNS = {  # configs/frames.py argument -> (model, source_view)
  "model=multimodal,task=qa": ("multimodal", "none"),
  "model=t5_multimodal,task=qa": ("t5_multimodal", "none"),
}
STEPS = 20
EVAL_EXAMPLES = 8  # one batch


@pytest.fixture(scope="module")
def frames_qa_data(tmp_path_factory):
  """Synthetic trajectories with frame features, their shards and QA shards (own folder)."""
  root = tmp_path_factory.mktemp("frames_qa")
  alfred_root, split_file = synthetic.write_synthetic_alfred(
    str(root / "raw"), num_train=12, num_valid_seen=4, num_valid_unseen=2
  )
  synthetic_features.write_feature_files(alfred_root, str(root / "features"))
  data_dir = str(root / "data")
  preprocess.preprocess(
    alfred_root, split_file, data_dir, spm_vocab_size=200, features_root=str(root / "features"),
    show_progress=False,
  )  # fmt: skip
  qa_dir = str(root / "qa")
  manifest = qa_shards.build_qa(data_dir, qa_dir, seed=0)
  return data_dir, qa_dir, manifest


def _config(arg: str, data_dir: str, qa_dir: str):
  c = config_lib.load_config_file(
    f"configs/frames.py:smoke,{arg},data_dir={data_dir},qa_dir={qa_dir}"
  )
  c.num_train_steps = c.checkpoint_every = STEPS
  c.log_every, c.eval_every = 5, 0
  c.progress_bar, c.async_checkpoints = False, False
  # one shape per input: one compile of each program
  c.data.source_buckets, c.data.target_buckets, c.data.frame_buckets = (64,), (16,), (64,)
  c.model.rnn.dropout = c.model.t5.dropout_rate = 0.0
  c.optimizer.update(dict(learning_rate=3e-3, warmup_steps=5, schedule="constant"))
  c.decode.max_len = 0  # the target bucket
  for e in c.evals.values():
    e.max_examples = EVAL_EXAMPLES
  return c


@pytest.fixture(scope="module", params=list(RUNS))
def trained(request, frames_qa_data, tmp_path_factory):
  data_dir, qa_dir, _ = frames_qa_data
  c = _config(request.param, data_dir, qa_dir)
  workdir = str(tmp_path_factory.mktemp("run"))
  with contextlib.redirect_stdout(io.StringIO()):
    result = train.train_and_evaluate(c, workdir)
  return request.param, c, workdir, result


def test_batches_hold_the_trajectory_frames_and_the_question(trained, frames_qa_data):
  arg, c, _, _ = trained
  data_dir, _, _ = frames_qa_data
  model, view = RUNS[arg]
  assert (c.model.name, c.data.source_view, c.data.task) == (model, view, "qa")
  exp = experiment.build(c)
  batch = next(
    iter(
      pipeline.train_dataset(
        data_dir,
        exp.spec,
        exp.source_tok,
        exp.target_tok,
        seed=0,
        batch_maps=exp.batch_maps("train"),
      )
    )
  )
  records = pipeline.open_records(data_dir, "train", exp.spec)
  store = frames.FrameStore(data_dir, "train")
  length = batch["encoder_features"].shape[1]
  for row, index in enumerate(batch["example_index"]):
    record = records[int(index)]
    prompt = record[view].decode()
    assert prompt == qa_shards.question_source(record["question"].decode(), None)
    tokens = batch["encoder_input_tokens"][row]
    assert list(tokens[tokens > 0][:-1]) == exp.source_tok.encode(prompt)
    target = batch["decoder_target_tokens"][row]
    assert list(target[target > 0][:-1]) == exp.target_tok.encode(record["answer"].decode())
    want = frames.fit_frames(store.get(record["task"].decode()), length)
    assert int(batch["encoder_feature_mask"][row].sum()) == len(want)
    assert int(record["num_low_actions"]) + 1 == store.tasks[record["task"].decode()][1]
    np.testing.assert_array_equal(batch["encoder_features"][row, : len(want)], want)
    assert np.abs(want.astype(np.float32)).sum() > 0  # the synthetic frames are not blank
  assert not batch["source_truncated"].any() and batch["example_valid"].all()


def test_trains_and_scores_answers_per_question_type(trained, frames_qa_data):
  arg, c, workdir, result = trained
  _, _, manifest = frames_qa_data
  losses = [r["train/loss"] for r in metric_writers.read_metrics(workdir) if "train/loss" in r]
  assert len(losses) == STEPS // c.log_every and losses[-1] < 0.7 * losses[0], (arg, losses)
  ev = result["valid_seen"]
  expected = min(EVAL_EXAMPLES, manifest["splits"]["valid_seen"]["dedup"]["questions"])
  assert ev["num_examples"] == ev["qa/count"] == expected
  types = {k.rsplit("/", 1)[1] for k in ev if k.startswith("qa/count/")}
  assert types and types <= set(qa.TYPES)
  assert sum(ev[f"qa/count/{t}"] for t in types) == expected
  for t in types:
    assert 0.0 <= ev[f"qa/em/{t}"] <= ev[f"qa/f1/{t}"] <= 1.0
  written = [r for r in metric_writers.read_metrics(workdir) if "eval/valid_seen/qa/em" in r]
  assert written, "no QA eval in metrics.jsonl"
  assert {f"eval/valid_seen/qa/{m}/{t}" for m in ("em", "f1", "count") for t in types} <= set(
    written[-1]
  )


def test_joint_adds_the_summarize_prompt_beside_the_frames(frames_qa_data):
  """task=joint (no training): the summary records are the frames and "summarize:" alone."""
  data_dir, qa_dir, manifest = frames_qa_data
  c = _config("model=multimodal,task=joint", data_dir, qa_dir)
  assert set(c.evals) == {"valid_seen_qa", "valid_seen_summary"}
  exp = experiment.build(c)
  records = pipeline.open_records(data_dir, "valid_seen", exp.spec)
  n_summary = len(records) - manifest["splits"]["valid_seen"]["questions"]
  assert n_summary > 0 and records[0]["none"] == b"summarize:" and records[0]["type"] == b"summary"
  assert records[n_summary]["none"].decode().startswith("question: ")
  spec = dataclasses.replace(exp.spec, task="summarize")
  [batch, *_] = pipeline.eval_dataset(
    data_dir, spec, exp.source_tok, exp.target_tok, split="valid_seen", dedup=False,
    batch_maps=exp.batch_maps("valid_seen"),
  )  # fmt: skip
  prompt = exp.source_tok.encode("summarize:")
  for row in range(int(batch["example_valid"].sum())):
    tokens = batch["encoder_input_tokens"][row]
    assert list(tokens[tokens > 0][:-1]) == prompt
    assert batch["encoder_feature_mask"][row].sum() > 1
    target = batch["decoder_target_tokens"][row]
    summary = records[int(batch["example_index"][row])]["answer"].decode()
    assert list(target[target > 0][:-1]) == exp.target_tok.encode(summary)[: len(target) - 1]


def test_a_text_context_beside_the_frames(frames_qa_data):
  """input=pddl (no training): the frames beside "question: <q> context: <pddl>"."""
  data_dir, qa_dir, _ = frames_qa_data
  c = _config("model=t5_multimodal,input=pddl,task=qa", data_dir, qa_dir)
  c.data.source_buckets = (256,)
  exp = experiment.build(c)
  [batch, *_] = pipeline.eval_dataset(
    data_dir, exp.spec, exp.source_tok, exp.target_tok, split="valid_seen",
    batch_maps=exp.batch_maps("valid_seen"),
  )  # fmt: skip
  records = pipeline.open_records(data_dir, "valid_seen", exp.spec)
  summary = shards.open_split(data_dir, "valid_seen", ("task", "pddl"))
  by_task = {summary[i]["task"]: summary[i]["pddl"].decode() for i in range(len(summary))}
  for row in range(int(batch["example_valid"].sum())):
    record = records[int(batch["example_index"][row])]
    prompt = qa_shards.question_source(record["question"].decode(), by_task[record["task"]])
    assert record["pddl"].decode() == prompt
    tokens = batch["encoder_input_tokens"][row]
    assert list(tokens[tokens > 0][:-1]) == exp.source_tok.encode(prompt)
    assert batch["encoder_feature_mask"][row].sum() == int(record["num_low_actions"]) + 1
  assert not batch["source_truncated"].any()
