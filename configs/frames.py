r"""The visual rows of Table 1: frames -> text, and frames & text -> text (Appendix A models).

    python -m alfsum_jax.main --workdir runs/img_sum --config configs/frames.py:target=summary
    python -m alfsum_jax.main --workdir runs/img_pddl_sum \
        --config configs/frames.py:input=pddl,target=summary          # multimodal
    python -m alfsum_jax.main --workdir runs/img_pddl --config configs/frames.py:target=pddl

``input``: ``images`` (frames only: the conv + BiGRU seq2seq) or ``pddl`` /
``actions`` (the multimodal model, frames + that text). ``model=t5_multimodal``
swaps in the T5 variant. Targets use the task's word vocabulary (the paper's
"task dependent vocab"); text sources theirs. Needs shards preprocessed with
``--features``. ``smoke``: seconds on CPU.
"""

from alfsum_jax import config_lib


def get_config(arg=None):
  a = config_lib.parse_arg(
    arg, input="images", target="summary", model="", smoke=False, data_dir="data/alfred"
  )
  c = config_lib.base_config()
  source = config_lib.view(a.input)
  c.model.name = a.model or ("rnn_frames" if source is None else "multimodal")
  c.data.data_dir = a.data_dir
  c.data.source_view = source or ""
  c.data.target_view = config_lib.view(a.target)
  if c.model.name == "t5_multimodal":
    c.data.source_tokenizer = c.data.target_tokenizer = "spm"
    c.model.t5.size = "cpu_small"
  else:
    c.data.target_tokenizer = f"words:{c.data.target_view}"
    c.data.source_tokenizer = f"words:{source}" if source else ""
  long_target = c.data.target_view in ("instructions", "actions")
  c.data.target_buckets = (64, 128, 256) if long_target else (16, 32, 64)
  c.data.source_buckets = (128, 256, 512) if source == "actions" else (32, 64, 128)
  c.data.frame_buckets = (64, 128, 256)
  c.data.batch_size = 16
  c.optimizer.update(dict(name="adam", learning_rate=5e-4, warmup_steps=200, weight_decay=0.0))
  if a.smoke:
    config_lib.apply_smoke(c)
  return c
