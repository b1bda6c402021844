"""QA shards from the real ALFRED train + valid_seen (skipped without ``../shared/alfred``).

The per-split counts are those this generator gives at seed 0 (measured once, Dec 2026):
a change of the rules must change them knowingly. The rejected episodes are checked
against the plans themselves, and every answer against the rule-based oracle.
"""

from __future__ import annotations

import json
import random
import tarfile

import pytest

from alfsum_jax.data import qa, qa_shards

pytestmark = pytest.mark.real_data

QUESTIONS = {"train": 353_260, "valid_seen": 13_859}
DEDUP_QUESTIONS = 4_063  # valid_seen, the 244 annotations whose plan is not in train
REJECTED = {
  "train": {
    "a CleanObject step with an empty argument": 54,
    "a HeatObject step with an empty argument": 9,
    "a CoolObject step with an empty argument": 3,
  },
  "valid_seen": {"a CoolObject step with an empty argument": 6},
}


@pytest.fixture(scope="module")
def real_qa(real_preprocessed, tmp_path_factory):
  out = str(tmp_path_factory.mktemp("qa_real"))
  manifest = qa_shards.build_qa(
    real_preprocessed.data_dir, out, seed=0, alfred_root=real_preprocessed.alfred_root
  )
  return out, manifest


def test_counts_per_split_and_type(real_qa, real_preprocessed):
  out, manifest = real_qa
  for split, c in manifest["splits"].items():
    assert c["questions"] == QUESTIONS[split]
    assert c["yes_fraction"] == 0.5
    assert c["rejected_reasons"] == REJECTED[split]
    assert all(c["by_type"][t] > 0 for t in qa.TYPES), c["by_type"]
    assert c["episodes"] == real_preprocessed.manifest["splits"][split]["examples"]
  assert manifest["splits"]["valid_seen"]["dedup"]["questions"] == DEDUP_QUESTIONS
  assert manifest["splits"]["valid_seen"]["dedup"]["yes_fraction"] == 0.5


def test_rejected_episodes_are_those_with_an_empty_plan_argument(real_qa, real_preprocessed):
  _, manifest = real_qa
  for split in QUESTIONS:
    records = qa_shards.read_records(real_preprocessed.data_dir, split)
    empty = {r["example_id"] for r in records if "Object ," in r["pddl"] + ","}
    rejected = {r["example_id"] for r in manifest["splits"][split]["rejected"]}
    assert rejected == empty


def test_every_answer_is_the_oracles_and_was_there_is_the_scenes(real_qa, real_preprocessed):
  out, _ = real_qa
  records = qa_shards.read_records(real_preprocessed.data_dir, "valid_seen")
  episodes = {
    r["example_id"]: qa.episode_from_example(r, i)
    for i, r in enumerate(records)
    if "Object ," not in r["pddl"] + ","  # the rejected ones (above) have no question
  }
  questions = qa_shards.open_qa_split(out, "valid_seen")
  for q in questions:
    assert qa.answer_from_plan(episodes[q["example_id"]], q["question"], q["type"]) == q["answer"]
  # "no, there was no X": X is absent from the raw file's scene.object_poses
  absent = [q for q in questions if q["type"] == "was_there" and q["answer"] == "no"]
  sample = {q["task"]: q for q in random.Random(0).sample(absent, 20)}
  with tarfile.open(real_preprocessed.alfred_root, mode="r|*") as tar:
    for member in tar:
      parts = member.name.split("/")
      task = "/".join(parts[-3:-1])
      if parts[-1] == "traj_data.json" and parts[-4] == "valid_seen" and task in sample:
        names = {
          p["objectName"].split("_")[0].lower()
          for p in json.load(tar.extractfile(member))["scene"]["object_poses"]
        }
        obj = sample.pop(task)["question"].removeprefix("was there ").split(" ", 1)[1][:-1]
        assert obj not in names
        if not sample:
          break
  assert not sample
