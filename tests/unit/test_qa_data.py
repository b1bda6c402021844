"""QA shards on the synthetic dataset: what is written, what the pipeline reads, the hooks."""

from __future__ import annotations

import json
import os

import pytest

from alfsum_jax import config_checks, config_lib
from alfsum_jax.data import pipeline, qa, qa_shards, shards, tokenizers


@pytest.fixture(scope="module")
def qa_data(synthetic_data, tmp_path_factory):
  """The QA shards of the synthetic data, written to their own folder: ``(qa_dir, manifest)``."""
  out = str(tmp_path_factory.mktemp("qa"))
  manifest = qa_shards.build_qa(synthetic_data.data_dir, out, seed=0)
  return out, manifest


def test_manifest_counts_every_split_and_type(qa_data, synthetic_data):
  qa_dir, manifest = qa_data
  with open(os.path.join(qa_dir, qa_shards.MANIFEST)) as f:
    assert json.load(f)["splits"] == json.loads(json.dumps(manifest["splits"]))
  assert set(manifest["splits"]) == {"train", "valid_seen", "valid_unseen"}
  for split, c in manifest["splits"].items():
    records = qa_shards.open_qa_split(qa_dir, split)
    assert c["questions"] == len(records) > 0
    assert c["by_type"] == {t: sum(r["type"] == t for r in records) for t in qa.TYPES}
    kept = [r for r in records if not r["pddl_in_train"]]
    assert c["dedup"]["questions"] == len(kept)
    assert c["yes_fraction"] == 0.5
    assert c["episodes"] == len(shards.open_split(synthetic_data.data_dir, split))
    # the synthetic scenes have no object_poses: was_there is skipped for every episode
    assert c["by_type"]["was_there"] == 0
    assert c["skips"]["was_there: no scene.object_poses (scene objects not read)"] == c["episodes"]
  # the validation dedup is the summary shards' own flag
  valid = qa_shards.open_qa_split(qa_dir, "valid_seen")
  summary = shards.open_split(synthetic_data.data_dir, "valid_seen")
  for r in valid:
    assert r["pddl_in_train"] == int(summary[r["source_index"]]["pddl_in_train"])
  assert 0 < manifest["splits"]["valid_seen"]["dedup"]["questions"] < len(valid)


def test_records_point_at_their_annotation_and_answer_from_its_plan(qa_data, synthetic_data):
  qa_dir, _ = qa_data
  records = qa_shards.read_records(synthetic_data.data_dir, "train")
  episodes = {r["example_id"]: qa.episode_from_example(r, i) for i, r in enumerate(records)}
  for r in qa_shards.open_qa_split(qa_dir, "train"):
    assert records[r["source_index"]]["example_id"] == r["example_id"]
    assert qa.answer_from_plan(episodes[r["example_id"]], r["question"], r["type"]) == r["answer"]


def test_the_same_seed_writes_the_same_questions(qa_data, synthetic_data, tmp_path):
  qa_dir, _ = qa_data
  again = qa_shards.build_qa(synthetic_data.data_dir, str(tmp_path / "again"), seed=0)
  assert again["splits"]["train"]["by_type"] == qa_data[1]["splits"]["train"]["by_type"]
  assert qa_shards.open_qa_split(str(tmp_path / "again"), "train") == qa_shards.open_qa_split(
    qa_dir, "train"
  )


def test_task_sources_compose_prompts(qa_data, synthetic_data):
  qa_dir, manifest = qa_data
  data_dir = synthetic_data.data_dir
  summary = shards.open_split(data_dir, "valid_seen")
  questions = qa_shards.open_qa_split(qa_dir, "valid_seen")
  source = qa_shards.TaskSource(data_dir, "valid_seen", "qa", "pddl", qa_dir)
  assert len(source) == len(questions)
  first = source[0]
  pddl = summary[questions[0]["source_index"]]["pddl"].decode()
  assert first["pddl"].decode() == f"question: {questions[0]['question']} context: {pddl}"
  assert first["answer"].decode() == questions[0]["answer"]
  joint = qa_shards.TaskSource(data_dir, "valid_seen", "joint", "actions", qa_dir)
  assert len(joint) == len(summary) + len(questions)
  assert joint[0]["actions"].decode() == "summarize: " + summary[0]["actions"].decode()
  assert joint[0]["answer"] == summary[0]["summary"] and joint[0]["type"] == b"summary"
  assert joint[len(summary)]["actions"].decode().startswith("question: ")
  with pytest.raises(ValueError, match="a QA context is one of"):
    qa_shards.TaskSource(data_dir, "valid_seen", "qa", "summary", qa_dir)


