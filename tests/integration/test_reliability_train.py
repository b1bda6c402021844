"""Reliability of training (issue #7): kill -9 at random points, a full or unwritable disk, NaN, pickles.

**Crash test.** A tiny T5 (tests/reliability_worker.py: one layer, one bucket, checkpoint every
step, ``keep_checkpoints=2``, async checkpoints) trains ``NUM_STEPS`` steps on the session's
synthetic data. The same training is SIGKILLed ``NUM_KILLS`` times at seeded random points and
restarted in the same workdir each time: during a checkpoint write (an
``*.orbax-checkpoint-tmp*`` folder of this process is on disk at the kill), a random moment after a
step's checkpoint, or during start-up (build / restore / compile). The first kill is of a real
``python -m alfsum_jax.main`` process; the others are of training processes forked from a fork
server that imported the package once (see reliability_worker.py: that saves the import time
of every restart). After the last restart the run completes and its final state (params, optimizer
state, step, data iterator) must equal an uninterrupted run's bitwise, and every loss logged
for a step, including steps re-done after a kill, must equal the uninterrupted run's loss of that step.

**Disk and workdir.** A 1 MiB tmpfs (``mount -t tmpfs``; as root) and a read-only tmpfs as the
workdir, and a workdir under a regular file: a clear error before anything is built.

**Non-finite loss.** NaN loss weights injected at step 5 (test side) stop the run with
``NonFiniteLossError``; the last good checkpoint (step 4) is kept, restorable and finite, and a
restart from it gives the uninterrupted run's final state bitwise.

**No unpickling.** Restoring a checkpoint triggers no ``pickle.find_class`` audit event; a
checkpoint whose JSON items were replaced by a malicious pickle, a ``pytorch_model.bin`` read by
``alfsum_jax.models.t5_hf`` and a ``feat_conv.pt`` that hold one are refused, and the marker file
their payload would create never appears.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing
import os
import pickle
import random
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
import reliability_worker as worker
import support

from alfsum_jax import checkpointing, experiment, metric_writers, train

REPO_ROOT = str(support.REPO_ROOT)
NUM_STEPS = 24
NUM_KILLS = 10
SEED = 20240607
TMP_MARK = ".orbax-checkpoint-tmp"


# ----------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def fork_context():
  """A fork server that has imported alfsum_jax.train (never JAX's backend) once."""
  ctx = multiprocessing.get_context("forkserver")
  ctx.set_forkserver_preload(worker.PRELOAD)
  return ctx


@pytest.fixture(scope="module")
def crash_setup(synthetic_data, tmp_path_factory):
  root = tmp_path_factory.mktemp("crash")
  config_path = worker.write_config(
    str(root / "crash_config.py"), REPO_ROOT, synthetic_data.data_dir, num_train_steps=NUM_STEPS
  )
  return {
    "root": root,
    "config": config_path,
    "cache": str(root / "jax_cache"),
    "data_dir": synthetic_data.data_dir,
  }


def checkpoint_dir(workdir) -> str:
  return os.path.join(str(workdir), "checkpoints")


def listing(workdir) -> dict[str, int]:
  """Entries of the checkpoint folder -> inode (a re-created tmp folder has a new inode)."""
  out = {}
  try:
    with os.scandir(checkpoint_dir(workdir)) as it:
      for entry in it:
        with contextlib.suppress(FileNotFoundError):
          out[entry.name] = entry.inode()
  except FileNotFoundError:
    pass
  return out


def finalized_steps(entries) -> list[int]:
  return sorted(int(name) for name in entries if name.isdigit())


def tmp_entries(entries) -> list[str]:
  return sorted(name for name in entries if TMP_MARK in name)


class Launch:
  """One training process: a fork-server child, or ``python -m alfsum_jax.main`` (``cli=True``)."""

  def __init__(
    self, ctx, setup, workdir, log_path, *, cli=False, config_path=None, poison_step=None
  ):
    self.cli, self.workdir, self.log_path, self.start = cli, workdir, log_path, time.perf_counter()
    self.finalized_at_start = max(finalized_steps(listing(workdir)), default=None)
    config_path = config_path or setup["config"]
    if cli:
      # The environment of the fork server's children (the pytest process's, XLA_FLAGS included).
      env = support.subprocess_env(
        JAX_PLATFORMS="cpu", **worker.compilation_cache_env(setup["cache"])
      )
      self.log = open(log_path, "a")
      self.proc = subprocess.Popen(
        [
          sys.executable,
          "-m",
          "alfsum_jax.main",
          "--config",
          config_path,
          "--workdir",
          str(workdir),
        ],
        cwd=REPO_ROOT,
        env=env,
        stdout=self.log,
        stderr=subprocess.STDOUT,
      )
      self.pid = self.proc.pid
    else:
      self.proc = ctx.Process(
        target=worker.run_training,
        args=(config_path, str(workdir), log_path, setup["cache"], poison_step),
      )
      self.proc.start()
      self.pid = self.proc.pid

  def alive(self) -> bool:
    return self.proc.poll() is None if self.cli else self.proc.is_alive()

  def kill(self) -> None:
    os.kill(self.pid, signal.SIGKILL)

  def wait(self, timeout: float = 240) -> int:
    if self.cli:
      code = self.proc.wait(timeout)
      self.log.close()
      return code
    self.proc.join(timeout)
    assert self.proc.exitcode is not None, (
      f"training process {self.pid} still running after {timeout} s"
    )
    return self.proc.exitcode


def read_log(path) -> str:
  with open(path, errors="replace") as f:
    return f.read()


def restore_final(config_path: str, workdir) -> tuple[int, object, dict]:
  """(step, state as numpy, data iterator state) of the latest checkpoint, restored as train.py does."""
  config = worker.load_config(config_path)
  exp = experiment.build(config)
  tx, _ = exp.optimizer()
  _, abstract, shardings = exp.state_setup(tx, jax.random.PRNGKey(0))
  manager = checkpointing.make_manager(str(workdir), async_save=False, create=False)
  step, state, data = checkpointing.restore(
    manager, checkpointing.abstract_like(abstract, shardings)
  )
  return step, jax.device_get(state), data


def assert_bitwise_equal(a, b, what: str) -> int:
  paths_a = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(a)]
  paths_b = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(b)]
  assert paths_a == paths_b, f"{what}: different trees"
  leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
  unequal = [
    p
    for p, x, y in zip(paths_a, leaves_a, leaves_b)
    if np.asarray(x).dtype != np.asarray(y).dtype
    or not np.array_equal(np.asarray(x), np.asarray(y))
  ]
  assert not unequal, f"{what}: {len(unequal)} of {len(paths_a)} leaves differ, e.g. {unequal[:3]}"
  return len(paths_a)


