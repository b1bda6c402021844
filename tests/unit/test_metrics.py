"""Metrics against hand-computed values (counts written out in the comments)."""

import math

import numpy as np
import pytest
from rouge_score import rouge_scorer
import sacrebleu

from alfsum_jax import metrics as M


def toks(text):
  return text.split()


# ----------------------------------------------------------------- tokenisation


def test_treebank_splits_final_punctuation():
  assert M.bleu_tokenize("Put the apple on the table.") == [
    "Put",
    "the",
    "apple",
    "on",
    "the",
    "table",
    ".",
  ]


def test_treebank_splits_every_sentence_period_commas_and_clitics():
  assert M.bleu_tokenize("Pick up the apple. Put it in the fridge, it isn't cold!") == [
    "Pick",
    "up",
    "the",
    "apple",
    ".",
    "Put",
    "it",
    "in",
    "the",
    "fridge",
    ",",
    "it",
    "is",
    "n't",
    "cold",
    "!",
  ]


def test_treebank_keeps_case():
  assert M.bleu_tokenize("The Mug") == ["The", "Mug"]


# ------------------------------------------------------------------------- BLEU


def test_bleu_zero_four_gram_matches_gives_zero_and_smooth_is_add_one():
  ref = toks("the cat sat on the mat")  # 6 tokens
  hyp = toks("the cat on the mat")  # 5 tokens
  # 1-grams: the x2 (ref has 2), cat, on, mat          -> 5/5
  # 2-grams: the cat, cat on, on the, the mat; 'cat on' missing -> 3/4
  # 3-grams: the cat on, cat on the, on the mat; only 'on the mat' -> 1/3
  # 4-grams: the cat on the, cat on the mat              -> 0/2
  result = M.compute_bleu([[ref]], [hyp])
  assert result.precisions == pytest.approx([1.0, 0.75, 1 / 3, 0.0])
  assert result.bleu == 0.0
  assert result.ratio == pytest.approx(5 / 6)
  assert result.brevity_penalty == pytest.approx(math.exp(1 - 6 / 5))
  smoothed = M.compute_bleu([[ref]], [hyp], smooth=True)
  # (5+1)/(5+1), (3+1)/(4+1), (1+1)/(3+1), (0+1)/(2+1)
  assert smoothed.precisions == pytest.approx([1.0, 0.8, 0.5, 1 / 3])
  geo = (1.0 * 0.8 * 0.5 * (1 / 3)) ** 0.25
  assert smoothed.bleu == pytest.approx(geo * math.exp(-0.2))


def test_bleu_shorter_prediction_brevity_penalty():
  ref = toks("the cat sat on the red mat")  # 7 tokens
  hyp = toks("the cat sat on the mat")  # 6 tokens
  # 1-grams: all 6 match (the x2 in both)                 -> 6/6
  # 2-grams: the cat, cat sat, sat on, on the match; the mat not -> 4/5
  # 3-grams: the cat sat, cat sat on, sat on the; on the mat not -> 3/4
  # 4-grams: the cat sat on, cat sat on the; sat on the mat not  -> 2/3
  # geo mean = (1 * 4/5 * 3/4 * 2/3) ** (1/4) = 0.4 ** 0.25
  # ratio 6/7 < 1 -> BP = exp(1 - 7/6) = exp(-1/6)
  result = M.compute_bleu([[ref]], [hyp])
  assert result.precisions == pytest.approx([1.0, 0.8, 0.75, 2 / 3])
  assert result.brevity_penalty == pytest.approx(math.exp(-1 / 6))
  assert result.bleu == pytest.approx(0.4**0.25 * math.exp(-1 / 6))
  assert (result.translation_length, result.reference_length) == (6, 7)
  bleu1 = M.compute_bleu([[ref]], [hyp], max_order=1)
  assert bleu1.bleu == pytest.approx(math.exp(-1 / 6))


