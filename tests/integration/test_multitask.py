"""A multi-task T5 (configs/multitask.py) trained on the four text rows and scored row by row."""

from __future__ import annotations

import contextlib
import io
import json
import os

import pytest

from alfsum_jax import config_lib, evaluation, experiment, predict, retrieval, runner
from alfsum_jax.data import mixture, pipeline


@pytest.fixture(scope="module")
def multitask_run(synthetic_data, tmp_path_factory, train_quietly):
  workdir = str(tmp_path_factory.mktemp("multitask"))
  # the synthetic word vocabulary lacks the prefix words; its SentencePiece model spells them
  spec = f"configs/multitask.py:smoke,tokenizer=spm,data_dir={synthetic_data.data_dir}"
  evals = {f"evals__{r.replace(':', '_to_')}__max_decode_len": 24 for r in mixture.ROWS}
  c, result = train_quietly(spec + ",repeats=2+1+1+1", workdir, decode__max_len=24, **evals)
  return c, workdir, result


def test_every_row_is_scored_on_its_own_references(multitask_run, synthetic_data):
  c, workdir, result = multitask_run
  assert sorted(result) == sorted(r.replace(":", "_to_") for r in mixture.ROWS)
  for name, values in result.items():
    assert values["num_examples"] == 16 and "paper/rougeL_f1" in values, name
  exp, variables, _ = experiment.load_for_inference(c, workdir)
  _, plain = pipeline.eval_records(synthetic_data.data_dir, "valid_seen", True)
  for row in ("pddl:instructions", "actions_compact:summary"):
    source, target = mixture.row_views(row)
    _, rows = evaluation.Evaluator(exp).evaluate(variables, "valid_seen", max_examples=4, row=row)
    for got, want in zip(rows, plain):
      assert got["reference"] == want[target].decode()
      assert got["input"] == mixture.prompt(target, want[source].decode())
  with pytest.raises(ValueError, match="one row at a time"):
    evaluation.Evaluator(exp).evaluate(variables, "valid_seen", max_examples=4)


def test_eval_mode_scores_the_row_it_is_given(multitask_run):
  c, workdir, _ = multitask_run
  c = c.copy_and_resolve_references()
  c.eval_row = "actions_compact:instructions"
  with contextlib.redirect_stdout(io.StringIO()) as out:
    result = runner.run_eval(c, workdir)
  assert "valid_seen_dedup_actions_compact_to_instructions" in out.getvalue()
  assert any(
    "actions_compact_to_instructions" in f for f in os.listdir(os.path.join(workdir, "eval"))
  )
  assert result["num_examples"] > 0


def test_one_row_decodes_with_annotations_retrieved_by_its_own_input_view(
  multitask_run, synthetic_data
):
  c, workdir, _ = multitask_run
  exp, variables, _ = experiment.load_for_inference(c, workdir)
  settings = exp.decode_settings(mbr_samples=3, retrieved=2, mbr_references="retrieved")
  row = "actions_compact:summary"
  result, rows = evaluation.Evaluator(exp).evaluate(
    variables, "valid_seen", max_examples=6, row=row, decode=settings
  )
  assert result["retrieved"] == 2 and len(rows) == 6
  index = retrieval.TrainIndex.open(synthetic_data.data_dir, "actions_compact", "summary")
  for got in rows:
    if got["mbr_kept"] == "retrieved":  # an annotation of a train trajectory near its actions
      targets = index.targets(mixture.unprompt("summary", got["input"]), 2)
      assert got["prediction"] in {exp.target_tok.decode(exp.target_tok.encode(t)) for t in targets}
  assert result["mbr_kept_retrieved"] > 0
  # the whole mixture at once has no one pair of views to retrieve by
  with pytest.raises(ValueError, match="or one row of a multi-task model"):
    evaluation.check_retrieval(exp, settings)


def test_the_pipeline_mode_feeds_one_row_its_prompts(
  multitask_run, synthetic_data, tmp_path, actions_pddl_run, monkeypatch
):
  _, text_dir, _ = multitask_run
  data_dir = synthetic_data.data_dir
  first_dir = actions_pddl_run
  config = config_lib.load_config_file("configs/pipeline.py:max_examples=4")
  config.pipeline.frames_workdir, config.pipeline.text_workdir = first_dir, text_dir
  _, plain = pipeline.eval_records(data_dir, "valid_seen", True)
  exp, variables, _ = experiment.load_for_inference(experiment.load_run_config(text_dir), text_dir)
  fed = []  # what the text model is given (a smoke model may write the same for any input)
  real_outputs = predict.output_texts
  monkeypatch.setattr(
    predict,
    "output_texts",
    lambda e, v, texts, *a: fed.append(texts) or real_outputs(e, v, texts, *a),
  )
  for row in ("", "pddl:instructions"):  # the first row reading plans, then the one named
    config.eval_row = row
    with contextlib.redirect_stdout(io.StringIO()):
      result = runner.run("pipeline", config, str(tmp_path / "pipe"))
    row = row or "pddl:summary"
    target = mixture.row_views(row)[1]
    assert result["final"]["num_examples"] == 4 and result["final"]["text_row"] == row
    name = f"predictions_pipeline_valid_seen_dedup_{row.replace(':', '_to_')}"
    with open(tmp_path / "pipe" / "eval" / f"{name}.jsonl") as f:
      rows = [json.loads(line) for line in f]
    assert len(rows) == 4
    prompts = [mixture.prompt(target, r["input"]) for r in rows]
    assert fed.pop() == prompts
    assert [r["prediction"] for r in rows] == real_outputs(exp, variables, prompts)
    for got, want in zip(rows, plain):
      assert got["reference"] == want[target].decode()
  # a row that reads actions cannot take the first stage's plans; a row the run lacks is named
  config.eval_row = "actions_compact:summary"
  with pytest.raises(ValueError, match="generates 'pddl' but the text model reads 'actions_comp"):
    runner.run("pipeline", config, str(tmp_path / "pipe2"))
  config.eval_row = "pddl:answer"
  with pytest.raises(ValueError, match="eval_row 'pddl:answer': the text run's rows are"):
    runner.run("pipeline", config, str(tmp_path / "pipe3"))
