"""The training system end to end: resume, NaN stop, workdir checks, init_from, eval/predict, configs.

Runs train a tiny T5 (``configs/t5.py:smoke``) on the session's small synthetic
dataset; the trained workdirs are shared by module-scoped fixtures. One test
(marked ``real_data``) runs the command line on a small sample of real ALFRED.

Speed: every ``train_and_evaluate`` call jits fresh functions, so this module
turns on JAX's persistent compilation cache (a temporary folder, restored at
the end) and the runs that share a config compile once. Bitwise comparisons are
unaffected: a cached executable is the same compiled program.
"""

from __future__ import annotations

import contextlib
import copy
import glob
import io
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.parse

from alfred_sample import small_alfred_sample
import jax
import ml_collections
import numpy as np
import pytest
import support

from alfsum_jax import (
  checkpointing,
  config_lib,
  experiment,
  metric_writers,
  predict,
  runner,
  sharding,
  train,
)
from alfsum_jax.data import pipeline, tokenizers

REPO_ROOT = str(support.REPO_ROOT)
N = 3  # steps before the restart; the uninterrupted run has 2N
METRIC_FIELDS = [
  f"{protocol}/{name}"
  for protocol in ("single", "multi")
  for name in (
    "rouge1_recall",
    "rouge2_recall",
    "rougeL_f1",
    "bleu",
    "bleu1_precision",
    "bleu1",
    "sacrebleu",
  )
] + ["loss", "num_examples"]
_GLOBAL_BATCH = sharding.global_batch


def synthetic_config(data_dir: str, **overrides) -> ml_collections.ConfigDict:
  """The smoke config, no periodic eval, a constant schedule (after warmup).

  Constant, because a cosine schedule depends on ``num_train_steps``: N steps
  then a restart with 2N would not be the same function as 2N steps. The
  crash test below restarts with the same ``num_train_steps`` instead.
  """
  c = config_lib.load_config_file(f"configs/t5.py:smoke,data_dir={data_dir}")
  c.progress_bar = False
  c.optimizer.schedule = "constant"
  c.evals = ml_collections.ConfigDict()
  c.log_every = 1
  c.checkpoint_every = N
  c.num_train_steps = 2 * N
  c.update_from_flattened_dict(overrides)
  return c


@pytest.fixture(scope="module")
def compilation_cache() -> str:
  """The session's persistent XLA cache (conftest.py sets it up before JAX is imported)."""
  return os.environ["JAX_COMPILATION_CACHE_DIR"]


class Preempted(Exception):
  pass


class BatchRecorder:
  """Stands in for ``sharding.global_batch`` in the train loop: keeps a copy of every batch,
  and can poison one batch's loss weights with NaN or stop the run (a preemption)."""

  def __init__(self, poison_call: int | None = None, fail_call: int | None = None):
    self.poison_call, self.fail_call = poison_call, fail_call
    self.batches: list[dict[str, np.ndarray]] = []

  def __call__(self, local_batch, mesh):
    call = len(self.batches) + 1
    if call == self.fail_call:
      raise Preempted(f"simulated preemption before step {call}")
    batch = {k: np.array(v) for k, v in local_batch.items()}
    self.batches.append(batch)
    if call == self.poison_call:
      batch = dict(batch, decoder_loss_weights=np.full_like(batch["decoder_loss_weights"], np.nan))
    return _GLOBAL_BATCH(batch, mesh)


def run_train(
  config, workdir: str, recorder: BatchRecorder | None = None, **patches
) -> tuple[dict, str]:
  """``train.train_and_evaluate`` with its stdout captured (and echoed); returns (metrics, stdout)."""
  out = io.StringIO()
  try:
    with pytest.MonkeyPatch.context() as mp:
      if recorder is not None:
        mp.setattr(train.sharding, "global_batch", recorder)
      for name, value in patches.items():
        owner, _, attr = name.rpartition(".")
        mp.setattr(getattr(train, owner) if owner else train, attr, value)
      with contextlib.redirect_stdout(out):
        result = train.train_and_evaluate(config, workdir)
  finally:
    sys.stdout.write(out.getvalue())
  return result, out.getvalue()


def restore_state(config, workdir: str, step: int | None = None):
  """``(step, state as numpy, data iterator state)`` of a checkpoint, restored as train.py does."""
  exp = experiment.build(config)
  tx, _ = exp.optimizer()
  _, abstract, shardings = exp.state_setup(tx, jax.random.PRNGKey(0))
  manager = checkpointing.make_manager(workdir, async_save=False, create=False)
  step, state, data = checkpointing.restore(
    manager, checkpointing.abstract_like(abstract, shardings), step
  )
  return step, jax.device_get(state), data


def checkpoint_steps(workdir: str) -> list[int]:
  return list(checkpointing.make_manager(workdir, async_save=False, create=False).all_steps())


