"""Reliability of training II (issue #20), in process: checksums, metrics.jsonl, lock, signals, resume.

The pieces the integration tests (tests/integration/test_reliability_train_*.py) use end to end:
the checkpoint checksum against a plain numpy reference, a torn ``metrics.jsonl`` repaired by
the writer and skipped by the readers, the workdir lock (held, released, stale), the stop
signals, and the refusal to resume a run with another task.
"""

from __future__ import annotations

import json
import os
import signal

import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from alfsum_jax import checkpointing, config_lib, experiment, metric_writers, train

# ----------------------------------------------------------------------------- checksums


def _reference_checksum(x: np.ndarray) -> str:
  """The documented algorithm, element by element in Python ints (the trusted reference)."""
  raw = np.ascontiguousarray(x)
  words = raw.view({1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint32}[raw.dtype.itemsize])
  mask = 0xFFFFFFFF

  def fmix(h):
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & mask
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & mask
    return h ^ (h >> 16)

  a = b = 0
  for i, w in enumerate(int(v) for v in words.ravel()):
    a = (a + w * (2 * i + 1)) & mask
    b = (b + fmix(w ^ fmix((i + 0x9E3779B9) & mask))) & mask
  return f"{a:08x}{b:08x}"


ARRAYS = {
  "float32": np.random.default_rng(0).normal(size=(7, 13)).astype(np.float32),
  "bfloat16": np.random.default_rng(1).normal(size=(5, 3, 4)).astype(ml_dtypes.bfloat16),
  "float16": np.random.default_rng(2).normal(size=(9,)).astype(np.float16),
  "int32 scalar": np.int32(-7),
  "bool": np.random.default_rng(3).random((3, 5)) > 0.5,
  "int8": np.arange(-6, 6, dtype=np.int8),
  "empty": np.zeros((0, 3), np.float32),
}


@pytest.mark.parametrize("name", sorted(ARRAYS))
def test_checksum_on_device_and_host_is_the_reference(name):
  x = ARRAYS[name]
  expected = _reference_checksum(np.asarray(x))
  assert checkpointing.host_checksum(np.asarray(x)) == expected
  assert checkpointing.array_checksums({"x": jnp.asarray(x)})["x"] == expected


def test_any_changed_word_changes_the_checksum():
  x = np.random.default_rng(4).normal(size=(64, 32)).astype(np.float32)
  base = checkpointing.host_checksum(x)
  for index in [(0, 0), (17, 5), (63, 31)]:
    for bit in (0, 13, 31):
      y = x.copy()
      y.view(np.uint32)[index] ^= np.uint32(1 << bit)
      assert checkpointing.host_checksum(y) != base, (index, bit)
  swapped = x.copy()
  swapped[[0, 1]] = swapped[[1, 0]]  # the same words in another order
  assert checkpointing.host_checksum(swapped) != base


def test_array_names_are_orbax_s_keys():
  state = {"params": {"enc": {"kernel": jnp.ones(2)}}, "opt": (jnp.ones(1), [jnp.ones(1)])}
  assert checkpointing.array_names(state) == ["opt.0", "opt.1.0", "params.enc.kernel"]


# ----------------------------------------------------------------------------- metrics.jsonl


def _lines(path) -> list[str]:
  with open(path) as f:
    return f.read().splitlines()


def test_writer_drops_a_torn_last_line_and_starts_on_its_own_line(tmp_path, capsys):
  path = tmp_path / "metrics.jsonl"
  path.write_text('{"step": 1, "train/loss": 2.0}\n{"step": 2, "train/lo')  # killed mid-write
  writer = metric_writers.MetricWriter(str(tmp_path))
  writer.write_scalars(3, {"loss": 1.5}, prefix="train/")
  writer.write_scalars(4, {"loss": 1.25}, prefix="train/")
  writer.close()
  err = capsys.readouterr().err
  assert err.count("warning:") == 1 and "dropped a torn last line (21 bytes" in err, err
  rows = [json.loads(line) for line in _lines(path)]  # every line is a record
  assert [r["step"] for r in rows] == [1, 3, 4]


def test_writer_keeps_a_whole_record_that_lost_its_newline(tmp_path, capsys):
  path = tmp_path / "metrics.jsonl"
  path.write_text('{"step": 1, "train/loss": 2.0}\n{"step": 2, "train/loss": 1.8}')
  writer = metric_writers.MetricWriter(str(tmp_path))
  writer.write_scalars(3, {"loss": 1.5}, prefix="train/")
  writer.close()
  assert "kept its last record" in capsys.readouterr().err
  assert [json.loads(line)["step"] for line in _lines(path)] == [1, 2, 3]


def test_samples_files_are_repaired_too(tmp_path, capsys):
  path = tmp_path / "samples_valid_seen.jsonl"
  path.write_text('{"step": 1, "prediction": "a"}\n{"step": 2, "predic')
  writer = metric_writers.MetricWriter(str(tmp_path))
  writer.write_samples(3, "valid_seen", [{"example_id": "x", "prediction": "b"}])
  writer.close()
  assert "dropped a torn last line" in capsys.readouterr().err
  assert [json.loads(line)["step"] for line in _lines(path)] == [1, 3]


