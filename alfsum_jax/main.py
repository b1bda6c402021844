r"""Entry point: ``python -m alfsum_jax.main --config configs/t5.py:... --workdir DIR [--mode=...]``.

``--config`` takes a config file, or from any directory a shipped config by name
(``--config t5:input=pddl,target=summary``, the package's ``configs/t5.py``);
``--mode=eval``, ``predict`` and ``export`` default to the run's own (``--config run:<workdir>``).

Modes (:mod:`alfsum_jax.runner`): ``train`` (default); ``eval`` (a checkpoint on
``config.eval_split`` -> metrics JSON and predictions JSONL under
``workdir/eval``); ``predict`` (``config.predict_input`` -> printed text);
``pipeline`` (frames -> PDDL/actions -> text); ``export`` (a T5 run as a
Hugging Face folder, ``config.export_dir``); ``compile`` (the train, eval and
decode programs compiled for ``config.compile.topology``, e.g. a TPU pod slice,
without running them). ``--jax_distributed`` starts multi-host JAX first.

Exit codes: 0 done; 1 an error (one line, no traceback, where the workdir cannot be used as
asked: no checkpoint that verifies, a run of another task, a workdir another trainer holds);
143 / 130 training stopped by SIGTERM / SIGINT, its checkpoint saved.
"""

import os
import sys

from absl import app, flags, logging
import jax
from ml_collections import config_flags

from alfsum_jax import aot, checkpointing, config_lib, experiment, runner, train


def _define_flags() -> None:
  config_flags.DEFINE_config_file(
    "config", None, "Config file (configs/*.py[:arg]).", lock_config=True
  )
  flags.DEFINE_string("workdir", None, "Run folder: checkpoints, metrics, predictions.")
  flags.DEFINE_enum("mode", "train", runner.MODES, "What to do.")
  flags.DEFINE_bool(
    "jax_distributed", False,
    "Call jax.distributed.initialize() (TPU pods, SLURM, or the --coordinator_address / "
    "--num_processes / --process_id flags for CPU processes).",
  )  # fmt: skip
  flags.DEFINE_string("coordinator_address", None, "host:port of process 0 (CPU multi-process).")
  flags.DEFINE_integer("num_processes", None, "Number of processes (CPU multi-process).")
  flags.DEFINE_integer("process_id", None, "This process's id (CPU multi-process).")


def _flag_value(args: list[str], name: str) -> str | None:
  for i, a in enumerate(args):
    if a == f"--{name}" and i + 1 < len(args):
      return args[i + 1]
    if a.startswith(f"--{name}="):
      return a[len(name) + 3 :]
  return None


def _resolve_config_flag(args: list[str]) -> list[str]:
  """``args`` with ``--config``'s file made one that exists (a shipped config by name).

  ``--mode=eval`` / ``predict`` without ``--config`` read the run's own
  (``--config run:<workdir>``).
  """
  args = list(args)
  mode, workdir = _flag_value(args, "mode"), _flag_value(args, "workdir")
  if _flag_value(args, "config") is None and mode in ("eval", "predict", "export") and workdir:
    if not os.path.isfile(os.path.join(workdir, experiment.RUN_CONFIG)):
      raise FileNotFoundError(
        f"no --config, and {workdir!r} has no config.json: is it a trained alfsum_jax run?"
      )
    args = ["--config", f"run:{workdir}", *args]
  for i, a in enumerate(args):
    if a == "--config" and i + 1 < len(args):
      args[i + 1] = config_lib.resolve_config_path(args[i + 1])
    elif a.startswith("--config="):
      args[i] = "--config=" + config_lib.resolve_config_path(a[len("--config=") :])
  return args


def main(argv):
  del argv
  f = flags.FLAGS
  if not f["verbosity"].present:  # orbax / tfds INFO lines drown the progress bar
    logging.set_verbosity(logging.WARNING)
  if f.jax_distributed:
    kwargs = {}
    if f.coordinator_address:  # explicit CPU processes: collectives over gloo
      jax.config.update("jax_cpu_collectives_implementation", "gloo")
      kwargs = dict(
        coordinator_address=f.coordinator_address,
        num_processes=f.num_processes,
        process_id=f.process_id,
      )
    jax.distributed.initialize(**kwargs)
  try:
    runner.run(f.mode, f.config, f.workdir)
  except aot.CompileError as e:  # a topology or an install problem: one line says what to do
    sys.exit(f"--mode=compile: {e}")
  except train.TrainingInterrupted as e:  # SIGTERM / SIGINT: checkpoint saved, the shell's code
    print(e, file=sys.stderr, flush=True)
    sys.exit(e.exit_code)
  except (
    checkpointing.CheckpointError,
    experiment.RunMismatchError,
    train.WorkdirLockedError,
  ) as e:  # a workdir that cannot be used as asked: one line, no traceback
    sys.exit(f"--mode={f.mode}: {e}")


if __name__ == "__main__":
  args = sys.argv[1:]
  if _flag_value(args, "mode") == "compile":
    aot.reexec_with_unlimited_stack("alfsum_jax.main", args)
  try:
    args = _resolve_config_flag(args)
  except FileNotFoundError as e:
    sys.exit(f"--config: {e}")
  _define_flags()
  flags.mark_flags_as_required(["config", "workdir"])
  app.run(main, argv=[sys.argv[0], *args])
