"""Smoke QA and joint models (configs/qa.py) train a few steps on synthetic QA shards, are
scored per question type, and answer questions in ``--mode=predict``."""

from __future__ import annotations

import contextlib
import glob
import io
import json
import os

import numpy as np
import pytest

from alfsum_jax import config_lib, runner, train
from alfsum_jax.data import qa_shards


@pytest.fixture(scope="module")
def qa_dir(synthetic_data, tmp_path_factory) -> str:
  out = str(tmp_path_factory.mktemp("qa"))
  qa_shards.build_qa(synthetic_data.data_dir, out, seed=0)
  return out


@pytest.fixture(scope="module", params=["qa", "joint"])
def trained(request, qa_dir, synthetic_data, tmp_path_factory):
  task = request.param
  c = config_lib.load_config_file(
    f"configs/qa.py:task={task},smoke,data_dir={synthetic_data.data_dir},qa_dir={qa_dir}"
  )
  c.num_train_steps, c.checkpoint_every, c.progress_bar = 3, 3, False
  c.decode.max_len = 8
  workdir = str(tmp_path_factory.mktemp(f"run_{task}"))
  with contextlib.redirect_stdout(io.StringIO()):
    result = train.train_and_evaluate(c, workdir)
  return task, c, workdir, result


def test_smoke_config_trains_and_scores_per_type(trained):
  task, c, _, result = trained
  assert c.data.task == task and c.data.target_view == "answer"
  qa_eval = result["valid_seen" if task == "qa" else "valid_seen_qa"]
  assert qa_eval["num_examples"] == 16 and qa_eval["qa/count"] == 16
  assert 0.0 <= qa_eval["qa/em"] <= qa_eval["qa/f1"] <= 1.0
  per_type = sum(v for k, v in qa_eval.items() if k.startswith("qa/count/"))
  assert per_type == 16
  assert np.isfinite(qa_eval["loss"])
  if task == "joint":
    assert "qa/em" not in result["valid_seen_summary"]
    assert "single/bleu" in result["valid_seen_summary"]


def test_predict_answers_a_question_about_a_trajectory(trained, synthetic_data, capsys):
  task, c, workdir, _ = trained
  [traj] = glob.glob(os.path.join(synthetic_data.alfred_root, "valid_seen", "*", "*", "*.json"))[:1]
  config = config_lib.load_config_file(f"configs/qa.py:task={task},smoke")
  config.update_from_flattened_dict(
    {"data.data_dir": c.data.data_dir, "data.qa_dir": c.data.qa_dir, "predict_input": traj,
     "question": "did you put the apple in the fridge?"}
  )  # fmt: skip
  result = runner.run_predict(config, workdir)
  printed = capsys.readouterr().out
  assert result["input"].startswith("question: did you put the apple in the fridge? context: Goto")
  assert isinstance(result["answer"], str) and f"answer: {result['answer']}" in printed
  if task == "joint":  # no question: the summarize prompt
    config.question = ""
    capsys.readouterr()
    result = runner.run_predict(config, workdir)
    assert result["input"].startswith("summarize: GotoLocation")
    assert f"\nsummary: {result['answer']}" in capsys.readouterr().out
  else:
    config.question = ""
    with pytest.raises(ValueError, match="set --config.question"):
      runner.run_predict(config, workdir)


def test_batch_predict_reads_input_question_pairs(trained, synthetic_data, tmp_path):
  task, c, workdir, _ = trained
  [traj] = glob.glob(os.path.join(synthetic_data.alfred_root, "train", "*", "*", "*.json"))[:1]
  rows = [
    {"id": "a", "input": traj, "question": "what did you pick up?"},
    {"input": "GotoLocation desk, PickupObject pen", "question": "did you pick up the pen?"},
    {"id": "bad", "input": traj},
  ]
  path = tmp_path / "ask.jsonl"
  path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
  config = config_lib.load_config_file(f"configs/qa.py:task={task},smoke")
  config.update_from_flattened_dict(
    {"data.data_dir": c.data.data_dir, "predict_input": str(path),
     "predict_output": str(tmp_path / "out.jsonl")}
  )  # fmt: skip
  with contextlib.redirect_stdout(io.StringIO()):
    result = runner.run_predict(config, workdir)
  out = [json.loads(line) for line in open(tmp_path / "out.jsonl")]
  assert [r["id"] for r in out] == ["a", f"{path}:2", "bad"] == [r["id"] for r in result["rows"]]
  assert out[0]["input"].startswith("question: what did you pick up? context: Goto")
  assert (
    out[1]["input"]
    == "question: did you pick up the pen? context: GotoLocation desk, PickupObject pen"
  )
  assert all(isinstance(r["answer"], str) for r in out[:2])
  assert out[2]["answer"] is None
  assert out[2]["rejected"] == "field 'question': expected a non-empty string"


@pytest.mark.parametrize("trained", ["joint"], indirect=True)
def test_eval_mode_on_either_task_of_a_joint_run(trained, capsys):
  task, c, workdir, _ = trained
  config = config_lib.load_config_file(f"configs/qa.py:task={task},smoke")
  config.update_from_flattened_dict(
    {"data.data_dir": c.data.data_dir, "data.qa_dir": c.data.qa_dir, "decode.max_len": 8}
  )
  config.eval_task = "qa"
  qa_result = runner.run_eval(config, workdir)
  assert "| did_step |" in capsys.readouterr().out
  config.eval_task = "summarize"
  summary_result = runner.run_eval(config, workdir)
  assert "qa/em" in qa_result and "qa/em" not in summary_result
  records = qa_shards.open_qa_split(c.data.qa_dir, "valid_seen")
  assert qa_result["num_examples"] == sum(not r["pddl_in_train"] for r in records)
  assert os.path.isfile(
    os.path.join(workdir, "eval", f"metrics_valid_seen_dedup_qa_{_tag(workdir)}.json")
  )


def _tag(workdir: str) -> str:
  [path] = glob.glob(os.path.join(workdir, "eval", "metrics_valid_seen_dedup_summarize_*.json"))
  return path.rsplit("_summarize_", 1)[1][: -len(".json")]
