"""Step-wise instructions (data.stepwise): marked plans, alignment, joining, the checks."""

from __future__ import annotations

import pytest

from alfsum_jax import config_checks, config_lib, evaluation, experiment
from alfsum_jax.data import pipeline, shards, stepwise, tokenizers

PLAN = "GotoLocation dresser, PickupObject alarmclock, GotoLocation desklamp, ToggleObject desklamp"


def test_a_local_prompt_is_the_step_then_the_mark_and_the_previous_steps_arguments():
  assert stepwise.steps(PLAN)[1] == "PickupObject alarmclock"
  assert stepwise.prompts(PLAN) == [
    "GotoLocation dresser",
    "PickupObject alarmclock now dresser",
    "GotoLocation desklamp now alarmclock",
    "ToggleObject desklamp now desklamp",
  ]
  assert stepwise.prompts("PutObject knife sidetable, GotoLocation sink") == [
    "PutObject knife sidetable", "GotoLocation sink now knife sidetable",
  ]  # fmt: skip
  assert stepwise.prompts("") == []
  with pytest.raises(ValueError, match="context 'window'"):
    stepwise.prompts(PLAN, "window")


def test_a_plan_prompt_is_the_whole_plan_with_one_step_marked():
  got = stepwise.prompts(PLAN, "plan")
  assert len(got) == 4
  assert got[0] == "now " + PLAN
  assert got[2] == (
    "GotoLocation dresser, PickupObject alarmclock, now GotoLocation desklamp, "
    "ToggleObject desklamp"
  )
  for prompt in got:  # the mark is the one word added
    assert prompt.replace("now ", "", 1) == PLAN
  assert stepwise.join(["Go to the desk. ", "", "Turn on the lamp."]) == (
    "Go to the desk. Turn on the lamp."
  )


def test_records_are_the_steps_of_every_annotation_with_its_instruction(synthetic_data):
  data_dir = synthetic_data.data_dir
  plain = shards.open_split(data_dir, "train", ("example_id", "pddl", "high_descs", "instructions"))
  source = stepwise.StepSource(data_dir, "train", train=True)
  assert source.annotations == len(plain) and source.unaligned == []
  whole = stepwise.StepSource(data_dir, "train", train=True, context="plan")
  assert len(whole) == len(source) and whole[3]["response"] == source[3]["response"]
  assert (
    whole[3]["prompt"].decode()
    == stepwise.prompts(whole[3]["source"].decode(), "plan")[whole[3]["step"]]
  )
  counts = [len(stepwise.steps(plain[i]["pddl"].decode())) for i in range(len(plain))]
  assert len(source) == sum(counts)
  index = 0
  for i in range(len(plain)):
    for step in range(counts[i]):
      r = source[index]
      assert r["example_id"] == plain[i]["example_id"] and r["step"] == step
      assert r["num_steps"] == counts[i] and r["source"] == plain[i]["pddl"]
      assert r["prompt"].decode() == stepwise.prompts(plain[i]["pddl"].decode())[step]
      assert r["response"] == plain[i]["high_descs"][step]
      index += 1
  # the joined targets are the instructions view, word for word
  first = source[0]
  n = first["num_steps"]
  assert (
    " ".join(source[k]["response"].decode() for k in range(n)) == first["instructions"].decode()
  )


def test_an_unaligned_annotation_is_counted_out_of_train_and_scored_in_eval(monkeypatch):
  def record(i, descs):
    return {
      "example_id": f"train/t{i}/{i}".encode(), "task": f"t{i}".encode(), "repeat_idx": 0,
      "pddl_in_train": 0, "instructions": b" ".join(descs), "pddl": PLAN.encode(),
      "high_descs": tuple(descs),
    }  # fmt: skip

  four = (b"Go to the dresser.", b"Take the clock.", b"Go to the lamp.", b"Turn it on.")
  fake = [record(0, four), record(1, four[:3]), record(2, four)]
  monkeypatch.setattr(shards, "open_split", lambda *a, **k: fake)
  train = stepwise.StepSource("d", "train", train=True)
  assert train.annotations == 3 and train.unaligned == ["train/t1/1"]
  assert len(train) == 8
  assert {train[k]["example_id"] for k in range(8)} == {b"train/t0/0", b"train/t2/2"}
  valid = stepwise.StepSource("d", "valid_seen")
  assert valid.unaligned == [] and len(valid) == 12
  assert [valid[k]["response"] for k in range(4, 8)] == [b""] * 4  # no per-step target
  with pytest.raises(ValueError, match="source view"):
    stepwise.StepSource("d", "train", source_view="actions")


def test_join_steps_orders_each_annotations_steps_and_refuses_a_missing_one():
  records = [
    {"example_id": b"a", "source": b"P", "instructions": b"R a", "step": 1, "num_steps": 2},
    {"example_id": b"b", "source": b"Q", "instructions": b"R b", "step": 0, "num_steps": 1},
    {"example_id": b"a", "source": b"P", "instructions": b"R a", "step": 0, "num_steps": 2},
  ]
  rows = [{"example_id": r["example_id"].decode(), "task": "t", "prediction": p}
          for r, p in zip(records, ("second.", "only.", "first."))]  # fmt: skip
  joined = evaluation.join_steps(rows, records)
  assert [r["example_id"] for r in joined] == ["a", "b"]
  assert joined[0]["prediction"] == "first. second." and joined[0]["reference"] == "R a"
  assert joined[0]["input"] == "P" and joined[0]["step_predictions"] == ["first.", "second."]
  with pytest.raises(RuntimeError, match="annotation a has steps \\[1\\] of 2"):
    evaluation.join_steps(rows[:2], records[:2])
  assert evaluation._steps_of_first(records, 1) == 1
  assert evaluation._steps_of_first(records, 2) == 3 == evaluation._steps_of_first(records, 9)


def test_a_stepwise_config_checks_its_views_and_the_spec_its_task():
  c = config_lib.load_config_file("configs/stepwise.py:smoke")
  config_checks.validate_config(c)
  assert c.data.task == "stepwise" and c.evals.valid_seen.max_decode_len == 48
  c.data.target_view, c.data.step_context = "instructions", "window"
  with pytest.raises(config_checks.ConfigError) as e:
    config_checks.validate_config(c)
  assert "data.target_view" in str(e.value) and "data.step_context" in str(e.value)
  with pytest.raises(ValueError, match="step_context"):
    pipeline.PipelineSpec("prompt", "response", task="stepwise", step_context="window")
  with pytest.raises(ValueError, match="go together"):
    pipeline.PipelineSpec("pddl", "instructions", task="stepwise")
  spec = pipeline.PipelineSpec("prompt", "response", task="stepwise")
  assert pipeline.run_views(spec.task, spec.source_view, spec.target_view) == (
    "pddl", "instructions",
  )  # fmt: skip


@pytest.mark.parametrize(
  "config, match",
  [("multitask", "reads the summary prefix 'what did you do'"), ("stepwise", "prefix 'now'")],
)
def test_a_vocabulary_without_the_prefix_or_mark_words_is_refused(
  synthetic_data, tmp_path, config, match
):
  narrow = tokenizers.WordTokenizer.build(["GotoLocation countertop , PickupObject apple"])
  path = tmp_path / "narrow.json"
  narrow.save(str(path))
  c = config_lib.load_config_file(f"configs/{config}.py:smoke,data_dir={synthetic_data.data_dir}")
  c.data.source_tokenizer = c.data.target_tokenizer = str(path)
  with pytest.raises(experiment.ConfigError, match=match):
    experiment.build(c)
