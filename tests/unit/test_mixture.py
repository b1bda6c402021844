"""Multi-task records (data.mixture): prompts per row, mixing, one row per eval, the checks."""

from __future__ import annotations

import pytest

from alfsum_jax import config_checks, config_lib
from alfsum_jax.data import mixture, pipeline, shards


def test_records_are_each_rows_prompt_and_target_repeated_as_asked(synthetic_data):
  data_dir = synthetic_data.data_dir
  plain = shards.open_split(data_dir, "train", ("example_id", "pddl", "summary", "instructions"))
  n = len(plain)
  source = mixture.MixtureSource(data_dir, "train", ("pddl:summary", "pddl:instructions"), (2, 1))
  assert len(source) == 3 * n
  for index, (row, i) in {0: ("pddl:summary", 0), n + 5: ("pddl:summary", 5),
                          2 * n + 7: ("pddl:instructions", 7)}.items():  # fmt: skip
    r = source[index]
    target = row.split(":")[1]
    assert r["row"] == row.encode() and r["example_id"] == plain[i]["example_id"]
    assert r["prompt"].decode() == mixture.PREFIXES[target] + " " + plain[i]["pddl"].decode()
    assert r["response"] == plain[i][target]
  with pytest.raises(IndexError):
    source[3 * n]
  # validation reads every row once, and the eval subset is the plain row's
  spec = pipeline.PipelineSpec(
    "prompt", "response", batch_size=4, task="mixture",
    mixture_rows=("actions_compact:summary", "pddl:summary"), mixture_repeats=(1, 3),
  )  # fmt: skip
  indices, records = pipeline.eval_records(data_dir, "valid_seen", True, spec)
  plain_indices, plain_records = pipeline.eval_records(data_dir, "valid_seen", True)
  assert len(indices) == 2 * len(plain_indices)
  assert [r["response"] for r in records[: len(plain_records)]] == [
    r["summary"] for r in plain_records
  ]


def test_a_multitask_config_evaluates_each_row_and_checks_its_rows():
  c = config_lib.load_config_file("configs/multitask.py:smoke")
  assert sorted(e.row for e in c.evals.values()) == sorted(mixture.ROWS)
  config_checks.validate_config(c)
  c.evals.pddl_to_summary.row = ""
  c.data.mixture_repeats = (1, 0, 1, 1)
  with pytest.raises(config_checks.ConfigError) as e:
    config_checks.validate_config(c)
  assert "evals.pddl_to_summary.row" in str(e.value) or "data.mixture_rows" in str(e.value)
  assert "mixture_repeats" in str(e.value)
  c = config_lib.load_config_file("configs/multitask.py:smoke,rows=pddl:summary+pddl:plan")
  with pytest.raises(config_checks.ConfigError, match="pddl:plan"):
    config_checks.validate_config(c)
  with pytest.raises(ValueError, match="go together"):
    pipeline.PipelineSpec("pddl", "response", task="mixture", mixture_rows=mixture.ROWS[:1],
                          mixture_repeats=(1,))  # fmt: skip


TRAIN = {  # task: (source view, plan, annotations)
  "a": ("PutObject knife table", "P1", ["put a knife on a table.", "place the knife on a table."]),
  "b": ("PutObject knife desk", "P2", ["put a knife on a desk."]),
  "c": ("PutObject knife desk", "P2", ["a twin of b."]),  # b's plan again
  "d": ("MoveAhead x3, PickupObject apple", "P3", ["take an apple.", "put a knife on a desk."]),
}


