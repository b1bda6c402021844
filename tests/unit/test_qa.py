"""Questions about past actions (alfsum_jax.data.qa) on hand-made episodes, and their scores.

Every expected question and answer below was written by hand from the episode's
plan following the templates of the module docstring, not produced by the code.
"""

from __future__ import annotations

import collections

import pytest

from alfsum_jax import qa_metrics
from alfsum_jax.data import qa, views

HEAT = qa.Episode(
  example_id="train/heat/trial_1/0",
  task="heat/trial_1",
  steps=(
    ("GotoLocation", ("countertop",)),
    ("PickupObject", ("egg",)),
    ("GotoLocation", ("microwave",)),
    ("HeatObject", ("egg",)),
    ("GotoLocation", ("sidetable",)),
    ("PutObject", ("egg", "sidetable")),
  ),
  actions=(
    "MoveAhead",
    "PickupObject egg",
    "OpenObject microwave",
    "PutObject egg microwave",
    "ToggleObjectOn microwave",
    "PickupObject egg",
    "PutObject egg sidetable",
  ),
  high_descs=(
    "Walk to the counter.",
    "Pick up the egg.",
    "Go to the microwave.",
    "Heat the egg in the microwave.",
    "Walk to the small table.",
    "Put the egg on the table.",
  ),
  scene_objects=frozenset({"egg", "apple", "mug"}),
)
LETTUCE = qa.Episode(
  example_id="train/wash/trial_2/0",
  task="wash/trial_2",
  steps=(
    ("GotoLocation", ("fridge",)),
    ("PickupObject", ("lettuce",)),
    ("GotoLocation", ("sinkbasin",)),
    ("PutObject", ("lettuce", "sinkbasin")),
  ),
  actions=("PickupObject lettuce", "PutObject lettuce sinkbasin"),
  high_descs=("Go to the fridge.", "Take the lettuce out.", "Go to the sink.", "Drop it in."),
  scene_objects=frozenset({"lettuce", "knife"}),
)
TWO_KEYS = qa.Episode(  # a pick-two plan: repeated steps are never asked about
  example_id="train/two/trial_3/1",
  task="two/trial_3",
  steps=(
    ("GotoLocation", ("sidetable",)),
    ("PickupObject", ("keychain",)),
    ("GotoLocation", ("sofa",)),
    ("PutObject", ("keychain", "sofa")),
    ("GotoLocation", ("keychain",)),
    ("PickupObject", ("keychain",)),
    ("GotoLocation", ("sofa",)),
    ("PutObject", ("keychain", "sofa")),
  ),
  actions=("PickupObject keychain", "PutObject keychain sofa"),
  high_descs=("Walk to the table.",) * 2 + ("x.",) * 6,  # one sentence for two steps
  scene_objects=frozenset({"keychain", "pillow"}),
)
ALL = {t: 20 for t in qa.TYPES}


def _stats(*episodes):
  return qa.SplitStats.build(episodes or (HEAT, LETTUCE, TWO_KEYS))


def _of(questions, kind):
  return {q.question: q.answer for q in questions if q.type == kind}


def test_step_text_puts_in_or_on():
  assert qa.step_text(("PutObject", ("apple", "fridge"))) == "put the apple in the fridge"
  assert (
    qa.step_text(("PutObject", ("soapbar", "bathtubbasin")))
    == "put the soapbar in the bathtubbasin"
  )
  assert qa.step_text(("PutObject", ("mug", "garbagecan"))) == "put the mug in the garbagecan"
  assert qa.step_text(("PutObject", ("apple", "diningtable"))) == "put the apple on the diningtable"
  assert qa.step_text(("PickupObject", ("apple",))) == "pick up the apple"
  assert qa.step_text(("ToggleObject", ("desklamp",))) == "toggle the desklamp"
  with pytest.raises(views.FieldError, match="plan.high_pddl.*unknown action 'FlyObject'"):
    qa.step_text(("FlyObject", ("apple",)))
  with pytest.raises(views.FieldError, match="PutObject expects 2 argument"):
    qa.step_text(("PutObject", ("apple",)))


def test_sentence_clause():
  assert qa.sentence_clause("Pick up the egg.. ") == "pick up the egg"
  assert qa.sentence_clause("Turn around, go to the sink!") == "turn around, go to the sink"


