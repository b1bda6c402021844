"""The train-trajectory index (alfsum_jax.retrieval) and MBR decoding with retrieved hypotheses
(evaluation.choose_candidates), on hand-made trajectories with hand-computed choices."""

from __future__ import annotations

import collections
import functools
import json
import types

import ml_collections
import numpy as np
import pytest

from alfsum_jax import baselines, decoding, evaluation, retrieval
from alfsum_jax import metrics as metrics_lib
from alfsum_jax.contract import EOS_ID
from alfsum_jax.data import mixture, tokenizers, views


def test_bag_and_overlap_by_hand():
  assert retrieval.bag("GotoLocation desk, PutObject book desk") == collections.Counter(
    {"GotoLocation": 1, "desk": 2, "PutObject": 1, "book": 1}
  )
  a, b = collections.Counter(a=2, b=1), collections.Counter(a=1, c=1)
  assert retrieval.overlap(a, b) == 1 / 4  # min counts 1; max counts a 2, b 1, c 1
  assert retrieval.overlap(a, a) == 1.0
  assert retrieval.overlap(collections.Counter(), collections.Counter()) == 0.0


def test_action_logs_are_indexed_by_their_interactions():
  log = "LookDown, MoveAhead x11, RotateLeft, MoveAhead x4, PickupObject apple"
  assert retrieval.bag(log) == collections.Counter({"PickupObject": 1, "apple": 1})
  # a log that walks the same way but picks up a mug shares 7 of 9 words with navigation
  # counted, 1 of 3 without; one that picks up the apple after another walk: 3 of 9, 2 of 2
  walk_log = "LookDown, MoveAhead x11, RotateLeft, MoveAhead x4, PickupObject mug"
  apple_log = "MoveAhead x2, PickupObject apple"
  walk, apple = _traj("walk", walk_log, "a"), _traj("apple", apple_log, "b")
  assert retrieval.TrainIndex([walk, apple]).nearest(log, 1)[0].task == "apple"
  assert retrieval.overlap(retrieval.bag(log), walk.words) == 1 / 3
  # navigation=True (the baselines' --navigation): every word counts, the walk wins
  assert sum(retrieval.bag(log, navigation=True).values()) == 8
  counted = [
    retrieval.Trajectory(t.task, retrieval.bag(plan, navigation=True), t.targets)
    for t, plan in ((walk, walk_log), (apple, apple_log))
  ]
  index = retrieval.TrainIndex(counted, navigation=True)
  assert index.nearest(log, 1)[0].task == "walk"


def _traj(task, plan, *targets):
  return retrieval.Trajectory(task, retrieval.bag(plan), targets)


TABLE = _traj("t0", "PutObject knife table", "put a knife on a table", "place the knife on a table")
DESK = _traj("t1", "PutObject knife desk", "put a knife on a desk", "put a knife on a table")
TWIN = _traj("t2", "PutObject knife desk", "a twin of t1")  # same words as t1: ties go to t1


def test_nearest_ranks_by_overlap_with_ties_in_record_order():
  index = retrieval.TrainIndex([TWIN, TABLE, DESK], name="hand")
  assert [t.task for t in index.nearest("GotoLocation desk, PutObject knife desk", 3)] == [
    "t2",
    "t1",
    "t0",
  ]  # t2 and t1 tie (3/5 each): record order; t0 shares 2 of 6
  index = retrieval.TrainIndex([TABLE, DESK, TWIN])
  assert [t.task for t in index.nearest("PutObject knife desk", 2)] == ["t1", "t2"]
  # distinct targets, nearest first: t1's second target is t0's first
  assert index.targets("PutObject knife desk", 3) == [
    "put a knife on a desk",
    "put a knife on a table",
    "a twin of t1",
    "place the knife on a table",
  ]
  with pytest.raises(ValueError, match="k must be >= 1, got 0"):
    index.nearest("PutObject", 0)
  with pytest.raises(ValueError, match="retrieval index empty: no trajectories"):
    retrieval.TrainIndex([], name="empty")


