r"""Table 1's "Gen PDDL/actions to sum/inst" rows: two trained runs chained.

    python -m alfsum_jax.main --mode=pipeline --workdir runs/gen_pddl_sum \
      --config configs/pipeline.py \
      --config.pipeline.frames_workdir=runs/img_pddl --config.pipeline.text_workdir=runs/pddl_sum

The frames run must generate what the text run reads (pddl or actions). Each stage decodes
with its run's saved settings; ``pipeline.frames_decode.*`` / ``pipeline.text_decode.*`` replace
the fields set (e.g. ``--config.pipeline.text_decode.beam_size=4``).
"""

import ml_collections

from alfsum_jax import config_lib


def get_config(arg=None):
  a = config_lib.parse_arg(arg, split="valid_seen", max_examples=0)
  c = config_lib.base_config()
  c.pipeline = ml_collections.ConfigDict(
    dict(
      frames_workdir="",
      text_workdir="",
      frames_decode=config_lib.decode_overrides(),
      text_decode=config_lib.decode_overrides(),
    )
  )
  c.eval_split = a.split
  c.evals.valid_seen.max_examples = a.max_examples
  return c