def test_pipeline_reads_a_task(qa_data, synthetic_data):
  qa_dir, manifest = qa_data
  data_dir = synthetic_data.data_dir
  tok = tokenizers.load_tokenizer("spm", data_dir)
  spec = pipeline.PipelineSpec(
    "pddl", "answer", source_buckets=(64, 128), target_buckets=(8, 16), batch_size=8,
    task="qa", qa_dir=qa_dir,
  )  # fmt: skip
  indices, records = pipeline.eval_records(data_dir, "valid_seen", True, spec)
  assert len(indices) == manifest["splits"]["valid_seen"]["dedup"]["questions"]
  batches = list(pipeline.eval_dataset(data_dir, spec, tok, tok, split="valid_seen"))
  assert sum(int(b["example_valid"].sum()) for b in batches) == len(indices)
  row = batches[0]["encoder_input_tokens"][0]
  first = records[0]
  # (the synthetic texts have no "q", ":" or "?": their SentencePiece model lacks them)
  assert list(row[row > 0][:-1]) == tok.encode(first["pddl"].decode())
  assert first["pddl"].decode().startswith("question: ")
  target = batches[0]["decoder_target_tokens"][0]
  assert list(target[target > 0][:-1]) == tok.encode(first["answer"].decode())
  train = iter(pipeline.train_dataset(data_dir, spec, tok, tok, seed=0))
  assert next(train)["encoder_input_tokens"].shape[0] == 8
  with pytest.raises(ValueError, match="task 'qa': expected target_view 'answer'"):
    pipeline.PipelineSpec("pddl", "summary", task="qa")
  with pytest.raises(ValueError, match="task: expected one of"):
    pipeline.PipelineSpec("pddl", "answer", task="quiz")


def test_joint_repeats_summaries_and_refuses_foreign_qa_shards(
  qa_data, synthetic_data, monkeypatch
):
  qa_dir, _ = qa_data
  data_dir = synthetic_data.data_dir
  n_summary = len(shards.open_split(data_dir, "train", ("example_id",)))
  n_questions = len(qa_shards.open_qa_split(qa_dir, "train"))
  joint = qa_shards.TaskSource(data_dir, "train", "joint", "pddl", qa_dir, summary_repeat=3)
  assert len(joint) == 3 * n_summary + n_questions
  assert joint[n_summary]["example_id"] == joint[0]["example_id"]  # the second pass
  assert joint[3 * n_summary]["type"] != b"summary"
  records = qa_shards.open_qa_split(qa_dir, "train")
  shifted = [dict(records[0], source_index=records[0]["source_index"] + 1)] + records[1:]
  monkeypatch.setattr(qa_shards, "open_qa_split", lambda *a: shifted)
  with pytest.raises(ValueError, match="QA shards were built from other summary shards"):
    qa_shards.TaskSource(data_dir, "train", "qa", "pddl", qa_dir)


@pytest.mark.parametrize("arg", ["input=pddl,task=qa", "input=actions,task=joint,summary_repeat=4"])
def test_qa_configs(arg):
  c = config_lib.load_config_file(f"configs/qa.py:{arg}")
  assert c.data.target_view == "answer" and c.model.name == "t5"
  if "joint" in arg:
    assert c.data.task == "joint" and c.data.summary_repeat == 4
    assert c.data.source_view == "actions" and c.data.source_buckets[-1] == 832
    assert {k: e.task for k, e in c.evals.items()} == {
      "valid_seen_qa": "qa",
      "valid_seen_summary": "summarize",
    }
  else:
    assert c.data.task == "qa" and c.evals.valid_seen.task == "qa"
    assert c.data.target_buckets == (8, 16, 32)
  with pytest.raises(ValueError, match="task='summary', expected 'qa' or 'joint'"):
    config_lib.load_config_file("configs/qa.py:task=summary")


def test_qa_vocabulary_extends_the_shared_one_and_reads_every_question(qa_data, synthetic_data):
  qa_dir, manifest = qa_data
  path = manifest["tokenizers"]["words:qa"]["path"]
  assert path == os.path.join(os.path.abspath(qa_dir), "tokenizers", qa_shards.QA_WORDS)
  vocab = tokenizers.load_tokenizer(path)
  shared = tokenizers.load_tokenizer("words:all", synthetic_data.data_dir)
  assert vocab.words[: shared.vocab_size] == shared.words  # a summary model's ids are kept
  assert {"yes", "question", "context", "summarize"} <= set(vocab.words)
  assert "yes" not in shared.words  # why it is needed
  unk_id = vocab.words.index(tokenizers._SPECIALS[2])
  assert unk_id in vocab.encode("zzzunknownword")
  for r in qa_shards.open_qa_split(qa_dir, "train"):
    text = qa_shards.question_source(r["question"], "") + " " + r["answer"]
    ids = vocab.encode(text)
    assert unk_id not in ids, text
    assert vocab.decode(vocab.encode(r["answer"])) == r["answer"]


