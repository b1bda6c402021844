"""Every visual row of Table 1 runs end to end on synthetic frame features.

images -> {summary, instructions, PDDL, actions}; images & {PDDL, actions} ->
{summary, instructions}; generated {PDDL, actions} -> {summary, instructions}
(the pipeline: a frames -> PDDL/actions run chained with a text run; the two
cases cover both intermediates and both targets; each config is trained once per
module and the pipeline tests chain the runs the row tests trained). Tiny sizes and two steps each: this proves the wiring (configs, frames in the
shards, the shared steps, decoding, both metric protocols, the outputs), not
quality.
"""

from __future__ import annotations

import json
import os

import pytest

from alfsum_jax import runner
from alfsum_jax.data import preprocess, synthetic, synthetic_features

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METRIC_FIELDS = ("rouge1_recall", "rouge2_recall", "rougeL_f1", "bleu", "bleu1_precision")


def _load_config(name: str, arg: str):
  import importlib.util

  spec = importlib.util.spec_from_file_location(name, os.path.join(REPO, "configs", f"{name}.py"))
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(arg)


@pytest.fixture(scope="module")
def frames_data(tmp_path_factory):
  root = tmp_path_factory.mktemp("visual")
  alfred_root, split_file = synthetic.write_synthetic_alfred(
    str(root / "raw"), num_train=12, num_valid_seen=4, num_valid_unseen=2
  )
  synthetic_features.write_feature_files(alfred_root, str(root / "features"))
  out = str(root / "data")
  manifest = preprocess.preprocess(
    alfred_root,
    split_file,
    out,
    spm_vocab_size=200,
    features_root=str(root / "features"),
    show_progress=False,
  )
  assert manifest["frames"]["train"]["trajectories"] == 12
  assert manifest["frames"]["valid_seen"]["rejected_count"] == 0
  return out


def _shrink(config, data_dir: str):
  config.data.data_dir = data_dir
  # One vocabulary for every row of the test: the rows then share shapes, so the session's
  # compilation cache serves most of them (tokenizers are tested elsewhere).
  config.data.target_tokenizer = "spm"
  config.data.source_tokenizer = "spm" if config.data.source_view else ""
  config.num_train_steps = 2
  config.checkpoint_every = 2
  config.log_every = 1
  config.eval_every = 0
  config.progress_bar = False
  config.async_checkpoints = False
  config.evals.valid_seen.max_examples = 6
  config.decode.max_len = 10
  return config


def _check(result: dict) -> None:
  for protocol in ("single", "multi"):
    for field in METRIC_FIELDS:
      value = result[f"{protocol}/{field}"]
      assert 0.0 <= value <= 1.0, (protocol, field, value)
  assert result["num_examples"] > 0


@pytest.fixture(scope="module")
def trained(frames_data, tmp_path_factory):
  """``trained(config_name, arg) -> (workdir, result)``: each row is trained once per module.

  The pipeline tests chain workdirs that the row tests train anyway (frames -> PDDL / actions,
  and the text rows), so they reuse them instead of training the same config again.
  """
  runs = {}

  def get(name: str, arg: str):
    if (name, arg) not in runs:
      workdir = str(tmp_path_factory.mktemp(f"{name}_run"))
      runs[name, arg] = (
        workdir,
        runner.run("train", _shrink(_load_config(name, arg), frames_data), workdir),
      )
    return runs[name, arg]

  return get


@pytest.mark.parametrize("target", ["summary", "instructions", "pddl", "actions"])
def test_images_to_text(trained, target):
  workdir, result = trained("frames", f"smoke,target={target}")
  with open(os.path.join(workdir, "config.json")) as f:
    assert json.load(f)["model"]["name"] == "rnn_frames"
  _check(result["valid_seen"])


@pytest.mark.parametrize(
  "source, target",
  [
    ("pddl", "summary"),
    ("pddl", "instructions"),
    ("actions", "summary"),
    ("actions", "instructions"),
  ],
)
def test_images_and_text_to_text(trained, source, target):
  workdir, result = trained("frames", f"smoke,input={source},target={target}")
  with open(os.path.join(workdir, "config.json")) as f:
    assert json.load(f)["model"]["name"] == "multimodal"
  _check(result["valid_seen"])


def test_t5_multimodal_variant(frames_data, tmp_path):
  config = _shrink(
    _load_config("frames", "smoke,input=pddl,target=summary,model=t5_multimodal"), frames_data
  )
  config.model.t5.preset = "tiny"
  result = runner.run("train", config, str(tmp_path))
  _check(result["valid_seen"])


@pytest.mark.parametrize("middle, target", [("pddl", "summary"), ("actions", "instructions")])
def test_generated_text_to_text_pipeline(trained, tmp_path, middle, target):
  frames_dir, _ = trained("frames", f"smoke,target={middle}")
  text_dir, _ = trained("t5", f"smoke,input={middle},target={target}")
  pipe_dir = str(tmp_path / "pipe")
  config = _load_config("pipeline", "max_examples=6")
  config.pipeline.frames_workdir, config.pipeline.text_workdir = frames_dir, text_dir
  result = runner.run("pipeline", config, pipe_dir)
  _check(result["intermediate"])
  _check(result["final"])
  with open(os.path.join(pipe_dir, "eval", "predictions_pipeline_valid_seen_dedup.jsonl")) as f:
    rows = [json.loads(line) for line in f]
  assert len(rows) == result["final"]["num_examples"]
  assert all(set(r) >= {"input", "gold_input", "reference", "prediction"} for r in rows)


def test_pipeline_refuses_mismatched_stages(trained, tmp_path):
  frames_dir, _ = trained("frames", "smoke,target=actions")
  text_dir, _ = trained("t5", "smoke,input=pddl,target=summary")
  config = _load_config("pipeline", "")
  config.pipeline.frames_workdir, config.pipeline.text_workdir = frames_dir, text_dir
  with pytest.raises(ValueError, match="generates 'actions' but the text model reads 'pddl'"):
    runner.run("pipeline", config, str(tmp_path / "pipe"))