def assert_trees_equal(a, b, what: str):
  leaves_a, tree_a = jax.tree.flatten(a)
  leaves_b, tree_b = jax.tree.flatten(b)
  assert tree_a == tree_b, f"{what}: different tree structures"
  paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(a)]
  unequal = [
    p
    for p, x, y in zip(paths, leaves_a, leaves_b)
    if not np.array_equal(np.asarray(x), np.asarray(y))
  ]
  assert not unequal, f"{what}: {len(unequal)} of {len(paths)} leaves differ, e.g. {unequal[:3]}"


def train_losses(workdir: str) -> dict[int, float]:
  return {
    r["step"]: r["train/loss"] for r in metric_writers.read_metrics(workdir) if "train/loss" in r
  }


# ----------------------------------------------------------------------------- resume


@pytest.fixture(scope="module")
def resume_runs(synthetic_data, tmp_path_factory):
  """2N uninterrupted steps; N steps then a restart with 2N; 2N steps killed after N+1, restarted."""
  root = tmp_path_factory.mktemp("resume")
  runs = {}
  start = time.perf_counter()
  config = synthetic_config(synthetic_data.data_dir)
  runs["full"] = {"workdir": str(root / "full"), "recorder": BatchRecorder()}
  runs["full"]["output"] = run_train(config, runs["full"]["workdir"], runs["full"]["recorder"])[1]

  part = runs["part"] = {
    "workdir": str(root / "part"),
    "recorder": BatchRecorder(),
    "restart_recorder": BatchRecorder(),
  }
  run_train(
    synthetic_config(synthetic_data.data_dir, num_train_steps=N), part["workdir"], part["recorder"]
  )
  part["steps_before_restart"] = checkpoint_steps(part["workdir"])
  part["output"] = run_train(config, part["workdir"], part["restart_recorder"])[1]

  crash = runs["crash"] = {
    "workdir": str(root / "crash"),
    "recorder": BatchRecorder(fail_call=N + 2),
    "restart_recorder": BatchRecorder(),
  }
  with pytest.raises(Preempted):
    run_train(config, crash["workdir"], crash["recorder"])
  crash["steps_before_restart"] = checkpoint_steps(crash["workdir"])
  crash["output"] = run_train(config, crash["workdir"], crash["restart_recorder"])[1]
  runs["config"] = config
  print(f"resume fixture: 5 train_and_evaluate calls in {time.perf_counter() - start:.1f} s")
  return runs


@pytest.mark.parametrize("name", ["part", "crash"])
def test_resume_gives_bitwise_the_uninterrupted_state(resume_runs, name):
  config, run, full = resume_runs["config"], resume_runs[name], resume_runs["full"]
  assert run["steps_before_restart"] == [N], "the restart must begin from the step-N checkpoint"
  assert f"resumed {run['workdir']} at step {N}" in run["output"]
  step_a, state_a, data_a = restore_state(config, full["workdir"])
  step_b, state_b, data_b = restore_state(config, run["workdir"])
  assert step_a == step_b == 2 * N and int(state_b.step) == 2 * N
  assert_trees_equal(state_b.params, state_a.params, f"{name}: params after 2N steps")
  assert_trees_equal(
    state_b.opt_state, state_a.opt_state, f"{name}: optimizer state after 2N steps"
  )
  assert data_b == data_a, f"{name}: data iterator state after 2N steps"
  losses_a, losses_b = train_losses(full["workdir"]), train_losses(run["workdir"])
  assert set(losses_a) == set(range(1, 2 * N + 1))
  assert all(losses_b[s] == losses_a[s] for s in range(N + 1, 2 * N + 1)), (losses_a, losses_b)
  print(
    f"\n{name}: resumed at step {N}, all {len(jax.tree.leaves(state_a))} state leaves bitwise equal "
    f"after {2 * N} steps"
  )


@pytest.mark.parametrize("name", ["part", "crash"])
def test_resume_continues_the_data_iterator(resume_runs, name):
  run, full = resume_runs[name], resume_runs["full"]
  full_batches = full["recorder"].batches
  assert len(full_batches) == 2 * N
  before, after = run["recorder"].batches[:N], run["restart_recorder"].batches
  assert len(after) == N
  # The (N+1)-th batch of the uninterrupted run is the first one after the restart, and so on.
  for i, batch in enumerate(before + after):
    for key in full_batches[i]:
      assert np.array_equal(batch[key], full_batches[i][key]), f"{name}: batch {i + 1}, {key}"
  # ... and not simply the start of the data again.
  assert not np.array_equal(
    after[0]["decoder_target_tokens"], full_batches[0]["decoder_target_tokens"]
  )
  _, _, data_full_n = restore_state(resume_runs["config"], full["workdir"], step=N)
  _, _, data_run_n = restore_state(resume_runs["config"], run["workdir"], step=N)
  assert data_run_n == data_full_n