def test_the_prompt_alone_for_frames_models(qa_data, synthetic_data):
  """Source view 'none': the question (or "summarize:") without a text context, and the frame
  batch maps' fields carried along."""
  qa_dir, _ = qa_data
  data_dir = synthetic_data.data_dir
  summary = shards.open_split(data_dir, "valid_seen")
  questions = qa_shards.open_qa_split(qa_dir, "valid_seen")
  fields = ("task", "num_low_actions")
  joint = qa_shards.TaskSource(data_dir, "valid_seen", "joint", "none", qa_dir, fields=fields)
  assert joint[0]["none"] == b"summarize:" and joint[0]["answer"] == summary[0]["summary"]
  first = joint[len(summary)]
  assert first["none"].decode() == f"question: {questions[0]['question']}"
  s = summary[questions[0]["source_index"]]
  assert (first["task"], first["num_low_actions"]) == (s["task"], s["num_low_actions"])
  assert (
    "num_low_actions" not in qa_shards.TaskSource(data_dir, "valid_seen", "qa", "pddl", qa_dir)[0]
  )
  frames_spec = dict(frame_buckets=(16, 32), target_buckets=(8, 16))
  spec = pipeline.PipelineSpec("none", "answer", task="qa", qa_dir=qa_dir, **frames_spec)
  record = pipeline.open_records(data_dir, "valid_seen", spec)[0]
  assert record["num_low_actions"] == s["num_low_actions"]
  with pytest.raises(ValueError, match="source_view 'none' .* needs frames"):
    pipeline.PipelineSpec("none", "answer", task="qa")
  with pytest.raises(ValueError, match="source_view 'none' .* needs frames and a task"):
    pipeline.PipelineSpec("none", "summary", **frames_spec)
  with pytest.raises(ValueError, match="the prompt is text, but source_view is None"):
    pipeline.PipelineSpec(None, "answer", task="qa", **frames_spec)


def test_frames_qa_configs(tmp_path):
  c = config_lib.load_config_file("configs/frames.py:task=qa")
  assert (c.model.name, c.data.source_view, c.data.task) == ("multimodal", "none", "qa")
  assert c.data.source_tokenizer == c.data.target_tokenizer == "words:qa"
  assert c.data.target_view == "answer" and c.evals.valid_seen.task == "qa"
  qa_dir = str(tmp_path / "qa")
  c = config_lib.load_config_file(
    f"configs/frames.py:model=t5_multimodal,input=pddl,task=joint,qa_dir={qa_dir}"
  )
  assert (c.model.name, c.data.source_view, c.data.qa_dir) == ("t5_multimodal", "pddl", qa_dir)
  assert c.data.source_tokenizer == "spm" and set(c.evals) == {
    "valid_seen_qa",
    "valid_seen_summary",
  }
  c = config_lib.load_config_file(f"configs/frames.py:input=actions,task=qa,qa_dir={qa_dir}")
  assert c.data.source_tokenizer == os.path.join(qa_dir, "tokenizers", qa_shards.QA_WORDS)
  assert c.data.source_buckets[-1] == 832
  with pytest.raises(ValueError, match="model=rnn_frames reads frames only: use model=multimodal"):
    config_lib.load_config_file("configs/frames.py:model=rnn_frames,task=qa")
  with pytest.raises(ValueError, match="the target is the answer"):
    config_lib.load_config_file("configs/frames.py:task=qa,target=pddl")
  with pytest.raises(ValueError, match="task='quiz', expected 'summary' or one of"):
    config_lib.load_config_file("configs/frames.py:task=quiz")
  # configs edited by hand: each problem named by its key
  bad = config_lib.load_config_file("configs/frames.py:task=qa")
  bad.model.name = "rnn_frames"
  with pytest.raises(
    config_checks.ConfigError, match="config.data.task='qa': .* reads frames only"
  ):
    config_checks.validate_config(bad, device_count=1, process_count=1)
  bad = config_lib.load_config_file("configs/frames.py:model=t5_multimodal,task=qa")
  bad.data.source_view = ""
  with pytest.raises(
    config_checks.ConfigError, match="config.data.source_view='': .* set it to 'none'"
  ):
    config_checks.validate_config(bad, device_count=1, process_count=1)
  bad = config_lib.load_config_file("configs/qa.py:task=qa")
  bad.data.source_view = "none"
  with pytest.raises(
    config_checks.ConfigError, match="config.data.source_view='none': .* would see no"
  ):
    config_checks.validate_config(bad, device_count=1, process_count=1)
