"""Questions about a robot's past actions, generated from an ALFRED episode's plan.

Every question is answered exactly by the episode's high-level plan
(``plan.high_pddl[*].discrete_action``, NoOp dropped: :func:`views.pddl_steps`),
its simplified low-level actions (:func:`views.action_steps`), the annotator's
``high_descs`` or, for ``was_there``, the scene's ``object_poses``. A step is
put into English by :func:`step_text`::

    GotoLocation countertop   -> go to the countertop
    PickupObject apple        -> pick up the apple
    PutObject apple fridge    -> put the apple in the fridge
    PutObject apple diningtable -> put the apple on the diningtable

("in" for ``*basin``, cabinet, fridge, garbagecan, microwave, drawer; "on"
otherwise). Object names stay the plan's lower-cased types (``garbagecan``,
``alarmclock``): the same words the model reads in its PDDL or actions input.

Question types (:data:`TYPES`; ``*`` = yes/no)::

    did_step*        did you {step}?  A "no" keeps the verb and draws the arguments by
                     their frequency in the split among those with no object of the episode.
    did_or           did you {A} or {B}?  (one true step, one such negative, random order)
    step_before      what did you do just before {step}?   (step occurring once; -> a step)
    step_after       what did you do just after {step}?
                     ("what did you do just before you pick up the apple?")
    inst_before      the same two with the step given as the annotator's sentence for it
    inst_after       (only when high_descs has one sentence per plan step, and the
                     sentence is given for that step only: "...just before this step: {sentence}?")
    did_instruction* did you {sentence}?  "no": a sentence of another episode of the split
                     such that no step it is given for anywhere in the split, nor any object
                     of such a step, is in this episode (a sentence may still name an object
                     beside its step's, "walk to the counter with the egg": not checked)
    before_yn*       did you {A} before {B}?  ("no": the pair the other way round)
    which_first      which did you do first, {A} or {B}?  (A and B each occur once)
    count_verb       how many times did you {pick something up}?  (any of the 8 verbs; 0 too)
    count_object     how many times did you {pick up} a {cellphone}?  (pairs of the episode)
    where_put        where did you put the {object}?  (objects put on one receptacle only)
    what_verb        what did you {slice|heat|cool|clean|toggle}?  (one object only)
    was_there*       was there a {object}?  (movable object types only, see below)

Left out, and why:

- questions whose answer the plan leaves ambiguous: before/after a repeated step, pairs
  with a repeated step, ``where_put`` of an object put on two receptacles, ``what_verb``
  of a verb applied to two object types;
- "how many {objects} did you pick up" as distinct objects: the views drop the instance
  ids (``CellPhone|-01.35|...`` -> ``cellphone``), so only times are counted;
- ``was_there`` about what the robot saw: ALFRED json_2.1.0 has no per-frame object
  visibility. Asked only about movable object types (those in some episode's
  ``scene.object_poses``): "yes" for a type the robot handled (plan arguments or
  low-level action objects), "no" for a type absent from this scene's
  ``object_poses``, which lists every movable object placed in the scene (AI2-THOR's
  SetObjectPoses removes the movable objects it is not given). Fixed objects
  (fridge, countertop, ...) are never asked: no field says which are absent. Without
  the scene objects (e.g. from the shards alone) the type is skipped, with that reason.

Determinism: the draws of an episode come from a ``random.Random`` seeded by
SHA-256 of ``(seed, example_id)`` and the split's statistics
(:class:`SplitStats`, built in sorted order), so the same inputs give the same
questions whatever the order or process.

Yes/no balance: each yes/no type is generated in (yes, no) pairs, a pair only
when both exist, so every split is exactly 50% yes.
"""

from __future__ import annotations

import collections
from collections.abc import Iterable, Sequence
import dataclasses
import hashlib
import random
import re
from typing import Any

from alfsum_jax.data import views

Step = tuple[str, tuple[str, ...]]