def test_bleu_sums_counts_over_corpus_and_longer_prediction_has_bp_one():
  refs = [[toks("the cat sat on the red mat")], [toks("a dog ran")]]
  hyps = [toks("the cat sat on the mat"), toks("a dog ran fast today")]
  # example 1 as above: 6/6, 4/5, 3/4, 2/3
  # example 2: 1-grams a, dog, ran match of 5 -> 3/5; 2-grams a dog, dog ran of 4 -> 2/4;
  #            3-grams a dog ran of 3 -> 1/3; 4-grams 0/2
  # corpus: 9/11, 6/9, 4/7, 2/5 (NOT the mean of per-sentence precisions)
  # lengths 11 vs 10 -> ratio 1.1 > 1 -> BP = 1
  result = M.compute_bleu(refs, hyps)
  assert result.precisions == pytest.approx([9 / 11, 6 / 9, 4 / 7, 2 / 5])
  assert result.brevity_penalty == 1.0
  assert result.ratio == pytest.approx(1.1)
  assert result.bleu == pytest.approx((9 / 11 * 6 / 9 * 4 / 7 * 2 / 5) ** 0.25)


def test_bleu_clips_counts():
  # 'the' appears 3 times in the prediction, once in the reference -> 1/3
  result = M.compute_bleu([[toks("the cat")]], [toks("the the the")], max_order=1)
  assert result.precisions == [pytest.approx(1 / 3)]
  assert result.bleu == pytest.approx(1 / 3)  # ratio 3/2 -> BP 1


def test_bleu_multi_reference_clips_against_max_count():
  refs = [[toks("the the cat"), toks("the mat")]]
  # max ref counts: the 2 (first ref), cat 1, mat 1 -> 'the the the mat': the 2 + mat 1 = 3/4
  result = M.compute_bleu(refs, [toks("the the the mat")], max_order=1)
  assert result.precisions == [pytest.approx(3 / 4)]
  assert result.reference_length == 2  # shortest reference


def test_bleu_brevity_uses_shortest_reference_not_closest():
  refs = [[toks("the cat"), toks("the cat sat on mat")]]  # lengths 2 and 5
  hyp = toks("the cat sat on")  # length 4
  # every n-gram of the prediction is in the second reference: precisions all 1
  # nmt: reference_length = min(2, 5) = 2, ratio 2 -> BP 1 -> BLEU 1
  result = M.compute_bleu(refs, [hyp])
  assert result.precisions == pytest.approx([1.0, 1.0, 1.0, 1.0])
  assert result.bleu == pytest.approx(1.0)
  # sacreBLEU uses the closest length (5): BP = exp(1 - 5/4)
  sacre = sacrebleu.metrics.BLEU(tokenize="none", smooth_method="none").corpus_score(
    ["the cat sat on"], [["the cat"], ["the cat sat on mat"]]
  )
  assert sacre.score / 100 == pytest.approx(math.exp(1 - 5 / 4))


def test_bleu_empty_prediction():
  assert M.compute_bleu([[toks("a dog ran")]], [[]]).bleu == 0.0
  refs = [[toks("the cat sat on the mat")], [toks("a dog")]]
  hyps = [toks("the cat sat on the mat"), []]
  # all precisions 6/6, 5/5, 4/4, 3/3; lengths 6 vs 8 -> BP = exp(1 - 8/6)
  result = M.compute_bleu(refs, hyps)
  assert result.bleu == pytest.approx(math.exp(1 - 8 / 6))


def test_bleu_is_case_sensitive():
  result = M.compute_bleu([[M.bleu_tokenize("the cat")]], [M.bleu_tokenize("The cat")], max_order=1)
  assert result.precisions == [pytest.approx(0.5)]


def test_bleu_matches_sacrebleu_on_pretokenised_single_reference():
  rng = np.random.default_rng(0)
  vocab = ["the", "a", "cat", "dog", "sat", "on", "mat", "red", ".", ","]
  refs, hyps = [], []
  for _ in range(30):
    ref = list(rng.choice(vocab, size=rng.integers(3, 12)))
    hyp = list(ref)
    for _ in range(rng.integers(0, 4)):  # perturb: replace / drop / insert
      op = rng.integers(3)
      pos = int(rng.integers(len(hyp))) if hyp else 0
      if op == 0 and hyp:
        hyp[pos] = str(rng.choice(vocab))
      elif op == 1 and hyp:
        del hyp[pos]
      else:
        hyp.insert(pos, str(rng.choice(vocab)))
    refs.append(ref)
    hyps.append(hyp)
  ours = M.compute_bleu([[r] for r in refs], hyps)
  assert ours.bleu > 0.1
  sacre = sacrebleu.metrics.BLEU(tokenize="none", smooth_method="none").corpus_score(
    [" ".join(h) for h in hyps], [[" ".join(r) for r in refs]]
  )
  assert ours.bleu == pytest.approx(sacre.score / 100, abs=1e-6)


