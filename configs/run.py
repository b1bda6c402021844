r"""A trained run's own config: ``--config run:<workdir>`` (what eval and predict default to).

``python -m alfsum_jax.main --mode=eval --workdir runs/pddl_sum`` reads
``runs/pddl_sum/config.json``; ``--config run:runs/pddl_sum --config.eval_split=valid_unseen``
does the same with overrides.
"""

from alfsum_jax import experiment


def get_config(arg=None):
  if not arg:
    raise ValueError("configs/run.py needs the run's folder: --config run:<workdir>")
  return experiment.load_run_config(arg)