def test_consensus_is_the_most_central_annotation_of_the_nearest():
  index = retrieval.TrainIndex([TABLE, DESK])
  # t1 then t0: 'put a knife on a desk', 'put a knife on a table', 'place the knife on a table';
  # mean ROUGE-L F1 against the other two: (5/6 + 3/6) / 2, (5/6 + 4/6) / 2, (3/6 + 4/6) / 2
  assert baselines.consensus(index, "PutObject knife desk", 2) == "put a knife on a table"
  assert baselines.consensus(index, "PutObject knife desk", 1) == "put a knife on a desk"  # tie


SAMPLES = ["put a knife on the bed", "put a knife on the bed", "put the knife in the bed"]


def _fake(monkeypatch, trajectories, task="summary", source_view="pddl", opened=None):
  tok = tokenizers.WordTokenizer.build(SAMPLES + [t for traj in trajectories for t in traj.targets])

  def train_index(*views, retrieval):
    if opened is not None:
      opened.append(retrieval)
    return retrieval_lib.TrainIndex(list(trajectories))

  retrieval_lib = retrieval
  monkeypatch.setattr(retrieval, "train_index", train_index)
  spec = types.SimpleNamespace(
    task=task, source_view=source_view, target_view="summary", retrieval="words"
  )
  config = ml_collections.ConfigDict({"data": {"data_dir": "unused"}})
  return types.SimpleNamespace(target_tok=tok, spec=spec, config=config)


def _candidates(tok, texts, length):
  rows = []
  for t in texts:
    ids = [*tok.encode(t), EOS_ID]
    rows.append(ids + [0] * (length - len(ids)))
  return np.asarray([rows], np.int32)  # 1 x C x T


def _choose(exp, settings, length=10, query="GotoLocation table, PutObject knife table"):
  tokens = _candidates(exp.target_tok, [SAMPLES[0], *SAMPLES], length)  # output, 3 samples
  out, origins = evaluation.choose_candidates(exp, tokens, settings, [query])
  return exp.target_tok.decode(out[0]), origins[0]


def test_mbr_over_retrieved_references_keeps_the_consensus_of_similar_plans(monkeypatch):
  exp = _fake(monkeypatch, [TABLE, DESK])
  mbr = decoding.DecodeSettings(max_len=10, mbr_samples=3)
  # against the samples, the output (equal to two of them) wins
  assert _choose(exp, mbr) == ("put a knife on the bed", "output")
  assert _choose(exp, decoding.DecodeSettings(max_len=10, mbr_samples=3, retrieved=1)) == (
    "put a knife on the bed",
    "output",
  )
  # against t0's two annotations: each annotation scores ROUGE-L F1 4/6 against the other,
  # the output 4/6 and 2/6 (mean 1/2), the third sample 2/6 and 2/6: the first annotation,
  # a retrieved text, is kept
  settings = decoding.DecodeSettings(
    max_len=10, mbr_samples=3, retrieved=1, mbr_references="retrieved"
  )
  assert _choose(exp, settings) == ("put a knife on a table", "retrieved")
  # a row without an input text (padding) gets no retrieved texts: the samples decide
  tokens = _candidates(exp.target_tok, [SAMPLES[0], *SAMPLES], 10)
  _, origins = evaluation.choose_candidates(exp, tokens, settings, [""])
  assert origins == ["output"]
  with pytest.raises(ValueError, match="1 rows need their input texts, got none"):
    evaluation.choose_candidates(exp, tokens, settings)


