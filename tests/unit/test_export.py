"""The exported tokenizers read by transformers alone encode and decode as the project's own."""

from __future__ import annotations

import json

from alfred_sample import first_listed_trajectories
import pytest
from transformers import AutoTokenizer, PreTrainedTokenizerFast

from alfsum_jax import decoding, export
from alfsum_jax.contract import EOS_ID, UNK_ID
from alfsum_jax.data import tokenizers


@pytest.fixture(scope="module")
def real_texts(alfred_shared):
  """Every summary and instruction of the first 60 listed train trajectories, plus edge cases."""
  texts = []
  for _, raw in first_listed_trajectories(alfred_shared.archive, alfred_shared.split_file, 60):
    for ann in json.loads(raw)["turk_annotations"]["anns"]:
      texts += [ann["task_desc"], *ann["high_descs"]]
  edges = ["Put it (the pen) here; then: go!", "robot's 'quoted' word", "  spaced   out ,  text ."]
  return texts + edges


def test_word_vocabulary_exports_as_a_tokenizer_transformers_reads(real_texts, tmp_path):
  ours = tokenizers.WordTokenizer.build(real_texts[::2], min_count=2)  # half: unknown words too
  export.write_tokenizer(ours, str(tmp_path), max_length=256)
  hf = AutoTokenizer.from_pretrained(str(tmp_path))
  assert isinstance(hf, PreTrainedTokenizerFast) and len(hf) == ours.vocab_size
  assert (hf.pad_token_id, hf.eos_token_id, hf.unk_token_id) == (0, 1, 2)
  unknown = 0
  for text in real_texts:
    ids = ours.encode(text)
    assert hf(text)["input_ids"] == ids + [EOS_ID], text
    known = [i for i in ids if i != UNK_ID]
    unknown += len(ids) - len(known)
    assert hf.decode(known + [EOS_ID], skip_special_tokens=True) == ours.decode(known), text
  assert unknown > 0, "the test should see unknown words"


def test_sentencepiece_exports_as_t5_tokenizer(real_texts, tmp_path):
  model = tokenizers.train_sentencepiece(real_texts, str(tmp_path / "sp" / "spm.model"), 600)
  ours = tokenizers.SentencePieceTokenizer(model)
  out = tmp_path / "export"
  out.mkdir()
  assert export.write_tokenizer(ours, str(out), max_length=128) == "T5Tokenizer"
  hf = AutoTokenizer.from_pretrained(str(out))
  assert len(hf) == ours.vocab_size
  for text in real_texts:
    ids = ours.encode(text) + [EOS_ID]
    assert hf(text)["input_ids"] == ids, text
    assert hf.decode(ids, skip_special_tokens=True) == ours.decode(ids), text


def test_generation_config_carries_the_decode_settings():
  greedy = export.generation_config(decoding.DecodeSettings(max_len=24))
  assert greedy["max_length"] == 25 and greedy["num_beams"] == 1 and not greedy["do_sample"]
  assert (greedy["decoder_start_token_id"], greedy["eos_token_id"]) == (0, 1)
  beam = export.generation_config(
    decoding.DecodeSettings(beam_size=4, length_penalty=0.6, max_len=48, no_repeat_ngram=3)
  )
  assert (beam["num_beams"], beam["length_penalty"], beam["no_repeat_ngram_size"]) == (4, 0.6, 3)


# ----------------------------------------------------------------------------- predict inputs


def test_predict_inputs_are_found_detected_or_refused(tmp_path):
  from alfsum_jax import predict

  with pytest.raises(FileNotFoundError, match=r"'runs/typo/traj_data.json': no such file"):
    predict.collect_inputs("runs/typo/traj_data.json", "pddl")
  with pytest.raises(FileNotFoundError, match="a folder with no input files"):
    predict.collect_inputs(str(tmp_path), "pddl")
  with pytest.raises(FileNotFoundError, match="the pattern matches no file"):
    predict.collect_inputs(str(tmp_path / "*.txt"), "pddl")
  [typed] = predict.collect_inputs("GotoLocation desk, PickupObject pen", "pddl")
  assert (typed.kind, typed.rejected) == ("typed text", "")
  (tmp_path / "rows.jsonl").write_text(
    '{"id": "a", "text": "GotoLocation desk"}\n\nnot json\n{"text": 3}\n'
    '{"id": "b", "text": "MoveAhead, RotateLeft"}\n'
  )
  (tmp_path / "plan.txt").write_text("GotoLocation shelf, PutObject pen shelf\n")
  found = predict.collect_inputs(str(tmp_path), "pddl")
  got = [(i.id, i.kind, i.rejected) for i in found]
  rows = str(tmp_path / "rows.jsonl")
  assert got == [
    (str(tmp_path / "plan.txt"), "pddl plan", ""),
    ("a", "jsonl", ""),
    (f"{rows}:3", "jsonl", got[2][2]),
    (f"{rows}:4", "jsonl", "field 'text': expected a string"),
    ("b", "jsonl", "an action log, but this run reads 'pddl' inputs"),
  ]
  assert got[2][2].startswith("not JSON")
  assert [i.id for i in predict.collect_inputs(str(tmp_path / "*.txt"), "actions")] == [got[0][0]]