def losses_by_step(workdir) -> dict[int, list[float]]:
  out: dict[int, list[float]] = {}
  for row in metric_writers.read_metrics(str(workdir)):
    if "train/loss" in row:
      out.setdefault(row["step"], []).append(row["train/loss"])
  return out


# ----------------------------------------------------------------------------- the uninterrupted run


@pytest.fixture(scope="module")
def reference(fork_context, crash_setup):
  workdir = crash_setup["root"] / "reference"
  log = str(crash_setup["root"] / "reference.log")
  start = time.perf_counter()
  launch = Launch(fork_context, crash_setup, workdir, log)
  code = launch.wait()
  assert code == 0, read_log(log)[-3000:]
  return {"workdir": workdir, "seconds": time.perf_counter() - start, "log": log}


# ----------------------------------------------------------------------------- kill -9


@dataclasses.dataclass
class Kill:
  index: int
  kind: str
  via: str
  finalized_at_start: int | None  # newest complete checkpoint on disk when the process started
  origin: str | int | None  # what it restored: a step, "scratch", None if killed before saying
  seconds_after_start: float
  finalized_before: int | None  # newest complete checkpoint seen just before the kill
  tmp_at_kill: list[str]  # tmp folders on disk right after the kill


def _wait_for(launch: Launch, condition, timeout: float = 180.0, poll: float = 0.001):
  deadline = time.perf_counter() + timeout
  while time.perf_counter() < deadline:
    if not launch.alive():
      return None
    entries = listing(launch.workdir)
    if condition(entries):
      return entries
    time.sleep(poll)
  raise AssertionError(f"no progress within {timeout} s; log:\n{read_log(launch.log_path)[-3000:]}")


def plan_kills(rng: random.Random) -> list[str]:
  kinds = ["checkpoint_write"] * 4 + ["after_checkpoint"] * 4 + ["startup"] * 2
  rng.shuffle(kinds)
  return kinds


