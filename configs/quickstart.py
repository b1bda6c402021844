r"""The README's main command: a small T5 on SYNTHETIC ALFRED data, a few CPU minutes.

    python -m alfsum_jax.main --config configs/quickstart.py --workdir runs/quickstart

Run ``python -m alfsum_jax.data.synthetic`` and the preprocessing first (the
README's first command does both); ``data_dir`` defaults to data/synthetic.
"""

from alfsum_jax import config_lib


def get_config(arg=None):
  a = config_lib.parse_arg(arg, data_dir="data/synthetic", steps=600)
  c = config_lib.base_config()
  c.model.name = "t5"
  c.model.t5.update(
    dict(size="tiny", d_model=128, d_ff=256, d_kv=32, num_layers=2, dropout_rate=0.0)
  )
  c.data.data_dir = a.data_dir
  c.data.source_view, c.data.target_view = "pddl", "summary"
  c.data.source_buckets, c.data.target_buckets = (32, 64), (16, 32)
  c.data.batch_size = 32
  c.optimizer.update(dict(learning_rate=3e-3, warmup_steps=50))
  c.num_train_steps = a.steps
  c.log_every = 25
  c.eval_every = 200
  c.checkpoint_every = 200
  c.evals.valid_seen.update(dict(split="valid_seen", dedup=True))
  c.decode.max_len = 32
  return c