def test_did_step_negatives_keep_the_verb_and_leave_the_episode():
  questions = qa.generate(HEAT, _stats(), per_episode=ALL)
  asked = _of(questions, "did_step")
  yes = {q for q, a in asked.items() if a == "yes"}
  # HeatObject egg has no negative (the only heated object of the split is the egg)
  assert yes == {
    "did you go to the countertop?",
    "did you pick up the egg?",
    "did you go to the microwave?",
    "did you go to the sidetable?",
    "did you put the egg on the sidetable?",
  }
  no_list = [q.question for q in questions if q.type == "did_step" and q.answer == "no"]
  assert len(no_list) == 5  # one per yes question
  # the same verbs, with arguments of the other episodes (the egg, HEAT's, is never drawn)
  picks = [q for q in no_list if q.startswith("did you pick up")]
  puts = [q for q in no_list if q.startswith("did you put")]
  assert len(picks) == len(puts) == 1
  assert picks[0] in {"did you pick up the lettuce?", "did you pick up the keychain?"}
  assert puts[0] in {
    "did you put the lettuce in the sinkbasin?",
    "did you put the keychain on the sofa?",
  }
  gotos = [q for q in no_list if q.startswith("did you go to")]
  assert len(gotos) == 3
  assert set(gotos) <= {
    f"did you go to the {r}?" for r in ("fridge", "sinkbasin", "sofa", "keychain")
  }


def test_did_or_answers_the_true_step():
  for q in qa.generate(HEAT, _stats(), per_episode=ALL):
    if q.type == "did_or":
      true_step = q.answer
      assert true_step in {qa.step_text(s) for s in HEAT.steps}
      a, b = q.question[len("did you ") : -1].split(" or ")
      assert true_step in (a, b)
      other = b if a == true_step else a
      assert other not in {qa.step_text(s) for s in HEAT.steps}


def test_just_before_and_after():
  questions = qa.generate(HEAT, _stats(), per_episode=ALL)
  assert _of(questions, "step_before") == {
    "what did you do just before you pick up the egg?": "go to the countertop",
    "what did you do just before you go to the microwave?": "pick up the egg",
    "what did you do just before you heat the egg?": "go to the microwave",
    "what did you do just before you go to the sidetable?": "heat the egg",
    "what did you do just before you put the egg on the sidetable?": "go to the sidetable",
  }
  assert _of(questions, "step_after")["what did you do just after you go to the countertop?"] == (
    "pick up the egg"
  )
  assert len(_of(questions, "step_after")) == 5
  assert _of(questions, "inst_before") == {
    "what did you do just before this step: pick up the egg?": "go to the countertop",
    "what did you do just before this step: go to the microwave?": "pick up the egg",
    "what did you do just before this step: heat the egg in the microwave?": "go to the microwave",
    "what did you do just before this step: walk to the small table?": "heat the egg",
    "what did you do just before this step: put the egg on the table?": "go to the sidetable",
  }
  assert _of(questions, "inst_after")[
    "what did you do just after this step: walk to the counter?"
  ] == ("pick up the egg")


def test_repeated_steps_and_sentences_are_left_out():
  skips = qa.Skips()
  questions = qa.generate(TWO_KEYS, _stats(), per_episode=ALL, skips=skips)
  # steps occurring once: go to the sidetable (0), go to the keychain (4)
  assert _of(questions, "step_before") == {
    "what did you do just before you go to the keychain?": "put the keychain on the sofa"
  }
  assert _of(questions, "step_after") == {
    "what did you do just after you go to the sidetable?": "pick up the keychain",
    "what did you do just after you go to the keychain?": "pick up the keychain",
  }
  # sentence 0 is also sentence 1, the others are all "x": no sentence names one step
  assert _of(questions, "inst_before") == {} and _of(questions, "inst_after") == {}
  assert skips[("inst_before", "no step occurring once has a step before it")] == 1
  assert _of(questions, "before_yn") == {
    "did you go to the sidetable before you go to the keychain?": "yes",
    "did you go to the keychain before you go to the sidetable?": "no",
  }
  assert set(_of(questions, "which_first").values()) == {"go to the sidetable"}
  assert _of(questions, "where_put") == {"where did you put the keychain?": "on the sofa"}
  counts = _of(questions, "count_object")
  assert counts["how many times did you pick up a keychain?"] == "2"
  assert counts["how many times did you go to a sofa?"] == "2"
  assert counts["how many times did you go to a sidetable?"] == "1"