def kill_once(launch: Launch, kind: str, rng: random.Random) -> tuple[float, int | None, list[str]]:
  """Waits for the kill point of ``kind``, sends SIGKILL; returns (seconds, finalized step, tmp at kill)."""
  stale = listing(launch.workdir)
  stale_tmp = {(n, i) for n, i in stale.items() if TMP_MARK in n}
  base = max(finalized_steps(stale), default=0)
  if kind == "startup":
    delay = rng.uniform(0.3, 2.5)
    end = time.perf_counter() + delay
    while time.perf_counter() < end and launch.alive():
      time.sleep(0.005)
  elif kind == "checkpoint_write":
    # The tmp folder of a step >= target written by THIS process: not one left behind by the
    # previous kill (same name, other inode).
    target = min(base + rng.randint(1, 3), NUM_STEPS - 2)
    entries = _wait_for(
      launch,
      lambda e: any(
        TMP_MARK in n and (n, i) not in stale_tmp and int(n.split(".")[0]) >= target
        for n, i in e.items()
      ),
    )
    assert entries is not None, (
      f"process ended before writing a checkpoint:\n{read_log(launch.log_path)[-3000:]}"
    )
    time.sleep(rng.uniform(0.0, 0.02))
  else:  # after_checkpoint: once step target is finalized, at a random moment of the next step(s)
    target = min(base + rng.randint(1, 3), NUM_STEPS - 2)
    entries = _wait_for(launch, lambda e: max(finalized_steps(e), default=0) >= target)
    assert entries is not None, (
      f"process ended before its checkpoint:\n{read_log(launch.log_path)[-3000:]}"
    )
    time.sleep(rng.uniform(0.0, 0.1))
  before = max(finalized_steps(listing(launch.workdir)), default=None)
  assert launch.alive(), f"the run ended before the planned {kind} kill (increase NUM_STEPS)"
  launch.kill()
  code = launch.wait()
  assert code == -signal.SIGKILL, code
  return time.perf_counter() - launch.start, before, tmp_entries(listing(launch.workdir))


def origin(log_text: str, workdir) -> str | int | None:
  marker = f"resumed {workdir} at step "
  if marker in log_text:
    return int(log_text[log_text.rindex(marker) + len(marker) :].split(";")[0])
  return "scratch" if "; scratch;" in log_text else None


@pytest.fixture(scope="module")
def crashed(fork_context, crash_setup, reference):
  workdir = crash_setup["root"] / "crashed"
  rng = random.Random(SEED)
  kills: list[Kill] = []
  start = time.perf_counter()
  for i, kind in enumerate(plan_kills(rng)):
    log = str(crash_setup["root"] / f"crashed_{i:02d}.log")
    launch = Launch(fork_context, crash_setup, workdir, log, cli=(i == 0))
    seconds, before, tmp = kill_once(launch, kind, rng)
    kills.append(
      Kill(
        i,
        kind,
        "python -m alfsum_jax.main" if launch.cli else "fork-server child",
        launch.finalized_at_start,
        origin(read_log(log), workdir),
        seconds,
        before,
        tmp,
      )
    )
  log = str(crash_setup["root"] / "crashed_final.log")
  final = Launch(fork_context, crash_setup, workdir, log)
  code = final.wait()
  text = read_log(log)
  assert code == 0, text[-3000:]
  return {
    "workdir": workdir,
    "kills": kills,
    "seconds": time.perf_counter() - start,
    "final": (final.finalized_at_start, origin(text, workdir)),
  }


