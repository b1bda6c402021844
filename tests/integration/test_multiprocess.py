"""Multi-process data parallelism on this machine, and the launch scripts.

The main test starts two JAX processes on localhost (CPU, gloo collectives) with
``launch/cpu_multiprocess.sh`` and, at the same time, one process with two fake
CPU devices; both train a few T5 smoke steps with a mesh of two devices on the
same global batches. The per-step train metrics (loss, accuracy, gradient and
parameter norms) and the final evaluation must agree. A direct pipeline test
checks that each process reads only its contiguous chunk of every global batch.

Runtime: three short CPU processes at once, dominated by XLA compilation
(~20-30 CPU seconds each): about a minute on a busy 2-core machine.
"""

from __future__ import annotations

import glob
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import support

from alfsum_jax.data import pipeline, tokenizers

REPO_ROOT = str(support.REPO_ROOT)
LAUNCH_DIR = os.path.join(REPO_ROOT, "launch")
STEPS = 4
COMPARED = (
  "train/loss",
  "train/accuracy",
  "train/grad_norm",
  "train/param_norm",
  "train/target_tokens",
)


def free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def main_args(data_dir: str, workdir: str) -> list[str]:
  return [
    "--config",
    f"configs/t5.py:smoke,data_dir={data_dir}",
    "--workdir",
    workdir,
    "--config.progress_bar=False",
    f"--config.num_train_steps={STEPS}",
    "--config.log_every=1",
    "--config.checkpoint_every=100",
    "--config.evals.valid_seen.max_examples=8",
  ]


def cpu_env(**extra: str) -> dict[str, str]:
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS", "PORT")}
  flags = " ".join(
    filter(None, [os.environ.get("ALFSUM_TEST_XLA_FLAGS"), extra.pop("XLA_FLAGS", None)])
  )
  if flags:
    env["XLA_FLAGS"] = flags
  env.update(
    HF_HUB_OFFLINE="1",
    JAX_PLATFORMS="cpu",
    PYTHON=sys.executable,
    PATH=os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", ""),
    **extra,
  )
  return env


def finish(proc: subprocess.Popen, what: str, deadline: float) -> str:
  """Waits for ``proc`` (its own session) until ``deadline``; kills its process group on timeout."""
  try:
    out, _ = proc.communicate(timeout=max(deadline - time.monotonic(), 1))
  except subprocess.TimeoutExpired:
    os.killpg(proc.pid, signal.SIGKILL)
    out, _ = proc.communicate()
    pytest.fail(f"{what} did not finish in time; its output:\n{out[-4000:]}")
  assert proc.returncode == 0, f"{what} failed (exit {proc.returncode}):\n{out[-4000:]}"
  return out


def read_metrics(workdir: str) -> tuple[dict[int, dict], dict]:
  """``({step: train scalars}, final eval scalars)`` from ``metrics.jsonl``."""
  train, evals = {}, {}
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    for row in map(json.loads, f):
      if "train/loss" in row:
        train[row["step"]] = row
      evals.update({k: v for k, v in row.items() if k.startswith("eval/")})
  return train, evals


@pytest.fixture(scope="module")
def two_runs(synthetic_data, tmp_path_factory):
  """The 2-process run and the 1-process 2-device run of the same config, started together."""
  root = tmp_path_factory.mktemp("multiprocess")
  start = time.monotonic()
  deadline = start + 420
  single = subprocess.Popen(
    [
      sys.executable,
      "-m",
      "alfsum_jax.main",
      *main_args(synthetic_data.data_dir, str(root / "single")),
    ],
    cwd=REPO_ROOT,
    env=cpu_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    text=True,
    start_new_session=True,
  )
  multi = subprocess.Popen(
    [
      "bash",
      os.path.join(LAUNCH_DIR, "cpu_multiprocess.sh"),
      "2",
      *main_args(synthetic_data.data_dir, str(root / "multi")),
    ],
    cwd=REPO_ROOT,
    env=cpu_env(PORT=str(free_port()), LOG_PREFIX=str(root / "process")),
    stdout=subprocess.PIPE,
    stderr=subprocess.STDOUT,
    text=True,
    start_new_session=True,
  )
  try:
    multi_out = finish(multi, "the 2-process run (launch/cpu_multiprocess.sh 2)", deadline)
    single_out = finish(single, "the 1-process 2-device run", deadline)
  finally:
    for proc in (single, multi):
      if proc.poll() is None:  # the other run failed first
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
  print(
    f"\n2-process and 1-process runs ({STEPS} steps each, concurrently): {time.monotonic() - start:.1f} s"
  )
  return {
    "root": root,
    "single": str(root / "single"),
    "multi": str(root / "multi"),
    "single_out": single_out,
    "multi_out": multi_out,
  }


