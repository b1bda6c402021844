r"""T5 answering questions about a robot's past actions, alone or jointly with summaries (issue 19).

    python -m alfsum_jax.data.qa_shards --data_dir data/alfred \
      --alfred_root ../shared/alfred/json_2.1.0-train-valid_seen.tar.xz   # QA shards, once
    python -m alfsum_jax.main --workdir runs/qa_pddl \
      --config configs/qa.py:input=pddl,task=qa,size=base \
      --config.init_from=t5-base --config.data.data_dir=data/alfred

``task=qa``: ``"question: <question> context: <view>"`` -> the answer.
``task=joint``: those plus every summary record as ``"summarize: <view>"`` ->
the summary, shuffled together (one model, the task picked by the prompt, as
the follow-up trains it); evaluated twice on valid_seen: ``valid_seen_qa``
(exact match and token F1 per question type, ``qa/*``) and
``valid_seen_summary`` (the paper's metrics, summarize prompt).
``input``: the context view, ``pddl``, ``actions`` or ``actions_compact``.
``qa_dir``: where the QA shards are ('' = ``data_dir``). ``summary_repeat``
(joint): each summary record this many times per train epoch (ALFRED train:
21,023 summaries beside 353,260 questions; 1 = each once, 5.6% of the records). Every other argument
is ``configs/t5.py``'s (``size``, ``init_from``, ``tokenizer``, ``smoke``).
"""

from alfsum_jax import config_lib


def get_config(arg=None):
  a = config_lib.parse_arg(
    arg,
    input="pddl",
    task="qa",
    size="",
    smoke=False,
    init_from="",
    tokenizer="",
    data_dir="data/alfred",
    qa_dir="",
    summary_repeat=1,
  )
  c = config_lib.t5_config(a, a.input, "summary")
  config_lib.set_qa_task(c, a.task, a.qa_dir, a.summary_repeat, "configs/qa.py")
  c.data.source_buckets = config_lib.qa_source_buckets(c.data.source_view)
  if a.smoke:
    config_lib.apply_smoke(c)
  config_lib.set_qa_evals(c, a.smoke)
  return c