def test_mbr_against_both_weighs_the_samples_by_the_sample_weight(monkeypatch):
  exp = _fake(monkeypatch, [TABLE, DESK])

  # ROUGE-L F1 by hand: the output 'put a knife on the bed' against the samples 1, 1, 4/6 (mean
  # 8/9) and t0's annotations 4/6, 2/6 (mean 1/2); the first annotation against the samples 4/6,
  # 4/6, 2/6 (5/9) and the other annotation 4/6. Share w on the samples: the output scores
  # 8w/9 + (1 - w)/2, the annotation (5w/9 + (1 - w)/3) / (w + (1 - w)/2)
  def both(w):
    return decoding.DecodeSettings(
      max_len=10, mbr_samples=3, retrieved=1, mbr_references="both", mbr_sample_weight=w
    )

  assert _choose(exp, both(0.5)) == ("put a knife on the bed", "output")  # .694 vs .593
  assert _choose(exp, both(0.2)) == ("put a knife on a table", "retrieved")  # .578 vs .630
  assert _choose(exp, both(0.0)) == ("put a knife on a table", "retrieved")  # as 'retrieved'
  assert both(0.2).tag.endswith("_ret1_vsboth_sw0.2") and both(0.5).tag.endswith("_vsboth")
  with pytest.raises(ValueError, match="mbr_sample_weight 1.5: expected a share in"):
    both(1.5)
  with pytest.raises(ValueError, match="mbr_sample_weight 0.2 is read only with decode.mbr_ref"):
    decoding.DecodeSettings(
      max_len=10, mbr_samples=3, retrieved=1, mbr_references="retrieved", mbr_sample_weight=0.2
    )


def test_retrieved_texts_longer_than_the_decode_length_are_not_candidates(monkeypatch):
  long = "put a knife on a table put a knife on a table"  # 13 tokens with EOS
  short = "put a knife on a table"
  exp = _fake(monkeypatch, [_traj("t0", "PutObject knife table", long, short)])
  settings = decoding.DecodeSettings(
    max_len=10, mbr_samples=3, retrieved=1, mbr_references="retrieved"
  )
  # 10 tokens: the short text is the only reference; it cannot score against itself, the
  # output scores 4/6 (LCS 'put a knife on'): the output is kept
  assert _choose(exp, settings, length=10) == ("put a knife on the bed", "output")
  # 14 tokens: both are candidates and references; each scores 2/3 against the other (the
  # short one is the long one's first half), the output (4/9 + 4/6) / 2: the first is kept
  assert _choose(exp, settings, length=14) == (long, "retrieved")


@pytest.mark.parametrize(
  "task, view, rows",
  [("stepwise", "source", ()), ("mixture", "prompt", mixture.ROWS[:2]), ("summary", None, ())],
)
def test_retrieval_needs_a_text_row(monkeypatch, task, view, rows):
  exp = _fake(monkeypatch, [TABLE], task=task, source_view=view)
  exp.spec.mixture_rows = rows
  settings = decoding.DecodeSettings(max_len=10, mbr_samples=3, retrieved=1)
  with pytest.raises(ValueError, match=rf"need a text row .* this run has task '{task}'"):
    evaluation.check_retrieval(exp, settings)
  evaluation.check_retrieval(exp, decoding.DecodeSettings(max_len=10, mbr_samples=3))


def test_one_row_of_a_multitask_model_retrieves_by_its_own_views():
  spec = types.SimpleNamespace(
    task=mixture.MIXTURE, source_view=mixture.SOURCE_VIEW, mixture_rows=("actions_compact:summary",)
  )
  assert evaluation.retrieval_views(spec) == ("actions_compact", "summary")
  record = {mixture.SOURCE_VIEW: mixture.prompt("summary", "PickupObject knife").encode()}
  assert evaluation.retrieval_query(spec, record) == "PickupObject knife"
  with pytest.raises(ValueError, match="expected it to start 'what did you do '"):
    mixture.unprompt("summary", "PickupObject knife")
  plain = types.SimpleNamespace(task="summary", source_view="pddl", target_view="summary")
  assert evaluation.retrieval_views(plain) == ("pddl", "summary")
  assert evaluation.retrieval_query(plain, {"pddl": b"GotoLocation desk"}) == "GotoLocation desk"


