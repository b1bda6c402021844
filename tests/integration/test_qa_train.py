"""A smoke QA model and a smoke joint model (configs/qa.py) train a few steps on synthetic QA shards."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest

from alfsum_jax import config_lib
from alfsum_jax.data import qa_shards


@pytest.fixture(scope="module")
def qa_dir(synthetic_data, tmp_path_factory) -> str:
  out = str(tmp_path_factory.mktemp("qa"))
  qa_shards.build_qa(synthetic_data.data_dir, out, seed=0)
  return out


@pytest.mark.parametrize("task", ["qa", "joint"])
def test_smoke_config_trains_and_scores_per_type(task, qa_dir, synthetic_data, tmp_path):
  from alfsum_jax import train

  c = config_lib.load_config_file(
    f"configs/qa.py:task={task},smoke,data_dir={synthetic_data.data_dir},qa_dir={qa_dir}"
  )
  assert c.data.task == task and c.data.target_view == "answer"
  c.num_train_steps, c.checkpoint_every, c.progress_bar = 3, 3, False
  c.decode.max_len = 8
  with contextlib.redirect_stdout(io.StringIO()):
    result = train.train_and_evaluate(c, str(tmp_path / task))
  qa_eval = result["valid_seen" if task == "qa" else "valid_seen_qa"]
  assert qa_eval["num_examples"] == 16 and qa_eval["qa/count"] == 16
  assert 0.0 <= qa_eval["qa/em"] <= qa_eval["qa/f1"] <= 1.0
  assert any(k.startswith("qa/em/") for k in qa_eval)
  assert np.isfinite(qa_eval["loss"])
  if task == "joint":
    assert "qa/em" not in result["valid_seen_summary"]
    assert "single/bleu" in result["valid_seen_summary"]
