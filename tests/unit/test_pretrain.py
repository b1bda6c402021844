"""Span-corruption pretraining (data.pretrain): the noise, the corpus, the batches, the config."""

from __future__ import annotations

import numpy as np
import pytest

from alfsum_jax import config_checks, config_lib
from alfsum_jax.contract import EOS_ID, UNK_ID
from alfsum_jax.data import pipeline, pretrain, shards, tokenizers


def _restore(source, target, sentinel=UNK_ID):
  """The text back from (input, target): the n-th sentinel of the input takes the n-th span."""
  spans, current = [], None
  for t in target[:-1]:
    if t == sentinel:
      current = []
      spans.append(current)
    else:
      current.append(int(t))
  out, k = [], 0
  for t in source[:-1]:
    if t == sentinel:
      out += spans[k]
      k += 1
    else:
      out.append(int(t))
  assert k == len(spans)
  return out


@pytest.mark.parametrize("length", [2, 3, 7, 10, 31, 128])
@pytest.mark.parametrize("density,mean_span", [(0.15, 3.0), (0.3, 3.0), (0.5, 1.0)])
def test_noise_spans_drop_the_share_asked_for_in_that_many_spans(length, density, mean_span):
  rng = np.random.default_rng(length)
  for _ in range(20):
    spans = pretrain.noise_spans(length, density, mean_span, rng)
    noise = min(max(round(length * density), 1), length - 1)
    assert sum(e - s for s, e in spans) == noise
    assert len(spans) == min(max(round(noise / mean_span), 1), noise, length - noise + 1)
    assert spans[0][0] >= 0
    assert all(s < e for s, e in spans)
    assert all(e1 < s2 for (_, e1), (s2, _) in zip(spans, spans[1:]))  # a kept token between
    assert spans[-1][1] <= length


def test_a_single_span_falls_anywhere_in_a_short_text():
  rng = np.random.default_rng(0)
  starts = [pretrain.noise_spans(10, 0.15, 3.0, rng) for _ in range(400)]
  assert all(len(s) == 1 and s[0][1] - s[0][0] == 2 for s in starts)  # 2 tokens, one span
  assert {s[0][0] for s in starts} == set(range(9))  # from the first word to the last two


def test_noise_span_lengths_average_the_mean_span():
  rng = np.random.default_rng(0)
  lengths = [e - s for _ in range(300) for s, e in pretrain.noise_spans(100, 0.15, 3.0, rng)]
  assert np.mean(lengths) == pytest.approx(3.0, rel=0.05)  # 15 tokens in 5 spans, each time
  assert len(set(lengths)) > 3  # of random lengths


def test_span_corrupt_is_undone_by_its_target_and_follows_the_seed():
  ids = list(range(10, 60))
  source, target = pretrain.span_corrupt(ids, np.random.default_rng(7), 0.15, 3.0)
  assert source[-1] == target[-1] == EOS_ID
  assert _restore(source, target) == ids
  assert len(source) < len(ids) + 1  # each dropped span became one sentinel
  assert (target == UNK_ID).sum() == (source == UNK_ID).sum() >= 1
  again = pretrain.span_corrupt(ids, np.random.default_rng(7), 0.15, 3.0)
  assert all(np.array_equal(a, b) for a, b in zip((source, target), again))
  other = pretrain.span_corrupt(ids, np.random.default_rng(8), 0.15, 3.0)
  assert not np.array_equal(source, other[0])
  # a text of one token cannot be corrupted: it is its own target
  one, one_target = pretrain.span_corrupt([42], np.random.default_rng(0))
  assert list(one) == list(one_target) == [42, EOS_ID]


def test_text_source_holds_each_distinct_text_of_its_views_once(synthetic_data):
  data_dir = synthetic_data.data_dir
  records = shards.open_split(data_dir, "train", pretrain.PRETRAIN_VIEWS)
  source = pretrain.TextSource(data_dir, "train")
  expected = {
    v: list(dict.fromkeys(records[i][v] for i in range(len(records)))) for v in source.views
  }
  assert source.counts == {v: len(t) for v, t in expected.items()}
  assert len(source) == sum(source.counts.values())
  assert [source[i]["text"] for i in range(len(source))] == [
    t for v in expected.values() for t in v
  ]
  assert source.counts["summary"] > source.counts["pddl"]  # several annotations of one plan
  only = pretrain.TextSource(data_dir, "train", ("summary",))
  assert len(only) == source.counts["summary"]
  with pytest.raises(ValueError, match="not among"):
    pretrain.TextSource(data_dir, "train", ("frames",))