def test_bleu_matches_sacrebleu_multi_reference_equal_lengths():
  refs = [
    [toks("the cat sat on the mat"), toks("a cat is on the mat")],
    [toks("a dog ran to me"), toks("the dog ran to us")],
  ]
  hyps = [toks("the cat is on the mat"), toks("a dog ran to us")]
  ours = M.compute_bleu(refs, hyps)
  sacre = sacrebleu.metrics.BLEU(tokenize="none", smooth_method="none").corpus_score(
    [" ".join(h) for h in hyps], [[" ".join(r[0]) for r in refs], [" ".join(r[1]) for r in refs]]
  )
  assert ours.bleu > 0.5
  assert ours.bleu == pytest.approx(sacre.score / 100, abs=1e-6)


# ------------------------------------------------------------------------ ROUGE


def test_rouge_single_reference_hand_computed():
  s = M.rouge_multi_score(["the cat sat on the mat"], "the cat on the mat")
  # 1-grams: overlap the x2, cat, on, mat = 5; ref 6, pred 5
  assert s["rouge1"].recall == pytest.approx(5 / 6)
  assert s["rouge1"].precision == pytest.approx(1.0)
  # 2-grams: ref the cat, cat sat, sat on, on the, the mat; pred shares 3 of its 4
  assert s["rouge2"].recall == pytest.approx(3 / 5)
  assert s["rouge2"].precision == pytest.approx(3 / 4)
  # LCS = 'the cat on the mat' = 5: R 5/6, P 1, F = 2 * 5/6 / (11/6) = 10/11
  assert s["rougeL"].fmeasure == pytest.approx(10 / 11)


def test_rouge_l_uses_longest_common_subsequence_not_overlap():
  s = M.rouge_multi_score(["cup on the box"], "the box on cup")
  assert s["rouge1"].recall == pytest.approx(1.0)  # same bag of words
  # LCS: 'the box' (2); 'on' then nothing after in both orders -> 2 of 4
  assert s["rougeL"].fmeasure == pytest.approx(0.5)
  # 2-grams: ref cup on, on the, the box; shared: the box -> 1/3
  assert s["rouge2"].recall == pytest.approx(1 / 3)


def test_rouge_stems_and_ignores_case_and_punctuation():
  # Porter: picked -> pick, apples/apple -> appl; 'the', 'up' (<= 3 chars) untouched
  s = M.rouge_multi_score(["Pick up the apples."], "picked up THE apple")
  assert s["rouge1"].recall == pytest.approx(1.0)
  assert s["rouge2"].recall == pytest.approx(1.0)


def test_rouge_multi_reference_best_f_vs_best_each():
  refs = ["the cat", "the cat sat on a big red mat"]
  pred = "the cat sat on the mat"
  # ref A: overlap 2, R 2/2 = 1, P 2/6, F = 2 * (1/3) / (4/3) = 0.5
  # ref B (8 tokens): overlap the, cat, sat, on, mat = 5; R 5/8, P 5/6,
  #        F = 2 * (5/8)(5/6) / (5/8 + 5/6) = 5/7 > 0.5  -> best_f picks B
  best_f = M.rouge_multi_score(refs, pred, "best_f")
  assert best_f["rouge1"].recall == pytest.approx(5 / 8)
  assert best_f["rouge1"].fmeasure == pytest.approx(5 / 7)
  best_each = M.rouge_multi_score(refs, pred, "best_each")
  assert best_each["rouge1"].recall == pytest.approx(1.0)
  assert best_each["rouge1"].precision == pytest.approx(5 / 6)