def test_training_writes_metrics_tensorboard_and_curves(resume_runs):
  workdir = resume_runs["full"]["workdir"]
  rows = metric_writers.read_metrics(workdir)
  steps_logged = [r["step"] for r in rows if "train/loss" in r]
  assert steps_logged == list(range(1, 2 * N + 1))
  for key in (
    "train/loss",
    "train/accuracy",
    "train/grad_norm",
    "train/learning_rate",
    "train/steps_per_sec",
    "train/tokens_per_sec",
    "train/tflops_per_sec",
  ):
    assert all(key in r and math.isfinite(r[key]) for r in rows if "train/loss" in r), key
  assert all(r["train/tflops_per_sec"] > 0 for r in rows if "train/loss" in r)
  events = glob.glob(os.path.join(workdir, "tensorboard", "events.out.tfevents.*"))
  assert events and all(os.path.getsize(e) > 0 for e in events)
  from tensorboard.backend.event_processing import event_accumulator

  acc = event_accumulator.EventAccumulator(os.path.join(workdir, "tensorboard"))
  acc.Reload()
  tags = acc.Tags()
  scalar_tags = set(tags.get("scalars", [])) | set(tags.get("tensors", []))
  assert "train/loss" in scalar_tags, tags
  # the config for TensorBoard's HParams dashboard
  from tensorboard.plugins.hparams import plugin_data_pb2

  [hparams] = acc.PluginTagToContent("hparams").values()
  start = plugin_data_pb2.HParamsPluginData.FromString(hparams).session_start_info
  assert start.hparams["num_train_steps"].number_value == 2 * N
  assert start.hparams["model.name"].string_value == "t5"
  curves = os.path.join(workdir, "curves.png")
  with open(curves, "rb") as f:
    assert f.read(8) == b"\x89PNG\r\n\x1a\n"
  with open(os.path.join(workdir, "config.json")) as f:
    assert json.load(f)["num_train_steps"] == 2 * N


# ----------------------------------------------------------------------------- NaN stop


def test_non_finite_loss_stops_with_the_last_good_checkpoint(synthetic_data, tmp_path):
  # NaN at step 5; logged every 4 steps and checkpointed every 2: the NaN sits in the
  # un-logged window (5, 6) and must be caught before the step-6 checkpoint is written.
  config = synthetic_config(
    synthetic_data.data_dir, num_train_steps=8, log_every=4, checkpoint_every=2
  )
  workdir = str(tmp_path / "nan")
  with pytest.raises(train.NonFiniteLossError) as info:
    run_train(config, workdir, BatchRecorder(poison_call=5))
  message = str(info.value)
  assert "non-finite loss" in message and "at step 5" in message, message
  assert "last good checkpoint is step 4" in message, message
  assert checkpoint_steps(workdir) == [2, 4]
  step, state, _ = restore_state(config, workdir)
  assert step == 4 and int(state.step) == 4
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state))
  assert max(train_losses(workdir)) == 4  # nothing non-finite was logged


def test_a_time_limit_stops_with_a_checkpoint_says_so_and_the_same_command_finishes(
  synthetic_data, tmp_path
):
  # Any first step (its compile included) outlasts 1 microsecond: the run stops at step 2, the
  # first check (every 2 steps), with a checkpoint there; the same config then runs the rest.
  config = synthetic_config(
    synthetic_data.data_dir, num_train_steps=6, log_every=2, checkpoint_every=4
  )
  config.max_train_seconds = 1e-6
  workdir = str(tmp_path / "timed")
  _, out = run_train(config, workdir)
  assert checkpoint_steps(workdir) == [2]
  said = [line for line in out.splitlines() if line.startswith("stopped at step")]
  assert len(said) == 1, out[-2000:]
  assert said[0].startswith("stopped at step 2 of 6: max_train_seconds 1e-06 spent"), said
  assert said[0].endswith("; the same command resumes the 4 steps left"), said
  config.max_train_seconds = 3600.0
  _, out = run_train(config, workdir)
  assert checkpoint_steps(workdir)[-1] == 6
  assert "stopped at step" not in out, out[-2000:]


# ----------------------------------------------------------------------------- workdir checks


def _must_not_build(*args, **kwargs):
  raise AssertionError("the workdir must be checked before the experiment is built / compiled")


def test_workdir_under_a_file_fails_at_start(synthetic_data, tmp_path):
  blocker = tmp_path / "a_file"
  blocker.write_text("not a folder")
  config = synthetic_config(synthetic_data.data_dir)
  for workdir in (blocker / "run", blocker):  # a path under a file; a file as the workdir
    with pytest.raises(OSError, match=r"workdir .* is not writable"):
      run_train(config, str(workdir), **{"experiment.build": _must_not_build})


