r"""PDDL -> instructions one plan step at a time (Table 1 row 2, issue 18; data.stepwise).

    python -m alfsum_jax.main --workdir runs/stepwise \
      --config configs/stepwise.py:size=cpu_small,tokenizer=words:all
    # its evaluation on any split by name: each annotation's steps joined, scored as the row
    python -m alfsum_jax.main --mode=eval --workdir runs/stepwise --config.eval_split=valid_seen

A record is one step of a plan: the input is the whole plan with the step to describe marked
(``data.stepwise.MARK``), the target that step's instruction; an eval joins the outputs of an
annotation's steps and scores them against its whole ``instructions``. Every argument is
``configs/t5.py``'s (``size``, ``init_from``, ``tokenizer``, ``data_dir``, ``smoke``).
"""

import os

from alfsum_jax import config_lib


def get_config(arg=None):
  a = config_lib.parse_arg(
    arg, size="cpu_small", smoke=False, init_from="", tokenizer="words:all", data_dir="data/alfred"
  )
  t5_arg = f"input=pddl,target=instructions,data_dir={a.data_dir},tokenizer={a.tokenizer}"
  for key in ("size", "init_from"):
    if a[key]:
      t5_arg += f",{key}={a[key]}"
  c = config_lib.load_config_file(os.path.join(os.path.dirname(__file__), "t5.py") + ":" + t5_arg)
  c.data.task = "stepwise"
  c.data.source_view, c.data.target_view = "prompt", "response"
  # plans are up to ~40 words, one step's instruction up to ~40 (most 8-15)
  c.data.source_buckets = (24, 48, 64)
  c.data.target_buckets = (16, 24, 48)
  if a.smoke:
    config_lib.apply_smoke(c)
  for ecfg in c.evals.values():
    ecfg.max_decode_len = 48
  return c