# ----------------------------------------------------------------- entry points


def test_compute_metrics_single_reference():
  m = M.compute_metrics(["the cat sat on the mat"], ["the cat sat on the red mat"])
  assert m["rouge1_recall"] == pytest.approx(6 / 7)
  assert m["rouge2_recall"] == pytest.approx(4 / 6)  # 4 of the ref's 6 bigrams
  assert m["rougeL_f1"] == pytest.approx(12 / 13)  # LCS 6: R 6/7, P 1
  assert m["bleu"] == pytest.approx(0.4**0.25 * math.exp(-1 / 6))
  assert m["bleu1_precision"] == pytest.approx(1.0)
  assert m["bleu1"] == pytest.approx(math.exp(-1 / 6))
  assert m["num_examples"] == 1 and m["num_references"] == 1
  assert "tok:13a" in m["sacrebleu_signature"] and "nrefs:1" in m["sacrebleu_signature"]
  assert 0.0 <= m["sacrebleu"] <= 1.0


def test_compute_metrics_averages_rouge_and_handles_empty_prediction():
  m = M.compute_metrics(["", "the cat on the mat"], [["a dog"], ["the cat sat on the mat"]])
  assert m["rouge1_recall"] == pytest.approx((0 + 5 / 6) / 2)
  assert m["rougeL_f1"] == pytest.approx((0 + 10 / 11) / 2)


def test_compute_metrics_multi_reference_and_tokenised_punctuation():
  m = M.compute_metrics(
    ["Put the mug on the table."], [["Put the mug on the table.", "Place a cup on the table."]]
  )
  assert m["bleu"] == pytest.approx(1.0)
  assert m["rouge1_recall"] == pytest.approx(1.0)
  assert m["num_references"] == 2
  m2 = M.compute_metrics(["Put the mug on the table"], ["Put the mug on the table."])
  # prediction 6 tokens all match; ref 7 tokens ('.' split) -> BP exp(1 - 7/6)
  assert m2["bleu1"] == pytest.approx(math.exp(1 - 7 / 6))


def test_compute_metrics_variable_reference_counts_sacrebleu():
  m = M.compute_metrics(["a b c", "d e f"], [["a b c"], ["d e f", "d e g"]])
  assert "nrefs:var" in m["sacrebleu_signature"]


def test_bootstrap_is_seeded_and_leaves_global_rng_alone():
  preds = ["the cat sat", "a dog ran", "put the mug on the table", "open the fridge"]
  refs = ["the cat sat down", "the dog ran", "put a mug on a table", "close the fridge"]
  np.random.seed(123)
  before = np.random.get_state()[1].copy()
  m1 = M.compute_metrics(preds, refs, bootstrap=True, seed=7)
  assert np.array_equal(np.random.get_state()[1], before)
  m2 = M.compute_metrics(preds, refs, bootstrap=True, seed=7)
  for key in ("rouge1_recall_mid", "rouge1_recall_low", "rougeL_f1_high"):
    assert m1[key] == m2[key]
  assert m1["rouge1_recall_low"] <= m1["rouge1_recall_mid"] <= m1["rouge1_recall_high"]
  assert m1["rouge1_recall_low"] <= m1["rouge1_recall"] <= m1["rouge1_recall_high"]


# Per-annotation rows of two trajectories, interleaved. Trajectory "a" has a fourth annotation,
# "the cat sat on the mat", whose row was left out (e.g. by an example cap).
PROTOCOL_ROWS = [
  {"task": "a", "prediction": "the cat sat on the mat", "reference": "the cat sat on the red mat"},
  {"task": "a", "prediction": "a dog", "reference": "the cat on the mat"},
  {"task": "b", "prediction": "put the mug on the table", "reference": "put a mug on a table"},
  {"task": "a", "prediction": "open the fridge", "reference": "a cat"},
]
PROTOCOL_REFERENCES = {
  "a": ["the cat sat on the red mat", "the cat on the mat", "a cat", "the cat sat on the mat"],
  "b": ["put a mug on a table", "put the mug on the table"],
  "c": ["never predicted"],
}
# multi/*, grouped by hand: each trajectory's first prediction against all its annotations.
MULTI_PREDICTIONS = ["the cat sat on the mat", "put the mug on the table"]
MULTI_REFERENCES = [PROTOCOL_REFERENCES["a"], PROTOCOL_REFERENCES["b"]]