YES_NO_TYPES = ("did_step", "did_instruction", "before_yn", "was_there")
TYPES = (
  "did_step",
  "did_or",
  "step_before",
  "step_after",
  "inst_before",
  "inst_after",
  "did_instruction",
  "before_yn",
  "which_first",
  "count_verb",
  "count_object",
  "where_put",
  "what_verb",
  "was_there",
)
# Questions of each type per episode (yes/no types: pairs, so twice as many questions).
PER_EPISODE = {t: 1 for t in TYPES}

IN_RECEPTACLES = frozenset({"cabinet", "fridge", "garbagecan", "microwave", "drawer"})
VERB_PHRASE = {  # step text without its object(s)
  "GotoLocation": "go to",
  "PickupObject": "pick up",
  "PutObject": "put down",
  "SliceObject": "slice",
  "HeatObject": "heat",
  "CoolObject": "cool",
  "CleanObject": "clean",
  "ToggleObject": "toggle",
}
VERB_SOMETHING = {  # count_verb: the verb with no object
  "GotoLocation": "go somewhere",
  "PickupObject": "pick something up",
  "PutObject": "put something down",
  "SliceObject": "slice something",
  "HeatObject": "heat something",
  "CoolObject": "cool something",
  "CleanObject": "clean something",
  "ToggleObject": "toggle something",
}
WHAT_VERBS = ("SliceObject", "HeatObject", "CoolObject", "CleanObject", "ToggleObject")
ACTIONS = tuple(VERB_PHRASE)
_FINAL_PUNCT = re.compile(r"[\s.!?;,:]+$")


# ----------------------------------------------------------------------------- English


def preposition(receptacle: str) -> str:
  return "in" if receptacle.endswith("basin") or receptacle in IN_RECEPTACLES else "on"


def step_text(step: Step) -> str:
  """One plan step in English (module docstring)."""
  action, args = step
  if action not in VERB_PHRASE:
    raise views.FieldError("plan.high_pddl", f"unknown action {action!r} (expected {ACTIONS})")
  want = 2 if action == "PutObject" else 1
  if len(args) != want:
    raise views.FieldError(
      "plan.high_pddl", f"{action} expects {want} argument(s), got {list(args)}"
    )
  if action == "PutObject":
    return f"put the {args[0]} {preposition(args[1])} the {args[1]}"
  return f"{VERB_PHRASE[action]} the {args[0]}"


def article(word: str) -> str:
  return ("an " if word[:1] in "aeiou" else "a ") + word


def sentence_clause(sentence: str) -> str:
  """An annotator's imperative sentence as a clause: ``"Pick up the egg."`` -> ``"pick up the egg"``."""
  text = _FINAL_PUNCT.sub("", views.normalize_text(sentence))
  return text[:1].lower() + text[1:]


# ----------------------------------------------------------------------------- episodes


@dataclasses.dataclass(frozen=True)
class Episode:
  """What the questions are generated from: one annotation of one trajectory."""

  example_id: str
  task: str
  steps: tuple[Step, ...]  # high-level plan, NoOp dropped
  actions: tuple[str, ...] = ()  # simplified low-level actions (views.action_steps)
  high_descs: tuple[str, ...] = ()
  pddl_in_train: bool = False
  source_index: int = -1  # the record of this annotation in the summary shards' split
  scene_objects: frozenset[str] | None = None  # movable object types of scene.object_poses

  @property
  def objects(self) -> frozenset[str]:
    """Every object type the plan or the low-level actions name."""
    out = {a for _, args in self.steps for a in args}
    for step in self.actions:
      out.update(step.split(" ")[1:])
    return frozenset(out)


def parse_pddl_text(text: str, field: str = "pddl") -> tuple[Step, ...]:
  """:func:`views.pddl_text` back into steps (``"PutObject apple fridge, ..."``)."""
  steps = []
  for part in text.split(", "):
    words = part.split(" ")
    if not words[0]:
      raise views.FieldError(field, f"expected 'Action arg ...' steps joined by ', ', got {text!r}")
    # real data: 24 train trajectories have a step such as CleanObject with args ['']
    if not all(words[1:]):
      raise views.FieldError(field, f"a {words[0]} step with an empty argument")
    steps.append((words[0], tuple(words[1:])))
  return tuple(steps)