def test_full_disk_fails_at_start(synthetic_data, tmp_path, monkeypatch):
  class Usage:
    total, used, free = 10 * 2**30, 10 * 2**30, 2**20

  monkeypatch.setattr(train.shutil, "disk_usage", lambda path: Usage)
  with pytest.raises(OSError, match=r"only 1\.0 MiB free"):
    run_train(
      synthetic_config(synthetic_data.data_dir),
      str(tmp_path / "run"),
      **{"experiment.build": _must_not_build},
    )


# ----------------------------------------------------------------------------- init_from vs resume


def test_init_from_loads_params_only(resume_runs, synthetic_data, tmp_path):
  source = resume_runs["full"]["workdir"]
  _, source_state, _ = restore_state(resume_runs["config"], source)
  config = synthetic_config(synthetic_data.data_dir, init_from=source, num_train_steps=1)
  config.evals.valid_seen = ml_collections.ConfigDict(
    dict(split="valid_seen", dedup=True, max_examples=8)
  )
  captured = {}
  initial_state = train._initial_state

  def capture(*args):
    state, origin = initial_state(*args)
    captured["state"] = jax.device_get(state)  # before the first step donates it
    return state, origin

  workdir = str(tmp_path / "init_from")
  result, output = run_train(config, workdir, _initial_state=capture)
  assert f"init_from {source} (params of another run)" in output
  start = captured["state"]
  assert int(start.step) == 0
  assert_trees_equal(start.params, source_state.params, "init_from params")
  tx, _ = experiment.build(config).optimizer()
  assert_trees_equal(
    start.opt_state, jax.device_get(tx.init(start.params)), "init_from optimizer state (fresh)"
  )
  assert checkpoint_steps(workdir) == [1]  # step 0 + 1, not the source's 2N + 1
  # The final eval ran (periodic evaluator path): scalars and samples written.
  assert result["valid_seen"]["num_examples"] == 8
  assert any("eval/valid_seen/loss" in r for r in metric_writers.read_metrics(workdir))
  with open(os.path.join(workdir, "samples_valid_seen.jsonl")) as f:
    samples = [json.loads(line) for line in f]
  assert samples and all({"step", "input", "reference", "prediction"} <= set(s) for s in samples)
  from tensorboard.backend.event_processing import event_accumulator

  acc = event_accumulator.EventAccumulator(os.path.join(workdir, "tensorboard"))
  acc.Reload()
  [sample] = acc.Tensors("samples/valid_seen")  # the same samples as a TensorBoard text table
  table = sample.tensor_proto.string_val[0].decode().splitlines()
  assert table[0] == "| example_id | input | reference | prediction |" and len(table) == 2 + len(
    samples
  )
  assert samples[0]["prediction"].replace("|", "\\|") in table[2]


def test_resume_from_another_run_continues_its_step(resume_runs, synthetic_data, tmp_path):
  source = resume_runs["full"]["workdir"]
  config = synthetic_config(synthetic_data.data_dir, resume=source, num_train_steps=2 * N + 1)
  workdir = str(tmp_path / "resume_other")
  recorder = BatchRecorder()
  _, output = run_train(config, workdir, recorder)
  assert f"resumed from {source} at step {2 * N}" in output
  assert checkpoint_steps(workdir) == [2 * N + 1]
  assert checkpoint_steps(source) == [N, 2 * N], "the other run's workdir is only read"
  assert len(recorder.batches) == 1


# ----------------------------------------------------------------------------- eval and predict modes


@pytest.fixture(scope="module")
def evaluated(resume_runs):
  config = resume_runs["config"]
  out = io.StringIO()
  with contextlib.redirect_stdout(out):
    result = runner.run_eval(config, resume_runs["full"]["workdir"])
  return config, result, out.getvalue()


def test_eval_mode_writes_all_metric_fields(evaluated, synthetic_data, resume_runs):
  config, result, output = evaluated
  eval_dir = os.path.join(resume_runs["full"]["workdir"], "eval")
  with open(os.path.join(eval_dir, "metrics_valid_seen_dedup_greedy.json")) as f:
    written = json.load(f)
  missing = [k for k in METRIC_FIELDS if k not in written]
  assert not missing, f"metrics JSON lacks {missing}"
  for key in METRIC_FIELDS:
    assert isinstance(written[key], int | float) and math.isfinite(written[key]), key
    if key.split("/")[-1] in (
      "rouge1_recall",
      "rouge2_recall",
      "rougeL_f1",
      "bleu",
      "bleu1_precision",
      "bleu1",
    ):
      assert 0.0 <= written[key] <= 1.0, (key, written[key])
  assert 0.0 <= written["single/sacrebleu"] <= 100.0
  assert written["loss"] > 0 and written["checkpoint_step"] == 2 * N and written["dedup"] is True
  dedup_indices, records = pipeline.eval_records(config.data.data_dir, "valid_seen", dedup=True)
  expected = synthetic_data.manifest["splits"]["valid_seen"]["dedup_examples"]
  assert written["num_examples"] == len(dedup_indices) == expected
  assert expected < synthetic_data.manifest["splits"]["valid_seen"]["examples"], (
    "the dedup removed nothing"
  )
  assert "wrote " in output and "| valid_seen_dedup | paper protocol (" in output
  assert result["num_examples"] == expected