def test_two_processes_really_ran_with_one_device_each(two_runs):
  assert (
    "mesh {'data': 2, 'fsdp': 1}; 2 cpu device(s) (cpu kernels), 2 process(es)"
    in two_runs["multi_out"]
  )
  assert (
    "mesh {'data': 2, 'fsdp': 1}; 2 cpu device(s) (cpu kernels), 1 process(es)"
    in two_runs["single_out"]
  )
  logs = sorted(glob.glob(str(two_runs["root"] / "process_*.log")))
  assert [os.path.basename(p) for p in logs] == ["process_0.log", "process_1.log"]
  with open(logs[1]) as f:
    log_1 = f.read()
  assert "Traceback" not in log_1, log_1[-3000:]
  assert "| model | protocol |" not in log_1, "only process 0 prints the metrics table"


def test_two_processes_train_exactly_as_one_process_with_two_devices(two_runs):
  train_1, eval_1 = read_metrics(two_runs["single"])
  train_2, eval_2 = read_metrics(two_runs["multi"])
  assert sorted(train_1) == sorted(train_2) == list(range(1, STEPS + 1))
  worst = {}
  for step in train_1:
    for key in COMPARED:
      a, b = train_1[step][key], train_2[step][key]
      assert np.isfinite(a) and abs(a - b) <= 1e-6 * max(1.0, abs(a)), (step, key, a, b)
      worst[key] = max(worst.get(key, 0.0), abs(a - b))
  losses = [train_1[s]["train/loss"] for s in sorted(train_1)]
  assert losses[-1] < losses[0], f"the loss should go down over {STEPS} steps: {losses}"
  # the final evaluation gathers predictions from both processes (process_allgather)
  assert eval_1 and set(eval_1) == set(eval_2)
  assert eval_2["eval/valid_seen/num_examples"] == 8
  for key, a in eval_1.items():
    if key.endswith("_seconds_per_example"):  # wall time, not a result
      continue
    assert abs(a - eval_2[key]) <= 1e-6 * max(1.0, abs(a)), (key, a, eval_2[key])
  print(f"\nlosses {losses}; max |difference| per metric: {worst}")


def test_predictions_match_across_process_counts(two_runs):
  def samples(workdir):
    with open(os.path.join(workdir, "samples_valid_seen.jsonl")) as f:
      return [(r["example_id"], r["prediction"]) for r in map(json.loads, f)]

  assert samples(two_runs["multi"]) == samples(two_runs["single"])


def test_checkpoint_is_written_once_by_the_two_processes(two_runs):
  steps = sorted(
    int(os.path.basename(p))
    for p in glob.glob(os.path.join(two_runs["multi"], "checkpoints", "*"))
    if os.path.basename(p).isdigit()
  )
  assert steps == [STEPS]


# ----------------------------------------------------------------------------- each process's slice


def _spec(batch_size: int) -> pipeline.PipelineSpec:
  return pipeline.PipelineSpec(
    source_view="pddl",
    target_view="summary",
    source_buckets=(64, 256),
    target_buckets=(32, 128),
    batch_size=batch_size,
  )