def episode_from_example(example, source_index: int = -1, scene_objects=None) -> Episode:
  """An :class:`alfred.Example` (or a decoded shard record as a dict) as an :class:`Episode`."""
  get = (lambda k: example[k]) if isinstance(example, dict) else (lambda k: getattr(example, k))
  text = views.as_text
  actions = text(get("actions"))
  return Episode(
    example_id=text(get("example_id")),
    task=text(get("task")),
    steps=parse_pddl_text(text(get("pddl"))),
    actions=tuple(actions.split(", ")) if actions else (),
    high_descs=tuple(text(h) for h in get("high_descs")),
    pddl_in_train=bool(get("pddl_in_train")),
    source_index=source_index,
    scene_objects=None if scene_objects is None else frozenset(scene_objects),
  )


def scene_object_types(traj_data: dict) -> frozenset[str]:
  """Movable object types of ``scene.object_poses`` (``KeyChain_2197d4a8`` -> ``keychain``)."""
  poses = traj_data.get("scene", {}).get("object_poses")
  if not isinstance(poses, list):
    raise views.FieldError("scene.object_poses", "expected a list")
  out = set()
  for i, pose in enumerate(poses):
    name = pose.get("objectName") if isinstance(pose, dict) else None
    if not isinstance(name, str) or not name:
      raise views.FieldError(f"scene.object_poses[{i}].objectName", "expected a string")
    out.add(name.split("_", 1)[0].lower())
  return frozenset(out)


# ----------------------------------------------------------------------------- split statistics


@dataclasses.dataclass
class SplitStats:
  """What negatives are drawn from: frequencies over every episode of a split."""

  args: dict[str, list[tuple[tuple[str, ...], int]]]  # verb -> [(args, count)], sorted
  sentences: list[tuple[str, str, Step]]  # (task, sentence, its step), sorted
  movable: list[tuple[str, int]]  # movable object type -> episodes whose scene has it, sorted

  def __post_init__(self):
    self.sentence_steps: dict[str, set[Step]] = collections.defaultdict(set)
    for _, sentence, step in self.sentences:  # a sentence given for several steps
      self.sentence_steps[sentence].add(step)

  @classmethod
  def build(cls, episodes: Iterable[Episode]) -> SplitStats:
    args: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    sentences = set()
    movable: collections.Counter = collections.Counter()
    for ep in episodes:
      for action, a in ep.steps:
        args[action][a] += 1
      if len(ep.high_descs) == len(ep.steps):
        sentences.update((ep.task, s, st) for s, st in zip(ep.high_descs, ep.steps))
      if ep.scene_objects is not None:
        movable.update(ep.scene_objects)
    return cls(
      args={v: sorted(c.items()) for v, c in sorted(args.items())},
      sentences=sorted(sentences),
      movable=sorted(movable.items()),
    )


# ----------------------------------------------------------------------------- questions


@dataclasses.dataclass(frozen=True)
class QA:
  example_id: str
  task: str
  type: str
  question: str
  answer: str
  pddl_in_train: bool = False
  source_index: int = -1

  def to_json(self) -> dict:
    return dataclasses.asdict(self)


def episode_rng(seed: int, example_id: str) -> random.Random:
  digest = hashlib.sha256(f"{seed}:{example_id}".encode()).digest()
  return random.Random(int.from_bytes(digest[:8], "big"))


def _once(steps: Sequence[Step]) -> list[int]:
  counts = collections.Counter(steps)
  return [i for i, s in enumerate(steps) if counts[s] == 1]


def _weighted(rng: random.Random, pairs: Sequence[tuple[Any, int]]):
  if not pairs:
    return None
  return rng.choices([p for p, _ in pairs], weights=[w for _, w in pairs])[0]


def negative_step(step: Step, episode: Episode, stats: SplitStats, rng: random.Random):
  """The step's verb with arguments drawn by split frequency, none of them in the episode."""
  action, _ = step
  objects = episode.objects
  pool = [(a, n) for a, n in stats.args.get(action, ()) if not set(a) & objects]
  args = _weighted(rng, pool)
  return None if args is None else (action, args)


def _sample(rng: random.Random, items: Sequence, k: int) -> list:
  return list(items) if len(items) <= k else rng.sample(list(items), k)