def test_kill_9_at_random_points_then_resume_is_bitwise_the_uninterrupted_run(
  crash_setup, reference, crashed
):
  kills = crashed["kills"]
  assert len(kills) == NUM_KILLS
  # Each process restored exactly the newest complete checkpoint on disk when it started (none
  # half-written, none skipped), and no checkpoint complete before a kill was lost by it.
  starts = [(k.finalized_at_start, k.origin) for k in kills] + [crashed["final"]]
  for at_start, said in starts:
    if said is not None:
      assert said == ("scratch" if at_start is None else at_start), (at_start, said, kills)
  assert crashed["final"][1] is not None
  for k, (next_at_start, _) in zip(kills, starts[1:]):
    if k.finalized_before is not None:
      assert next_at_start is not None and next_at_start >= k.finalized_before, (k, next_at_start)
  during_write = [k for k in kills if k.tmp_at_kill]
  assert sum(k.kind == "checkpoint_write" for k in during_write) >= 3, kills
  # The restarts cleaned up: no temporary folder left, keep_checkpoints respected.
  entries = listing(crashed["workdir"])
  assert tmp_entries(entries) == [] and finalized_steps(entries) == [NUM_STEPS - 1, NUM_STEPS], (
    entries
  )

  step_a, state_a, data_a = restore_final(crash_setup["config"], reference["workdir"])
  step_b, state_b, data_b = restore_final(crash_setup["config"], crashed["workdir"])
  assert step_a == step_b == NUM_STEPS == int(state_b.step)
  n_params = assert_bitwise_equal(state_b.params, state_a.params, "params")
  n_opt = assert_bitwise_equal(state_b.opt_state, state_a.opt_state, "optimizer state")
  assert data_b == data_a, "data iterator state"
  ref_losses, losses = losses_by_step(reference["workdir"]), losses_by_step(crashed["workdir"])
  assert sorted(losses) == sorted(ref_losses) == list(range(1, NUM_STEPS + 1))
  redone = 0
  for step, values in losses.items():
    assert all(v == ref_losses[step][0] for v in values), (step, values, ref_losses[step])
    redone += len(values) - 1

  print(
    f"\nuninterrupted run: {reference['seconds']:.1f} s; {NUM_KILLS} kills + restarts: {crashed['seconds']:.1f} s"
  )
  print(
    "  #  kind              via                        restored  killed at  last ckpt  tmp folders at kill"
  )
  for k in kills:
    print(
      f"  {k.index:<2d} {k.kind:17s} {k.via:26s} {str(k.origin):8s} {k.seconds_after_start:8.2f}s  "
      f"{str(k.finalized_before):9s}  {','.join(k.tmp_at_kill) or '-'}"
    )
  print(f"  final run restored {crashed['final'][1]} and completed")
  print(
    f"  kills during a checkpoint write: {len(during_write)}; steps re-done after a kill: {redone} "
    f"(each re-done loss bitwise equal); final params ({n_params} arrays) and optimizer state "
    f"({n_opt} arrays) bitwise equal to the uninterrupted run at step {NUM_STEPS}"
  )


# ----------------------------------------------------------------------------- NaN


def test_non_finite_loss_stops_cleanly_and_the_kept_checkpoint_resumes(
  fork_context, crash_setup, reference
):
  root = crash_setup["root"]
  config_path = worker.write_config(
    str(root / "nan_config.py"),
    REPO_ROOT,
    crash_setup["data_dir"],
    num_train_steps=NUM_STEPS,
    checkpoint_every=2,
    log_every=3,
  )
  workdir = root / "nan"
  log = str(root / "nan.log")
  # NaN loss weights in step 5's batch; logged at 3, 6: the NaN is found at step 6, before its checkpoint.
  code = Launch(
    fork_context, crash_setup, workdir, log, config_path=config_path, poison_step=5
  ).wait()
  text = read_log(log)
  assert code == 3, text[-3000:]
  assert (
    "non-finite loss nan" in text
    and "at step 5" in text
    and "last good checkpoint is step 4" in text
  ), text[-2000:]
  entries = listing(workdir)
  assert finalized_steps(entries) == [2, 4] and tmp_entries(entries) == [], entries
  step, state, _ = restore_final(config_path, workdir)
  assert step == 4 == int(state.step)
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state))
  assert max(losses_by_step(workdir)) == 3  # nothing non-finite was logged
  # Restart without the fault: the same final state as the uninterrupted run.
  code = Launch(fork_context, crash_setup, workdir, log, config_path=config_path).wait()
  assert code == 0, read_log(log)[-3000:]
  assert f"resumed {workdir} at step 4" in read_log(log)
  _, state_a, _ = restore_final(crash_setup["config"], reference["workdir"])
  _, state_b, _ = restore_final(config_path, workdir)
  assert_bitwise_equal(state_b.params, state_a.params, "params after the NaN stop and a restart")


# ----------------------------------------------------------------------------- disk / workdir


def _must_not_build(*args, **kwargs):
  raise AssertionError("the workdir must be checked before the experiment is built / compiled")


