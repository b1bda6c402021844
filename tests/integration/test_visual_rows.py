"""The visual rows of Table 1 learn, end to end, on synthetic frame features.

One run per model family through the real path (configs/frames.py, frames in
the shards, the shared steps, decoding, both metric protocols): each trains on
a dozen synthetic trajectories whose frames encode their actions, and must
drive its loss far below where it started and reproduce the PDDL of
trajectories it was trained on. Then one pipeline chain (frames -> PDDL -> a
T5 text run -> summary) checks that the second stage reads what the first
generated.
"""

from __future__ import annotations

import json
import os

import pytest

from alfsum_jax import config_lib, evaluation, experiment, metric_writers, predict, runner
from alfsum_jax.data import preprocess, synthetic, synthetic_features

FAMILIES = {  # config argument of configs/frames.py -> model family
  "input=images,target=pddl": "rnn_frames",
  "input=actions,target=pddl": "multimodal",
  "input=images,target=pddl,model=t5_multimodal": "t5_multimodal",
}
TRAIN_STEPS = 200
MEMORISED = 4  # train examples whose prediction must equal the reference


@pytest.fixture(scope="module")
def frames_data(tmp_path_factory):
  root = tmp_path_factory.mktemp("visual")
  alfred_root, split_file = synthetic.write_synthetic_alfred(
    str(root / "raw"), num_train=12, num_valid_seen=4, num_valid_unseen=2
  )
  synthetic_features.write_feature_files(alfred_root, str(root / "features"))
  out = str(root / "data")
  manifest = preprocess.preprocess(
    alfred_root, split_file, out, spm_vocab_size=200, features_root=str(root / "features"),
    show_progress=False,
  )  # fmt: skip
  assert manifest["frames"]["train"]["trajectories"] == 12
  assert manifest["frames"]["valid_seen"]["rejected_count"] == 0
  return out


def _config(path: str, arg: str, data_dir: str, steps: int):
  config = config_lib.load_config_file(f"{path}:smoke,{arg}")
  config.data.data_dir = data_dir
  config.num_train_steps = steps
  config.checkpoint_every = steps
  config.log_every = 10
  config.eval_every = 0
  config.progress_bar = False
  config.async_checkpoints = False
  config.model.rnn.update(dict(dropout=0.0, hidden=64))
  config.model.t5.dropout_rate = 0.0
  config.decode.max_len = 0  # the largest target bucket
  config.optimizer.update(dict(learning_rate=3e-3, warmup_steps=10, schedule="constant"))
  config.evals.valid_seen.max_examples = 4
  return config


@pytest.fixture(scope="module")
def trained(frames_data, tmp_path_factory):
  """``trained(path, arg) -> (config, workdir, result)``, each config trained once per module."""
  runs = {}

  def get(path: str, arg: str, steps: int = TRAIN_STEPS):
    if (path, arg) not in runs:
      config = _config(path, arg, frames_data, steps)
      workdir = str(tmp_path_factory.mktemp("run"))
      runs[path, arg] = (config, workdir, runner.run("train", config, workdir))
    return runs[path, arg]

  return get


@pytest.mark.parametrize("arg", list(FAMILIES))
def test_each_visual_family_learns_and_reproduces_what_it_was_trained_on(trained, arg):
  config, workdir, result = trained("configs/frames.py", arg)
  with open(os.path.join(workdir, "config.json")) as f:
    assert json.load(f)["model"]["name"] == FAMILIES[arg]
  losses = [r["train/loss"] for r in metric_writers.read_metrics(workdir) if "train/loss" in r]
  assert losses[-1] < 0.2 * losses[0], f"{FAMILIES[arg]}: loss {losses[0]:.3f} -> {losses[-1]:.3f}"
  assert result["valid_seen"]["num_examples"] == 4
  exp, variables, step = experiment.load_for_inference(config, workdir)
  assert step == TRAIN_STEPS
  _, rows = evaluation.Evaluator(exp).evaluate(variables, "train", max_examples=MEMORISED)
  wrong = [(r["reference"], r["prediction"]) for r in rows if r["prediction"] != r["reference"]]
  assert not wrong, f"{FAMILIES[arg]}: {len(wrong)} of {MEMORISED} not reproduced, e.g. {wrong[0]}"


def test_generated_pddl_feeds_the_text_model(trained, tmp_path):
  _, frames_dir, frames_result = trained("configs/frames.py", "input=images,target=pddl")
  _, text_dir, _ = trained("configs/t5.py", "input=pddl,target=summary", steps=20)
  config = config_lib.load_config_file("configs/pipeline.py:max_examples=4")
  config.pipeline.frames_workdir, config.pipeline.text_workdir = frames_dir, text_dir
  pipe_dir = str(tmp_path / "pipe")
  result = runner.run("pipeline", config, pipe_dir)
  eval_dir = os.path.join(pipe_dir, "eval")
  with open(
    os.path.join(eval_dir, "predictions_pipeline_valid_seen_dedup_intermediate.jsonl")
  ) as f:
    stage1 = [json.loads(line) for line in f]
  with open(os.path.join(eval_dir, "predictions_pipeline_valid_seen_dedup.jsonl")) as f:
    stage2 = [json.loads(line) for line in f]
  assert len(stage1) == len(stage2) == result["final"]["num_examples"] == 4
  assert [r["input"] for r in stage2] == [r["prediction"] for r in stage1]
  assert [r["gold_input"] for r in stage2] == [r["reference"] for r in stage1]
  # the frames stage scored the same as the frames run's own eval of those examples
  assert (
    result["intermediate"]["single/rougeL_f1"] == frames_result["valid_seen"]["single/rougeL_f1"]
  )
  for part in ("intermediate", "final"):
    assert {"paper/rougeL_f1", "paper/bleu", "single/rougeL_f1", "multi/bleu"} <= set(result[part])
  assert (result["final"]["decode_tag"], result["final"]["first_decode_tag"]) == ("greedy",) * 2
  # the second stage with other decode settings than its run's: they reach it, and the files
  # say which
  text = config.pipeline.text_decode
  text.mbr_samples, text.retrieved, text.mbr_references = 4, 2, "retrieved"
  again = runner.run("pipeline", config, pipe_dir)
  tag = "greedy_mbr4_eps0.02_ret2_vsretrieved"
  assert again["final"]["decode_tag"] == tag
  with open(
    os.path.join(eval_dir, f"predictions_pipeline_valid_seen_dedup_greedy_then_{tag}.jsonl")
  ) as f:
    rows = [json.loads(line) for line in f]
  exp, variables, _ = experiment.load_for_inference(experiment.load_run_config(text_dir), text_dir)
  settings = exp.decode_settings(mbr_samples=4, retrieved=2, mbr_references="retrieved")
  want = predict.output_texts(exp, variables, [r["input"] for r in rows], settings)
  assert [r["prediction"] for r in rows] == want


def test_pipeline_refuses_mismatched_stages(trained, tmp_path):
  _, frames_dir, _ = trained("configs/frames.py", "input=images,target=pddl")
  _, actions_reader, _ = trained("configs/frames.py", "input=actions,target=pddl")
  config = config_lib.load_config_file("configs/pipeline.py")
  config.pipeline.frames_workdir, config.pipeline.text_workdir = frames_dir, actions_reader
  with pytest.raises(ValueError, match="generates 'pddl' but the text model reads 'actions'"):
    runner.run("pipeline", config, str(tmp_path / "pipe"))