def _spec(**kw):
  return pipeline.PipelineSpec(
    "text", "text", source_buckets=(32, 64, 128), target_buckets=(8, 16, 32), batch_size=8,
    task=pretrain.SPAN_CORRUPTION, **kw,
  )  # fmt: skip


@pytest.mark.parametrize("length_grouping", [0, 4])
def test_pipeline_batches_are_corrupted_texts_new_at_every_epoch_and_restorable(
  synthetic_data, length_grouping
):
  data_dir = synthetic_data.data_dir
  tok = tokenizers.load_tokenizer("words:all", data_dir)
  spec = _spec(length_grouping=length_grouping)
  texts = pretrain.TextSource(data_dir, "train")
  n = len(texts)
  by_text = {tuple(tok.encode(texts[i]["text"].decode())[:127]): i for i in range(n)}

  it = iter(pipeline.train_dataset(data_dir, spec, tok, tok, seed=3))
  batches = [next(it) for _ in range(2 * (-(-n // 8)) + 2)]  # over two epochs
  seen: dict[int, list] = {}
  for b in batches:
    for src, tgt, w in zip(
      b["encoder_input_tokens"], b["decoder_target_tokens"], b["decoder_loss_weights"]
    ):
      src, tgt = src[src > 0], tgt[tgt > 0]
      assert (w > 0).sum() == len(tgt)
      text = tuple(_restore(src, tgt))
      assert text in by_text  # every row is one text of the corpus, corrupted
      assert (src == UNK_ID).any()
      seen.setdefault(by_text[text], []).append(tuple(src))
  # new spans each epoch: the texts of 12+ tokens (many ways to corrupt) seen twice differ
  long_texts = {i for t, i in by_text.items() if len(t) >= 12}
  twice = [masks for i, masks in seen.items() if len(masks) > 1 and i in long_texts]
  assert len(twice) > 20 and sum(len(set(m)) > 1 for m in twice) > 0.8 * len(twice)

  # the same seed: the same batches; a restored iterator goes on with the same batches
  it2 = iter(pipeline.train_dataset(data_dir, spec, tok, tok, seed=3))
  first = next(it2)
  state = it2.get_state()
  np.testing.assert_array_equal(first["encoder_input_tokens"], batches[0]["encoder_input_tokens"])
  it3 = iter(pipeline.train_dataset(data_dir, spec, tok, tok, seed=3))
  it3.set_state(state)
  for b in batches[1:4]:
    np.testing.assert_array_equal(next(it3)["decoder_target_tokens"], b["decoder_target_tokens"])


def test_span_corruption_specs_and_configs_are_checked():
  with pytest.raises(ValueError, match="go together"):
    pipeline.PipelineSpec("pddl", "summary", task=pretrain.SPAN_CORRUPTION)
  with pytest.raises(ValueError, match="go together"):
    pipeline.PipelineSpec("text", "text")
  with pytest.raises(ValueError, match="noise_density"):
    pretrain.SpanCorrupt(0.0, 3.0, 32)
  c = config_lib.load_config_file("configs/pretrain.py:smoke")
  assert c.data.task == pretrain.SPAN_CORRUPTION and not c.evals
  config_checks.validate_config(c)
  bad = config_lib.load_config_file("configs/pretrain.py:smoke")
  bad.evals = {"valid_seen": dict(split="valid_seen", dedup=True, max_examples=0)}
  bad.data.noise_density = 1.5
  bad.data.pretrain_views = ("summary", "summary")
  with pytest.raises(config_checks.ConfigError) as e:
    config_checks.validate_config(bad)
  for field in ("evals", "data.noise_density", "data.pretrain_views"):
    assert field in str(e.value)