def test_score_protocols_single_is_per_annotation():
  result = M.score_protocols(PROTOCOL_ROWS, PROTOCOL_REFERENCES)
  # R-1 recall per row: 6/7 (red missing); 'a dog' vs 5 tokens: 0; put, mug, on, table of 6: 4/6;
  # 'open the fridge' vs 'a cat': 0
  assert result["single/rouge1_recall"] == pytest.approx((6 / 7 + 0 + 4 / 6 + 0) / 4)
  single = M.compute_metrics(
    [r["prediction"] for r in PROTOCOL_ROWS], [r["reference"] for r in PROTOCOL_ROWS]
  )
  assert M.protocol_columns(result, "single") == single
  assert result["single/num_examples"] == result["single/num_references"] == 4
  assert result["num_examples"] == 4 and result["num_trajectories"] == 2


def test_score_protocols_multi_takes_first_prediction_and_every_reference():
  result = M.score_protocols(PROTOCOL_ROWS, PROTOCOL_REFERENCES)
  # a's first prediction is its left-out annotation, b's is its second: every n-gram matches and
  # both are at least as long as their shortest reference (BP 1).
  assert result["multi/bleu"] == pytest.approx(1.0)
  assert result["multi/rouge1_recall"] == pytest.approx(1.0)
  assert result["multi/rougeL_f1"] == pytest.approx(1.0)
  assert M.protocol_columns(result, "multi") == M.compute_metrics(
    MULTI_PREDICTIONS, MULTI_REFERENCES
  )
  assert result["multi/num_examples"] == 2 and result["multi/num_references"] == 6
  # With only the rows' own references the best F of a's prediction is against 'the cat sat on
  # the red mat' (F 12/13 beats 10/11 of 'the cat on the mat'): R-1 R 6/7; b's is 4/6.
  own = M.score_protocols(
    PROTOCOL_ROWS, {t: [r["reference"] for r in PROTOCOL_ROWS if r["task"] == t] for t in "ab"}
  )
  assert own["multi/rouge1_recall"] == pytest.approx((6 / 7 + 4 / 6) / 2)
  assert own["multi/num_references"] == 4


def test_score_protocols_errors_and_empty_rows():
  assert M.score_protocols([], PROTOCOL_REFERENCES) == {"num_examples": 0}
  with pytest.raises(ValueError, match=r"no references for trajectory 'b' \(1 in all\)"):
    M.score_protocols(PROTOCOL_ROWS, {"a": PROTOCOL_REFERENCES["a"]})
  with pytest.raises(ValueError, match=r"no references for trajectory 'a' \(2 in all\)"):
    M.score_protocols(PROTOCOL_ROWS, {"a": [], "b": []})


def test_protocol_table_is_the_paper_table_of_both_protocols():
  result = M.score_protocols(PROTOCOL_ROWS, PROTOCOL_REFERENCES)
  single = M.compute_metrics(
    [r["prediction"] for r in PROTOCOL_ROWS], [r["reference"] for r in PROTOCOL_ROWS]
  )
  multi = M.compute_metrics(MULTI_PREDICTIONS, MULTI_REFERENCES)
  table = M.protocol_table(result, name="toy")
  assert table == M.paper_table(single, multi, name="toy")
  lines = table.splitlines()
  assert lines[2].startswith(f"| toy | {M.PAPER_ROW} | ")
  assert lines[3].startswith(f"| toy | {M.SINGLE_ROW} | ")
  assert f"| toy | {M.BEST_OF_ROW} | 1.000 | " in lines[4]
  assert M.protocol_columns(
    {"single/bleu": 0.5, "multi/bleu": 0.7, "num_examples": 3}, "multi"
  ) == {"bleu": 0.7}