@pytest.mark.parametrize("process_count", [2, 4])
def test_each_process_reads_only_its_chunk_of_every_global_batch(synthetic_data, process_count):
  tok = tokenizers.load_tokenizer("spm", synthetic_data.data_dir)
  spec = _spec(8)
  num_batches = 30  # 240 rows: more than one epoch of the 180 train examples
  whole = iter(pipeline.train_dataset(synthetic_data.data_dir, spec, tok, tok, seed=0))
  parts = [
    iter(
      pipeline.train_dataset(
        synthetic_data.data_dir,
        spec,
        tok,
        tok,
        seed=0,
        process_index=p,
        process_count=process_count,
      )
    )
    for p in range(process_count)
  ]
  for b in range(num_batches):
    reference = next(whole)
    local = [next(it) for it in parts]
    index_sets = [set(batch["example_index"].tolist()) for batch in local]
    for p in range(process_count):
      assert len(local[p]["example_index"]) == spec.batch_size // process_count
      for q in range(p):
        assert not index_sets[p] & index_sets[q], f"batch {b}: processes {q} and {p} share rows"
    assert set().union(*index_sets) == set(reference["example_index"].tolist())
    for key, value in reference.items():  # the chunks, in process order, are the global batch
      np.testing.assert_array_equal(
        np.concatenate([batch[key] for batch in local]), value, err_msg=key
      )


def test_eval_batches_split_the_same_way(synthetic_data):
  tok = tokenizers.load_tokenizer("spm", synthetic_data.data_dir)
  spec = _spec(8)
  whole = list(pipeline.eval_dataset(synthetic_data.data_dir, spec, tok, tok, split="valid_seen"))
  parts = [
    list(
      pipeline.eval_dataset(
        synthetic_data.data_dir,
        spec,
        tok,
        tok,
        split="valid_seen",
        process_index=p,
        process_count=2,
      )
    )
    for p in range(2)
  ]
  assert len(parts[0]) == len(parts[1]) == len(whole)
  for reference, first, second in zip(whole, *parts):
    for key, value in reference.items():
      np.testing.assert_array_equal(np.concatenate([first[key], second[key]]), value, err_msg=key)
  valid = np.concatenate([b["example_index"][b["example_valid"]] for b in whole])
  assert (
    len(valid)
    == len(set(valid.tolist()))
    == synthetic_data.manifest["splits"]["valid_seen"]["dedup_examples"]
  )


def test_a_batch_that_does_not_split_evenly_is_refused(synthetic_data):
  tok = tokenizers.load_tokenizer("spm", synthetic_data.data_dir)
  with pytest.raises(ValueError, match="not divisible by process_count 3"):
    pipeline.train_dataset(synthetic_data.data_dir, _spec(8), tok, tok, seed=0, process_count=3)


# ----------------------------------------------------------------------------- launch scripts


LAUNCH_SCRIPTS = sorted(glob.glob(os.path.join(LAUNCH_DIR, "*.sh")))
DOCUMENTED = ("cpu_multiprocess.sh", "tpu_vm.sh", "gpu_slurm.sh")  # headers show the exact command


def test_the_launch_scripts_are_all_there():
  names = {os.path.basename(p) for p in LAUNCH_SCRIPTS}
  assert {"quickstart.sh", "cpu_multiprocess.sh", "tpu_vm.sh", "gpu_slurm.sh"} <= names, names


@pytest.mark.parametrize("path", LAUNCH_SCRIPTS, ids=os.path.basename)
def test_launch_script_parses(path):
  proc = subprocess.run(["bash", "-n", path], capture_output=True, text=True, timeout=60)
  assert proc.returncode == 0, f"bash -n {path}:\n{proc.stderr}"
  with open(path) as f:
    text = f.read()
  assert text.startswith(("#!/usr/bin/env bash\n", "#!/bin/bash\n")), f"{path}: not a bash script"
  if os.path.basename(path) in DOCUMENTED:
    header = re.match(r"(#[^\n]*\n)+", text).group(0)
    assert f"launch/{os.path.basename(path)}" in header, (
      f"{path}: the header should show the exact command"
    )


