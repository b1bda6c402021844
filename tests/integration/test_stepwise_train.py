"""A step-wise T5 (configs/stepwise.py): trained on plan steps, scored and used per trajectory."""

from __future__ import annotations

import contextlib
import glob
import io
import json
import os

import pytest

from alfsum_jax import config_lib, evaluation, experiment, export, predict, runner
from alfsum_jax.data import pipeline, stepwise


@pytest.fixture(scope="module")
def stepwise_run(synthetic_data, tmp_path_factory, train_quietly):
  workdir = str(tmp_path_factory.mktemp("stepwise"))
  # the synthetic word vocabulary lacks the mark; its SentencePiece model spells it
  spec = f"configs/stepwise.py:smoke,tokenizer=spm,data_dir={synthetic_data.data_dir}"
  c, result = train_quietly(spec, workdir, num_train_steps=10)
  return c, workdir, result


def test_an_eval_scores_each_annotation_once_on_its_whole_instructions(
  stepwise_run, synthetic_data
):
  c, workdir, result = stepwise_run
  assert result["valid_seen"]["num_examples"] == 16  # annotations, not steps
  exp, variables, _ = experiment.load_for_inference(c, workdir)
  _, plain = pipeline.eval_records(synthetic_data.data_dir, "valid_seen", True)
  metrics, rows = evaluation.Evaluator(exp).evaluate(variables, "valid_seen", max_examples=5)
  assert metrics["num_examples"] == 5 and len(rows) == 5
  for got, want in zip(rows, plain):
    assert got["example_id"] == want["example_id"].decode()
    assert got["reference"] == want["instructions"].decode()
    assert got["input"] == want["pddl"].decode()
    assert len(got["step_predictions"]) == len(stepwise.steps(got["input"]))
    assert got["prediction"] == stepwise.join(got["step_predictions"])
  # each step's output is what the model writes for that marked plan on its own
  first = rows[0]
  direct = predict.predict_texts(exp, variables, stepwise.prompts(first["input"]), exp.decode)
  assert direct == first["step_predictions"]


def test_predict_writes_a_trajectorys_instructions_step_by_step(
  stepwise_run, synthetic_data, tmp_path
):
  c, workdir, _ = stepwise_run
  [traj] = glob.glob(os.path.join(synthetic_data.alfred_root, "valid_seen", "*", "*", "*.json"))[:1]
  config = c.copy_and_resolve_references()
  config.predict_input = traj
  with contextlib.redirect_stdout(io.StringIO()) as out:
    result = runner.run_predict(config, workdir)
  plan = result["input"]
  assert plan.startswith("GotoLocation") and "input (pddl)" in out.getvalue()
  exp, variables, _ = experiment.load_for_inference(c, workdir)
  steps = predict.predict_texts(exp, variables, stepwise.prompts(plan), exp.decode)
  assert result["instructions"] == stepwise.join(steps)
  assert f"instructions: {result['instructions']}" in out.getvalue()
  # a folder of logs: one row per input, an action log refused (this run reads plans)
  path = tmp_path / "in.jsonl"
  rows = [{"id": "a", "text": plan}, {"id": "b", "text": "MoveAhead, RotateLeft, LookDown"}]
  path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
  config.predict_input, config.predict_output = str(path), str(tmp_path / "out.jsonl")
  with contextlib.redirect_stdout(io.StringIO()):
    batch = runner.run_predict(config, workdir)
  got = {r["id"]: r for r in batch["rows"]}
  assert got["a"]["instructions"] == result["instructions"]
  assert got["b"]["instructions"] is None and "reads 'pddl' inputs" in got["b"]["rejected"]


def test_the_model_card_says_how_the_input_is_marked(stepwise_run):
  c, workdir, _ = stepwise_run
  card = export.model_card(c, workdir, 10, "T5TokenizerFast")
  assert f"then `{stepwise.MARK}` and the previous step's arguments" in card
  c = c.copy_and_resolve_references()
  c.data.step_context = "plan"
  card = export.model_card(c, workdir, 10, "T5TokenizerFast")
  assert f"`{stepwise.MARK}` before the step to describe" in card


def test_the_pipeline_mode_chains_an_actions_to_pddl_run_into_it(
  stepwise_run, synthetic_data, tmp_path, actions_pddl_run
):
  _, step_dir, _ = stepwise_run
  data_dir = synthetic_data.data_dir
  first_dir = actions_pddl_run
  config = config_lib.load_config_file("configs/pipeline.py:max_examples=4")
  config.pipeline.frames_workdir, config.pipeline.text_workdir = first_dir, step_dir
  with contextlib.redirect_stdout(io.StringIO()) as out:
    result = runner.run("pipeline", config, str(tmp_path / "pipe"))
  assert "actions_compact -> pddl" in out.getvalue()
  assert result["final"]["num_examples"] == 4
  name = "predictions_pipeline_valid_seen_dedup"
  with open(tmp_path / "pipe" / "eval" / f"{name}.jsonl") as f:
    rows = [json.loads(line) for line in f]
  _, plain = pipeline.eval_records(data_dir, "valid_seen", True)
  exp, variables, _ = experiment.load_for_inference(experiment.load_run_config(step_dir), step_dir)
  for row, want in zip(rows, plain):
    assert row["reference"] == want["instructions"].decode()
    steps = predict.predict_texts(exp, variables, stepwise.prompts(row["input"]), exp.decode)
    assert row["prediction"] == stepwise.join(steps)
  # a first stage that writes instructions cannot feed a model that reads actions
  config.pipeline.frames_workdir, config.pipeline.text_workdir = step_dir, first_dir
  match = "generates 'instructions' but the text model reads 'actions_compact'"
  with pytest.raises(ValueError, match=match):
    runner.run("pipeline", config, str(tmp_path / "pipe2"))
