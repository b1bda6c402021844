"""The data package on the real ALFRED json_2.1.0 train + valid_seen (``../shared/alfred``).

The expected strings of the hand-checked trajectories were worked out from
their raw ``traj_data.json`` following the documented forms in
``alfsum_jax/data/views.py``, not produced by the code under test.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import random

from alfred_sample import pack, small_alfred_sample
import grain
import numpy as np
import pytest

from alfsum_jax import baselines, evaluation, metrics, retrieval
from alfsum_jax.contract import EOS_ID, UNK_ID
from alfsum_jax.data import alfred, mixture, pipeline, shards, tokenizers

pytestmark = pytest.mark.real_data

TRAIN_ENTRIES, VALID_SEEN_ENTRIES = 21_023, 820
TRAIN_TRAJECTORIES, VALID_SEEN_TRAJECTORIES = 6_574, 251
DEDUP_EXAMPLES, DEDUP_TRAJECTORIES = 244, 70  # the paper's figure


THREE_ANNS = "pick_two_obj_and_place-CellPhone-None-Sofa-224/trial_T20190907_194445_206988"


@pytest.fixture(scope="module")
def real_sample(alfred_shared, tmp_path_factory):
  """150 (+ THREE_ANNS) train + 60 valid_seen real trajectories as a folder and as a ``.tar.xz``: (folder, archive, split file)."""
  out = tmp_path_factory.mktemp("alfred_sample")
  root, split_file = small_alfred_sample(
    alfred_shared.archive,
    alfred_shared.split_file,
    str(out / "sample"),
    counts=(("train", 150), ("valid_seen", 60)),
    extra=(("train", THREE_ANNS),),
  )
  return root, pack(root, str(out / "sample.tar.xz")), split_file


def _example(results, split, task, repeat_idx):
  found = [e for e in results[split].examples if e.task == task and e.repeat_idx == repeat_idx]
  assert len(found) == 1, (split, task, repeat_idx)
  return found[0]


# ============================================================================= counts


def test_counts_dedup_and_absent_split(real_loaded):
  results, provenance = real_loaded
  assert sorted(results) == ["train", "valid_seen"]
  assert provenance["absent_splits"] == ["valid_unseen"]  # absent, not rejected
  train, valid = results["train"].counts(), results["valid_seen"].counts()
  assert (train["entries"], train["examples"], train["trajectories"]) == (
    TRAIN_ENTRIES,
    TRAIN_ENTRIES,
    TRAIN_TRAJECTORIES,
  )
  assert (valid["entries"], valid["examples"], valid["trajectories"]) == (
    VALID_SEEN_ENTRIES,
    VALID_SEEN_ENTRIES,
    VALID_SEEN_TRAJECTORIES,
  )
  assert train["rejected_count"] == valid["rejected_count"] == 0
  assert train["rejected"] == valid["rejected"] == []
  assert (valid["dedup_examples"], valid["dedup_trajectories"]) == (
    DEDUP_EXAMPLES,
    DEDUP_TRAJECTORIES,
  )
  assert (train["dedup_examples"], train["dedup_trajectories"]) == (
    TRAIN_ENTRIES,
    TRAIN_TRAJECTORIES,
  )
  # the dedup flag is per trajectory: all annotations of a trajectory agree
  flags = {}
  for e in results["valid_seen"].examples:
    assert flags.setdefault(e.task, e.pddl_in_train) == e.pddl_in_train
  # one example per split-file entry, in split-file order
  entries = alfred.read_split_file(provenance["split_file"])
  for split in results:
    assert [(e.task, e.repeat_idx) for e in results[split].examples] == entries[split]


def test_archive_reads_exactly_like_the_unpacked_folder(real_sample, real_loaded):
  folder_root, archive, split_file = real_sample
  folder, folder_prov = alfred.load_alfred(folder_root, split_file)
  packed, packed_prov = alfred.load_alfred(archive, split_file)
  assert packed_prov["inputs_sha256"] == folder_prov["inputs_sha256"]
  assert packed_prov["absent_splits"] == folder_prov["absent_splits"] == ["valid_unseen"]
  assert sorted(packed) == sorted(folder) == ["train", "valid_seen"]
  for split in folder:
    assert packed[split].counts() == folder[split].counts()
    assert (
      packed[split].examples == folder[split].examples
    )  # every field of every example, in order
  assert [len({e.task for e in folder[s].examples}) for s in ("train", "valid_seen")] in (
    [150, 60],
    [151, 60],
  )
  # ... and the folder's examples are the full archive's (but for the dedup flag, which depends on all of train)
  full, _ = real_loaded
  for split in folder:
    by_id = {(e.task, e.repeat_idx): e for e in full[split].examples}
    for e in folder[split].examples:
      assert (
        dataclasses.replace(e, pddl_in_train=by_id[e.task, e.repeat_idx].pddl_in_train)
        == by_id[e.task, e.repeat_idx]
      )


def test_file_with_three_annotations_listed_once_gives_one_example(real_loaded, real_sample):
  results, _ = real_loaded
  task = THREE_ANNS
  with open(f"{real_sample[0]}/train/{task}/traj_data.json") as f:
    assert len(json.load(f)["turk_annotations"]["anns"]) == 3
  examples = [e for e in results["train"].examples if e.task == task]
  assert [e.repeat_idx for e in examples] == [0]
  assert examples[0].summary == "Take both phones from the dresser and set them on the sofa."


def test_backspace_in_annotations_is_dropped(real_loaded):
  results, _ = real_loaded
  assert (
    _example(
      results,
      "train",
      "pick_cool_then_place_in_recep-Lettuce-None-SinkBasin-7/trial_T20190909_001149_762893",
      1,
    ).summary
    == "Put cold lettuce in the sink."
  )
  assert (
    _example(
      results,
      "train",
      "pick_two_obj_and_place-KeyChain-None-Drawer-307/trial_T20190919_014613_455486",
      2,
    ).summary
    == "Put two sets of keys in the top drawer of the desk."
  )
  for split in results:
    for e in results[split].examples:
      for text in (e.summary, e.instructions):
        assert text == text.strip() and "  " not in text
        assert not any(ord(c) < 32 or 0x7F <= ord(c) < 0xA0 for c in text), (e.example_id, text)


# ============================================================================= hand-checked views

EGG = "pick_and_place_simple-Egg-None-Microwave-4/trial_T20190906_234406_356490"
LETTUCE = (
  "pick_clean_then_place_in_recep-LettuceSliced-None-CounterTop-19/trial_T20190909_005709_232606"
)
POTATO = (
  "pick_heat_then_place_in_recep-PotatoSliced-None-SinkBasin-13/trial_T20190909_115736_122556"
)


def test_views_egg_in_microwave(real_loaded):
  """Short plan with a PutObject into a receptacle; the annotation has a trailing space."""
  results, _ = real_loaded
  e = _example(results, "valid_seen", EGG, 0)
  assert e.summary == "Put an egg in the microwave."
  assert e.high_descs == (
    "Move to the sink.",
    "Pick up the egg in the sink.",
    "Bring the egg to the microwave.",
    "Put the egg in the microwave.",
  )
  assert e.instructions == (
    "Move to the sink. Pick up the egg in the sink. Bring the egg to the microwave. "
    "Put the egg in the microwave."
  )
  assert (
    e.pddl
    == "GotoLocation sinkbasin, PickupObject egg, GotoLocation microwave, PutObject egg microwave"
  )
  assert e.actions == (
    "LookDown, RotateLeft, MoveAhead, MoveAhead, MoveAhead, MoveAhead, PickupObject egg, "
    "RotateLeft, LookUp, OpenObject microwave, PutObject egg microwave, CloseObject microwave"
  )
  assert e.actions_compact == (
    "LookDown, RotateLeft, MoveAhead x4, PickupObject egg, RotateLeft, LookUp, "
    "OpenObject microwave, PutObject egg microwave, CloseObject microwave"
  )
  assert e.frame_indices == (0, 11, 22, 24, 26, 28, 30, 45, 56, 67, 71, 86, 89)
  assert (e.num_images, e.num_low_actions, e.scene, e.task_type) == (
    90,
    12,
    4,
    "pick_and_place_simple",
  )
  assert e.pddl_params == {
    "mrecep_target": "",
    "object_sliced": False,
    "object_target": "Egg",
    "parent_target": "Microwave",
    "toggle_target": "",
  }
  assert e.pddl_in_train is False
  assert e.example_id == f"valid_seen/{EGG}/0"
  assert (e.task_folder, e.trial) == (
    "pick_and_place_simple-Egg-None-Microwave-4",
    "trial_T20190906_234406_356490",
  )
  other = _example(results, "valid_seen", EGG, 2)
  assert other.summary == "Put a potato in the microwave."
  assert other.instructions == (
    "Turn left, go to the sink. Take the potato in the right of the sink above the "
    "knife. Turn left, face towards the microwave. Put the potato in the microwave."
  )
  assert (other.pddl, other.actions, other.frame_indices) == (e.pddl, e.actions, e.frame_indices)


def test_views_sliced_lettuce_washed_in_sink(real_loaded):
  """Sliced object ids (``Lettuce|...|LettuceSliced_6``), the faucet toggled, a plan that occurs in train."""
  results, _ = real_loaded
  e = _example(results, "valid_seen", LETTUCE, 0)
  assert e.summary == "Put a washed piece of lettuce on the counter by the sink."
  assert e.instructions == (
    "Go to the counter to the left of the toaster. Pick up the butter knife on the counter. Turn to the counter "
    "on the left of the sink. Slice the lettuce on the counter. Move away from the counter. Set the butter "
    "knife in front of the lettuce on the counter. Move back to the counter to the left of the sink. Pick up a "
    "slice of lettuce. Move over to the sink on the right. Wash the lettuce in the sink. Take the cleaned "
    "lettuce to the counter to the left of the sink. Set the lettuce down on the counter."
  )
  assert e.pddl == (
    "GotoLocation countertop, PickupObject butterknife, GotoLocation lettuce, SliceObject lettuce, "
    "GotoLocation countertop, PutObject butterknife countertop, GotoLocation countertop, PickupObject lettuce, "
    "GotoLocation sinkbasin, CleanObject lettuce, GotoLocation countertop, PutObject lettuce countertop"
  )
  assert e.actions == (
    "LookDown, RotateRight, MoveAhead, MoveAhead, RotateLeft, MoveAhead, MoveAhead, PickupObject butterknife, "
    "RotateRight, RotateRight, MoveAhead, RotateLeft, MoveAhead, SliceObject lettuce, RotateLeft, MoveAhead, "
    "RotateRight, RotateRight, PutObject butterknife countertop, MoveAhead, RotateLeft, "
    "PickupObject lettucesliced, RotateRight, MoveAhead, MoveAhead, RotateLeft, LookDown, "
    "PutObject lettucesliced sinkbasin, ToggleObjectOn faucet, ToggleObjectOff faucet, "
    "PickupObject lettucesliced, LookUp, RotateLeft, MoveAhead, MoveAhead, MoveAhead, RotateRight, RotateRight, "
    "PutObject lettucesliced countertop"
  )
  assert e.actions_compact == (
    "LookDown, RotateRight, MoveAhead x2, RotateLeft, MoveAhead x2, PickupObject butterknife, RotateRight x2, "
    "MoveAhead, RotateLeft, MoveAhead, SliceObject lettuce, RotateLeft, MoveAhead, RotateRight x2, "
    "PutObject butterknife countertop, MoveAhead, RotateLeft, PickupObject lettucesliced, RotateRight, "
    "MoveAhead x2, RotateLeft, LookDown, PutObject lettucesliced sinkbasin, ToggleObjectOn faucet, "
    "ToggleObjectOff faucet, PickupObject lettucesliced, LookUp, RotateLeft, MoveAhead x3, RotateRight x2, "
    "PutObject lettucesliced countertop"
  )
  assert e.frame_indices == (
    0,
    11,
    22,
    24,
    26,
    37,
    39,
    41,
    56,
    67,
    78,
    80,
    91,
    93,
    103,
    114,
    116,
    127,
    138,
    153,
    155,
    166,
    181,
    192,
    194,
    196,
    207,
    218,
    233,
    251,
    257,
    272,
    283,
    294,
    296,
    298,
    300,
    311,
    322,
    336,
  )
  assert (e.num_images, e.num_low_actions, e.scene) == (337, 39, 19)
  assert e.pddl_in_train is True
  lowercase = _example(results, "valid_seen", LETTUCE, 2)
  assert (
    lowercase.summary == "put a clean slice of lettuce on to the counter"
  )  # no final mark added


POTATO_ACTIONS = (
  ["LookDown"]
  + ["RotateRight"] * 2
  + ["MoveAhead"] * 12
  + ["RotateLeft"]
  + ["MoveAhead"] * 2
  + ["PickupObject butterknife", "RotateLeft"]
  + ["MoveAhead"] * 8
  + ["RotateLeft"]
  + ["MoveAhead"] * 7
  + ["LookUp", "OpenObject fridge", "SliceObject potato", "CloseObject fridge", "LookDown"]
  + ["RotateRight"] * 2
  + ["MoveAhead"] * 7
  + ["RotateLeft"]
  + ["MoveAhead"] * 4
  + ["LookUp"] * 2
  + ["OpenObject microwave", "PutObject butterknife microwave", "CloseObject microwave"]
  + ["LookDown"] * 2
  + ["RotateLeft"] * 2
  + ["MoveAhead"] * 4
  + ["RotateRight"]
  + ["MoveAhead"] * 7
  + ["LookUp", "OpenObject fridge", "PickupObject potatosliced", "CloseObject fridge", "LookDown"]
  + ["RotateRight"] * 2
  + ["MoveAhead"] * 7
  + ["RotateLeft"]
  + ["MoveAhead"] * 4
  + ["LookUp"] * 2
  + [
    "OpenObject microwave",
    "PutObject potatosliced microwave",
    "CloseObject microwave",
    "ToggleObjectOn microwave",
    "ToggleObjectOff microwave",
    "OpenObject microwave",
    "PickupObject potatosliced",
    "CloseObject microwave",
  ]
  + ["LookDown"] * 2
  + ["RotateRight"] * 2
  + ["MoveAhead"] * 4
  + ["RotateLeft"]
  + ["MoveAhead"] * 4
  + ["LookDown", "PutObject potatosliced sinkbasin"]
)

POTATO_FRAMES = (
  0,
  11,
  22,
  33,
  35,
  37,
  39,
  41,
  43,
  45,
  47,
  49,
  51,
  53,
  55,
  57,
  68,
  70,
  72,
  87,
  98,
  100,
  102,
  104,
  106,
  108,
  110,
  112,
  114,
  125,
  127,
  129,
  131,
  133,
  135,
  137,
  139,
  150,
  154,
  164,
  168,
  179,
  190,
  201,
  203,
  205,
  207,
  209,
  211,
  213,
  215,
  226,
  228,
  230,
  232,
  234,
  245,
  256,
  260,
  275,
  279,
  290,
  301,
  312,
  323,
  325,
  327,
  329,
  331,
  342,
  344,
  346,
  348,
  350,
  352,
  354,
  356,
  367,
  371,
  386,
  390,
  401,
  412,
  423,
  425,
  427,
  429,
  431,
  433,
  435,
  437,
  448,
  450,
  452,
  454,
  456,
  467,
  478,
  482,
  497,
  501,
  519,
  525,
  529,
  544,
  548,
  559,
  570,
  581,
  592,
  594,
  596,
  598,
  600,
  611,
  613,
  615,
  617,
  619,
  630,
  644,
)


def test_views_first_valid_seen_trajectory(real_loaded):
  """The first valid_seen entry: a sliced potato heated and put into the sink (``Sink|...|SinkBasin``)."""
  results, _ = real_loaded
  first = results["valid_seen"].examples[0]
  assert (first.task, first.repeat_idx) == (POTATO, 0)
  assert first.summary == "Place a cooked potato slice in the sink"
  e = _example(results, "valid_seen", POTATO, 1)
  assert e.summary == "Put a cooked piece of potato in the sink."
  assert e.instructions == (
    "Go to the counter across the room from the stove. Pick up the butter knife on the counter. Go to the "
    "fridge. Cut the potato in the fridge. Take the knife to the microwave. Put the knife in the microwave. "
    "Go to the fridge. Pick up the potato slice in the fridge. Take the potato slice to the microwave. Cook the "
    "potato in the microwave. Take the cooked potato slice to the sink. Put the potato slice in the sink."
  )
  assert e.pddl == (
    "GotoLocation countertop, PickupObject butterknife, GotoLocation potato, SliceObject potato, "
    "GotoLocation microwave, PutObject butterknife microwave, GotoLocation fridge, PickupObject potato, "
    "GotoLocation microwave, HeatObject potato, GotoLocation sinkbasin, PutObject potato sinkbasin"
  )
  assert len(POTATO_ACTIONS) == 120
  assert e.actions == ", ".join(POTATO_ACTIONS)
  assert e.actions_compact == (
    "LookDown, RotateRight x2, MoveAhead x12, RotateLeft, MoveAhead x2, PickupObject butterknife, RotateLeft, "
    "MoveAhead x8, RotateLeft, MoveAhead x7, LookUp, OpenObject fridge, SliceObject potato, CloseObject fridge, "
    "LookDown, RotateRight x2, MoveAhead x7, RotateLeft, MoveAhead x4, LookUp x2, OpenObject microwave, "
    "PutObject butterknife microwave, CloseObject microwave, LookDown x2, RotateLeft x2, MoveAhead x4, "
    "RotateRight, MoveAhead x7, LookUp, OpenObject fridge, PickupObject potatosliced, CloseObject fridge, "
    "LookDown, RotateRight x2, MoveAhead x7, RotateLeft, MoveAhead x4, LookUp x2, OpenObject microwave, "
    "PutObject potatosliced microwave, CloseObject microwave, ToggleObjectOn microwave, "
    "ToggleObjectOff microwave, OpenObject microwave, PickupObject potatosliced, CloseObject microwave, "
    "LookDown x2, RotateRight x2, MoveAhead x4, RotateLeft, MoveAhead x4, LookDown, "
    "PutObject potatosliced sinkbasin"
  )
  assert len(POTATO_FRAMES) == 121
  assert e.frame_indices == POTATO_FRAMES
  assert (e.num_images, e.num_low_actions, e.scene) == (645, 120, 13)
  assert e.pddl_params["object_sliced"] is True
  assert e.pddl_in_train is False


# ============================================================================= preprocessing output


def test_manifest_of_the_real_preprocessing(real_preprocessed, real_loaded):
  results, provenance = real_loaded
  manifest = real_preprocessed.manifest
  with open(f"{real_preprocessed.data_dir}/manifest.json") as f:
    assert json.load(f) == manifest
  assert manifest["provenance"]["inputs_sha256"] == provenance["inputs_sha256"]
  assert len(manifest["provenance"]["inputs_sha256"]) == 64
  assert manifest["provenance"]["absent_splits"] == ["valid_unseen"]
  assert sorted(manifest["splits"]) == ["train", "valid_seen"]
  expected = {
    "train": (TRAIN_TRAJECTORIES, TRAIN_ENTRIES, TRAIN_TRAJECTORIES, TRAIN_ENTRIES),
    "valid_seen": (VALID_SEEN_TRAJECTORIES, VALID_SEEN_ENTRIES, DEDUP_TRAJECTORIES, DEDUP_EXAMPLES),
  }
  for split, (trajectories, examples, dedup_trajectories, dedup_examples) in expected.items():
    counts = manifest["splits"][split]
    assert (
      counts["trajectories"],
      counts["examples"],
      counts["dedup_trajectories"],
      counts["dedup_examples"],
    ) == (trajectories, examples, dedup_trajectories, dedup_examples)
    assert counts["rejected"] == [] and counts["rejected_count"] == 0
    assert counts == results[split].counts()
  assert manifest["tokenizers"]["spm"]["vocab_size"] >= 1000


def test_full_records_equal_field_source_and_the_loaded_examples(real_preprocessed, real_loaded):
  results, _ = real_loaded
  fields = shards.TEXT_FIELDS + shards.SCALAR_INT_FIELDS
  rng = random.Random(0)
  for split, count in (("train", TRAIN_ENTRIES), ("valid_seen", VALID_SEEN_ENTRIES)):
    full = shards.open_split(real_preprocessed.data_dir, split)
    fast = shards.open_split(real_preprocessed.data_dir, split, fields)
    assert len(full) == len(fast) == count
    by_id = {e.example_id: e for e in results[split].examples}
    for i in rng.sample(range(count), 150) + [0, count - 1]:
      record, light = full[i], fast[i]
      for f in fields:
        assert light[f] == record[f], (split, i, f)
      example = by_id[record["example_id"].decode()]
      for f in ("summary", "instructions", "pddl", "actions", "actions_compact", "task"):
        assert record[f].decode() == getattr(example, f)
      assert [int(x) for x in record["frame_indices"]] == list(example.frame_indices)
      assert [h.decode() for h in record["high_descs"]] == list(example.high_descs)
      assert bool(record["pddl_in_train"]) == example.pddl_in_train
  flags = shards.open_split(real_preprocessed.data_dir, "valid_seen", ("pddl_in_train",))
  assert sum(1 - flags[i]["pddl_in_train"] for i in range(len(flags))) == DEDUP_EXAMPLES


def test_grain_map_dataset_on_the_tfds_source(real_preprocessed):
  source = shards.open_split(real_preprocessed.data_dir, "valid_seen")
  ds = grain.MapDataset.source(source)
  assert len(ds) == VALID_SEEN_ENTRIES
  assert ds[17]["example_id"] == source[17]["example_id"]
  shuffled = ds.shuffle(seed=3)
  ids = [shuffled[i]["example_id"] for i in range(len(shuffled))]
  assert sorted(ids) == sorted(source[i]["example_id"] for i in range(len(source)))
  assert ids != [source[i]["example_id"] for i in range(len(source))]
  first = next(iter(ds.map(lambda r: r["summary"].decode()).to_iter_dataset()))
  assert first == source[0]["summary"].decode()


def test_real_eval_pipeline_covers_the_dedup_subset(real_preprocessed):
  tok = tokenizers.load_tokenizer("spm", real_preprocessed.data_dir)
  spec = pipeline.PipelineSpec("actions_compact", "summary", batch_size=64)
  ds = pipeline.eval_dataset(real_preprocessed.data_dir, spec, tok, tok, split="valid_seen")
  index = np.concatenate([b["example_index"][b["example_valid"]] for b in ds])
  assert len(ds) == -(-DEDUP_EXAMPLES // 64)
  assert (
    index.tolist() == pipeline.eval_records(real_preprocessed.data_dir, "valid_seen", dedup=True)[0]
  )
  assert len(index) == DEDUP_EXAMPLES


def test_retrieval_index_and_the_floor_on_real_data(real_preprocessed, real_loaded):
  results, _ = real_loaded
  index = retrieval.TrainIndex.open(real_preprocessed.data_dir, "pddl", "summary")
  assert len(index.trajectories) == TRAIN_TRAJECTORIES
  assert {t.task for t in index.trajectories} == {e.task for e in results["train"].examples}
  assert sum(len(t.targets) for t in index.trajectories) == TRAIN_ENTRIES
  # the floor of docs/RESULTS.md (PDDL -> summary, dedup valid_seen, paper protocol)
  rows, records = baselines.nearest_neighbour_rows(real_preprocessed.data_dir, "pddl", "summary")
  assert len(rows) == DEDUP_EXAMPLES
  got = metrics.score_protocols(rows, evaluation.references_by_trajectory(records, "summary"))
  keys = ("rouge1_recall", "rouge2_recall", "rougeL_f1", "bleu", "bleu1_precision")
  assert [round(got[f"paper/{k}"], 3) for k in keys] == [0.503, 0.222, 0.440, 0.329, 0.691]
  # actions -> summary: an action log's neighbours by its interactions (the default) against
  # by every step, navigation counted (the floor measured before; docs/RESULTS.md)
  for navigation, want in (
    (False, [0.500, 0.222, 0.447, 0.325, 0.708]),
    (True, [0.473, 0.189, 0.418, 0.231, 0.643]),
  ):
    rows, records = baselines.nearest_neighbour_rows(
      real_preprocessed.data_dir, "actions_compact", "summary", navigation=navigation
    )
    got = metrics.score_protocols(rows, evaluation.references_by_trajectory(records, "summary"))
    assert [round(got[f"paper/{k}"], 3) for k in keys] == want, navigation
  # by whole steps too, every key weighted by its rarity (retrieval="steps_idf"): the nearest
  # trajectory did the same things to the same objects more often, +.043 / +.013 R-L
  for view, want in (
    ("pddl", [0.545, 0.259, 0.483, 0.377, 0.741]),
    ("actions_compact", [0.520, 0.232, 0.460, 0.342, 0.709]),
  ):
    rows, records = baselines.nearest_neighbour_rows(
      real_preprocessed.data_dir, view, "summary", retrieval_by="steps_idf"
    )
    got = metrics.score_protocols(rows, evaluation.references_by_trajectory(records, "summary"))
    assert [round(got[f"paper/{k}"], 3) for k in keys] == want, view


def test_retrieved_contexts_on_real_data_are_the_index_neighbours(real_preprocessed):
  """data.mixture's vectorised neighbours (a multi-task run's retrieved context) are
  retrieval.TrainIndex's, to the text, for both summary rows' views."""
  data_dir = real_preprocessed.data_dir
  plain = shards.open_split(data_dir, "valid_seen", ("task", "pddl", "actions_compact"))
  sources = {}
  for i in range(len(plain)):
    sources.setdefault(plain[i]["task"].decode(), plain[i])
  for view, by in itertools.product(("pddl", "actions_compact"), ("words", "steps_idf")):
    index = retrieval.TrainIndex.open(data_dir, view, "summary", retrieval=by)
    for k in (1, 2):
      got = mixture.retrieved_contexts(data_dir, "valid_seen", view, "summary", k, by)
      assert got.keys() == sources.keys()
      for task, record in sources.items():
        assert got[task] == " ".join(index.targets(record[view].decode(), k)), (view, by, k, task)
  words = mixture.retrieved_contexts(data_dir, "valid_seen", "pddl", "summary", 1)
  steps = mixture.retrieved_contexts(data_dir, "valid_seen", "pddl", "summary", 1, "steps_idf")
  # a plan that is also in train is found by either (181 of 251); of the 70 whose plan is not
  # (dedup), 32 read another neighbour's annotations
  _, records = pipeline.eval_records(data_dir, "valid_seen", dedup=True)
  dedup = {r["task"].decode() for r in records}
  assert (len(words), len(dedup)) == (251, 70)
  assert sum(words[t] != steps[t] for t in words) == sum(words[t] != steps[t] for t in dedup) == 32
  # on train, the nearest of another plan (valid_seen's dedup holds no plan of train), checked
  # by brute force on the first 150 trajectories
  got = mixture.retrieved_contexts(data_dir, "train", "pddl", "summary", 1)
  assert len(got) == TRAIN_TRAJECTORIES
  index = retrieval.TrainIndex.open(data_dir, "pddl", "summary")
  plans = {t.task: t.words for t in index.trajectories}  # a plan's words: the PDDL view's bag
  texts = shards.open_split(data_dir, "train", ("task", "pddl"))
  plan_of = {texts[i]["task"].decode(): texts[i]["pddl"].decode() for i in range(len(texts))}
  differing = 0
  for query in index.trajectories[:150]:
    others = [t for t in index.trajectories if plan_of[t.task] != plan_of[query.task]]
    best = max(others, key=lambda t: retrieval.overlap(plans[query.task], t.words))
    assert got[query.task] == " ".join(dict.fromkeys(best.targets)), query.task
    differing += index.nearest(" ".join(query.words.elements()), 1)[0].task != best.task
  assert differing > 0  # without the rule some would find a trajectory of their own plan


def test_sentencepiece_trained_on_train_round_trips(real_preprocessed, real_loaded):
  results, _ = real_loaded
  tok = tokenizers.load_tokenizer("spm", real_preprocessed.data_dir)
  assert tok.vocab_size == real_preprocessed.manifest["tokenizers"]["spm"]["vocab_size"]
  sp = tok._sp
  assert (sp.pad_id(), sp.eos_id(), sp.unk_id(), sp.bos_id()) == (0, 1, 2, -1)
  texts = {e.summary for e in results["train"].examples} | {
    e.pddl for e in results["train"].examples
  }
  for e in results["valid_seen"].examples:
    texts |= {e.summary, e.instructions, e.pddl, e.actions, e.actions_compact}
  texts = sorted(texts)
  for text, ids in zip(texts, tok.encode_batch(texts)):
    assert UNK_ID not in ids, text
    assert tok.decode(ids) == text
  ids = tok.encode("Put an egg in the microwave.")
  assert tok.decode(ids + [EOS_ID] + ids) == "Put an egg in the microwave."
  assert (
    len(tok.encode("GotoLocation countertop, PickupObject butterknife")) < 20
  )  # the vocabulary fits the views
