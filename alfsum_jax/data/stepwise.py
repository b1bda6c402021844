"""Step-wise instructions: one instruction per plan step, joined (issue 18).

ALFRED's step instructions are written one per high-level PDDL step: on train, 21,002 of the
21,023 annotations have exactly as many ``high_descs`` as their plan has steps (NoOp dropped),
valid_seen 820 of 820. So PDDL -> instructions can be learnt as PDDL + step -> that step's
instruction: every record is one step, and its input (:data:`CONTEXTS`) is either

``local`` (the default)
    the step, then :data:`MARK` and the previous step's arguments (where it starts: the
    location of a pick-up, what is carried to a place)::

        prompt:   "PickupObject alarmclock now dresser"
        response: "Pick up the alarm clock on the dresser."

``plan``
    the whole plan with :data:`MARK` before the step to describe
    (``"GotoLocation dresser, now PickupObject alarmclock, GotoLocation desklamp"``). T5's
    cross-attention has no positions, so the decoder learns which step is meant only once the
    encoder has learnt to carry the mark to the next words: the 6.2M T5 from scratch had not
    in 1,700 steps (docs/RESULTS.md) and wrote the same sentence for every step. ``local``
    needs no positions: the step's own words say which it is.

and the instructions of a trajectory are its steps' outputs joined in order with a space, as
the ``instructions`` view joins ``high_descs`` (:mod:`alfsum_jax.data.views`). Each target is
one sentence, so a decoder has no long text to loop in, and an eval scores the joined text
against the annotation's whole ``instructions`` (the plain row's references and protocol:
``Evaluator.evaluate`` joins the steps of each annotation before scoring).

A training annotation whose instruction count differs from its step count cannot be aligned:
it is left out, counted in :attr:`StepSource.unaligned` and reported when the source opens.
An eval annotation needs no alignment (its inputs are the plan's steps, its reference the whole
text): every one is scored, with an empty per-step target where the counts differ.
"""

from __future__ import annotations

from collections.abc import Sequence
import logging

from alfsum_jax.data import shards

STEPWISE = "stepwise"  # PipelineSpec.task
SOURCE_VIEWS = ("pddl",)  # the plan views a step can be marked in
CONTEXTS = ("local", "plan")  # PipelineSpec.step_context: what a step's input holds
MARK = "now"  # a word of ALFRED's own text (experiment.build refuses a vocabulary without it)
SEPARATOR = ", "  # between the steps of views.pddl_text
_BASE = ("example_id", "task", "repeat_idx", "pddl_in_train", "instructions")


def steps(plan: str) -> list[str]:
  """``"A x, B y"`` -> ``["A x", "B y"]`` (the steps of a ``pddl`` text)."""
  return [s.strip() for s in plan.split(SEPARATOR) if s.strip()]


def prompts(plan: str, context: str = "local") -> list[str]:
  """One input per step of ``plan`` (module docstring): ``local``, the step, then
  :data:`MARK` and the previous step's arguments; ``plan``, the whole plan with :data:`MARK`
  before the step."""
  if context not in CONTEXTS:
    raise ValueError(f"stepwise context {context!r}: expected one of {CONTEXTS}")
  parts = steps(plan)
  if context == "plan":
    return [SEPARATOR.join(p if j != i else f"{MARK} {p}" for j, p in enumerate(parts))
            for i in range(len(parts))]  # fmt: skip
  out = []
  for i, part in enumerate(parts):
    before = parts[i - 1].split()[1:] if i else []
    out.append(" ".join([part, MARK, *before]) if before else part)
  return out


def join(outputs: Sequence[str]) -> str:
  """A trajectory's instructions from its steps' outputs, in step order."""
  return " ".join(o.strip() for o in outputs if o.strip())


class StepSource:
  """Random access to the step records of a split, annotation after annotation.

  A record holds the annotation's ``example_id, task, repeat_idx, pddl_in_train,
  instructions`` and ``source`` (the plan), plus ``step`` / ``num_steps``, ``prompt`` (the
  step's input, :func:`prompts` of ``context``) and ``response`` (that step's instruction).
  ``train=True`` leaves out (and counts in ``unaligned``) annotations whose instructions do
  not align with the plan's steps.
  """

  def __init__(
    self,
    data_dir: str,
    split: str,
    source_view: str = "pddl",
    train: bool = False,
    context: str = "local",
  ):
    if source_view not in SOURCE_VIEWS:
      raise ValueError(f"stepwise: source view {source_view!r}: expected one of {SOURCE_VIEWS}")
    records = shards.open_split(data_dir, split, _BASE + (source_view, "high_descs"))
    self.annotations = len(records)
    self.unaligned: list[str] = []  # example ids left out of train
    self._steps: list[tuple[dict, int, str, bytes, int]] = []  # base, step, prompt, target, count
    for i in range(len(records)):
      record = records[i]
      plan = record[source_view].decode("utf-8")
      marked, descs = prompts(plan, context), record["high_descs"]
      if len(descs) != len(marked):
        if train:
          self.unaligned.append(record["example_id"].decode("utf-8"))
          continue
        descs = (b"",) * len(marked)
      base = {k: record[k] for k in _BASE}
      base["source"] = record[source_view]
      for step, (text, desc) in enumerate(zip(marked, descs)):
        self._steps.append((base, step, text, desc, len(marked)))
    if self.unaligned:
      logging.warning(
        "%s/%s: %d of %d annotations left out of step-wise training: their instruction count "
        "is not their plan's step count (first: %s)", data_dir, split, len(self.unaligned),
        self.annotations, self.unaligned[0],
      )  # fmt: skip

  def __len__(self) -> int:
    return len(self._steps)

  def __getitem__(self, index: int) -> dict:
    base, step, text, desc, count = self._steps[int(index)]
    return {
      **base,
      "step": step,
      "num_steps": count,
      "prompt": text.encode("utf-8"),
      "response": desc,
    }