def test_bag_index_overlaps_are_the_loops_to_the_bit_and_its_order_keeps_ties_in_row_order():
  rng = np.random.default_rng(0)
  words = ["put", "knife", "table", "apple", "fridge", "x3"]
  bags = [collections.Counter(rng.choice(words, size=rng.integers(0, 6))) for _ in range(200)]
  index = views.BagIndex(bags)
  for query in bags[:40] + [collections.Counter(), collections.Counter(["sofa", "put"])]:
    want = [views.overlap(query, b) for b in bags]
    got = index.overlaps(query)
    assert got.dtype == np.float64 and list(got) == want  # equal floats, not close ones
    order = sorted(range(len(bags)), key=lambda i: -want[i])  # stable: ties in row order
    assert list(index.nearest(query, 7)) == order[:7]
    skip = np.arange(len(bags)) % 3 == 0  # rows never found, the rest in the same order
    assert list(index.nearest(query, 7, skip)) == [i for i in order if i % 3][:7]
  assert list(index.nearest(bags[0], 500, np.arange(len(bags)) > 4)) == sorted(
    range(5), key=lambda i: -views.overlap(bags[0], bags[i])
  )  # fewer than k left
  assert len({float(x) for x in index.overlaps(bags[0])}) < len(bags) / 4  # ties were tested


# ------------------------------------------------------------------ retrieval="steps_idf"


def test_steps_idf_keys_are_the_words_and_each_whole_step():
  plan = "GotoLocation desk, PutObject book desk"
  assert views.retrieval_bag(plan) == retrieval.bag(plan)  # words: the bag alone
  assert views.retrieval_bag(plan, "steps_idf") == retrieval.bag(plan) + collections.Counter(
    {"step:GotoLocation_desk": 1, "step:PutObject_book_desk": 1}
  )
  log = "MoveAhead x11, PickupObject apple, MoveAhead x11"
  assert views.retrieval_bag(log, "steps_idf") == collections.Counter(
    {"PickupObject": 1, "apple": 1, "step:PickupObject_apple": 1}
  )  # navigation steps are no keys, whole or in words
  with_walks = views.retrieval_bag(log, "steps_idf", navigation=True)
  assert with_walks["step:MoveAhead_x11"] == 2 and with_walks["MoveAhead"] == 2
  with pytest.raises(
    ValueError, match=r"retrieval: expected one of \('words', 'steps_idf'\), got 'bm25'"
  ):
    views.retrieval_bag(plan, "bm25")


def test_weighted_bag_index_overlaps_by_hand():
  # 3 rows: 'a' in all (idf log 1 = 0), 'b' and 'c' in one each (idf log 3)
  bags = [collections.Counter(a=1, b=1), collections.Counter(a=1, c=1), collections.Counter(a=1)]
  index = views.BagIndex(bags, weighted=True)
  assert list(index.overlaps(collections.Counter(a=1, b=1))) == [1.0, 0.0, 0.0]
  # 'z' is in no row (weight log 3 per count): row 0 shares b, log 3 of a union of 3 log 3
  got = index.overlaps(collections.Counter(b=1, z=2))
  assert got[0] == pytest.approx(1 / 3) and list(got[1:]) == [0.0, 0.0]
  assert list(index.overlaps(collections.Counter())) == [0.0, 0.0, 0.0]
  assert list(index.nearest(collections.Counter(a=1, c=1), 2)) == [1, 0]  # ties in row order
  # unweighted, 'a' alone makes every row alike
  assert list(views.BagIndex(bags).overlaps(collections.Counter(a=1, c=1))) == [1 / 3, 1, 1 / 2]


PLANS = {
  "mug": "GotoLocation countertop, PickupObject mug, GotoLocation countertop, PutObject mug countertop",
  "bowl": "GotoLocation countertop, PickupObject bowl, GotoLocation shelf, PutObject bowl shelf",
  "cup": "GotoLocation countertop, PickupObject cup, GotoLocation sinkbasin, PutObject cup sinkbasin",
  "apple": "GotoLocation fridge, PickupObject apple, GotoLocation diningtable, PutObject apple "
  "diningtable",
}
APPLE_ON_COUNTER = (
  "GotoLocation countertop, PickupObject apple, GotoLocation countertop, PutObject apple countertop"
)


