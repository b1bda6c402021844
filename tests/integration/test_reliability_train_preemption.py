"""Reliability of training II (issue #20): preemption, a second trainer, a torn metrics line,
a resume with another task.

**SIGTERM, then a bitwise resume.** The crash tests' tiny T5 (reliability_worker.py) trains
``NUM_STEPS`` steps without interruption, checkpointing only at the end. The same training, its
steps slowed by ``STEP_SECONDS``, gets SIGTERM once step ``SIGNAL_AFTER`` is logged: it writes
the pending metrics, saves a checkpoint with the data iterator at the next step boundary and
exits with 143 and one line (no traceback). Restarted in the same workdir it resumes at that
step and ends with params, optimizer state and iterator state bitwise equal to the
uninterrupted run's, and the same loss at every step.

**SIGINT on the command line.** A real ``python -m alfsum_jax.main`` training (no end in sight)
holds its workdir: a second trainer started on it exits 1 naming the workdir and the holder's
pid. Ctrl-C (SIGINT) then stops the first with 130, its checkpoint saved. A fragment of a
record is appended to ``metrics.jsonl`` (a kill mid-write); the restart drops it with one
warning, resumes, and every line of the file is a record again. A restart with another task
(``actions -> instructions``) is refused in one line and changes nothing.
"""

from __future__ import annotations

import glob
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
import reliability_worker as worker
import support

from alfsum_jax import checkpointing, experiment, metric_writers

REPO_ROOT = str(support.REPO_ROOT)
NUM_STEPS = 12
SIGNAL_AFTER = 4  # SIGTERM once this step is logged
STEP_SECONDS = 0.4


@pytest.fixture(scope="module")
def setup(synthetic_data, tmp_path_factory):
  root = tmp_path_factory.mktemp("preemption")
  config = worker.write_config(
    str(root / "config.py"), REPO_ROOT, synthetic_data.data_dir, num_train_steps=NUM_STEPS,
    checkpoint_every=1000, log_every=1,
  )  # fmt: skip
  ctx = multiprocessing.get_context("forkserver")
  ctx.set_forkserver_preload(worker.PRELOAD)
  return {"root": root, "config": config, "ctx": ctx, "cache": str(root / "jax_cache")}


def child(setup, workdir, log, **kwargs):
  """A training process forked from the fork server (reliability_worker.run_training)."""
  proc = setup["ctx"].Process(
    target=worker.run_training,
    args=(setup["config"], str(workdir), str(log), setup["cache"]),
    kwargs=kwargs,
  )
  proc.start()
  return proc


def read(path) -> str:
  with open(path, errors="replace") as f:
    return f.read()