def test_eval_mode_writes_one_prediction_row_per_example(evaluated, synthetic_data, resume_runs):
  config = evaluated[0]
  path = os.path.join(
    resume_runs["full"]["workdir"], "eval", "predictions_valid_seen_dedup_greedy.jsonl"
  )
  with open(path) as f:
    rows = [json.loads(line) for line in f]
  _, records = pipeline.eval_records(config.data.data_dir, "valid_seen", dedup=True)
  assert (
    len(rows) == len(records) == synthetic_data.manifest["splits"]["valid_seen"]["dedup_examples"]
  )
  assert len({r["example_id"] for r in rows}) == len(rows)
  for row, record in zip(rows, records):
    assert all(isinstance(row[k], str) for k in ("input", "reference", "prediction"))
    assert (
      row["reference"] == record["summary"].decode() and row["input"] == record["pddl"].decode()
    )


def test_predict_mode_on_a_trajectory_file_and_on_typed_text(resume_runs, synthetic_data, capsys):
  config = resume_runs["config"]
  [traj_path] = glob.glob(
    os.path.join(synthetic_data.alfred_root, "valid_seen", "*", "*", "traj_data.json")
  )[:1]
  for predict_input in (
    traj_path,
    "GotoLocation desk, PickupObject pen, GotoLocation shelf, PutObject pen shelf",
  ):
    config.predict_input = predict_input
    try:
      result = runner.run_predict(config, resume_runs["full"]["workdir"])
    finally:
      config.predict_input = ""
    printed = capsys.readouterr().out
    assert isinstance(result["summary"], str) and isinstance(result["input"], str)
    assert result["input"].startswith("GotoLocation"), result["input"]
    assert f"summary: {result['summary']}" in printed
  assert "PickupObject pen" in result["input"]


def test_predict_mode_without_input_says_what_to_set(resume_runs):
  config = resume_runs["config"]
  with pytest.raises(ValueError, match="predict_input"):
    runner.run_predict(config, resume_runs["full"]["workdir"])


def test_a_run_carries_its_config_and_tokenizers(resume_runs, tmp_path):
  """Predict from a copy of the run whose dataset folder is gone; a changed vocabulary is refused."""
  run = tmp_path / "run"
  shutil.copytree(resume_runs["full"]["workdir"], run)
  with open(run / "tokenizers" / "manifest.json") as f:
    manifest = json.load(f)
  assert set(manifest) == {"spm"} and manifest["spm"]["file"] == "spm.model"
  saved = experiment.load_run_config(str(run))
  assert os.path.isabs(saved.data.data_dir)
  saved.data.data_dir = str(tmp_path / "no_dataset_here")
  saved.predict_input = (
    "GotoLocation desk, PickupObject pen, GotoLocation shelf, PutObject pen shelf"
  )
  result = runner.run_predict(saved, str(run))
  config = copy.deepcopy(resume_runs["config"])
  config.predict_input = saved.predict_input
  original = runner.run_predict(config, resume_runs["full"]["workdir"])  # the dataset's
  assert result["rows"] == original["rows"] and result["summary"] == original["summary"]
  before = sorted(p.relative_to(run) for p in run.rglob("*"))

  other = copy.deepcopy(saved)
  other.model.t5.d_model = 96
  with pytest.raises(experiment.ConfigError, match=r"config.model.t5.d_model: 96 here, None in "):
    runner.run_predict(other, str(run))

  with open(run / "tokenizers" / "spm.model", "r+b") as f:
    f.seek(100)
    byte = f.read(1)
    f.seek(100)
    f.write(bytes([byte[0] ^ 0xFF]))
  with pytest.raises(tokenizers.TokenizerError, match=r"spm.model: sha256 .* changed or corrupted"):
    runner.run_predict(saved, str(run))
  assert sorted(p.relative_to(run) for p in run.rglob("*")) == before  # read-only: nothing new


