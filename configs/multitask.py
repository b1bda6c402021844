r"""One T5 for the four Table 1 text rows at once, the row named by a task prefix (issue 18).

    python -m alfsum_jax.main --workdir runs/multitask \
      --config configs/multitask.py:size=cpu_small,tokenizer=words:all
    # one row of it on any split by name
    python -m alfsum_jax.main --mode=eval --workdir runs/multitask \
      --config.eval_row=pddl:summary --config.eval_split=valid_seen

``rows``: the rows trained together, joined by ``+`` (``data.mixture.ROWS``: ``pddl:summary``,
``pddl:instructions``, ``actions_compact:summary``, ``actions_compact:instructions``);
``repeats``: how many times each row's annotations are in an epoch, joined by ``+`` (the
mixing rates; default each once); ``context``: how many nearest train trajectories' annotations
follow the input (``data.mixture``'s retrieved context; summary rows only; default 0);
``retrieval``: how those trajectories are found (``data.views.RETRIEVALS``: ``words``, the
default, or ``steps_idf``, whole steps too and every key weighted by its rarity). The
input is the row's source view after a prefix that names the target (``data.mixture.PREFIXES``). Every row is evaluated on valid_seen (dedup) as
its own ``evals.<row>`` entry, with the paper's metrics of that row. Every other argument is
``configs/t5.py``'s (``size``, ``init_from``, ``tokenizer``, ``data_dir``, ``smoke``).
"""

from alfsum_jax import config_lib


def get_config(arg=None):
  a = config_lib.parse_arg(
    arg,
    **config_lib.CPU_T5_ARGS,
    rows="pddl:summary+pddl:instructions+actions_compact:summary+actions_compact:instructions",
    repeats="",
    context=0,
    retrieval="words",
  )
  c = config_lib.t5_config(a, "pddl", "summary")
  rows = tuple(a.rows.split("+"))
  c.data.task = "mixture"
  c.data.source_view, c.data.target_view = "prompt", "response"
  c.data.mixture_rows = rows
  c.data.mixture_repeats = (
    tuple(int(r) for r in a.repeats.split("+")) if a.repeats else (1,) * len(rows)
  )
  c.data.mixture_context = a.context
  c.data.retrieval = a.retrieval
  # plans are short, compact actions up to ~200 words; summaries ~10 words, instructions ~80;
  # a retrieved context adds ~40 words
  c.data.source_buckets = (96, 160, 256) if a.context else (48, 96, 192)
  c.data.target_buckets = (24, 96, 160)
  if a.smoke:
    config_lib.apply_smoke(c)
  smoke_cap = 16 if a.smoke else 0
  c.evals = {
    row.replace(":", "_to_"): dict(
      split="valid_seen",
      dedup=True,
      max_examples=smoke_cap,
      row=row,
      max_decode_len=40 if row.endswith(":summary") else 160,
    )  # fmt: skip
    for row in rows
  }
  c.eval_row = rows[0]
  return c