def test_instructions_yes_and_other_episodes_no():
  questions = qa.generate(HEAT, _stats(), per_episode=ALL)
  asked = [(q.question, q.answer) for q in questions if q.type == "did_instruction"]
  yes = [q for q, a in asked if a == "yes"]
  no = [q for q, a in asked if a == "no"]
  assert set(yes) == {f"did you {qa.sentence_clause(s)}?" for s in HEAT.high_descs}
  # drawn from LETTUCE's and TWO_KEYS's sentences whose step and objects are not HEAT's
  own = {f"did you {qa.sentence_clause(s)}?" for s in HEAT.high_descs}
  assert len(no) == len(yes) == 6 and not set(no) & own
  others = {f"did you {qa.sentence_clause(s)}?" for s in LETTUCE.high_descs + TWO_KEYS.high_descs}
  assert set(no) <= others
  assert "did you walk to the table?" not in no  # go to the sidetable: an object of HEAT


def test_counts_where_and_what():
  questions = qa.generate(HEAT, _stats(), per_episode=ALL)
  assert _of(questions, "count_verb") == {
    "how many times did you go somewhere?": "3",
    "how many times did you pick something up?": "1",
    "how many times did you put something down?": "1",
    "how many times did you slice something?": "0",
    "how many times did you heat something?": "1",
    "how many times did you cool something?": "0",
    "how many times did you clean something?": "0",
    "how many times did you toggle something?": "0",
  }
  assert _of(questions, "count_object")["how many times did you pick up an egg?"] == "1"
  assert _of(questions, "where_put") == {"where did you put the egg?": "on the sidetable"}
  assert _of(questions, "what_verb") == {"what did you heat?": "the egg"}


def test_ambiguous_where_and_what_are_skipped():
  ep = qa.Episode(
    "train/x/0",
    "x",
    (
      ("PickupObject", ("apple",)),
      ("SliceObject", ("apple",)),
      ("SliceObject", ("bread",)),
      ("PutObject", ("apple", "fridge")),
      ("PutObject", ("apple", "countertop")),
    ),
  )
  skips = qa.Skips()
  questions = qa.generate(ep, _stats(ep), per_episode=ALL, skips=skips)
  assert not _of(questions, "where_put") and not _of(questions, "what_verb")
  assert skips[("where_put", "every object put on two receptacles")] == 1
  assert (
    skips[("what_verb", "no slice / heat / cool / clean / toggle step on a single object")] == 1
  )
  assert skips[("was_there", "no scene.object_poses (scene objects not read)")] == 1
  assert skips[("inst_before", "high_descs count differs from the plan's step count")] == 1


def test_was_there_only_movable_types():
  questions = qa.generate(HEAT, _stats(), per_episode=ALL)
  asked = _of(questions, "was_there")
  # the only movable type HEAT handled is the egg; "no": movable types of the split absent
  # from HEAT's scene {egg, apple, mug}: lettuce, knife, keychain, pillow
  assert asked.pop("was there an egg?") == "yes"
  assert len(asked) == 1
  [(question, answer)] = asked.items()
  assert answer == "no"
  assert question in {
    f"was there {qa.article(o)}?" for o in ("lettuce", "knife", "keychain", "pillow")
  }


def test_deterministic_and_seeded():
  a = qa.generate(HEAT, _stats(HEAT, LETTUCE, TWO_KEYS), seed=3, per_episode=ALL)
  b = qa.generate(HEAT, _stats(TWO_KEYS, LETTUCE, HEAT), seed=3, per_episode=ALL)  # order free
  assert a == b
  seeds = {tuple(q.question for q in qa.generate(HEAT, _stats(), seed=s)) for s in range(6)}
  assert len(seeds) > 1


def test_split_balance_rejections_and_counts():
  bad = qa.Episode("train/bad/0", "bad", (("FlyObject", ("apple",)),))
  questions, rejected, skips = qa.generate_split([HEAT, LETTUCE, TWO_KEYS, bad])
  assert rejected == [
    {
      "example_id": "train/bad/0",
      "field": "plan.high_pddl",
      "reason": f"unknown action 'FlyObject' (expected {qa.ACTIONS})",
    }
  ]
  c = qa.counts(questions)
  assert c["yes_fraction"] == 0.5 and c["yes"] == c["no"] > 0
  assert c["questions"] == len(questions) == sum(c["by_type"].values())
  assert all(q.type in qa.TYPES for q in questions)
  by_type = collections.Counter(q.type for q in questions)
  assert by_type["did_step"] == 6  # one (yes, no) pair of each of the three episodes


