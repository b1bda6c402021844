r"""Asking a trained run about a trajectory: ``--mode=predict`` with a question.

    python -m alfsum_jax.main --mode=predict --workdir runs/qa_pddl \
      --config.predict_input=path/to/traj_data.json \
      --config.question="did you put the apple in the fridge?"

prints ``answer: yes``. The input is anything ``predict.collect_inputs`` reads
(a ``traj_data.json``, an action log or PDDL plan as a file or typed text, a
folder, a glob); the question is asked of each. Batch: a ``.jsonl`` whose rows
are ``{"id": ..., "input": <path or text>, "question": "..."}`` (``id``
optional) asks each row's question of its own input, one output row each.

The model input is the run's task prompt (:mod:`alfsum_jax.data.qa_shards`):
``question: <q> context: <view>`` for a question; ``summarize: <view>`` when a
joint run is given no question. A summary-only run refuses a question, and a
QA-only run an input without one. A multi-task run (:mod:`alfsum_jax.data.mixture`) reads
one of its rows (``--config.eval_row``, default its first): the input in that row's source
view after the row's prefix, and, where the run was trained with retrieved context, the
annotations of the nearest train trajectories of its data_dir (:func:`row_prompts`).
"""

from __future__ import annotations

import dataclasses
import json
import os

from alfsum_jax import predict
from alfsum_jax.data import mixture, qa_shards, stepwise


def is_question_jsonl(spec: str) -> bool:
  """Whether ``spec`` is a ``.jsonl`` file whose first row has a ``question`` field."""
  spec = spec.strip()
  if not (spec.endswith(".jsonl") and os.path.isfile(spec)):
    return False
  with open(spec, encoding="utf-8", errors="replace") as f:
    for line in f:
      if line.strip():
        try:
          row = json.loads(line)
        except ValueError:
          return False
        return isinstance(row, dict) and "question" in row
  return False


def _ask(inputs: list[predict.Input], question: str) -> list[predict.Input]:
  return [
    inp
    if inp.rejected
    else dataclasses.replace(inp, text=qa_shards.question_source(question, inp.text))
    for inp in inputs
  ]


def _question_rows(path: str, view: str) -> list[predict.Input]:
  out = []
  with open(path, encoding="utf-8", errors="replace") as f:
    lines = f.read().splitlines()
  for n, line in enumerate(lines, 1):
    if not line.strip():
      continue
    where = f"{path}:{n}"
    try:
      row = json.loads(line)
    except ValueError as e:
      out.append(predict.Input(where, "jsonl", rejected=f"not JSON ({e})"))
      continue
    problems = [
      f"field {k!r}: expected a non-empty string"
      for k in ("input", "question")
      if not isinstance(row, dict) or not isinstance(row.get(k), str) or not row[k].strip()
    ]
    row_id = str(row.get("id", where)) if isinstance(row, dict) else where
    if problems:
      out.append(predict.Input(row_id, "jsonl", rejected="; ".join(problems)))
      continue
    try:
      found = predict.collect_inputs(row["input"], view)
    except FileNotFoundError as e:
      out.append(predict.Input(row_id, "jsonl", rejected=str(e)))
      continue
    found = [dataclasses.replace(inp, id=row_id) for inp in found] if len(found) == 1 else found
    out.extend(_ask(found, row["question"]))
  return out


def collect(spec: str, view: str, question: str = "", task: str = "summary") -> list[predict.Input]:
  """The inputs of ``--mode=predict`` with the run's task prompt (module docstring)."""
  question = (question or "").strip()
  batch = is_question_jsonl(spec)
  if task in ("summary", stepwise.STEPWISE, mixture.MIXTURE):
    if question or batch:
      does = "writes step instructions" if task == stepwise.STEPWISE else "summarises"
      raise ValueError(
        f"this run {does} (data.task={task!r}): it was not trained to answer questions; "
        "use a run of configs/qa.py"
      )
    return predict.collect_inputs(spec, view)
  if batch:
    if question:
      raise ValueError(
        f"predict_input {spec!r} holds a question per row: leave --config.question out"
      )
    return _question_rows(spec.strip(), view)
  inputs = predict.collect_inputs(spec, view)
  if question:
    return _ask(inputs, question)
  if task == "qa":
    raise ValueError(
      "this run answers questions (data.task='qa'): set --config.question, or give a .jsonl "
      'of {"input": ..., "question": ...} rows'
    )
  return [
    inp if inp.rejected else dataclasses.replace(inp, text=qa_shards.summarize_source(inp.text))
    for inp in inputs
  ]


def row_prompts(
  inputs: list[predict.Input],
  row: str,
  context: int = 0,
  data_dir: str = "",
  retrieval: str = "words",
) -> list[predict.Input]:
  """A multi-task run's inputs (read in ``row``'s source view) as that row's prompts
  (:func:`mixture.row_prompts`, with the retrieved context the run was trained with)."""
  texts = iter(
    mixture.row_prompts(
      [i.text for i in inputs if not i.rejected], row, context, data_dir, retrieval
    )
  )
  return [inp if inp.rejected else dataclasses.replace(inp, text=next(texts)) for inp in inputs]
