r"""PDDL -> instructions one plan step at a time (Table 1 row 2, issue 18; data.stepwise).

    python -m alfsum_jax.main --workdir runs/stepwise \
      --config configs/stepwise.py:size=cpu_small,tokenizer=words:all
    # its evaluation on any split by name: each annotation's steps joined, scored as the row
    python -m alfsum_jax.main --mode=eval --workdir runs/stepwise --config.eval_split=valid_seen

A record is one step of a plan: the input is the step and the previous step's arguments
(``context=local``) or the whole plan with the step marked (``context=plan``;
``data.stepwise``), the target that step's instruction; an eval joins the outputs of an
annotation's steps and scores them against its whole ``instructions``. Every argument is
``configs/t5.py``'s (``size``, ``init_from``, ``tokenizer``, ``data_dir``, ``smoke``).
"""

from alfsum_jax import config_lib


def get_config(arg=None):
  a = config_lib.parse_arg(arg, **config_lib.CPU_T5_ARGS, context="local")
  c = config_lib.t5_config(a, "pddl", "instructions")
  c.data.task = "stepwise"
  c.data.step_context = a.context
  c.data.source_view, c.data.target_view = "prompt", "response"
  # a step with its context is 3-8 words, a whole plan up to ~40; one instruction up to ~40 words
  c.data.source_buckets = (8, 16, 64) if a.context == "local" else (24, 48, 64)
  c.data.target_buckets = (16, 24, 48)
  if a.smoke:
    config_lib.apply_smoke(c)
  for ecfg in c.evals.values():
    ecfg.max_decode_len = 48
  return c
