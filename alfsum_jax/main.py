r"""Entry point: ``python -m alfsum_jax.main --config configs/t5.py:... --workdir DIR``.

Modes: ``train`` (default), ``eval`` (a checkpoint on ``config.eval_split``
-> metrics JSON + predictions JSONL under ``workdir/eval``), ``predict``
(``config.predict_input``: a traj_data.json, a text file or typed text ->
printed output), ``pipeline`` (frames -> PDDL/actions -> text; see
``alfsum_jax.pipeline_eval``). The logic lives in importable modules that a
notebook can call the same way.
"""

from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
  "config", None, "Config file (configs/*.py[:arg]).", lock_config=True
)
_WORKDIR = flags.DEFINE_string(
  "workdir", None, "Run folder: checkpoints, metrics, predictions.", required=True
)
_MODE = flags.DEFINE_enum("mode", "train", ["train", "eval", "predict", "pipeline"], "What to do.")
_DISTRIBUTED = flags.DEFINE_bool(
  "jax_distributed",
  False,
  "Call jax.distributed.initialize() (multi-host TPU/GPU, SLURM, or the "
  "--coordinator_address/--num_processes/--process_id flags for CPU).",
)
_COORDINATOR = flags.DEFINE_string(
  "coordinator_address", None, "host:port of process 0 (CPU multi-process)."
)
_NUM_PROCESSES = flags.DEFINE_integer(
  "num_processes", None, "Number of processes (CPU multi-process)."
)
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "This process's id (CPU multi-process).")


def main(argv):
  del argv
  if not flags.FLAGS["verbosity"].present:  # orbax/tfds INFO lines drown the progress bar
    logging.set_verbosity(logging.WARNING)
  import jax

  if _DISTRIBUTED.value:
    kwargs = {}
    if _COORDINATOR.value:  # explicit CPU processes: collectives over gloo
      jax.config.update("jax_cpu_collectives_implementation", "gloo")
      kwargs = dict(
        coordinator_address=_COORDINATOR.value,
        num_processes=_NUM_PROCESSES.value,
        process_id=_PROCESS_ID.value,
      )
    jax.distributed.initialize(**kwargs)
  from alfsum_jax import runner

  runner.run(_MODE.value, _CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
  flags.mark_flags_as_required(["config"])
  app.run(main)