def test_paper_table_formats_five_columns():
  single = M.compute_metrics(["the cat sat on the mat"], ["the cat sat on the red mat"])
  multi = M.compute_metrics(
    ["the cat sat on the mat"], [["the cat sat on the red mat", "the cat sat on the mat"]]
  )
  table = M.paper_table(single, multi, name="toy")
  lines = table.splitlines()
  assert lines[0] == "| model | protocol | R-1 R | R-2 R | R-L F1 | BLEU | BLEU-1 |"
  assert len(lines) == 5
  # paper: ROUGE of the single reference, BLEU of both references (an exact match: 1.0)
  assert lines[2] == f"| toy | {M.PAPER_ROW} | 0.857 | 0.667 | 0.923 | 1.000 | 1.000 |"
  assert lines[3].startswith(f"| toy | {M.SINGLE_ROW} | 0.857 | 0.667 | 0.923 |")
  assert lines[4] == f"| toy | {M.BEST_OF_ROW} | 1.000 | 1.000 | 1.000 | 1.000 | 1.000 |"
  only_single = M.paper_table(single, name="toy").splitlines()
  assert len(only_single) == 3 and M.SINGLE_ROW in only_single[2]


def test_paper_protocol_is_single_rouge_and_multi_bleu_by_hand():
  # Trajectory t1 has two annotations and the model says the first one for both; t2 has one.
  refs = {
    "t1": ["put the apple in the fridge", "place an apple into a fridge"],
    "t2": ["cut the bread with a knife"],
  }
  rows = [
    {"task": "t1", "prediction": "put the apple in the fridge", "reference": refs["t1"][0]},
    {"task": "t1", "prediction": "put the apple in the fridge", "reference": refs["t1"][1]},
    {"task": "t2", "prediction": "cut the bread with a knife", "reference": refs["t2"][0]},
  ]
  result = M.score_protocols(rows, refs)
  # Row 2 against its own reference: unigrams apple, fridge of 6 (R-1 R 1/3), no bigram in common
  # (R-2 R 0), LCS apple .. fridge of 6 and 6 (R-L F1 1/3); rows 1 and 3 are exact (1, 1, 1).
  assert result["paper/rouge1_recall"] == pytest.approx((1 + 1 / 3 + 1) / 3)
  assert result["paper/rouge2_recall"] == pytest.approx((1 + 0 + 1) / 3)
  assert result["paper/rougeL_f1"] == pytest.approx((1 + 1 / 3 + 1) / 3)
  # BLEU per trajectory against all its annotations: both predictions are references themselves,
  # every n-gram is matched and neither is shorter than its shortest reference.
  assert result["paper/bleu"] == pytest.approx(1.0)
  assert result["paper/bleu1_precision"] == pytest.approx(1.0)
  # Best-of-references ROUGE would score t1 as exact: the generous number the paper never used.
  assert result["multi/rouge1_recall"] == pytest.approx(1.0)
  # Single-reference BLEU is lower: row 2 shares only 'apple' and 'fridge' (and no 2-gram).
  assert result["single/bleu"] < 0.9
  assert list(result)[:5] == [f"paper/{k}" for _, k in M.PAPER_COLUMNS]


ROUGE_PAIRS = [
  ("put the apple in the fridge", "place an apple into a fridge"),
  ("Pick up the knife, slice the bread.", "slice bread with the knife"),
  ("a a a b", "a b a"),
  ("", "something"),
  ("walking to the cabinets", "walk to a cabinet"),
]


@pytest.mark.parametrize("kind", ["rougeL", "rouge1", "rouge2"])
def test_rouge_f1_tokens_equals_rouge_score(kind):
  scorer = rouge_scorer.RougeScorer([kind], use_stemmer=True)
  for cand, ref in ROUGE_PAIRS:
    tokens = [M._ROUGE_TOKENIZER.tokenize(t) for t in (cand, ref)]
    want = scorer.score(ref, cand)[kind].fmeasure
    assert M.rouge_f1_tokens(*tokens, kind) == pytest.approx(want), (cand, ref)