def test_parse_pddl_text_rejects_an_empty_argument():
  assert qa.parse_pddl_text("GotoLocation sofa, PutObject apple sofa") == (
    ("GotoLocation", ("sofa",)),
    ("PutObject", ("apple", "sofa")),
  )
  with pytest.raises(views.FieldError, match="a CleanObject step with an empty argument"):
    qa.parse_pddl_text("GotoLocation sofa, CleanObject , PutObject apple sofa")


def test_oracle_answers_every_generated_question():
  stats = _stats()
  for ep in (HEAT, LETTUCE, TWO_KEYS):
    for q in qa.generate(ep, stats, per_episode=ALL):
      assert qa.answer_from_plan(ep, q.question, q.type) == q.answer, q
  assert qa.answer_from_plan(HEAT, "did you fly?", "which_first") == ""


# ----------------------------------------------------------------------------- metrics


def test_normalisation_em_and_f1():
  assert qa_metrics.normalize_answer("The  Apple!") == "apple"
  assert qa_metrics.normalize_answer("an egg, then a mug.") == "egg then mug"
  assert qa_metrics.exact_match("the apple", "Apple.") == 1.0
  assert qa_metrics.exact_match("apple", "egg") == 0.0
  # put apple in fridge vs put egg in fridge: 3 common of 4 and 4 -> P = R = F1 = 0.75
  assert qa_metrics.token_f1("put the apple in the fridge", "put the egg in the fridge") == 0.75
  # "on the sofa" vs "sofa": P = 1/2, R = 1 -> F1 = 2/3
  assert qa_metrics.token_f1("on the sofa", "sofa") == pytest.approx(2 / 3)
  assert qa_metrics.token_f1("the", "a") == 1.0  # both empty once normalised
  assert qa_metrics.token_f1("yes", "no") == 0.0


def test_score_per_type():
  rows = [
    {"type": "did_step", "reference": "yes", "prediction": "Yes."},
    {"type": "did_step", "reference": "no", "prediction": "yes"},
    {"type": "where_put", "reference": "on the sofa", "prediction": "sofa"},
    {"type": "summary", "reference": "x", "prediction": "y"},
  ]
  s = qa_metrics.score(rows)
  assert s["qa/em/did_step"] == 0.5 and s["qa/f1/did_step"] == 0.5
  assert s["qa/em/where_put"] == 0.0 and s["qa/f1/where_put"] == pytest.approx(2 / 3)
  assert s["qa/count"] == 3 and s["qa/em"] == pytest.approx(1 / 3)
  assert s["qa/f1"] == pytest.approx((1 + 0 + 2 / 3) / 3)
  assert "qa/em/summary" not in s


def test_majority_and_oracle_baselines():
  train = [
    {"type": "count_verb", "answer": "1"},
    {"type": "count_verb", "answer": "1"},
    {"type": "count_verb", "answer": "0"},
    {"type": "did_step", "answer": "yes"},
    {"type": "did_step", "answer": "no"},  # tie: alphabetically first
  ]
  assert qa_metrics.majority_answers(train) == {"count_verb": "1", "did_step": "no"}
  rows = [
    {"example_id": HEAT.example_id, "type": "count_verb",
     "question": "how many times did you go somewhere?", "answer": "3"},
    {"example_id": HEAT.example_id, "type": "did_step",
     "question": "did you pick up the egg?", "answer": "yes"},
  ]  # fmt: skip
  result = qa_metrics.baselines(train, rows, {HEAT.example_id: HEAT})
  assert result["majority"]["em"] == 0.0  # "1" for 3, "no" for yes
  assert result["oracle"]["em"] == 1.0 and result["oracle"]["count/did_step"] == 1


def test_type_table():
  rows = [
    {"type": "did_step", "reference": "yes", "prediction": "yes"},
    {"type": "where_put", "reference": "on the sofa", "prediction": "sofa"},
  ]
  lines = qa_metrics.type_table(qa_metrics.score(rows)).splitlines()
  assert lines[2:] == [
    "| all | 2 | 50.0 | 83.3 |",
    "| did_step | 1 | 100.0 | 100.0 |",
    "| where_put | 1 | 0.0 | 66.7 |",
  ]
