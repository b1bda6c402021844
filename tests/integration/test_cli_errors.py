"""Bad input through the command lines (subprocesses): errors are named, nothing is created.

``python -m alfsum_jax.data.preprocess --on_error fail`` on a corrupted trajectory, ``python -m
alfsum_jax.main`` with unknown config keys, wrong types and impossible values (rejected before
the workdir is created or anything is compiled), and ``python -m alfsum_jax.error_analysis``.
The same inputs in-process are in tests/unit/test_reliability_data.py and test_error_analysis.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from alfred_sample import first_listed_trajectories
import pytest
import support

from alfsum_jax import error_analysis
from alfsum_jax.data import alfred, shards

TRAJ = alfred.TRAJ_FILE


def _run(module: str, *args: str, timeout: int = 300, cwd=support.REPO_ROOT, **env_extra: str):
  return subprocess.run(
    [sys.executable, "-m", module, *args],
    cwd=cwd,
    env=support.subprocess_env(**env_extra),
    capture_output=True,
    text=True,
    timeout=timeout,
    check=False,
  )


# ============================================================================= preprocess


@pytest.fixture(scope="module")
def corrupted_root(alfred_shared, tmp_path_factory):
  """Unmodified copies of the first two train trajectories that the split file lists, then one
  with ``images[5].low_idx = -1`` and one without ``plan``; the split file lists them in that
  order. Returns ``(alfred root, split file, path of the low_idx file)``."""
  reals = [
    (task, json.loads(raw))
    for task, raw in first_listed_trajectories(alfred_shared.archive, alfred_shared.split_file, 2)
  ]
  assert len(reals) == 2 and all(len(data["images"]) > 5 for _, data in reals)
  base = tmp_path_factory.mktemp("cli_corrupted")
  layout = base / "alfred" / "json_2.1.0" / "train"
  low_idx_negative = json.loads(json.dumps(reals[0][1]))
  low_idx_negative["images"][5]["low_idx"] = -1
  no_plan = json.loads(json.dumps(reals[1][1]))
  del no_plan["plan"]
  folders = [(task, data) for task, data in reals]
  folders += [
    (reals[0][0].replace("/", "-low_idx_negative/"), low_idx_negative),
    (reals[1][0].replace("/", "-no_plan/"), no_plan),
  ]
  entries = []
  for task, data in folders:
    (layout / task).mkdir(parents=True)
    (layout / task / TRAJ).write_text(json.dumps(data))
    anns = data["turk_annotations"]["anns"]
    entries += [{"task": task, "repeat_idx": k} for k in range(len(anns))]
  split_file = base / "split.json"
  split_file.write_text(json.dumps({"train": entries, "valid_seen": []}))
  return str(base / "alfred"), str(split_file), str(layout / folders[2][0] / TRAJ)


def test_fail_on_the_command_line(corrupted_root, tmp_path):
  root, split_file, path = corrupted_root
  out = tmp_path / "out"
  proc = _run(
    "alfsum_jax.data.preprocess",
    *("--alfred_root", root, "--split_file", split_file, "--out", str(out)),
    *("--splits", "train", "--on_error", "fail", "--spm_vocab_size", "0"),
  )
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert f"error: {path}: field 'images[5].low_idx': -1 out of range" in proc.stderr, proc.stderr[
    -3000:
  ]
  assert "no_plan" not in proc.stderr  # stopped at the first bad file
  assert "Traceback" not in proc.stderr
  assert not (out / "manifest.json").exists()


# ============================================================================= main's config


def _main(*args: str, **env_extra: str) -> subprocess.CompletedProcess:
  return _run("alfsum_jax.main", *args, JAX_PLATFORMS="cpu", JAX_LOG_COMPILES="1", **env_extra)


FLAG_ERRORS = {  # override -> what stderr must say (config_flags rejects these while parsing flags)
  "--config.data.batch_sise=4": ["batch_sise", 'Did you mean "batch_size"'],
  "--config.modle.name=t5": ["modle", 'Did you mean "model"'],
  "--config.optimizer.learnig_rate=1e-3": ["learnig_rate", 'Did you mean "learning_rate"'],
  "--config.num_train_steps=abc": ["--config.num_train_steps=abc", "invalid literal for int()"],
  "--config.data.batch_size=2.5": ["--config.data.batch_size=2.5", "invalid literal for int()"],
  "--config.optimizer.learning_rate=fast": [
    "--config.optimizer.learning_rate=fast",
    "could not convert",
  ],
  "--config.async_checkpoints=maybe": ["--config.async_checkpoints=maybe", "Non-boolean argument"],
}


@pytest.mark.parametrize("override", sorted(FLAG_ERRORS))
def test_unknown_key_or_wrong_type_on_the_command_line(override, tmp_path):
  workdir = tmp_path / "never"
  start = time.perf_counter()
  proc = _main("--config", "configs/t5.py:smoke", override, "--workdir", str(workdir))
  assert proc.returncode != 0
  for text in FLAG_ERRORS[override]:
    assert text in proc.stderr, proc.stderr[-2000:]
  assert not workdir.exists()
  assert "Compiling" not in proc.stderr
  print(f"\n{override}: rejected in {time.perf_counter() - start:.1f} s")


def test_config_argument_that_is_no_boolean_on_the_command_line(tmp_path):
  workdir = tmp_path / "never"
  proc = _main("--config", "configs/t5.py:smoke=ture", "--workdir", str(workdir))
  assert proc.returncode != 0
  assert "flag --config=configs/t5.py:smoke=ture: Error whilst parsing config file" in proc.stderr
  assert "config argument smoke='ture': expected one of ['0', '1', 'false'," in proc.stderr
  assert not workdir.exists()
  assert "Compiling" not in proc.stderr


@pytest.mark.parametrize("name", ["t5:smoke", "configs/t5.py:smoke", "t5.py:smoke"])
def test_shipped_configs_by_name_from_another_directory(name, tmp_path):
  # A typo after the config was found and loaded: the error proves the shipped file was read.
  proc = _main(
    "--config", name, "--config.data.batch_sise=4", "--workdir", "never", cwd=str(tmp_path)
  )
  assert proc.returncode != 0
  assert 'Did you mean "batch_size"' in proc.stderr, proc.stderr[-2000:]
  assert not (tmp_path / "never").exists()


def test_an_unknown_config_name_lists_the_shipped_ones(tmp_path):
  proc = _main("--config", "t6:smoke", "--workdir", "never", cwd=str(tmp_path))
  assert proc.returncode == 1
  last = proc.stderr.strip().splitlines()[-1]
  assert last.startswith("--config: config file 't6' not found"), last
  assert (
    "shipped configs: frames, multitask, pipeline, pretrain, qa, quickstart, run, stepwise, t5"
    in last
    and "Traceback" not in proc.stderr
  )


def test_impossible_sizes_on_the_command_line_fail_before_compiling(tmp_path):
  """One run, several impossible values: one error names them all; nothing compiled or created."""
  workdir = tmp_path / "never"
  proc = _main(
    "--config",
    "configs/t5.py:smoke",
    "--workdir",
    str(workdir),
    "--config.data.batch_size=3",
    "--config.model.t5.num_heads=-4",
    "--config.data.source_buckets=(64,32)",
    "--config.data.source_view=pdl",
    "--config.checkpoint_every=0",
    XLA_FLAGS=f"{os.environ.get('ALFSUM_TEST_XLA_FLAGS', '')} "
    "--xla_force_host_platform_device_count=2",
  )
  assert proc.returncode != 0
  tail = proc.stderr[-3000:]
  assert "ConfigError: invalid config (5 problems)" in tail, tail
  for text in (
    "config.data.batch_size=3: not divisible by the 2 devices",
    "config.model.t5.num_heads=-4: expected an integer >= 1",
    "config.data.source_buckets=(64, 32): expected strictly increasing",
    "config.data.source_view='pdl': expected one of",
    "config.checkpoint_every=0: expected an integer >= 1",
  ):
    assert text in tail, tail
  assert "Compiling" not in proc.stderr
  assert not workdir.exists()


# ============================================================================= error_analysis


def test_error_analysis_on_the_command_line(synthetic_data, tmp_path):
  source = shards.open_split(
    synthetic_data.data_dir, "valid_seen", fields=("example_id", "summary")
  )
  rows = [
    {
      "example_id": source[i]["example_id"].decode(),
      "reference": source[i]["summary"].decode(),
      "prediction": "Put the zebra in the volcano." if i % 2 else source[i]["summary"].decode(),
    }
    for i in range(4)
  ]
  path = tmp_path / "predictions_valid_seen.jsonl"
  path.write_text("".join(json.dumps(r) + "\n" for r in rows))
  args = (
    "--predictions",
    str(path),
    "--data_dir",
    synthetic_data.data_dir,
    "--split",
    "valid_seen",
  )
  tables = {}
  for on_references in (False, True):
    proc = _run("alfsum_jax.error_analysis", *args, *(["--references"] if on_references else []))
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = error_analysis.analyze_file(
      str(path), synthetic_data.data_dir, "valid_seen", on_references=on_references
    )
    assert summary["num_examples"] == 4
    cells = [f"{summary[k]:.1f}" for k in ("no_errors", "action", "object", "place", "extra")]
    assert proc.stdout.splitlines() == [
      "| no errors | action | object | place | extra | n |",
      "|---|---|---|---|---|---|",
      f"| {' | '.join(cells)} | 4 |",
    ]
    tables[on_references] = summary
  # the two zebras name no object of their plans; their references do
  assert tables[False]["object"] >= 50.0 > tables[True]["object"]


def test_error_analysis_without_predictions_is_a_usage_error():
  proc = _run("alfsum_jax.error_analysis", "--data_dir", "nowhere")
  assert proc.returncode != 0
  assert "Flag --predictions must have a value other than None" in proc.stderr, proc.stderr[-2000:]


def test_read_only_modes_on_a_folder_that_is_no_run_create_nothing(tmp_path):
  for mode in ("eval", "predict", "export"):
    proc = _main(f"--mode={mode}", "--workdir", str(tmp_path), cwd=str(tmp_path))
    assert proc.returncode == 1, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last == f"--config: no --config, and {str(tmp_path)!r} has no config.json: is it a " \
      "trained alfsum_jax run?", last  # fmt: skip
  assert not os.listdir(tmp_path)