class Skips(collections.Counter):
  """``(type, reason) -> count`` of questions a type could not ask of an episode."""


def generate(
  episode: Episode,
  stats: SplitStats,
  *,
  seed: int = 0,
  per_episode: dict[str, int] | None = None,
  skips: Skips | None = None,
) -> list[QA]:
  """The questions of one episode, in :data:`TYPES` order (see the module docstring)."""
  per = {**PER_EPISODE, **(per_episode or {})}
  skips = Skips() if skips is None else skips
  rng = episode_rng(seed, episode.example_id)
  steps = episode.steps
  for step in steps:
    step_text(step)  # an unknown action or arity fails the episode here, with its field
  step_set = set(steps)
  once = _once(steps)
  out: list[QA] = []

  def add(kind: str, question: str, answer: str) -> None:
    out.append(
      QA(episode.example_id, episode.task, kind, question, answer, episode.pddl_in_train,
         episode.source_index)
    )  # fmt: skip

  def skip(kind: str, reason: str) -> None:
    skips[(kind, reason)] += 1

  # did_step / did_or: true steps of the episode, negatives with the same verb
  distinct = sorted(step_set)
  for kind in ("did_step", "did_or"):
    made = 0
    for step in _sample(rng, distinct, len(distinct)):
      if made == per[kind]:
        break
      neg = negative_step(step, episode, stats, rng)
      if neg is None:
        continue
      made += 1
      if kind == "did_step":
        add(kind, f"did you {step_text(step)}?", "yes")
        add(kind, f"did you {step_text(neg)}?", "no")
      else:
        a, b = (step, neg) if rng.random() < 0.5 else (neg, step)
        add(kind, f"did you {step_text(a)} or {step_text(b)}?", step_text(step))
    if per[kind] and not made:
      skip(kind, "no negative step: every argument of the split occurs in the episode")

  # just before / just after a step that occurs once
  for kind, offset, word in (("step_before", -1, "before"), ("step_after", 1, "after")):
    where = [i for i in once if 0 <= i + offset < len(steps)]
    if not where:
      skip(kind, f"no step occurring once has a step {word} it")
    for i in _sample(rng, where, per[kind]):
      add(kind, f"what did you do just {word} you {step_text(steps[i])}?",
          step_text(steps[i + offset]))  # fmt: skip

  # the same with the annotator's sentence; did you {sentence}?
  matched = len(episode.high_descs) == len(steps)
  sentence_kinds = ("inst_before", "inst_after", "did_instruction")
  if not matched:
    for kind in sentence_kinds:
      skip(kind, "high_descs count differs from the plan's step count")
  else:
    clauses = [sentence_clause(s) for s in episode.high_descs]
    clause_counts = collections.Counter(clauses)  # a sentence given for two steps names neither
    for kind, offset, word in (("inst_before", -1, "before"), ("inst_after", 1, "after")):
      where = [
        i
        for i in once
        if 0 <= i + offset < len(steps) and clauses[i] and clause_counts[clauses[i]] == 1
      ]
      if not where:
        skip(kind, f"no step occurring once has a step {word} it")
      for i in _sample(rng, where, per[kind]):
        add(kind, f"what did you do just {word} this step: {clauses[i]}?",
            step_text(steps[i + offset]))  # fmt: skip
    objects = episode.objects
    made = 0
    for i in _sample(rng, [i for i, c in enumerate(clauses) if c], len(clauses)):
      if made == per["did_instruction"]:
        break
      neg = None
      for _ in range(20):  # rejection sampling from the split's (sentence, step) pool
        if not stats.sentences:
          break
        task, sentence, _ = stats.sentences[rng.randrange(len(stats.sentences))]
        named = stats.sentence_steps[sentence]  # every step the split gives this sentence for
        if task != episode.task and not any(st in step_set or set(st[1]) & objects for st in named):
          neg = sentence_clause(sentence)
          if neg:
            break
          neg = None
      if neg is None:
        continue
      made += 1
      add("did_instruction", f"did you {clauses[i]}?", "yes")
      add("did_instruction", f"did you {neg}?", "no")
    if per["did_instruction"] and not made:
      skip("did_instruction", "no sentence of another episode has a step absent from this one")

  # order of two steps that occur once
  pairs = [(i, j) for i in once for j in once if i < j]
  if not pairs:
    for kind in ("before_yn", "which_first"):
      skip(kind, "fewer than two steps occur once")
  else:
    for _ in range(per["before_yn"]):
      i, j = rng.choice(pairs)
      add("before_yn", f"did you {step_text(steps[i])} before you {step_text(steps[j])}?", "yes")
      i, j = rng.choice(pairs)
      add("before_yn", f"did you {step_text(steps[j])} before you {step_text(steps[i])}?", "no")
    for i, j in _sample(rng, pairs, per["which_first"]):
      a, b = (i, j) if rng.random() < 0.5 else (j, i)
      add("which_first", f"which did you do first, {step_text(steps[a])} or "
          f"{step_text(steps[b])}?", step_text(steps[i]))  # fmt: skip

  # counts
  verb_counts = collections.Counter(action for action, _ in steps)
  for verb in _sample(rng, ACTIONS, per["count_verb"]):
    add("count_verb", f"how many times did you {VERB_SOMETHING[verb]}?", str(verb_counts[verb]))
  object_counts = collections.Counter((action, args[0]) for action, args in steps)
  for action, obj in _sample(rng, sorted(object_counts), per["count_object"]):
    add("count_object", f"how many times did you {VERB_PHRASE[action]} {article(obj)}?",
        str(object_counts[(action, obj)]))  # fmt: skip

  # where did you put X?
  placed: dict[str, set[str]] = collections.defaultdict(set)
  for action, args in steps:
    if action == "PutObject":
      placed[args[0]].add(args[1])
  unique = sorted(o for o, r in placed.items() if len(r) == 1)
  if not unique:
    skip("where_put", "no object put" if not placed else "every object put on two receptacles")
  for obj in _sample(rng, unique, per["where_put"]):
    [recep] = placed[obj]
    add("where_put", f"where did you put the {obj}?", f"{preposition(recep)} the {recep}")

  # what did you slice / heat / cool / clean / toggle?
  applied: dict[str, set[str]] = collections.defaultdict(set)
  for action, args in steps:
    if action in WHAT_VERBS:
      applied[action].add(args[0])
  verbs = sorted(v for v, objs in applied.items() if len(objs) == 1)
  if not verbs:
    skip("what_verb", "no slice / heat / cool / clean / toggle step on a single object")
  for verb in _sample(rng, verbs, per["what_verb"]):
    [obj] = applied[verb]
    add("what_verb", f"what did you {VERB_PHRASE[verb]}?", f"the {obj}")

  # was there a X? (movable object types only; see the module docstring)
  if episode.scene_objects is None:
    skip("was_there", "no scene.object_poses (scene objects not read)")
  else:
    universe = {t for t, _ in stats.movable}
    objects = episode.objects  # once: it walks the whole plan and actions
    handled = sorted(
      t for t in objects & universe if not t.endswith("sliced")
    )  # a slice is made by the robot, never placed in the scene
    present = episode.scene_objects | objects
    absent = [(t, n) for t, n in stats.movable if t not in present]
    made = 0
    for obj in _sample(rng, handled, per["was_there"]):
      neg = _weighted(rng, absent)
      if neg is None:
        break
      made += 1
      add("was_there", f"was there {article(obj)}?", "yes")
      add("was_there", f"was there {article(neg)}?", "no")
    if per["was_there"] and not made:
      skip("was_there", "no handled movable object" if not handled else "no absent movable type")
  return out