def test_steps_idf_finds_the_same_object_where_words_find_the_same_counter():
  def index(by):
    trajectories = [
      retrieval.Trajectory(task, views.retrieval_bag(plan, by), (f"a {task}",))
      for task, plan in PLANS.items()
    ]
    return retrieval.TrainIndex(trajectories, retrieval=by)

  # words: the mug plan shares 7 of 11 words (every countertop); the apple plan 5 of 10
  words = index("words").neighbours(APPLE_ON_COUNTER, 2)
  assert [(t.task, s) for t, s in words] == [("mug", 7 / 11), ("apple", 5 / 10)]
  # steps_idf: 'countertop' is in 3 of 4 plans, 'apple' and its pick-up step in one
  assert [t.task for t in index("steps_idf").nearest(APPLE_ON_COUNTER, 4)] == [
    "apple", "mug", "bowl", "cup",
  ]  # fmt: skip
  with pytest.raises(ValueError, match="retrieval: expected one of"):
    retrieval.TrainIndex(list(index("words").trajectories), retrieval="tfidf")


def test_weighted_targets_weigh_each_annotation_by_its_nearest_holders_overlap():
  index = retrieval.TrainIndex([TABLE, DESK])
  query = "GotoLocation table, PutObject knife table"  # t0 shares 3 of 5 words, t1 2 of 6
  assert index.weighted_targets(query, 2) == {
    "put a knife on a table": 1.0, "place the knife on a table": 1.0, "put a knife on a desk": 1.0,
  }  # fmt: skip
  got = index.weighted_targets(query, 2, sharpness=2)
  assert list(got) == index.targets(query, 2)  # the same texts, nearest first
  assert got == pytest.approx(
    {
      "put a knife on a table": 0.36,
      "place the knife on a table": 0.36,
      "put a knife on a desk": 1 / 9,
    }
  )  # t1's 'put a knife on a table' is t0's already: it keeps t0's weight
  with pytest.raises(ValueError, match="sharpness must be >= 0, got -1"):
    index.weighted_targets(query, 2, sharpness=-1)


def test_mbr_weighs_retrieved_references_by_sharpness_and_retrieves_as_told(monkeypatch):
  opened = []
  exp = _fake(monkeypatch, [TABLE, DESK], opened=opened)
  seen = []
  choose = metrics_lib.mbr_choose
  monkeypatch.setattr(
    metrics_lib,
    "mbr_choose",
    lambda t, n, u, w, bonus=None, cache=None: (
      seen.append((list(t), n, w)) or choose(t, n, u, w, bonus, cache)
    ),
  )

  def settings(**kw):
    return decoding.DecodeSettings(
      max_len=10, mbr_samples=3, retrieved=2, mbr_references="both", mbr_sample_weight=0.2, **kw
    )

  _choose(exp, settings())
  texts, n, weights = seen[-1]
  assert n == 6 and texts[4:] == index_targets()  # 3 samples, then the 3 annotations
  assert weights == [0.2 / 3] * 3 + [0.8 / 3] * 3  # alike: as before sharpness existed
  _choose(exp, settings(retrieved_sharpness=2.0, retrieval="steps_idf"))
  _, _, weights = seen[-1]
  total = 0.36 + 0.36 + 1 / 9
  assert weights == pytest.approx([0.2 / 3] * 3 + [0.8 * x / total for x in (0.36, 0.36, 1 / 9)])
  assert opened == ["words", "steps_idf"]  # the run's data.retrieval, then the decode's own
  exp.spec.retrieval = "steps_idf"
  _choose(exp, settings())
  assert opened[-1] == "steps_idf"
  # retrieved only: the weights alone, normalised
  _choose(exp, decoding.DecodeSettings(
    max_len=10, mbr_samples=3, retrieved=2, mbr_references="retrieved", retrieved_sharpness=2.0
  ))  # fmt: skip
  _, n, weights = seen[-1]
  assert n == 3 and weights == pytest.approx([x / total for x in (0.36, 0.36, 1 / 9)])
  assert settings(retrieved_sharpness=4.0, retrieval="steps_idf").tag.endswith(
    "_ret2_vsboth_sw0.2_bysteps_idf_sh4"
  )