def logged_steps(workdir) -> list[int]:
  path = os.path.join(str(workdir), "metrics.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line)["step"] for line in f if line.endswith("\n")]


def wait_for_step(alive, workdir, step: int, log, timeout: float = 240) -> None:
  deadline = time.perf_counter() + timeout
  while max(logged_steps(workdir), default=0) < step:
    assert alive(), f"training ended before step {step}:\n{read(log)[-3000:]}"
    assert time.perf_counter() < deadline, f"no step {step} in {timeout} s:\n{read(log)[-3000:]}"
    time.sleep(0.05)


def checkpoint_steps(workdir) -> list[int]:
  folder = os.path.join(str(workdir), "checkpoints")
  return sorted(int(n) for n in os.listdir(folder) if n.isdigit())


def restore_final(config_path, workdir):
  exp = experiment.build(worker.load_config(config_path))
  tx, _ = exp.optimizer()
  _, abstract, shardings = exp.state_setup(tx, jax.random.PRNGKey(0))
  manager = checkpointing.make_manager(str(workdir), async_save=False, create=False)
  target = checkpointing.abstract_like(abstract, shardings)
  step, state, data = checkpointing.restore(manager, target)
  return step, jax.device_get(state), data, target


def assert_bitwise_equal(a, b, what: str) -> int:
  leaves_a, tree_a = jax.tree.flatten(a)
  leaves_b, tree_b = jax.tree.flatten(b)
  assert tree_a == tree_b, what
  unequal = [i for i, (x, y) in enumerate(zip(leaves_a, leaves_b)) if not np.array_equal(x, y)]
  assert not unequal, f"{what}: {len(unequal)} of {len(leaves_a)} arrays differ"
  return len(leaves_a)


def losses(workdir) -> dict[int, list[float]]:
  out: dict[int, list[float]] = {}
  for row in metric_writers.read_metrics(str(workdir)):
    out.setdefault(row["step"], []).append(row["train/loss"])
  return out


# ----------------------------------------------------------------------------- SIGTERM


def test_sigterm_mid_run_saves_a_checkpoint_and_the_resume_is_bitwise_the_uninterrupted_run(setup):
  root = setup["root"]
  reference = root / "reference"
  proc = child(setup, reference, root / "reference.log")
  proc.join(300)
  assert proc.exitcode == 0, read(root / "reference.log")[-3000:]

  workdir, log = root / "preempted", root / "preempted.log"
  proc = child(setup, workdir, log, step_seconds=STEP_SECONDS)
  wait_for_step(proc.is_alive, workdir, SIGNAL_AFTER, log)
  os.kill(proc.pid, signal.SIGTERM)
  proc.join(120)
  text = read(log)
  assert proc.exitcode == 143, text[-3000:]
  assert "Traceback" not in text, text[-3000:]
  [line] = [x for x in text.splitlines() if x.startswith("SIGTERM: ")]
  stopped = int(line.split("training stopped at step ")[1].split(",")[0])
  assert SIGNAL_AFTER <= stopped < NUM_STEPS, line
  assert line == (
    f"SIGTERM: training stopped at step {stopped}, checkpoint saved in {workdir / 'checkpoints'}; "
    "the same command resumes it"
  )
  assert checkpoint_steps(workdir) == [stopped]  # checkpoint_every is 1000: the signal's save
  assert logged_steps(workdir) == list(range(1, stopped + 1))  # the metrics were flushed
  _, state, _, target = restore_final(setup["config"], workdir)
  assert int(state.step) == stopped
  assert checkpointing.verify_step(str(workdir), target, stopped)

  proc = child(setup, workdir, log)
  proc.join(300)
  assert proc.exitcode == 0, read(log)[-3000:]
  assert f"resumed {workdir} at step {stopped}" in read(log)
  step_a, state_a, data_a, _ = restore_final(setup["config"], reference)
  step_b, state_b, data_b, _ = restore_final(setup["config"], workdir)
  assert step_a == step_b == NUM_STEPS
  n_params = assert_bitwise_equal(state_b.params, state_a.params, "params")
  n_opt = assert_bitwise_equal(state_b.opt_state, state_a.opt_state, "optimizer state")
  assert data_b == data_a, "data iterator state"
  assert losses(workdir) == {s: [v] for s, [v] in losses(reference).items()}
  print(
    f"\nSIGTERM after step {SIGNAL_AFTER} was logged: stopped at step {stopped} (exit 143), "
    f"checkpoint {stopped} saved; resumed to {NUM_STEPS}: params ({n_params} arrays), optimizer "
    f"state ({n_opt}) and data iterator bitwise equal to the uninterrupted run; lost: 0 steps"
  )


# ----------------------------------------------------------------------------- SIGINT, CLI


def main_process(workdir, config, *args, log=None):
  cmd = [sys.executable, "-m", "alfsum_jax.main", "--config", config, "--workdir", str(workdir)]
  env = support.subprocess_env(JAX_PLATFORMS="cpu")
  if log is None:
    return subprocess.run(
      [*cmd, *args], cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300,
      check=False,
    )  # fmt: skip
  out = open(log, "w")
  return subprocess.Popen(
    [*cmd, *args], cwd=REPO_ROOT, env=env, stdout=out, stderr=subprocess.STDOUT
  )


def tree(workdir) -> list[tuple[str, int]]:
  return sorted(
    (os.path.relpath(p, workdir), os.path.getsize(p) if os.path.isfile(p) else -1)
    for p in glob.glob(f"{workdir}/**", recursive=True)
  )


def test_sigint_a_second_trainer_a_torn_metrics_line_and_another_task_on_the_command_line(setup):
  root = setup["root"]
  workdir, log = root / "cli", root / "cli.log"
  first = main_process(workdir, setup["config"], "--config.num_train_steps=1000000", log=log)
  try:
    wait_for_step(lambda: first.poll() is None, workdir, 3, log)
    second = main_process(workdir, setup["config"])
    assert first.poll() is None, "the first trainer ended before the second was refused"
  finally:
    first.send_signal(signal.SIGINT)
    code = first.wait(120)
  last = second.stderr.strip().splitlines()[-1]
  assert second.returncode == 1, second.stderr[-3000:]
  assert last.startswith(
    f"--mode=train: workdir {str(workdir)!r} is in use by another trainer (pid {first.pid} on "
  ), last
  assert "Traceback" not in second.stderr

  text = read(log)
  assert code == 130, text[-3000:]
  assert "Traceback" not in text and "KeyboardInterrupt" not in text, text[-3000:]
  last = text.strip().splitlines()[-1]
  assert last.startswith("SIGINT: training stopped at step ") and "checkpoint saved" in last, last
  stopped = int(last.split("training stopped at step ")[1].split(",")[0])
  assert checkpoint_steps(workdir) == [stopped]

  with open(workdir / "metrics.jsonl", "a") as f:  # a kill in the middle of a write
    f.write('{"step": 99999, "train/loss": 1.2')
  before = tree(workdir)
  other_task = main_process(
    workdir, setup["config"], "--config.data.source_view=actions",
    "--config.data.target_view=instructions",
  )  # fmt: skip
  last = other_task.stderr.strip().splitlines()[-1]
  assert other_task.returncode == 1 and "Traceback" not in other_task.stderr, last
  assert last == (
    f"--mode=train: cannot resume {workdir}: the config changes its task, data or model "
    "(data.source_view 'actions' (run: 'pddl'); data.target_view 'instructions' (run: "
    "'summary')); train in another --workdir, or set these back"
  ), last
  assert [e for e in tree(workdir) if e[0] != "train.lock"] == [
    e for e in before if e[0] != "train.lock"
  ], "a refused resume changed the run"

  resumed = main_process(workdir, setup["config"], f"--config.num_train_steps={stopped + 2}")
  assert resumed.returncode == 0, resumed.stderr[-3000:]
  assert f"resumed {workdir} at step {stopped}" in resumed.stdout
  assert "metrics.jsonl: dropped a torn last line (33 bytes, a write cut short)" in resumed.stderr
  with open(workdir / "metrics.jsonl") as f:
    steps = [json.loads(line)["step"] for line in f]  # every line is a record again
  assert steps == list(range(1, stopped + 3)), steps
  assert os.path.getsize(workdir / "curves.png") > 0
  print(
    f"\nsecond trainer refused (exit 1, holder pid named); SIGINT: stopped at step {stopped} "
    f"(exit 130, checkpoint saved); another task refused in one line; torn metrics line "
    f"dropped and the resume went on to step {stopped + 2}"
  )