def test_eval_and_predict_from_another_directory_need_no_config(resume_runs, tmp_path):
  workdir = str(tmp_path / "run")
  shutil.copytree(resume_runs["full"]["workdir"], workdir)
  elsewhere = tmp_path / "elsewhere"
  elsewhere.mkdir()
  env = support.subprocess_env(JAX_PLATFORMS="cpu")
  text = "GotoLocation desk, PickupObject pen, GotoLocation shelf, PutObject pen shelf"
  for args in (
    ["--mode=predict", f"--config.predict_input={text}"],
    ["--mode=eval"],
  ):
    proc = subprocess.run(
      [sys.executable, "-m", "alfsum_jax.main", "--workdir", workdir, *args],
      cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert ("summary: " if "predict" in args[0] else "| valid_seen_dedup |") in proc.stdout
  assert os.path.exists(os.path.join(workdir, "eval", "metrics_valid_seen_dedup_greedy.json"))
  assert not os.listdir(elsewhere), "nothing is written where the command ran"


def test_export_generates_with_transformers_what_the_run_predicts(resume_runs, tmp_path):
  import torch
  from transformers import AutoTokenizer, GenerationConfig, T5ForConditionalGeneration

  workdir = resume_runs["full"]["workdir"]
  config = copy.deepcopy(resume_runs["config"])
  config.export_dir = str(tmp_path / "hf")
  result = runner.run("export", config, workdir)
  assert result["tokenizer_class"] == "T5Tokenizer" and result["step"] == 2 * N
  names = sorted(os.listdir(config.export_dir))
  for name in ("README.md", "alfsum_config.json", "config.json", "generation_config.json",
               "model.safetensors", "spiece.model", "tokenizer_config.json"):  # fmt: skip
    assert name in names, names
  card = (tmp_path / "hf" / "README.md").read_text()
  assert f"checkpoint step {2 * N}" in card and f"--config run:{workdir}" in card

  exp, variables, _ = experiment.load_for_inference(config, workdir)
  _, records = pipeline.eval_records(config.data.data_dir, "valid_seen", dedup=True)
  texts = [r[config.data.source_view].decode() for r in records[:8]]
  ours = predict.predict_tokens(exp, variables, texts)

  tok = AutoTokenizer.from_pretrained(config.export_dir)
  model = T5ForConditionalGeneration.from_pretrained(config.export_dir).eval()
  generation = GenerationConfig.from_pretrained(config.export_dir)
  assert generation.max_length == exp.decode.max_len + 1 and generation.num_beams == 1
  with torch.no_grad():
    out = model.generate(**tok(texts, padding=True, return_tensors="pt")).numpy()
  for i, text in enumerate(texts):
    mine = [int(t) for t in ours[i]]
    theirs = [int(t) for t in out[i, 1 : 1 + len(mine)]]  # after the decoder start
    assert theirs == mine and not out[i, 1 + len(mine) :].any(), text  # then padding only
    # This barely trained model emits runs of the bare "▁" piece: SentencePiece decodes them to
    # nothing, transformers' T5Tokenizer to spaces; the words are the same.
    text_hf = " ".join(tok.decode(theirs, skip_special_tokens=True).split())
    assert text_hf == exp.target_tok.decode(ours[i])


def test_export_refuses_what_it_cannot_do(resume_runs, tmp_path, monkeypatch):
  workdir = resume_runs["full"]["workdir"]
  config = copy.deepcopy(resume_runs["config"])
  with pytest.raises(experiment.ConfigError, match="set --config.export_dir"):
    runner.run("export", config, workdir)
  config.export_dir = str(tmp_path / "hf")
  config.export_push_to_hub = "someone/alfsum-t5"
  monkeypatch.setenv("HF_HUB_OFFLINE", "1")
  with pytest.raises(ConnectionError, match="HF_HUB_OFFLINE is set, so nothing can be pushed"):
    runner.run("export", config, workdir)
  assert (tmp_path / "hf" / "model.safetensors").exists()  # the export itself is kept


# ----------------------------------------------------------------------------- command line


def _main(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
  env = support.subprocess_env(JAX_PLATFORMS="cpu")
  return subprocess.run(
    [sys.executable, "-m", "alfsum_jax.main", *args],
    cwd=REPO_ROOT,
    env=env,
    capture_output=True,
    text=True,
    timeout=timeout,
    check=False,
  )


def test_a_typo_in_a_config_override_fails_clearly(tmp_path):
  workdir = tmp_path / "never"
  proc = _main(
    "--config", "configs/t5.py:smoke", "--config.num_trian_steps=3", "--workdir", str(workdir)
  )
  assert proc.returncode != 0
  assert "num_trian_steps" in proc.stderr and 'Did you mean "num_train_steps"' in proc.stderr, (
    proc.stderr[-2000:]
  )
  assert not workdir.exists()
  proc = _main("--config", "configs/t5.py:smok", "--workdir", str(workdir))
  assert proc.returncode != 0 and "'smok' unknown" in proc.stderr, proc.stderr[-2000:]


# ----------------------------------------------------------------------------- real data, command line


@pytest.mark.real_data
def test_end_to_end_on_real_alfred(alfred_shared, tmp_path, compilation_cache):
  """Real sample -> preprocess -> train -> resume -> eval, all through the command line."""
  start = time.perf_counter()
  times = {}
  env = dict(
    os.environ,
    HF_HUB_OFFLINE="1",
    JAX_PLATFORMS="cpu",
    JAX_COMPILATION_CACHE_DIR=compilation_cache,
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
  )
  env.pop("XLA_FLAGS", None)
  if os.environ.get("ALFSUM_TEST_XLA_FLAGS"):
    env["XLA_FLAGS"] = os.environ["ALFSUM_TEST_XLA_FLAGS"]

  def cli(stage, *args, cwd=REPO_ROOT):
    t = time.perf_counter()
    proc = subprocess.run(
      [sys.executable, "-m", *args],
      cwd=cwd,
      env=env,
      capture_output=True,
      text=True,
      timeout=600,
      check=False,
    )
    times[stage] = round(time.perf_counter() - t, 1)
    assert proc.returncode == 0, f"{args} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    return proc.stdout

  root, split_file = small_alfred_sample(
    alfred_shared.archive, alfred_shared.split_file, str(tmp_path / "alfred")
  )
  times["extract"] = round(time.perf_counter() - start, 1)
  data_dir, workdir = str(tmp_path / "data"), str(tmp_path / "run")
  cli(
    "preprocess",
    "alfsum_jax.data.preprocess",
    "--alfred_root",
    root,
    "--split_file",
    split_file,
    "--out",
    data_dir,
    "--spm_vocab_size",
    "300",
  )
  with open(os.path.join(data_dir, "manifest.json")) as f:
    manifest = json.load(f)
  assert manifest["splits"]["train"]["trajectories"] == 40
  assert manifest["splits"]["valid_seen"]["trajectories"] == 15
  assert manifest["provenance"]["absent_splits"] == ["valid_unseen"]

  common = [
    "--config",
    f"configs/t5.py:smoke,data_dir={data_dir}",
    "--workdir",
    workdir,
    "--config.progress_bar=False",
    "--config.evals.valid_seen.max_examples=8",
  ]
  out = cli(
    "train",
    "alfsum_jax.main",
    *common,
    "--config.num_train_steps=4",
    "--config.checkpoint_every=2",
    "--mode=train",
  )
  assert "scratch" in out and "| valid_seen | paper protocol (" in out
  assert checkpoint_steps(workdir) == [2, 4]
  # no progress bar: a plain line per log step and per eval (cluster logs)
  assert re.search(r"^step 2/4 \(50\.0%\) loss \d+\.\d{4} acc .* steps/s .* ETA \d+", out, re.M)
  assert re.search(r"^eval valid_seen: 8 examples decoded in .* s \(.*/s, greedy\)", out, re.M)
  out = cli(
    "resume",
    "alfsum_jax.main",
    *common,
    "--config.num_train_steps=6",
    "--config.checkpoint_every=2",
    "--mode=train",
  )
  assert f"resumed {workdir} at step 4" in out, out[-2000:]
  assert checkpoint_steps(workdir) == [2, 4, 6]
  rows = metric_writers.read_metrics(workdir)
  assert [r["step"] for r in rows if "train/loss" in r] == [2, 4, 6]  # smoke: log_every 2
  assert all(math.isfinite(r["train/loss"]) for r in rows if "train/loss" in r)
  assert glob.glob(os.path.join(workdir, "tensorboard", "events.out.tfevents.*"))
  assert os.path.exists(os.path.join(workdir, "curves.png"))

  out = cli("eval", "alfsum_jax.main", *common, "--mode=eval")
  with open(os.path.join(workdir, "eval", "metrics_valid_seen_dedup_greedy.json")) as f:
    result = json.load(f)
  missing = [k for k in METRIC_FIELDS if k not in result]
  assert not missing, f"metrics JSON lacks {missing}"
  assert result["num_examples"] == manifest["splits"]["valid_seen"]["dedup_examples"]
  assert result["checkpoint_step"] == 6
  with open(os.path.join(workdir, "eval", "predictions_valid_seen_dedup_greedy.jsonl")) as f:
    predictions = [json.loads(line) for line in f]
  assert len(predictions) == result["num_examples"]

  # the eval's HTML report as a person sees it in a browser (headless Chromium)
  report = os.path.join(workdir, "eval", "report_valid_seen_dedup_greedy.html")
  assert f"{report}" in out
  check_report_in_a_browser(report, predictions, tmp_path)

  # batch predict over a folder: the 15 real valid_seen trajectories, a plan too long for the
  # model, a trajectory without its plan and an action log given to a PDDL model
  logs = tmp_path / "logs"
  shutil.copytree(os.path.join(root, "valid_seen"), logs / "valid_seen")
  plan = predictions[0]["input"]
  (logs / "long_plan.txt").write_text(", ".join([plan] * 40))
  (logs / "low_level.log").write_text("LookDown, MoveAhead, RotateLeft, PickupObject apple")
  broken = json.loads(next((logs / "valid_seen").rglob("traj_data.json")).read_text())
  del broken["plan"]
  (logs / "broken").mkdir()
  (logs / "broken" / "traj_data.json").write_text(json.dumps(broken))
  elsewhere = tmp_path / "elsewhere"
  elsewhere.mkdir()
  out = cli("predict", "alfsum_jax.main", "--mode=predict", "--workdir", workdir,
            f"--config.predict_input={logs}", cwd=elsewhere)  # fmt: skip
  [written] = glob.glob(os.path.join(workdir, "predict", "predictions_greedy.jsonl"))
  with open(written) as f:
    rows = {r["id"]: r for r in map(json.loads, f)}
  assert len(rows) == 15 + 3 and not os.listdir(elsewhere)
  assert "| traj_data.json | 16 | 15 | 0 | 1 |" in out and "| pddl plan | 1 | 1 | 1 | 0 |" in out
  assert "| action log | 1 | 0 | 0 | 1 |" in out, out
  assert rows[str(logs / "long_plan.txt")]["truncated"] is True
  assert "plan" in rows[str(logs / "broken" / "traj_data.json")]["rejected"]
  assert "an action log, but this run reads 'pddl'" in rows[str(logs / "low_level.log")]["rejected"]
  by_input = {r["input"]: r["prediction"] for r in predictions}
  real = [r for r in rows.values() if r["kind"] == "traj_data.json" and r["summary"] is not None]
  assert len(real) == 15 and all(
    by_input.get(r["input"], r["summary"]) == r["summary"] for r in real
  )

  # export (the run's own config: no --config) -> transformers alone generates the eval's output
  export_dir = os.path.join(str(tmp_path), "hf")
  out = cli("export", "alfsum_jax.main", "--mode=export", "--workdir", workdir,
            f"--config.export_dir={export_dir}")  # fmt: skip
  assert f"exported step 6 of {workdir}" in out
  import torch
  from transformers import AutoTokenizer, T5ForConditionalGeneration

  tok = AutoTokenizer.from_pretrained(export_dir)
  model = T5ForConditionalGeneration.from_pretrained(export_dir).eval()
  rows = predictions[:8]
  with torch.no_grad():
    generated = model.generate(**tok([r["input"] for r in rows], padding=True, return_tensors="pt"))
  for row, ids in zip(rows, generated):
    text = " ".join(tok.decode(ids, skip_special_tokens=True).split())
    assert text == row["prediction"], row["input"]
  card = (tmp_path / "hf" / "README.md").read_text()  # the card has the eval's metrics
  assert "| valid_seen_dedup_greedy | paper protocol (" in card and "checkpoint step 6" in card
  duration = time.perf_counter() - start
  print(
    f"\nend-to-end on real ALFRED ({manifest['splits']['train']['examples']} train / "
    f"{result['num_examples']} dedup valid_seen examples): {duration:.1f} s; stages {times}"
  )


def check_report_in_a_browser(report: str, predictions: list[dict], tmp_path) -> None:
  from xml.etree import ElementTree

  from matplotlib import image

  def shown(dom: str) -> int:
    return int(re.search(r'<body data-shown="(\d+)"', dom).group(1))

  dom = support.chromium(report)
  assert shown(dom) == len(predictions) and f"{len(predictions)} of {len(predictions)}" in dom
  metrics_table = re.search(r'<table id="metrics">.*?</table>', dom, re.S).group(0)
  cells = ["".join(td.itertext()) for td in ElementTree.fromstring(metrics_table).iter("td")]
  assert cells[0].startswith("this run") and cells[6] == "the paper, Table 1 (valid_seen)"
  assert cells[7:12] == ["0.628", "0.372", "0.590", "0.624", "0.902"]  # Table 1, PDDL -> summary
  flags = re.findall(r'<tr data-task="[^"]*" data-errors="([a-z ]*)"', dom)
  assert len(flags) == len(predictions)
  # the filters, set from the page's fragment: a task type, an error kind, a text search
  kind = predictions[0]["task"].split("-")[0]
  of_kind = sum(r["task"].split("-")[0] == kind for r in predictions)
  assert shown(support.chromium(report, f"task={kind}")) == of_kind
  clean, with_object = sum(not f for f in flags), sum("object" in f.split() for f in flags)
  assert clean != with_object, "the error filter should change what is shown here"
  assert shown(support.chromium(report, "error=none")) == clean
  assert shown(support.chromium(report, "error=object")) == with_object
  plan = predictions[0]["input"]  # dedup: one trajectory per plan, all its annotations shown
  same = sum(r["input"] == plan for r in predictions)
  assert shown(support.chromium(report, "q=" + urllib.parse.quote(plan))) == same < len(predictions)
  # the screenshot: a white page with dark text at the top (the title and the metrics table)
  png = str(tmp_path / "report.png")
  support.chromium(report, screenshot=png)
  pixels = image.imread(png)[..., :3].mean(axis=-1)
  assert pixels.shape == (900, 1280) and pixels.mean() > 0.8  # mostly background
  assert (pixels[:200] < 0.3).mean() > 0.005, "no text drawn at the top of the page"