@contextlib.contextmanager
def tmpfs(path, options: str):
  """A tmpfs mounted at ``path`` (root only); skips when mounting is not allowed."""
  os.makedirs(path, exist_ok=True)
  proc = subprocess.run(
    ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
    capture_output=True,
    text=True,
    check=False,
  )
  if proc.returncode != 0:
    pytest.skip(
      f"cannot mount a tmpfs here ({proc.stderr.strip()}); test_train.py covers a full disk by "
      "monkeypatching shutil.disk_usage"
    )
  try:
    yield path
  finally:
    subprocess.run(["umount", str(path)], check=False)


def _config(crash_setup):
  return worker.load_config(crash_setup["config"])


def test_full_disk_fails_at_start(crash_setup, tmp_path, monkeypatch):
  monkeypatch.setattr(train.experiment, "build", _must_not_build)
  with tmpfs(tmp_path / "small", "size=1m") as mount:
    with pytest.raises(OSError, match=r"workdir .* has only 1\.0 MiB free; need >= 50 MiB"):
      train.train_and_evaluate(_config(crash_setup), str(mount / "run"))


def test_read_only_workdir_fails_at_start(crash_setup, tmp_path, monkeypatch):
  monkeypatch.setattr(train.experiment, "build", _must_not_build)
  with tmpfs(tmp_path / "ro", "size=64m,ro") as mount:
    with pytest.raises(OSError, match=r"workdir .* is not writable: Read-only file system"):
      train.train_and_evaluate(_config(crash_setup), str(mount / "run"))


def test_workdir_under_a_regular_file_fails_at_start(crash_setup, tmp_path, monkeypatch):
  monkeypatch.setattr(train.experiment, "build", _must_not_build)
  blocker = tmp_path / "a_file"
  blocker.write_text("not a folder")
  with pytest.raises(OSError, match=r"workdir .* is not writable: Not a directory"):
    train.train_and_evaluate(_config(crash_setup), str(blocker / "run"))


def test_disk_filling_up_mid_run_stops_and_the_kept_checkpoint_resumes(
  fork_context, crash_setup, reference, tmp_path
):
  """The disk fills after step 3's checkpoint: the run stops with ENOSPC (no hang), the complete
  checkpoints stay restorable, and once space is freed a restart gives the uninterrupted result."""
  with tmpfs(tmp_path / "disk", "size=64m") as mount:
    workdir = mount / "run"
    log = str(tmp_path / "full.log")
    launch = Launch(fork_context, crash_setup, workdir, log)
    assert _wait_for(launch, lambda e: max(finalized_steps(e), default=0) >= 3) is not None, (
      read_log(log)[-3000:]
    )
    filler = mount / "filler"
    with open(filler, "wb") as f:
      with contextlib.suppress(OSError):
        while True:
          f.write(b"\0" * 2**20)
          f.flush()
    stop_code = launch.wait(timeout=180)
    text = read_log(log)
    assert stop_code != 0 and "No space left on device" in text, (stop_code, text[-3000:])
    kept = finalized_steps(listing(workdir))
    assert kept and kept[-1] >= 3 and "TRAINING DONE" not in text
    step, state, _ = restore_final(crash_setup["config"], workdir)
    assert step == kept[-1] and all(
      np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state)
    )
    os.remove(filler)
    code = Launch(fork_context, crash_setup, workdir, log).wait()
    assert code == 0, read_log(log)[-3000:]
    assert f"resumed {workdir} at step {kept[-1]}" in read_log(log)
    _, state_a, _ = restore_final(crash_setup["config"], reference["workdir"])
    _, state_b, _ = restore_final(crash_setup["config"], workdir)
    assert_bitwise_equal(state_b.params, state_a.params, "params after a full disk and a restart")
    print(
      f"\ndisk filled after checkpoint {kept[-1]}: the run stopped (exit code {stop_code}, ENOSPC in its log), "
      f"checkpoints {kept} restorable; after freeing space the restart resumed at {kept[-1]} and matched"
    )


# ----------------------------------------------------------------------------- no unpickling


class MarkerPayload:
  """Unpickling this calls ``open(marker, 'w')``: the marker file appears."""

  def __init__(self, marker: str):
    self.marker = marker

  def __reduce__(self):
    return (open, (self.marker, "w"))


_AUDIT = {"on": False, "events": []}


def _audit_hook(event, args):
  if _AUDIT["on"] and event == "pickle.find_class":
    _AUDIT["events"].append(args)


sys.addaudithook(_audit_hook)


@contextlib.contextmanager
def pickle_audit():
  _AUDIT["events"].clear()
  _AUDIT["on"] = True
  try:
    yield _AUDIT["events"]
  finally:
    _AUDIT["on"] = False