def test_mbr_likelihood_lets_the_model_judge_its_own_and_the_retrieved_candidates(monkeypatch):
  exp = _fake(monkeypatch, [TABLE, DESK])
  seen = []

  def scorer(pool_BxCxT, favourite):
    """log p 0 for the favourite candidate, -10 per token for any other."""
    seen.append(pool_BxCxT)
    texts = [exp.target_tok.decode(c) for c in pool_BxCxT[0]]
    lengths = (pool_BxCxT != 0).sum(-1)
    return np.where([[t == favourite for t in texts]], 0.0, -10.0 * lengths), lengths

  def settings(lam):
    return decoding.DecodeSettings(
      max_len=10, mbr_samples=3, retrieved=1, mbr_references="retrieved", mbr_likelihood=lam
    )

  query = ["GotoLocation table, PutObject knife table"]
  tokens = _candidates(exp.target_tok, [SAMPLES[0], *SAMPLES], 10)
  # without the model's judgement the first of t0's annotations wins (the test above)
  assert _choose(exp, settings(0.0)) == ("put a knife on a table", "retrieved")
  # the model finds the third sample far likelier than anything else: with weight 1 it is kept
  third = functools.partial(scorer, favourite="put the knife in the bed")
  out, origins = evaluation.choose_candidates(exp, tokens, settings(1.0), query, scorer=third)
  assert (exp.target_tok.decode(out[0]), origins) == ("put the knife in the bed", ["sample"])
  # the scorer saw each distinct candidate once (the output and the first two samples are one
  # text): 4, padded to 16 with PAD, cut to 8 tokens (the longest has 7 with its EOS)
  (pool,) = seen
  assert pool.shape == (1, 16, 8) and (pool[0, 4:] == 0).all() and (pool[0, :4] != 0).any(-1).all()
  texts = [exp.target_tok.decode(c) for c in pool[0, :4]]
  assert texts == [SAMPLES[0], SAMPLES[2], "put a knife on a table", "place the knife on a table"]
  # a weight small against the utilities' differences leaves the choice to them
  out, _ = evaluation.choose_candidates(exp, tokens, settings(1e-4), query, scorer=third)
  assert exp.target_tok.decode(out[0]) == "put a knife on a table"
  with pytest.raises(ValueError, match="mbr_likelihood 1.0: the candidates need the model's"):
    evaluation.choose_candidates(exp, tokens, settings(1.0), query)


def index_targets():
  return retrieval.TrainIndex([TABLE, DESK]).targets("GotoLocation table, PutObject knife table", 2)


def test_decode_settings_refuse_a_sharpness_or_retrieval_they_cannot_use():
  with pytest.raises(ValueError, match="retrieved_sharpness 2.0: expected 0, or a power > 0 with"):
    decoding.DecodeSettings(max_len=10, mbr_samples=3, retrieved=2, retrieved_sharpness=2.0)
  with pytest.raises(ValueError, match="retrieved_sharpness -1.0"):
    decoding.DecodeSettings(
      max_len=10, mbr_samples=3, retrieved=2, mbr_references="both", retrieved_sharpness=-1.0
    )
  with pytest.raises(ValueError, match="decode.retrieval 'bm25': expected '' .* or one of"):
    decoding.DecodeSettings(max_len=10, mbr_samples=3, retrieved=2, retrieval="bm25")


def test_a_run_trained_before_data_retrieval_is_read_as_words_and_takes_the_new_fields(tmp_path):
  import json

  from alfsum_jax import config_lib

  old = config_lib.load_config_file("configs/multitask.py:smoke,context=1,rows=pddl:summary")
  old = old.to_dict()
  del old["data"]["retrieval"], old["decode"]["retrieval"], old["decode"]["retrieved_sharpness"]
  del old["eval_save_pools"]  # a top-level inference field added later
  (tmp_path / "config.json").write_text(json.dumps(old, default=list))
  config = config_lib.load_config_file(f"run:{tmp_path}")
  assert config.eval_save_pools is False
  config.eval_save_pools = True  # and takes an override
  assert config.data.retrieval == "words"  # as it was trained: contexts found by words
  assert (config.decode.retrieval, config.decode.retrieved_sharpness) == ("", 0.0)
  config.decode.retrieved_sharpness = 8.0  # an override on the command line takes
  config.data.retrieval = "steps_idf"


