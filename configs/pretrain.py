r"""Self-supervised pretraining of a T5 on ALFRED's own text (span corruption; issue 18).

    # 1. pretrain on the distinct texts of train's plans, compact actions, summaries, instructions
    python -m alfsum_jax.main --workdir runs/pretrain \
      --config configs/pretrain.py:size=cpu_small,tokenizer=words:all
    # 2. save it as a Hugging Face T5 (save_pretrained: config.json + model.safetensors)
    python -m alfsum_jax.main --mode=export --workdir runs/pretrain \
      --config.export_dir=runs/pretrain/hf
    # 3. fine-tune it on a Table 1 row, loaded as any pretrained T5 is
    python -m alfsum_jax.main --workdir runs/pddl_sum_ft \
      --config configs/t5.py:input=pddl,target=summary,init_from=runs/pretrain/hf,tokenizer=words:all

Each text (``data.pretrain.TextSource``) becomes ``(text with dropped spans, the spans)``
(``data.pretrain.span_corrupt``): ``noise_density`` of its tokens in spans of mean length
``mean_span``, new spans at every position of the training order. ``views``: which views
make the corpus, joined by ``+``. Fine-tuning needs the same tokenizer (step 3 names it:
the export's ``tokenizer.json`` is the same vocabulary). There is no eval: the targets are
dropped spans, not summaries; the train loss (metrics.jsonl) is the curve to watch. Every
other argument is ``configs/t5.py``'s (``size``, ``tokenizer``, ``data_dir``, ``smoke``).
"""

from alfsum_jax import config_lib


def get_config(arg=None):
  a = config_lib.parse_arg(
    arg,
    size="cpu_small",
    smoke=False,
    tokenizer="words:all",
    data_dir="data/alfred",
    views="pddl+actions_compact+summary+instructions",
    noise_density=0.15,
    mean_span=3.0,
  )
  c = config_lib.t5_config(a, "pddl", "summary")
  c.data.task = "span_corruption"
  c.data.source_view = c.data.target_view = "text"
  c.data.pretrain_views = tuple(a.views.split("+"))
  c.data.noise_density = float(a.noise_density)
  c.data.mean_span = float(a.mean_span)
  # texts up to 128 tokens (instructions: mean 83 words; compact actions are cut there and
  # counted in truncation.json); a target is about noise_density * length + one sentinel a span
  c.data.source_buckets = (32, 64, 128)
  c.data.target_buckets = (8, 16, 32, 48)
  if a.smoke:
    config_lib.apply_smoke(c)
  c.evals = {}
  return c