def test_readers_skip_and_report_lines_that_are_no_records(tmp_path, capsys):
  path = tmp_path / "metrics.jsonl"
  path.write_text(
    '{"step": 1, "train/loss": 2.0}\n{"step": 2, "train/lo{"step": 3, "train/loss": 1.0}\n'
    '[1, 2]\n{"no_step": 1}\n\n{"step": 4, "train/loss": "high"}\n' + "[" * 100_000 + "\n"
    '{"step": 5, "train/loss": 0.5}'
  )
  rows = metric_writers.read_metrics(str(tmp_path))
  assert [r["step"] for r in rows] == [1, 4, 5]
  err = capsys.readouterr().err
  assert "skipped 4 line(s) that are no metric record (line 2, 3, 4, 7)" in err, err
  png = metric_writers.plot_curves(str(tmp_path))  # a string value is no point, not a crash
  assert png and os.path.getsize(png) > 0


# ----------------------------------------------------------------------------- workdir lock


def test_a_second_trainer_is_refused_with_the_holder_s_pid(tmp_path):
  workdir = str(tmp_path)
  with train.workdir_lock(workdir):
    with pytest.raises(train.WorkdirLockedError) as info:
      with train.workdir_lock(workdir):
        pass
  message = str(info.value)
  assert f"workdir {workdir!r} is in use by another trainer (pid {os.getpid()} on " in message
  with train.workdir_lock(workdir):  # released when the first block ended
    pass


def test_a_stale_lock_file_of_a_dead_process_does_not_block(tmp_path):
  lock = tmp_path / train.LOCK_FILE
  lock.write_text(json.dumps({"pid": 999999, "host": "gone", "since": "2026-01-01 00:00:00"}))
  with train.workdir_lock(str(tmp_path)):
    holder = json.loads(lock.read_text())
  assert holder["pid"] == os.getpid()


# ----------------------------------------------------------------------------- signals


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_is_recorded_not_acted_on(signum):
  before = signal.getsignal(signum)
  with train.StopSignals() as signals:
    assert not signals.requested(log_step=True)
    os.kill(os.getpid(), signum)  # handled here: the process goes on
    assert signals.signum == signum and signals.requested(log_step=False)
  assert signal.getsignal(signum) is before


def test_a_second_ctrl_c_stops_at_once():
  with pytest.raises(KeyboardInterrupt):
    with train.StopSignals() as signals:
      os.kill(os.getpid(), signal.SIGINT)
      assert signals.signum == signal.SIGINT
      os.kill(os.getpid(), signal.SIGINT)


def test_interrupted_exit_codes_are_the_shell_s():
  assert train.TrainingInterrupted(signal.SIGTERM, 5, "/w/checkpoints").exit_code == 143
  error = train.TrainingInterrupted(signal.SIGINT, 5, "/w/checkpoints")
  assert error.exit_code == 130
  assert str(error) == (
    "SIGINT: training stopped at step 5, checkpoint saved in /w/checkpoints; the same command "
    "resumes it"
  )


# ----------------------------------------------------------------------------- resume


def _run_with_config(tmp_path, config) -> str:
  workdir = tmp_path / "run"
  workdir.mkdir()
  (workdir / experiment.RUN_CONFIG).write_text(config.to_json_best_effort())
  return str(workdir)


def test_resume_with_another_task_is_refused_in_one_line(tmp_path):
  config = config_lib.load_config_file("configs/t5.py:smoke")
  workdir = _run_with_config(tmp_path, config)
  other = config_lib.load_config_file("configs/t5.py:smoke")
  other.data.source_view, other.data.target_view = "actions", "instructions"
  other.model.t5.num_layers = 3
  other.optimizer.name = "adafactor"
  with pytest.raises(experiment.RunMismatchError) as info:
    experiment.check_resume(other, workdir)
  message = str(info.value)
  assert "\n" not in message
  assert message.startswith(f"cannot resume {workdir}: the config changes its task, data or model")
  for text in (
    "data.source_view 'actions' (run: 'pddl')",
    "data.target_view 'instructions' (run: 'summary')",
    "model.t5.num_layers 3 (run: None)",
    "optimizer.name 'adafactor' (run: 'adamw')",
  ):
    assert text in message, message


def test_resume_allows_what_does_not_change_the_task(tmp_path):
  config = config_lib.load_config_file("configs/t5.py:smoke")
  workdir = _run_with_config(tmp_path, config)
  changed = config_lib.load_config_file("configs/t5.py:smoke")
  changed.num_train_steps, changed.max_train_seconds = 10_000, 3600.0
  changed.log_every, changed.eval_every, changed.checkpoint_every = 7, 70, 700
  changed.keep_checkpoints, changed.async_checkpoints = 9, False
  changed.optimizer.learning_rate = 3e-4
  changed.model.t5.dropout_rate = 0.0
  changed.data.batch_size = 4
  experiment.check_resume(changed, workdir)


def test_resume_of_a_run_without_a_readable_config_is_not_compared(tmp_path, capsys):
  config = config_lib.load_config_file("configs/t5.py:smoke")
  experiment.check_resume(config, str(tmp_path))  # no config.json
  (tmp_path / experiment.RUN_CONFIG).write_text('{"model": ')
  experiment.check_resume(config, str(tmp_path))
  assert "not valid JSON" in capsys.readouterr().err