def test_an_eval_with_another_context_retrieval_than_trained_is_named_apart(tmp_path):
  import json

  from alfsum_jax import runner

  (tmp_path / "config.json").write_text(json.dumps({"data": {"mixture_context": 1}}))
  spec = types.SimpleNamespace(mixture_context=1, retrieval="words")
  assert runner.context_tag(spec, str(tmp_path)) == ""  # as trained (words: the old default)
  spec.retrieval = "steps_idf"
  assert runner.context_tag(spec, str(tmp_path)) == "_ctxbysteps_idf"
  spec.mixture_context = 0  # no context: nothing retrieved into the input
  assert runner.context_tag(spec, str(tmp_path)) == ""
  (tmp_path / "config.json").write_text(json.dumps({"data": {"retrieval": "steps_idf"}}))
  spec.mixture_context = 1
  assert runner.context_tag(spec, str(tmp_path)) == ""


def test_nearest_targets_give_each_annotation_its_holders_overlap_and_rank_nearest_first():
  index = retrieval.TrainIndex([TABLE, DESK])
  query = "GotoLocation table, PutObject knife table"
  assert index.nearest_targets(query, 2) == {
    "put a knife on a table": (0.6, 0), "place the knife on a table": (0.6, 0),
    "put a knife on a desk": (pytest.approx(1 / 3), 1),
  }  # fmt: skip
  assert index.nearest_targets(query, 1) == {
    t: v for t, v in index.nearest_targets(query, 2).items() if v[1] < 1
  }  # the nearest one's are the first K' = 1 of K = 2's: a saved pool can choose with fewer


def test_mbr_records_hold_what_mbr_chose_from_and_mbr_pick_chooses_from_them_alike(monkeypatch):
  exp = _fake(monkeypatch, [TABLE, DESK])
  settings = decoding.DecodeSettings(
    max_len=10, mbr_samples=3, retrieved=2, mbr_references="both", mbr_sample_weight=0.2,
    retrieved_sharpness=2.0, mbr_likelihood=0.05,
  )  # fmt: skip
  tokens = _candidates(exp.target_tok, [SAMPLES[0], *SAMPLES], 10)
  query = ["GotoLocation table, PutObject knife table"]

  def scorer(pool_BxCxT):
    lengths = (pool_BxCxT != 0).sum(-1)
    return -np.arange(pool_BxCxT.shape[1], dtype=np.float32)[None] * lengths, lengths

  records = []
  out, origins = evaluation.choose_candidates(
    exp, tokens, settings, query, scorer=scorer, records=records
  )
  (record,) = records
  assert record["origins"] == ["output"] + ["sample"] * 3 + ["retrieved"] * 3
  assert record["texts"] == [SAMPLES[0], *SAMPLES, *index_targets()]
  assert record["rank"] == [-1] * 4 + [0, 0, 1]
  assert record["overlap"] == pytest.approx([0.0] * 4 + [0.6, 0.6, 1 / 3])
  # the log-probabilities of each distinct candidate, repeated where a text repeats
  assert record["log_prob"][0] == record["log_prob"][1] == 0.0
  ids = [[*exp.target_tok.encode(t), EOS_ID] for t in record["texts"]]
  assert record["length"] == [len(x) for x in ids]
  json.dumps(record)  # plain JSON, as a pools file holds it
  pick = evaluation.mbr_pick(record, settings)
  assert (record["texts"][pick], record["origins"][pick]) == (
    exp.target_tok.decode(out[0]),
    origins[0],
  )
  with pytest.raises(ValueError, match="holds no log-probabilities"):
    evaluation.mbr_pick({k: v for k, v in record.items() if k != "log_prob"}, settings)