def test_mbr_choose_by_hand():
  # The greedy output first, then 3 samples. Unigram F1 (no repeated words): greedy 'a b c' vs
  # the samples: 2/3, 2/3, 0 -> 4/9. Sample 'a b d' vs 'a b e', 'x y z': 2/3, 0 -> 1/3; 'a b e'
  # likewise 1/3; 'x y z' 0. The greedy output wins although no sample equals it.
  cands = ["a b c", "a b d", "a b e", "x y z"]
  assert M.mbr_choose(cands, 3, "rouge1") == 0
  # Without the greedy candidate the two similar samples tie (1/3 each): the earliest wins.
  assert M.mbr_choose(cands[1:], 3, "rouge1") == 0
  # A sample drawn twice: each copy matches the other (1), so it wins over the greedy output.
  assert M.mbr_choose(["a b c", "x y", "x y", "a b"], 3, "rougeL") == 1
  with pytest.raises(ValueError, match="5 samples among 4 candidates"):
    M.mbr_choose(cands, 5)


def test_mbr_choose_with_a_cache_kept_across_utilities_chooses_as_without():
  # unigram F1 keeps 'b c d' (candidate 2), bigram F1 'a d b c' (1): a cache keyed without the
  # utility would carry one utility's values into the other's choice
  cands = ["d d d b", "a d b c", "b c d", "b d b d"]
  assert (M.mbr_choose(cands, 3, "rouge1"), M.mbr_choose(cands, 3, "rouge2")) == (2, 1)
  cache: dict = {}
  for utility in ("rouge1", "rouge2", "rougeL", "rouge2", "rouge1"):
    assert M.mbr_choose(cands, 3, utility, cache=cache) == M.mbr_choose(cands, 3, utility), utility


def test_mbr_choose_adds_a_bonus_per_candidate_by_hand():
  # 'a b c' expects 4/9 unigram F1 and 'a b d' 1/3 (test_mbr_choose_by_hand): a bonus .2
  # higher on 'a b d' makes it 1/3 + .2 > 4/9 + 0; a smaller one (.1) does not
  cands = ["a b c", "a b d", "a b e", "x y z"]
  assert M.mbr_choose(cands, 3, "rouge1", bonus=[0.0, 0.2, 0.0, 0.0]) == 1
  assert M.mbr_choose(cands, 3, "rouge1", bonus=[0.0, 0.1, 0.0, 0.0]) == 0
  # log-probabilities are negative: scores below -1 are still compared, not left at index 0
  assert M.mbr_choose(cands, 3, "rouge1", bonus=[-9.0, -2.0, -9.0, -9.0]) == 1
  # an equal bonus everywhere changes nothing
  assert M.mbr_choose(cands, 3, "rouge1", bonus=[-3.0] * 4) == M.mbr_choose(cands, 3, "rouge1")
  with pytest.raises(ValueError, match="mbr bonus: expected 4 values, got 3"):
    M.mbr_choose(cands, 3, bonus=[0.0] * 3)


def test_mbr_choose_weighted_expectation_by_hand():
  # references 'a b', 'x y', 'x y' (the last 3). Equal weights: candidate 0 'a b' scores
  # (1 + 0 + 0) / 3, candidate 1 'x y' (not a reference itself) (0 + 1 + 1) / 3 = 2/3.
  cands = ["a b", "x y", "a b", "x y", "x y"]
  assert M.mbr_choose(cands, 3) == 1
  # weights 4, 1, 1: 'a b' (4 * 1) / 6 = 2/3 against 'x y' 2/6
  assert M.mbr_choose(cands, 3, weights=[4, 1, 1]) == 0
  # the weight of a left-out reference leaves the normaliser: the first reference 'a b' is
  # compared only with the two 'x y' (0), a weight-0 reference counts for nothing
  assert M.mbr_choose(["x y", "a b", "x y"], 2, weights=[1, 0]) == 0  # 'x y' vs 'a b': 0 = tie
  assert M.mbr_choose(["a b", "x y", "a b"], 2, weights=[0, 1]) == 0  # 'a b' vs 'a b': 1
  with pytest.raises(ValueError, match="expected 3 weights >= 0"):
    M.mbr_choose(cands, 3, weights=[1, 1])
  with pytest.raises(ValueError, match="expected 3 weights >= 0"):
    M.mbr_choose(cands, 3, weights=[1, -1, 1])