def test_retrieved_context_is_the_nearest_trajectories_annotations_by_hand():
  queries = {
    # {GotoLocation, desk x2, PutObject, knife} against b and c: 3 of 5 words; a: 2 of 6
    "v": ("GotoLocation desk, PutObject knife desk", "P9"),
    "w": ("RotateLeft, PickupObject apple", "P8"),  # navigation left out: d's words exactly
  }
  got = mixture.nearest_contexts(TRAIN, queries, 1)
  assert got == {"v": "put a knife on a desk.", "w": "take an apple. put a knife on a desk."}
  # two neighbours: b and c tie (record order), d's second annotation is b's: said once
  got = mixture.nearest_contexts(TRAIN, queries, 2)
  assert got["v"] == "put a knife on a desk. a twin of b."
  # on train: neither itself nor a trajectory of the same plan (valid_seen's dedup holds no
  # plan of train); a shares 2 of 4 words with b and with c, d none
  train = {t: v[:2] for t, v in TRAIN.items()}
  got = mixture.nearest_contexts(TRAIN, train, 1, leave_out=True)
  assert got == {
    "a": "put a knife on a desk.",
    "b": "put a knife on a table. place the knife on a table.",
    "c": "put a knife on a table. place the knife on a table.",
    "d": "put a knife on a table. place the knife on a table.",  # all 0: the first
  }
  alone = {"b": TRAIN["b"], "c": TRAIN["c"]}  # one plan: nothing else to find
  assert mixture.nearest_contexts(alone, {"b": ("PutObject knife desk", "P2")}, 1, True) == {
    "b": ""
  }
  with pytest.raises(ValueError, match="k must be >= 1"):
    mixture.nearest_contexts(TRAIN, train, 0)


def test_retrieved_context_by_steps_idf_weighs_rare_keys():
  train = {  # three plans to the countertop, one with the apple
    "mug": ("GotoLocation countertop, PickupObject mug, PutObject mug countertop", "P1", ["mug."]),
    "cup": ("GotoLocation countertop, PickupObject cup, PutObject cup countertop", "P2", ["cup."]),
    "pan": ("GotoLocation countertop, PickupObject pan, PutObject pan countertop", "P3", ["pan."]),
    "apple": (
      "GotoLocation fridge, PickupObject apple, GotoLocation sinkbasin, PutObject apple sinkbasin",
      "P4",
      ["ap."],
    ),
  }
  query = {"q": ("GotoLocation countertop, PickupObject apple, PutObject apple countertop", "P9")}
  # words: each countertop plan shares 5 of 9 words, the apple plan 5 of 11
  assert mixture.nearest_contexts(train, query, 1) == {"q": "mug."}
  # steps_idf: 'countertop' is in 3 of 4 plans, 'apple' and 'PickupObject apple' in one
  assert mixture.nearest_contexts(train, query, 1, retrieval="steps_idf") == {"q": "ap."}
  with pytest.raises(ValueError, match="retrieval: expected one of"):
    mixture.nearest_contexts(train, query, 1, retrieval="bm25")
  c = config_lib.load_config_file("configs/multitask.py:smoke,context=1,rows=pddl:summary")
  c.data.retrieval = "bm25"
  with pytest.raises(config_checks.ConfigError, match="data.retrieval"):
    config_checks.validate_config(c)
  c = config_lib.load_config_file(
    "configs/multitask.py:smoke,context=1,rows=pddl:summary,retrieval=steps_idf"
  )
  config_checks.validate_config(c)
  assert c.data.retrieval == "steps_idf"
  with pytest.raises(ValueError, match="retrieval: expected one of"):
    pipeline.PipelineSpec("prompt", "response", task="mixture", mixture_rows=("pddl:summary",),
                          mixture_repeats=(1,), retrieval="bm25")  # fmt: skip


def test_a_prompt_with_context_and_its_source_round_trip():
  text = mixture.prompt("summary", "PutObject knife desk", "put a knife on a desk.")
  assert text == "what did you do PutObject knife desk like put a knife on a desk."
  assert mixture.unprompt("summary", text) == "PutObject knife desk"
  assert mixture.prompt("summary", "PutObject knife desk") == "what did you do PutObject knife desk"


