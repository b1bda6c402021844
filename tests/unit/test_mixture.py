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
