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

Questions about the trajectory (issue 19; QA shards from ``python -m
alfsum_jax.data.qa_shards``, as for configs/qa.py)::

    python -m alfsum_jax.main --workdir runs/img_qa \
        --config configs/frames.py:model=multimodal,task=qa            # frames + question
    python -m alfsum_jax.main --workdir runs/img_pddl_qa \
        --config configs/frames.py:model=t5_multimodal,input=pddl,task=qa

``task=qa``: the frames beside ``"question: <question>"`` (``input=images``:
data.source_view ``none``, no text context) or ``"question: <question>
context: <view>"`` (``input=pddl`` / ``actions``) -> the answer, scored per
question type (``qa/*``). ``task=joint``: those plus every summary record as
the frames beside ``"summarize:"`` (or ``"summarize: <view>"``) -> the summary,
evaluated as ``valid_seen_qa`` and ``valid_seen_summary``. The model reads the
text, so it is ``multimodal`` (the default) or ``t5_multimodal``; both
vocabularies are ``words:qa`` (the QA shards' word vocabulary, in ``qa_dir``)
for ``multimodal`` and the dataset's SentencePiece model for ``t5_multimodal``.
``qa_dir`` / ``summary_repeat``: as in configs/qa.py; ``target`` is left out.
"""

from alfsum_jax import config_lib


def get_config(arg=None):
  a = config_lib.parse_arg(
    arg,
    input="images",
    target="summary",
    model="",
    smoke=False,
    data_dir="data/alfred",
    task="summary",
    qa_dir="",
    summary_repeat=1,
  )
  c = config_lib.base_config()
  source = config_lib.view(a.input)
  if a.task not in ("summary",) + config_lib.QA_TASKS:
    raise ValueError(
      f"configs/frames.py: task={a.task!r}, expected 'summary' or one of {config_lib.QA_TASKS}"
    )
  qa = a.task != "summary"
  if qa and a.model == "rnn_frames":
    raise ValueError(
      f"configs/frames.py: task={a.task} asks a question in text, and model=rnn_frames reads "
      "frames only: use model=multimodal (frames + a text BiGRU) or model=t5_multimodal"
    )
  if qa and a.target != "summary":
    raise ValueError(
      f"configs/frames.py: task={a.task}: the target is the answer (joint: and the summary), "
      f"not target={a.target}: leave target out"
    )
  c.model.name = a.model or ("rnn_frames" if source is None and not qa else "multimodal")
  c.data.data_dir = a.data_dir
  c.data.source_view = source or ("none" if qa else "")
  c.data.target_view = config_lib.view(a.target)
  if c.model.name == "t5_multimodal":
    c.data.source_tokenizer = c.data.target_tokenizer = "spm"
    c.model.t5.size = "cpu_small"
  elif qa:
    c.data.source_tokenizer = c.data.target_tokenizer = config_lib.qa_words(a.qa_dir)
  else:
    c.data.target_tokenizer = f"words:{c.data.target_view}"
    c.data.source_tokenizer = f"words:{source}" if source else ""
  long_target = c.data.target_view in ("instructions", "actions")
  c.data.target_buckets = (64, 128, 256) if long_target else (16, 32, 64)
  c.data.source_buckets = (128, 256, 512) if source == "actions" else (32, 64, 128)
  if qa:
    config_lib.set_qa_task(c, a.task, a.qa_dir, a.summary_repeat, "configs/frames.py")
    c.data.source_buckets = config_lib.qa_source_buckets(c.data.source_view)
  c.data.frame_buckets = (64, 128, 256)
  c.data.batch_size = 16
  c.optimizer.update(dict(name="adam", learning_rate=5e-4, warmup_steps=200, weight_decay=0.0))
  if a.smoke:
    config_lib.apply_smoke(c)
  if qa:
    config_lib.set_qa_evals(c, a.smoke)
  return c
