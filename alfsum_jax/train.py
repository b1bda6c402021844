"""The training loop: state init / resume, periodic eval, checkpoints, metric writers.

``train_and_evaluate(config, workdir)`` is what ``main --mode=train`` and the
notebooks call. Resume order (big_vision's): a checkpoint in ``workdir``, then
``config.resume`` (another run's workdir: state and data iterator), then
``config.init_from`` (params only: a Hugging Face T5 directory or hub id, or
another run's workdir), then scratch. A checkpoint is restored only once it
verifies (:mod:`alfsum_jax.checkpointing`), and only with a config of the same
task, data and model (``experiment.check_resume``).

The workdir is locked for the whole run (``train.lock``, an ``flock`` the kernel
releases when the process dies, so a crashed run never blocks the next one): a
second trainer on it stops at once, naming the holder's pid. SIGTERM (what TPU
VMs, SLURM and Kubernetes send before they preempt) and SIGINT only record the
signal; at the next step boundary the loop writes the pending metrics, saves a
checkpoint with the data iterator and raises :class:`TrainingInterrupted`,
whose exit code (143 / 130) ``main`` exits with. A second Ctrl-C stops at once.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import signal
import socket
import sys
import threading
import time

import jax
from jax.experimental import multihost_utils
import ml_collections
import numpy as np
import tqdm

from alfsum_jax import checkpointing, config_lib, experiment, metric_writers, sharding, steps
from alfsum_jax.contract import model_inputs
from alfsum_jax.data import pipeline, tokenizers
from alfsum_jax.evaluation import Evaluator


class NonFiniteLossError(FloatingPointError):
  pass


class WorkdirLockedError(RuntimeError):
  """Another trainer holds the workdir."""


class TrainingInterrupted(Exception):
  """SIGTERM / SIGINT stopped training at a step boundary, its checkpoint saved."""

  def __init__(self, signum: int, step: int, directory: str):
    self.signum, self.step, self.exit_code = signum, step, 128 + signum
    super().__init__(
      f"{signal.Signals(signum).name}: training stopped at step {step}, checkpoint saved in "
      f"{directory}; the same command resumes it"
    )


LOCK_FILE = "train.lock"


def _process_index_before_backend() -> int:
  """This process's index without starting a backend: a second trainer must stop before it
  takes the accelerator (a TPU admits one process; a GPU's memory is preallocated)."""
  try:
    from jax._src import distributed

    return int(distributed.global_state.process_id or 0)
  except (ImportError, AttributeError):
    return jax.process_index()


def _lock_holder(fd: int) -> str:
  try:
    holder = json.loads(os.pread(fd, 4096, 0))
    return f"pid {holder['pid']} on {holder['host']}, since {holder['since']}"
  except (OSError, ValueError, KeyError, TypeError):
    return "pid unknown"


@contextlib.contextmanager
def workdir_lock(workdir: str):
  """Holds ``<workdir>/train.lock`` (process 0 of a run) until the block ends.

  ``flock`` rather than a pid file: the kernel drops the lock when its process dies, however
  it dies, so a stale file never blocks; its content only names the holder.
  """
  if _process_index_before_backend() != 0:
    yield
    return
  path = os.path.join(workdir, LOCK_FILE)
  fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
  try:
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      raise WorkdirLockedError(
        f"workdir {workdir!r} is in use by another trainer ({_lock_holder(fd)}): let it "
        "finish or stop it, or train in another --workdir"
      ) from None
    except OSError as e:  # a file system without locks: train unlocked, and say so
      print(f"warning: cannot lock {path} ({e.strerror}): a second trainer would not be "
            "stopped", file=sys.stderr)  # fmt: skip
    else:
      since = time.strftime("%Y-%m-%d %H:%M:%S")
      holder = {"pid": os.getpid(), "host": socket.gethostname(), "since": since}
      os.ftruncate(fd, 0)
      os.pwrite(fd, json.dumps(holder).encode() + b"\n", 0)
    yield
  finally:
    os.close(fd)  # releases the lock


class StopSignals:
  """Records SIGTERM / SIGINT while training runs; the loop acts at step boundaries.

  The handler only records the signal (work in a handler could interrupt a checkpoint
  write); a second SIGINT raises KeyboardInterrupt, for a person who wants out now.
  Handlers can only be installed from the main thread; elsewhere signals keep theirs.
  """

  SIGNALS = (signal.SIGTERM, signal.SIGINT)

  def __init__(self):
    self.signum: int | None = None
    self._previous: dict = {}

  def __enter__(self):
    if threading.current_thread() is threading.main_thread():
      self._previous = {s: signal.signal(s, self._record) for s in self.SIGNALS}
    return self

  def __exit__(self, *exc):
    for s, handler in self._previous.items():
      signal.signal(s, handler)

  def _record(self, signum, frame):
    if signum == signal.SIGINT and self.signum == signal.SIGINT:
      raise KeyboardInterrupt
    self.signum = self.signum or signum

  def requested(self, log_step: bool) -> bool:
    """Whether to stop at this step; in a multi-process run all processes decide together at
    log steps (a signal may reach one process only, or each at another step)."""
    if jax.process_count() == 1:
      return self.signum is not None
    if not log_step:
      return False
    signums = multihost_utils.process_allgather(np.asarray(self.signum or 0, np.int32))
    self.signum = int(np.max(signums)) or None
    return self.signum is not None


def check_workdir(workdir: str, min_free_bytes: int = 50 * 2**20) -> None:
  """Fails at start, not at the first checkpoint, on an unwritable or full workdir."""
  try:
    os.makedirs(workdir, exist_ok=True)
    # one probe per process: the processes of a multi-process run share the workdir
    probe = os.path.join(workdir, f".write_probe.{socket.gethostname()}.{os.getpid()}")
    with open(probe, "w") as f:
      f.write("ok")
    os.remove(probe)
  except OSError as e:
    raise OSError(f"workdir {workdir!r} is not writable: {e.strerror or e}") from None
  free = shutil.disk_usage(workdir).free
  if free < min_free_bytes:
    raise OSError(
      f"workdir {workdir!r} has only {free / 2**20:.1f} MiB free; "
      f"need >= {min_free_bytes / 2**20:.0f} MiB"
    )


def save_run_files(config: ml_collections.ConfigDict, exp: experiment.Experiment, workdir: str):
  """What eval / predict need besides checkpoints: the config (its data_dir absolute, so the
  run works from any directory) and copies of its tokenizers (``tokenizers.snapshot``)."""
  saved = ml_collections.ConfigDict(config.to_dict())
  saved.data.data_dir = os.path.abspath(config.data.data_dir)
  with open(os.path.join(workdir, experiment.RUN_CONFIG), "w") as f:
    f.write(saved.to_json_best_effort(indent=1))
  specs = [config.data.target_tokenizer]
  if exp.source_tok is not None:
    specs.insert(0, config.data.source_tokenizer)
  tokenizers.snapshot(specs, config.data.data_dir, workdir)


def loss_config(config: ml_collections.ConfigDict) -> steps.LossConfig:
  return steps.LossConfig(
    label_smoothing=config.loss.label_smoothing,
    z_loss=config.loss.z_loss,
    loss_normalizing_factor=config.loss.normalizing_factor or None,
  )


def make_train_step(exp: experiment.Experiment, tx, lr_fn, state_shardings):
  """The jitted train step of an experiment: sharded, the state donated."""
  config = exp.config
  step = steps.make_train_step(
    exp.module, tx, loss_cfg=loss_config(config), accum_steps=config.accum_steps,
    learning_rate_fn=lr_fn,
  )  # fmt: skip
  repl = sharding.replicated(exp.mesh)
  return jax.jit(
    sharding.under_mesh(step, exp.mesh),
    in_shardings=(state_shardings, sharding.batch_sharding(exp.mesh), repl),
    out_shardings=(state_shardings, repl),
    donate_argnums=0,
  )


def _initial_state(exp, init_fn, abstract_state, state_shardings, init_rng, manager, train_iter):
  """The state to start from, by the resume order of the module docstring, and where it came from."""
  config = exp.config
  target = checkpointing.abstract_like(abstract_state, state_shardings)
  if manager.latest_step() is not None:
    _, state, data_state = checkpointing.restore(manager, target, quarantine=True)
    train_iter.set_state(data_state)
    workdir = os.path.dirname(str(manager.directory))
    return state, f"resumed {workdir} at step {int(state.step)}"
  if config.resume:
    other = checkpointing.make_manager(config.resume, async_save=False, create=False)
    _, state, data_state = checkpointing.restore(other, target)
    train_iter.set_state(data_state)
    return state, f"resumed from {config.resume} at step {int(state.step)}"
  state = jax.jit(init_fn, out_shardings=state_shardings)(init_rng)
  if exp.init_from == "hf":
    return state, f"init_from {config.init_from} (Hugging Face T5)"
  if exp.init_from == "run":
    abstract = checkpointing.abstract_like(state.params, state_shardings.params)
    state = state.replace(params=checkpointing.restore_params(config.init_from, abstract))
    return state, f"init_from {config.init_from} (params of another run)"
  return state, "scratch"


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str) -> dict:
  """Trains ``config.num_train_steps`` steps; returns the final eval metrics by eval name.

  Raises :class:`TrainingInterrupted` after SIGTERM / SIGINT (checkpoint saved) and
  :class:`WorkdirLockedError` while another trainer holds ``workdir``.
  """
  experiment.validate_config(config)  # before the workdir is created or anything compiles
  check_workdir(workdir)
  with workdir_lock(workdir), StopSignals() as signals:
    if checkpointing.latest_step(workdir) is not None:
      experiment.check_resume(config, workdir)
    elif config.resume:
      experiment.check_resume(config, config.resume)
    return _train(config, workdir, signals)