def generate_split(
  episodes: Sequence[Episode],
  *,
  seed: int = 0,
  per_episode: dict[str, int] | None = None,
  stats: SplitStats | None = None,
) -> tuple[list[QA], list[dict], Skips]:
  """``(questions, rejected, skips)`` of a split's episodes.

  ``rejected``: one ``{example_id, field, reason}`` per episode with no question
  (a bad plan, or nothing to ask); ``skips``: per (type, reason), how many
  episodes a type asked nothing of.
  """
  stats = SplitStats.build(episodes) if stats is None else stats
  questions: list[QA] = []
  rejected: list[dict] = []
  skips = Skips()
  for ep in episodes:
    try:
      qas = generate(ep, stats, seed=seed, per_episode=per_episode, skips=skips)
    except views.FieldError as e:
      rejected.append({"example_id": ep.example_id, "field": e.field, "reason": e.reason})
      continue
    if not qas:
      rejected.append({"example_id": ep.example_id, "field": "", "reason": "no question"})
    questions.extend(qas)
  return questions, rejected, skips


def counts(questions: Iterable[QA]) -> dict[str, Any]:
  """Per-type counts, and the yes share of the yes/no questions."""
  by_type = collections.Counter(q.type for q in questions)
  yes_no = collections.Counter(q.answer for q in questions if q.type in YES_NO_TYPES)
  total = yes_no["yes"] + yes_no["no"]
  return {
    "questions": sum(by_type.values()),
    "by_type": {t: by_type[t] for t in TYPES},
    "yes": yes_no["yes"],
    "no": yes_no["no"],
    "yes_fraction": round(yes_no["yes"] / total, 6) if total else None,
  }


