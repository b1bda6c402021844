r"""A trained run's own config: ``--config run:<workdir>`` (what eval and predict default to).

``python -m alfsum_jax.main --mode=eval --workdir runs/pddl_sum`` reads
``runs/pddl_sum/config.json``; ``--config run:runs/pddl_sum --config.eval_split=valid_unseen``
does the same with overrides.
"""

from alfsum_jax import config_lib, experiment


def get_config(arg=None):
  if not arg:
    raise ValueError("configs/run.py needs the run's folder: --config run:<workdir>")
  config = experiment.load_run_config(arg)
  # Inference fields added after the run was trained keep their defaults, so that they can be
  # overridden on the command line (--config.decode.mbr_samples=16) for an older run too.
  base = config_lib.base_config()
  for key, value in base.items():  # top-level fields (eval_save_pools, ensemble, ...)
    if key not in config and not isinstance(value, type(base)):
      config[key] = value
  if "data" in config and "retrieval" not in config.data:  # runs before data.retrieval: words
    config.data.retrieval = base.data.retrieval
  if "decode" in config:
    for key, value in base.decode.items():
      if key not in config.decode:
        config.decode[key] = value
  return config