TRUNCATION_FILE = "truncation.json"  # <workdir>/: per split and side, the examples cut


def report_truncation(exp: experiment.Experiment, config, workdir: str) -> dict:
  """Counts, per split the run reads (train and each eval), the examples longer than the largest
  bucket on each side; prints a warning where more than 1% are, writes ``truncation.json``."""
  splits = {"train": None}
  for ecfg in config.evals.values():
    splits.setdefault(ecfg.split, ecfg.get("dedup", True))
  out = {}
  for split, dedup in splits.items():
    try:
      stats = pipeline.truncation_stats(
        config.data.data_dir, exp.spec, exp.source_tok, exp.target_tok, split=split, dedup=dedup
      )
    except (FileNotFoundError, KeyError) as e:  # an eval split that is not downloaded
      print(f"truncation of {split}: not counted ({e})")
      continue
    for line in stats.warnings():
      print(line, flush=True)
    out[split] = stats.to_json()
  with open(os.path.join(workdir, TRUNCATION_FILE), "w") as f:
    json.dump(out, f, indent=1)
  return out


def _train(config: ml_collections.ConfigDict, workdir: str, signals: StopSignals) -> dict:
  exp = experiment.build(config)
  is_main = jax.process_index() == 0
  tx, lr_fn = exp.optimizer()
  init_rng, train_rng = jax.random.split(jax.random.PRNGKey(config.seed))
  init_fn, abstract_state, state_shardings = exp.state_setup(tx, init_rng)

  train_ds = pipeline.train_dataset(
    config.data.data_dir, exp.spec, exp.source_tok, exp.target_tok, seed=config.seed,
    process_index=jax.process_index(), process_count=jax.process_count(),
    batch_maps=exp.batch_maps("train"),
  )  # fmt: skip
  train_iter = iter(train_ds)
  manager = checkpointing.make_manager(
    workdir, keep=config.keep_checkpoints, async_save=config.async_checkpoints
  )
  state, origin = _initial_state(
    exp, init_fn, abstract_state, state_shardings, init_rng, manager, train_iter
  )
  writer = metric_writers.MetricWriter(workdir, enabled=is_main)
  if is_main:
    save_run_files(config, exp, workdir)
  writer.write_hparams(config_lib.flatten(config.to_dict()))
  if is_main:
    report_truncation(exp, config, workdir)
  config_json = checkpointing.config_to_json(config)
  train_step = make_train_step(exp, tx, lr_fn, state_shardings)
  evaluator = Evaluator(exp)

  start_step, num_steps = int(state.step), config.num_train_steps
  n_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(abstract_state.params)))
  if is_main:
    print(
      f"model {config.model.name}: {n_params:,} params; {origin}; mesh {dict(exp.mesh.shape)}; "
      f"{jax.device_count()} {exp.platform} device(s) ({exp.kernels} kernels), "
      f"{jax.process_count()} process(es)"
    )
  peak = config.peak_flops_per_device * jax.device_count()
  flops_of_shape: dict[tuple, float] = {}

  run_start = time.time()
  target = checkpointing.abstract_like(abstract_state, state_shardings)
  final_metrics: dict = {}
  bar = tqdm.tqdm(
    total=num_steps, initial=start_step, desc="train", unit="step", dynamic_ncols=True,
    disable=not is_main or not config.progress_bar,
  )  # fmt: skip
  window = _Window()
  pending = []
  step, timed_out = start_step, False
  try:
    while step < num_steps:
      local = next(train_iter)
      gbatch = sharding.global_batch(model_inputs(local), exp.mesh)
      state, metrics = train_step(state, gbatch, train_rng)
      step += 1
      bar.update(1)
      shapes = tuple(sorted((k, tuple(v.shape)) for k, v in gbatch.items()))
      if shapes not in flops_of_shape:
        flops_of_shape[shapes] = exp.train_step_flops(dict(shapes))
      window.add(local, flops_of_shape[shapes])
      pending.append(metrics)
      stop = step < num_steps and signals.requested(step % config.log_every == 0)
      timed_out = (
        step < num_steps and step % config.log_every == 0 and _out_of_time(config, run_start)
      )
      is_last = step == num_steps or stop or timed_out
      if timed_out:  # the budget's figure, before the checkpoint and the final eval add theirs
        spent = time.time() - run_start
      if step % config.log_every == 0 or is_last:
        fetched = jax.device_get(pending)
        pending = []
        _check_finite(fetched, step - len(fetched) + 1, manager, target)
        scalars = {k: float(np.mean([m[k] for m in fetched])) for k in fetched[-1]}
        scalars.update(window.rates(peak))
        writer.write_scalars(step, scalars, prefix="train/")
        bar.set_postfix(loss=f"{scalars['loss']:.3f}", acc=f"{scalars['accuracy']:.3f}")
        if is_main and not config.progress_bar:
          print(log_line(step, num_steps, start_step, scalars, time.time() - run_start), flush=True)
        window = _Window()
      if (
        step % config.checkpoint_every == 0 or is_last
      ):  # before eval: a failed eval loses no steps
        if pending:  # never save a non-finite state; the metrics stay pending for the next log
          _check_finite(jax.device_get(pending), step - len(pending) + 1, manager, target)
        checkpointing.save(manager, step, state, train_iter.get_state(), config_json, force=is_last)
      if not stop and ((config.eval_every and step % config.eval_every == 0) or is_last):
        final_metrics = evaluator.run_all(state.variables, step, writer)
      if is_last:
        break
  finally:
    bar.close()
    manager.wait_until_finished()
    writer.close()
  if signals.signum is not None and step < num_steps:
    raise TrainingInterrupted(signals.signum, step, str(manager.directory))
  if timed_out and is_main:
    lr = scalars.get("learning_rate")
    print(
      f"stopped at step {step} of {num_steps}: max_train_seconds {config.max_train_seconds:g} "
      f"spent ({spent:.0f} s since the loop began), so the schedule for "
      f"{num_steps} steps did not reach its end"
      + (f" (learning rate {lr:.3g})" if lr is not None else "")
      + f"; the same command resumes the {num_steps - step} steps left",
      flush=True,
    )
  if is_main:
    _plot(workdir)
  return final_metrics