def test_audit_hook_sees_unpickling(tmp_path):
  """The detector works: unpickling any object that names a callable raises the audit event."""
  marker = tmp_path / "marker"
  with pickle_audit() as events:
    pickle.loads(pickle.dumps(MarkerPayload(str(marker))))
  assert events and marker.exists()


def test_checkpoint_restore_unpickles_nothing(crash_setup, reference):
  with pickle_audit() as events:
    step, state, data = restore_final(crash_setup["config"], reference["workdir"])
  assert step == NUM_STEPS and data
  assert events == [], f"restoring a checkpoint unpickled {events[:3]}"


@pytest.mark.parametrize(
  "item", ["data/metadata", "config/metadata", "state/_METADATA", "_CHECKPOINT_METADATA"]
)
def test_crafted_pickle_in_a_checkpoint_is_never_unpickled(crash_setup, reference, tmp_path, item):
  workdir = tmp_path / "tampered"
  shutil.copytree(reference["workdir"] / "checkpoints", workdir / "checkpoints")
  marker = tmp_path / "pwned"
  target = workdir / "checkpoints" / str(NUM_STEPS) / item
  assert target.is_file()
  target.write_bytes(pickle.dumps(MarkerPayload(str(marker))))
  with pickle_audit() as events:
    try:
      step, _, _ = restore_final(crash_setup["config"], workdir)
      outcome = (
        "restored (the tampered file is not needed for the state)"
        if step == NUM_STEPS
        else f"step {NUM_STEPS} refused, step {step} (the newest that verifies) restored"
      )
    except Exception as e:
      outcome = f"refused: {type(e).__name__}: {str(e)[:200]}"
  assert not marker.exists(), "the pickle payload ran"
  assert events == []
  if item.startswith(("data/", "state/")):  # read as JSON: the step fails verification
    assert outcome.startswith(f"step {NUM_STEPS} refused, step {NUM_STEPS - 1}"), outcome
  print(f"\n{item} replaced by a pickle: {outcome}")


def _torch():
  return pytest.importorskip("torch")


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("layout", ["single", "sharded"])
def test_pytorch_model_bin_with_a_payload_is_refused(tmp_path, layout):
  torch = _torch()
  from alfsum_jax.models import t5_hf

  marker = tmp_path / "pwned"
  ckpt = tmp_path / "t5_evil"
  ckpt.mkdir()
  (ckpt / "config.json").write_text(
    json.dumps(
      {
        "model_type": "t5",
        "vocab_size": 32,
        "d_model": 8,
        "d_kv": 4,
        "d_ff": 16,
        "num_layers": 1,
        "num_heads": 2,
        "feed_forward_proj": "relu",
      }
    )
  )
  state = {"shared.weight": torch.zeros(32, 8), "evil": MarkerPayload(str(marker))}
  if layout == "single":
    torch.save(state, ckpt / "pytorch_model.bin")
  else:
    torch.save(state, ckpt / "pytorch_model-00001-of-00001.bin")
    (ckpt / "pytorch_model.bin.index.json").write_text(
      json.dumps({"weight_map": {"shared.weight": "pytorch_model-00001-of-00001.bin"}})
    )
  calls = []
  real_load = torch.load

  def spy(*args, **kwargs):
    calls.append(kwargs.get("weights_only"))
    return real_load(*args, **kwargs)

  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(torch, "load", spy)
    with pytest.raises(Exception) as info:
      t5_hf.from_pretrained(str(ckpt))
  assert calls == [True], calls
  assert "weights_only" in str(info.value) or "Unsupported global" in str(info.value), info.value
  assert not marker.exists(), "the pickle payload ran"
  path = ckpt / ("pytorch_model.bin" if layout == "single" else "pytorch_model-00001-of-00001.bin")
  real_load(path, weights_only=False)  # the payload is live: an unsafe load runs it
  assert marker.exists()


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_feat_conv_with_a_payload_is_refused(tmp_path):
  torch = _torch()
  from alfsum_jax.data import features

  marker = tmp_path / "pwned"
  path = tmp_path / "feat_conv.pt"
  torch.save(MarkerPayload(str(marker)), path)
  with pytest.raises(features.FeatureError) as info:
    features.load_feat_conv(str(path))
  assert info.value.field == "pickle" and str(path) in str(info.value)
  assert not marker.exists()
