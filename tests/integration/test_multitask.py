"""A multi-task T5 (configs/multitask.py) trained on the four text rows and scored row by row."""

from __future__ import annotations

import contextlib
import io
import os

import pytest

from alfsum_jax import evaluation, experiment, retrieval, runner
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