def _plot(workdir: str) -> None:
  """``curves.png``; a picture that cannot be drawn never fails a finished run."""
  try:
    metric_writers.plot_curves(workdir)
  except Exception as e:
    print(f"warning: {workdir}/curves.png not drawn: {type(e).__name__}: {e}", file=sys.stderr)


def _duration(seconds: float) -> str:
  seconds = int(round(seconds))
  if seconds >= 3600:
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
  return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


def log_line(step: int, num_steps: int, start_step: int, scalars: dict, elapsed: float) -> str:
  """One plain line per log step (no progress bar: cluster logs, files)."""
  done = step - start_step
  eta = elapsed / done * (num_steps - step) if done else 0.0
  return (
    f"step {step}/{num_steps} ({100 * step / num_steps:.1f}%) loss {scalars['loss']:.4f} "
    f"acc {scalars['accuracy']:.3f} | {scalars['steps_per_sec']:.2f} steps/s "
    f"{scalars['examples_per_sec']:.0f} ex/s | elapsed {_duration(elapsed)} ETA {_duration(eta)}"
  )


class _Window:
  """Throughput over the steps since the last log line (all processes' examples and tokens)."""

  def __init__(self):
    self.start, self.steps, self.examples, self.tokens, self.flops = (
      time.perf_counter(),
      0,
      0,
      0.0,
      0.0,
    )

  def add(self, local: dict, flops: float) -> None:
    processes = jax.process_count()
    self.steps += 1
    self.examples += int(local["example_valid"].sum()) * processes
    tokens = float(local["decoder_loss_weights"].sum())
    if "encoder_input_tokens" in local:
      tokens += float((local["encoder_input_tokens"] != 0).sum())
    self.tokens += tokens * processes
    self.flops += flops

  def rates(self, peak_flops: float) -> dict[str, float]:
    elapsed = time.perf_counter() - self.start
    out = {
      "steps_per_sec": self.steps / elapsed,
      "examples_per_sec": self.examples / elapsed,
      "tokens_per_sec": self.tokens / elapsed,
      "tflops_per_sec": self.flops / elapsed / 1e12,
    }
    if peak_flops:
      out["mfu"] = self.flops / elapsed / peak_flops
    return out