def test_cpu_launcher_stops_the_other_processes_when_one_fails(tmp_path):
  """Process 1 exits 3 at once, process 0 would wait forever: the launcher must not hang."""
  fake = tmp_path / "fake_python.sh"
  fake.write_text(
    "#!/usr/bin/env bash\n"
    'if [[ " $* " == *" --process_id 1 "* ]]; then echo boom; exit 3; fi\n'
    "exec sleep 300\n"
  )
  fake.chmod(0o755)
  env = dict(os.environ, PYTHON=str(fake), PORT="1", LOG_PREFIX=str(tmp_path / "p"))
  start = time.monotonic()
  proc = subprocess.run(
    ["bash", os.path.join(LAUNCH_DIR, "cpu_multiprocess.sh"), "3", "--anything"],
    env=env,
    capture_output=True,
    text=True,
    timeout=60,
    start_new_session=True,
  )
  assert proc.returncode == 3
  assert "process 1 failed (exit 3)" in proc.stderr and "boom" in proc.stderr
  assert time.monotonic() - start < 30


def test_tpu_script_runs_the_same_main_command_on_every_worker(tmp_path):
  env = dict(os.environ, DRY_RUN="1", ZONE="us-central2-b", ACCELERATOR="v5litepod-8", TPU_NAME="t")
  proc = subprocess.run(
    [
      "bash",
      os.path.join(LAUNCH_DIR, "tpu_vm.sh"),
      "all",
      "--config",
      "configs/t5.py:input=pddl,target=summary",
      "--workdir",
      "runs/x",
    ],
    cwd=tmp_path,
    env=env,
    capture_output=True,
    text=True,
    timeout=60,
  )
  assert proc.returncode == 0, proc.stderr
  lines = proc.stdout.splitlines()
  assert lines[0].startswith(
    "gcloud compute tpus tpu-vm create t --accelerator-type=v5litepod-8 "
    "--version=v2-alpha-tpuv5-lite --zone=us-central2-b"
  )
  remote = [line for line in lines if " ssh t --worker=all " in line]
  assert len(remote) == 3, lines  # install, data, train
  assert "pip\\ install" in remote[0] and "jax\\[tpu\\]" in remote[0]
  assert (
    "python\\ -m\\ alfsum_jax.main\\ --jax_distributed\\ --config\\ configs/t5.py:input=pddl"
    in remote[-1]
  )
  assert sum(" scp " in line and "--worker=all" in line for line in lines) == 2


def test_slurm_script_starts_one_task_per_gpu_with_jax_distributed():
  env = dict(os.environ, DRY_RUN="1")
  proc = subprocess.run(
    [
      "bash",
      os.path.join(LAUNCH_DIR, "gpu_slurm.sh"),
      "--config",
      "configs/t5.py:smoke",
      "--workdir",
      "/shared/x",
    ],
    env=env,
    capture_output=True,
    text=True,
    timeout=60,
  )
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout.splitlines()[-1].strip() == (
    "srun --kill-on-bad-exit=1 --cpu-bind=none python -m "
    "alfsum_jax.main --jax_distributed --config configs/t5.py:smoke "
    "--workdir /shared/x"
  )
  with open(os.path.join(LAUNCH_DIR, "gpu_slurm.sh")) as f:
    directives = dict(
      line[len("#SBATCH --") :].strip().split("=", 1) for line in f if line.startswith("#SBATCH --")
    )
  assert directives["ntasks-per-node"] == directives["gpus-per-node"], "one process per GPU"
  outside = subprocess.run(
    ["bash", os.path.join(LAUNCH_DIR, "gpu_slurm.sh"), "--workdir", "x"],
    env={k: v for k, v in os.environ.items() if not k.startswith("SLURM_")},
    capture_output=True,
    text=True,
    timeout=60,
  )
  assert outside.returncode == 2 and "sbatch" in outside.stderr