# ----------------------------------------------------------------------------- oracle


def answer_from_plan(episode: Episode, question: str, kind: str) -> str:
  """The rule-based oracle: a question's answer read off the episode's plan.

  It knows the question templates and reads the plan (plus, for ``was_there``,
  the objects of the low-level actions; for the sentence types, which sentence
  belongs to which step: the annotation's alignment, which a model reading PDDL
  or actions does not have). It never reads the stored answer. ``""`` when the
  question matches no template of ``kind``.
  """
  steps = episode.steps
  texts = [step_text(s) for s in steps]
  counts = collections.Counter(texts)
  once = [i for i, t in enumerate(texts) if counts[t] == 1]
  clauses = (
    [sentence_clause(s) for s in episode.high_descs]
    if len(episode.high_descs) == len(steps)
    else []
  )
  if kind == "did_step":
    return "yes" if question in {f"did you {t}?" for t in texts} else "no"
  if kind == "did_or":
    for t in texts:
      if question.startswith(f"did you {t} or ") or question.endswith(f" or {t}?"):
        return t
    return ""
  for word, offset in (("before", -1), ("after", 1)):
    if kind == f"step_{word}":
      for i in once:
        if question == f"what did you do just {word} you {texts[i]}?" and 0 <= i + offset < len(
          texts
        ):
          return texts[i + offset]
      return ""
    if kind == f"inst_{word}":
      for i, clause in enumerate(clauses):
        if (
          question == f"what did you do just {word} this step: {clause}?"
          and 0 <= i + offset < len(texts)
        ):
          return texts[i + offset]
      return ""
  if kind == "did_instruction":
    return "yes" if question in {f"did you {c}?" for c in clauses} else "no"
  if kind == "before_yn":
    for i in once:
      for j in once:
        if question == f"did you {texts[i]} before you {texts[j]}?":
          return "yes" if i < j else "no"
    return ""
  if kind == "which_first":
    for i in once:
      for j in once:
        if question == f"which did you do first, {texts[i]} or {texts[j]}?":
          return texts[min(i, j)]
    return ""
  if kind == "count_verb":
    for verb, phrase in VERB_SOMETHING.items():
      if question == f"how many times did you {phrase}?":
        return str(sum(action == verb for action, _ in steps))
    return ""
  if kind == "count_object":
    for action, args in steps:
      if question == f"how many times did you {VERB_PHRASE[action]} {article(args[0])}?":
        return str(sum(s[0] == action and s[1][0] == args[0] for s in steps))
    return ""
  if kind == "where_put":
    for action, args in steps:
      if action == "PutObject" and question == f"where did you put the {args[0]}?":
        return f"{preposition(args[1])} the {args[1]}"
    return ""
  if kind == "what_verb":
    for action, args in steps:
      if action in WHAT_VERBS and question == f"what did you {VERB_PHRASE[action]}?":
        return f"the {args[0]}"
    return ""
  if kind == "was_there":
    return "yes" if question in {f"was there {article(o)}?" for o in episode.objects} else "no"
  return ""