def _out_of_time(config: ml_collections.ConfigDict, run_start: float) -> bool:
  """``max_train_seconds`` reached (decided by process 0 so that all processes stop together)."""
  if not config.get("max_train_seconds"):
    return False
  over = np.asarray(time.time() - run_start >= config.max_train_seconds)
  if jax.process_count() > 1:
    over = multihost_utils.broadcast_one_to_all(over)
  return bool(over)


def _check_finite(fetched: list[dict], first_step: int, manager, target) -> None:
  for i, m in enumerate(fetched):
    if not np.isfinite(m["loss"]) or not np.isfinite(m["grad_norm"]):
      manager.wait_until_finished()
      raise NonFiniteLossError(
        f"non-finite loss {m['loss']} / grad norm {m['grad_norm']} at step {first_step + i}; "
        f"training stopped. {_last_good(manager, target)}; lower the learning rate or enable "
        "grad clipping."
      )


def _last_good(manager, target) -> str:
  """Names the newest checkpoint that verifies, read back from disk: not merely the last one
  this process wrote (a damaged step is never named good)."""
  step, verified, failed = checkpointing.newest_good_step(manager, target)
  skipped = "; ".join(f"step {s} fails verification: {why}" for s, why in failed)
  if step is None:
    return f"No checkpoint in {manager.directory} verifies ({skipped or 'none saved yet'})"
  how = "verified" if verified else "restorable, saved without checksums"
  skipped = f"; {skipped}" if skipped else ""
  return f"The last good checkpoint is step {step} ({how}, in {manager.directory}{skipped})"