def test_row_prompts_of_a_splits_own_inputs_are_its_records_prompts(synthetic_data, tmp_path):
  data_dir = synthetic_data.data_dir
  plain = shards.open_split(data_dir, "valid_seen", ("pddl",))
  texts = [plain[i]["pddl"].decode() for i in range(3)]
  source = mixture.MixtureSource(data_dir, "valid_seen", ("pddl:summary",), context=1)
  want = [source[i]["prompt"].decode() for i in range(3)]
  assert mixture.row_prompts(texts, "pddl:summary", 1, data_dir) == want
  assert " like " in want[0]
  plain_prompts = [mixture.prompt("summary", t) for t in texts]
  assert mixture.row_prompts(texts, "pddl:summary") == plain_prompts
  with pytest.raises(ValueError, match="needs the train split of data_dir"):
    mixture.row_prompts(texts, "pddl:summary", 1, str(tmp_path))


def test_records_carry_the_retrieved_context_and_instruction_rows_refuse_it(synthetic_data):
  data_dir = synthetic_data.data_dir
  rows = ("pddl:summary", "actions_compact:summary")
  for split in ("train", "valid_seen"):
    plain = shards.open_split(data_dir, split, ("task", "pddl", "actions_compact"))
    source = mixture.MixtureSource(data_dir, split, rows, context=1)
    for row, view in zip(rows, ("pddl", "actions_compact")):
      contexts = mixture.retrieved_contexts(data_dir, split, view, "summary", 1)
      assert len(contexts) == len({r["task"] for r in (plain[i] for i in range(len(plain)))})
      offset = rows.index(row) * len(plain)
      for i in (0, len(plain) - 1):
        record, task = source[offset + i], plain[i]["task"].decode()
        want = mixture.prompt("summary", plain[i][view].decode(), contexts[task])
        assert record["prompt"].decode() == want and contexts[task]
        assert mixture.unprompt("summary", want) == plain[i][view].decode()
  with pytest.raises(ValueError, match="mixture_context 1: .*pddl:instructions"):
    mixture.MixtureSource(data_dir, "train", ("pddl:summary", "pddl:instructions"), context=1)
  with pytest.raises(ValueError, match="integer >= 0"):
    mixture.check_context(rows, -1)
  c = config_lib.load_config_file("configs/multitask.py:smoke,context=1")  # all four rows
  with pytest.raises(config_checks.ConfigError, match="data.mixture_context"):
    config_checks.validate_config(c)
  c = config_lib.load_config_file(f"configs/multitask.py:smoke,context=1,rows={'+'.join(rows)}")
  config_checks.validate_config(c)
  assert c.data.source_buckets[-1] == 256


def test_predict_prompts_a_row_as_training_did(synthetic_data):
  """--mode=predict on a multi-task run: the row's prefix, and with retrieved context the same
  neighbours' annotations that the run's eval records hold."""
  from alfsum_jax import ask, predict

  data_dir = synthetic_data.data_dir
  plain = shards.open_split(data_dir, "valid_seen", ("task", "actions_compact"))
  contexts = mixture.retrieved_contexts(data_dir, "valid_seen", "actions_compact", "summary", 2)
  inputs = [predict.Input(f"r{i}", "action log", plain[i]["actions_compact"].decode())
            for i in range(3)] + [predict.Input("bad", "jsonl", rejected="not JSON")]  # fmt: skip
  got = ask.row_prompts(inputs, "actions_compact:summary", 2, data_dir)
  for i in range(3):
    want = mixture.prompt("summary", inputs[i].text, contexts[plain[i]["task"].decode()])
    assert got[i].text == want and got[i].id == f"r{i}"
  assert got[3] == inputs[3]  # a rejected input stays as it was, with its reason
  # a run trained with retrieval=steps_idf prompts with its own neighbours
  steps = mixture.retrieved_contexts(
    data_dir, "valid_seen", "actions_compact", "summary", 2, "steps_idf"
  )
  got = ask.row_prompts(inputs, "actions_compact:summary", 2, data_dir, "steps_idf")
  for i in range(3):
    assert got[i].text == mixture.prompt(
      "summary", inputs[i].text, steps[plain[i]["task"].decode()]
    )
  plain_prompt = ask.row_prompts(inputs[:1], "pddl:summary")[0].text
  assert plain_prompt == "what did you do " + inputs[0].text
  with pytest.raises(ValueError, match="needs the train split of data_dir"):
    ask.row_prompts(inputs, "pddl:summary", 1, data_dir + "/nowhere")
