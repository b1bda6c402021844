"""The data package on synthetic trajectories (fast): views, bad input, dedup, shards, grain pipeline, tokenizers."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tarfile
import time

import numpy as np
import pytest

from alfsum_jax.contract import EOS_ID, PAD_ID, UNK_ID
from alfsum_jax.data import alfred, pipeline, preprocess, shards, synthetic, tokenizers, views
from alfsum_jax.data.alfred import AlfredError
from alfsum_jax.data.views import FieldError

# ============================================================================= views


@pytest.mark.parametrize(
  "raw, expected",
  [
    ("Put the mug on the table.", "Put the mug on the table."),
    ("  Put  the\tmug\non the   table.  ", "Put the mug on the table."),
    ("Put the mug on the table .", "Put the mug on the table."),
    ("Go left , then right ; stop !", "Go left, then right; stop!"),
    ("Turn on the lamp..", "Turn on the lamp."),
    ("Turn on the lamp. . .", "Turn on the lamp."),
    ("Really?!", "Really?"),
    ("Wait... then go.", "Wait... then go."),  # only the final run collapses
    (
      "put a clean slice of lettuce on to the counter",
      "put a clean slice of lettuce on to the counter",
    ),
    ("PUT The Mug", "PUT The Mug"),  # case kept
    ("\x08Put cold lettuce in the sink.", "Put cold lettuce in the sink."),  # real train data
    ("a\x00b\x1bc", "abc"),
    ("  \n\t ", ""),
    ("", ""),
  ],
)
def test_normalize_text(raw, expected):
  assert views.normalize_text(raw) == expected


@pytest.mark.parametrize(
  "object_id, expected",
  [
    ("AlarmClock|-01.35|+01.24|-00.65", "alarmclock"),
    ("Microwave|-00.37|+01.11|+00.43", "microwave"),
    ("Apple|-01.49|+00.97|-01.03|AppleSliced_1", "applesliced"),
    ("Bread|+00.10|+00.95|-02.20|BreadSliced_10", "breadsliced"),
    ("Sink|-04.19|+00.92|+03.28|SinkBasin", "sinkbasin"),  # fifth field without a _N suffix
    ("Bathtub|-01.55|+00.36|+00.63|BathtubBasin", "bathtubbasin"),
    ("Mug", "mug"),
  ],
)
def test_object_type(object_id, expected):
  assert views.object_type(object_id) == expected


def test_action_steps_objects_and_receptacles():
  low = [
    {"api_action": {"action": "MoveAhead", "forceAction": True, "moveMagnitude": 0.25}},
    {"api_action": {"action": "PickupObject", "objectId": "Apple|+01|+02|+03|AppleSliced_2"}},
    {
      "api_action": {
        "action": "PutObject",
        "objectId": "Apple|+01|+02|+03|AppleSliced_2",
        "receptacleObjectId": "Fridge|-00.32|00.00|+03.60",
        "forceAction": True,
      }
    },
    # coordinateReceptacleObjectId / cleanObjectId are not the receptacle
    {
      "api_action": {
        "action": "ToggleObjectOn",
        "objectId": "Faucet|-01.79|+01.14|-03.91",
        "cleanObjectId": "Lettuce|-01.32|+00.99|-03.76",
        "coordinateReceptacleObjectId": ["SinkBasin", [1.0, 2.0]],
      }
    },
  ]
  assert views.action_steps(low) == (
    "MoveAhead",
    "PickupObject applesliced",
    "PutObject applesliced fridge",
    "ToggleObjectOn faucet",
  )


@pytest.mark.parametrize(
  "low, field",
  [
    ({"api_action": {}}, "plan.low_actions"),
    ([], "plan.low_actions"),
    (
      [{"api_action": {"action": "MoveAhead"}}, {"discrete_action": {}}],
      "plan.low_actions[1].api_action",
    ),
    ([{"api_action": {"action": 3}}], "plan.low_actions[0].api_action.action"),
    (
      [{"api_action": {"action": "PickupObject", "objectId": None}}],
      "plan.low_actions[0].api_action.objectId",
    ),
    (
      [{"api_action": {"action": "PutObject", "objectId": "Mug|1|2|3", "receptacleObjectId": 7}}],
      "plan.low_actions[0].api_action.receptacleObjectId",
    ),
  ],
)
def test_action_steps_errors_name_the_field(low, field):
  with pytest.raises(FieldError) as info:
    views.action_steps(low)
  assert info.value.field == field
  assert repr(field) in str(info.value)


def test_pddl_steps_and_text():
  high = [
    {"discrete_action": {"action": "GotoLocation", "args": ["dresser"]}},
    {"discrete_action": {"action": "PickupObject", "args": ["alarmclock"]}},
    {"discrete_action": {"action": "PutObject", "args": ["alarmclock", "desk"]}},
    {"discrete_action": {"action": "NoOp", "args": []}},
  ]
  steps = views.pddl_steps(high)
  assert steps == (
    ("GotoLocation", ("dresser",)),
    ("PickupObject", ("alarmclock",)),
    ("PutObject", ("alarmclock", "desk")),
  )
  assert (
    views.pddl_text(steps)
    == "GotoLocation dresser, PickupObject alarmclock, PutObject alarmclock desk"
  )


@pytest.mark.parametrize(
  "high, field",
  [
    ("GotoLocation", "plan.high_pddl"),
    ([{"discrete_action": {"action": "NoOp", "args": []}}], "plan.high_pddl"),
    ([{"high_idx": 0}], "plan.high_pddl[0].discrete_action"),
    ([{"discrete_action": {"args": []}}], "plan.high_pddl[0].discrete_action.action"),
    (
      [{"discrete_action": {"action": "GotoLocation", "args": "desk"}}],
      "plan.high_pddl[0].discrete_action.args",
    ),
    (
      [{"discrete_action": {"action": "GotoLocation", "args": [1]}}],
      "plan.high_pddl[0].discrete_action.args",
    ),
  ],
)
def test_pddl_steps_errors(high, field):
  with pytest.raises(FieldError) as info:
    views.pddl_steps(high)
  assert info.value.field == field


@pytest.mark.parametrize(
  "steps, expected",
  [
    (["MoveAhead"] * 3 + ["RotateLeft", "MoveAhead"], "MoveAhead x3, RotateLeft, MoveAhead"),
    (
      ["LookDown", "LookDown", "PickupObject mug", "PickupObject mug", "PickupObject apple"],
      "LookDown x2, PickupObject mug x2, PickupObject apple",
    ),
    (["RotateLeft", "RotateRight", "RotateLeft"], "RotateLeft, RotateRight, RotateLeft"),
    (["MoveAhead"], "MoveAhead"),
    (["MoveAhead"] * 12, "MoveAhead x12"),
  ],
)
def test_actions_compact_runs(steps, expected):
  assert views.actions_compact_text(steps) == expected
  assert views.actions_text(steps) == ", ".join(steps)


def test_frame_indices_first_frame_per_action_then_stop_frame():
  images = [
    {"low_idx": 0},
    {"low_idx": 0},
    {"low_idx": 1},
    {"low_idx": 1},
    {"low_idx": 1},
    {"low_idx": 2},
    {"low_idx": 2},
  ]
  assert views.frame_indices(images, 3) == (0, 2, 5, 6)
  assert views.frame_indices([{"low_idx": 0}], 1) == (0, 0)


@pytest.mark.parametrize(
  "images, num, field, reason",
  [
    ([], 2, "images", "non-empty"),
    ("000.png", 2, "images", "non-empty"),
    ([{"low_idx": 0}, {"low_idx": 2}], 2, "images[1].low_idx", "out of range"),
    ([{"low_idx": -1}, {"low_idx": 0}], 1, "images[0].low_idx", "out of range"),
    ([{"low_idx": 0}, {"image_name": "1.png"}], 2, "images[1].low_idx", "missing"),
    ([{"low_idx": "0"}], 1, "images[0].low_idx", "expected int"),
    ([{"low_idx": True}], 2, "images[0].low_idx", "expected int"),
    ([{"low_idx": 0}, {"low_idx": 2}], 3, "images", "no frame for low-level action(s) [1]"),
    (["000.png"], 1, "images[0]", "expected an object"),
  ],
)
def test_frame_indices_errors(images, num, field, reason):
  with pytest.raises(FieldError) as info:
    views.frame_indices(images, num)
  assert info.value.field == field
  assert reason in info.value.reason


# ============================================================================= bad input

TASK_INDEX = 1  # the train trajectory the bad-input cases break


def _small_alfred(tmp_path, **kw):
  sizes = dict(num_train=4, num_valid_seen=2, num_valid_unseen=0, num_annotations=3, seed=5)
  sizes.update(kw)
  root, split_file = synthetic.write_synthetic_alfred(str(tmp_path / "alfred"), **sizes)
  with open(split_file) as f:
    entries = json.load(f)
  return root, split_file, entries


def _traj_path(root, split, task):
  return os.path.join(root, split, task, alfred.TRAJ_FILE)


def _edit_json(path, fn):
  with open(path) as f:
    data = json.load(f)
  fn(data)
  with open(path, "w") as f:
    json.dump(data, f)


def _write_bytes(data: bytes):
  def apply(path):
    with open(path, "wb") as f:
      f.write(data)

  return apply


def _json_edit(fn):
  return lambda path: _edit_json(path, fn)


def _make_directory(path):
  os.remove(path)
  os.makedirs(path)


def _set(keys, value):
  def fn(data):
    node = data
    for k in keys[:-1]:
      node = node[k]
    node[keys[-1]] = value

  return fn


def _delete(keys):
  def fn(data):
    node = data
    for k in keys[:-1]:
      node = node[k]
    del node[keys[-1]]

  return fn


def _first_interaction(data):
  return next(i for i, a in enumerate(data["plan"]["low_actions"]) if "objectId" in a["api_action"])


def _bad_object_id(data):
  data["plan"]["low_actions"][_first_interaction(data)]["api_action"]["objectId"] = 17


def _low_idx_past_end(data):
  data["images"][3]["low_idx"] = len(data["plan"]["low_actions"])


def _not_utf8(path):
  with open(path, "rb") as f:
    raw = f.read()
  with open(path, "wb") as f:  # a Latin-1 byte inside a JSON string
    f.write(raw.replace(b'"task_desc": "', b'"task_desc": "caf\xe9 ', 1))


# name -> (mutation of the file, expected field (or a function of the clean file), reason fragment,
#          rejected repeat_idx values)
BAD_INPUTS = {
  "missing_file": (os.remove, "", "file not found", {0, 1, 2}),
  "directory_instead_of_file": (_make_directory, "", "directory", {0, 1, 2}),
  "not_json": (_write_bytes(b'{"plan": {"high_pddl": ['), "", "not valid JSON", {0, 1, 2}),
  "json_not_object": (_write_bytes(b"[1, 2]"), "", "expected a JSON object", {0, 1, 2}),
  "not_utf8": (_not_utf8, "", "not UTF-8", {0, 1, 2}),
  "no_plan": (_json_edit(_delete(["plan"])), "plan", "missing", {0, 1, 2}),
  "high_pddl_not_list": (
    _json_edit(_set(["plan", "high_pddl"], {"0": "GotoLocation"})),
    "plan.high_pddl",
    "expected list",
    {0, 1, 2},
  ),
  "high_pddl_only_noop": (
    _json_edit(_set(["plan", "high_pddl"], [{"discrete_action": {"action": "NoOp", "args": []}}])),
    "plan.high_pddl",
    "NoOp",
    {0, 1, 2},
  ),
  "no_low_actions": (
    _json_edit(_delete(["plan", "low_actions"])),
    "plan.low_actions",
    "missing",
    {0, 1, 2},
  ),
  "low_action_without_api_action": (
    _json_edit(_set(["plan", "low_actions", 2], {"high_idx": 0})),
    "plan.low_actions[2].api_action",
    "missing",
    {0, 1, 2},
  ),
  "object_id_not_string": (
    _json_edit(_bad_object_id),
    lambda d: f"plan.low_actions[{_first_interaction(d)}].api_action.objectId",
    "expected str",
    {0, 1, 2},
  ),
  "no_images": (_json_edit(_delete(["images"])), "images", "missing", {0, 1, 2}),
  "images_not_list": (
    _json_edit(_set(["images"], "000000000.png")),
    "images",
    "expected list",
    {0, 1, 2},
  ),
  "low_idx_out_of_range": (
    _json_edit(_low_idx_past_end),
    "images[3].low_idx",
    "out of range",
    {0, 1, 2},
  ),
  "low_idx_not_int": (
    _json_edit(_set(["images", 0, "low_idx"], "0")),
    "images[0].low_idx",
    "expected int",
    {0, 1, 2},
  ),
  "scene_num_missing": (
    _json_edit(_delete(["scene", "scene_num"])),
    "scene.scene_num",
    "missing",
    {0, 1, 2},
  ),
  "pddl_params_not_object": (
    _json_edit(_set(["pddl_params"], [])),
    "pddl_params",
    "expected dict",
    {0, 1, 2},
  ),
  "anns_not_list": (
    _json_edit(_set(["turk_annotations", "anns"], {})),
    "turk_annotations.anns",
    "expected list",
    {0, 1, 2},
  ),
  "task_desc_empty": (
    _json_edit(_set(["turk_annotations", "anns", 1, "task_desc"], " \n\t ")),
    "turk_annotations.anns[1].task_desc",
    "empty",
    {1},
  ),
  "task_desc_not_string": (
    _json_edit(_set(["turk_annotations", "anns", 0, "task_desc"], ["Put"])),
    "turk_annotations.anns[0].task_desc",
    "expected str",
    {0, 1, 2},
  ),
  "high_descs_has_empty": (
    _json_edit(_set(["turk_annotations", "anns", 2, "high_descs", 1], "  ")),
    "turk_annotations.anns[2].high_descs",
    "empty",
    {2},
  ),
  "repeat_idx_beyond_annotations": (
    _json_edit(lambda d: d["turk_annotations"]["anns"].pop()),
    "turk_annotations.anns",
    "repeat_idx 2 but only 2",
    {2},
  ),
}


def _entry_set(entries):
  return [(e["task"], e["repeat_idx"]) for e in entries]


def _check_accounting(result, entries):
  """Every split-file entry is exactly one example or one rejected entry."""
  got = [(e.task, e.repeat_idx) for e in result.examples] + [
    (r.task, r.repeat_idx) for r in result.rejected
  ]
  assert sorted(got) == sorted(_entry_set(entries))
  assert len(result.examples) + len(result.rejected) == result.entries == len(entries)


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_input_is_rejected_with_path_and_field(tmp_path, name):
  root, split_file, entries = _small_alfred(tmp_path)
  tasks = list(dict.fromkeys(e["task"] for e in entries["train"]))
  bad_task = tasks[TASK_INDEX]
  path = _traj_path(root, "train", bad_task)
  mutate, field, reason, bad_repeats = BAD_INPUTS[name]
  if callable(field):  # depends on the generated plan
    with open(path) as f:
      field = field(json.load(f))
  mutate(path)

  results, provenance = alfred.load_alfred(
    root, split_file, ["train", "valid_seen"], on_error="skip"
  )
  train = results["train"]
  assert [(r.task, r.repeat_idx) for r in train.rejected] == [
    (bad_task, k) for k in sorted(bad_repeats)
  ]
  for r in train.rejected:
    assert (r.path, r.field, r.split) == (path, field, "train")
    assert reason in r.reason, r.reason
  _check_accounting(train, entries["train"])
  # the run went on: every other trajectory and the other split are complete
  assert {e.task for e in train.examples} >= set(tasks) - {bad_task}
  assert len(results["valid_seen"].examples) == len(entries["valid_seen"])
  assert results["valid_seen"].rejected == []
  assert train.counts()["rejected_count"] == len(bad_repeats)
  assert provenance["absent_splits"] == []  # valid_unseen was not asked for

  with pytest.raises(AlfredError) as info:
    alfred.load_alfred(root, split_file, ["train", "valid_seen"], on_error="fail")
  assert (info.value.path, info.value.field) == (path, field)
  assert path in str(info.value) and reason in str(info.value)
  if field:
    assert repr(field) in str(info.value)


def test_many_bad_inputs_at_once_account_for_every_entry(tmp_path):
  root, split_file, entries = _small_alfred(tmp_path, num_train=8, num_valid_seen=3)
  tasks = list(dict.fromkeys(e["task"] for e in entries["train"]))
  for task, name in zip(
    tasks,
    [
      "missing_file",
      "not_json",
      "task_desc_empty",
      "repeat_idx_beyond_annotations",
      "low_idx_out_of_range",
    ],
  ):
    BAD_INPUTS[name][0](_traj_path(root, "train", task))
  results, _ = alfred.load_alfred(root, split_file, ["train", "valid_seen"])
  _check_accounting(results["train"], entries["train"])
  assert len(results["train"].rejected) == 3 + 3 + 1 + 1 + 3
  assert len(results["train"].examples) == 8 * 3 - 11
  _check_accounting(results["valid_seen"], entries["valid_seen"])


def test_split_file_errors_name_path_and_field(tmp_path):
  bad = tmp_path / "oct21.json"
  with pytest.raises(AlfredError, match="split file not found"):
    alfred.read_split_file(str(tmp_path / "nope.json"))
  bad.write_bytes(b"{\xff}")
  with pytest.raises(AlfredError, match="not a UTF-8 JSON split file"):
    alfred.read_split_file(str(bad))
  bad.write_text(
    json.dumps({"train": [{"task": "a/b", "repeat_idx": 0}, {"task": "a/b", "repeat_idx": -1}]})
  )
  with pytest.raises(AlfredError) as info:
    alfred.read_split_file(str(bad))
  assert info.value.field == "train[1].repeat_idx" and str(bad) in str(info.value)
  bad.write_text(json.dumps({"train": [{"repeat_idx": 0}]}))
  with pytest.raises(AlfredError) as info:
    alfred.read_split_file(str(bad))
  assert info.value.field == "train[0].task"
  bad.write_text(json.dumps({"train": [{"task": "a/b", "repeat_idx": 0}]}))
  with pytest.raises(AlfredError, match="split not in the split file"):
    alfred.load_alfred(str(tmp_path), str(bad), ["train", "valid_seen"])


def test_missing_root_and_non_archive_are_clear_errors(tmp_path):
  split_file = tmp_path / "oct21.json"
  split_file.write_text(json.dumps({"train": [{"task": "a/b", "repeat_idx": 0}]}))
  with pytest.raises(AlfredError, match="ALFRED root not found"):
    alfred.load_alfred(str(tmp_path / "nothing"), str(split_file), ["train"])
  junk = tmp_path / "junk.tar.gz"
  junk.write_bytes(b"not a tar file at all")
  with pytest.raises(AlfredError, match="not a tar archive"):
    alfred.load_alfred(str(junk), str(split_file), ["train"])


def test_absent_split_is_reported_not_rejected(tmp_path):
  root, split_file, entries = _small_alfred(tmp_path, num_valid_unseen=2)
  shutil.rmtree(os.path.join(root, "valid_unseen"))
  results, provenance = alfred.load_alfred(root, split_file)
  assert sorted(results) == ["train", "valid_seen"]
  assert provenance["absent_splits"] == ["valid_unseen"]
  assert all(not r.rejected for r in results.values())
  assert len(entries["valid_unseen"]) == 6


def test_validation_without_train_is_an_error(tmp_path):
  root, split_file, _ = _small_alfred(tmp_path)
  shutil.rmtree(os.path.join(root, "train"))
  with pytest.raises(AlfredError, match="train split is needed"):
    alfred.load_alfred(root, split_file, ["valid_seen"])


# ============================================================================= tar archives


def _tar(root, path, mode="w:gz"):
  with tarfile.open(path, mode) as tar:
    tar.add(root, arcname="json_2.1.0")
  return path


def _comparable(results):
  return {
    s: (
      [e for e in r.examples],
      [(r2.task, r2.repeat_idx, r2.field) for r2 in r.rejected],
      r.counts()["examples"],
    )
    for s, r in results.items()
  }


def test_tar_gz_reads_like_the_folder_including_bad_files(tmp_path):
  root, split_file, entries = _small_alfred(
    tmp_path, num_train=6, num_valid_seen=3, num_valid_unseen=2
  )
  tasks = list(dict.fromkeys(e["task"] for e in entries["train"]))
  BAD_INPUTS["not_json"][0](_traj_path(root, "train", tasks[0]))
  BAD_INPUTS["task_desc_empty"][0](_traj_path(root, "train", tasks[2]))
  os.remove(_traj_path(root, "valid_seen", entries["valid_seen"][0]["task"]))
  archive = _tar(root, str(tmp_path / "alfred.tar.gz"))

  folder, folder_prov = alfred.load_alfred(root, split_file)
  packed, packed_prov = alfred.load_alfred(archive, split_file)
  assert _comparable(packed) == _comparable(folder)
  assert packed_prov["inputs_sha256"] == folder_prov["inputs_sha256"]
  assert packed_prov["absent_splits"] == folder_prov["absent_splits"] == []
  assert len(folder["train"].rejected) == 4 and len(folder["valid_seen"].rejected) == 3
  for r in packed["train"].rejected:
    assert r.path == f"{archive}!train/{r.task}/{alfred.TRAJ_FILE}"
  # another archive of the same files hashes the same; other content does not
  plain = _tar(root, str(tmp_path / "alfred.tar"), "w")
  assert alfred.load_alfred(plain, split_file)[1]["inputs_sha256"] == folder_prov["inputs_sha256"]
  BAD_INPUTS["task_desc_empty"][0](_traj_path(root, "train", tasks[3]))
  assert alfred.load_alfred(root, split_file)[1]["inputs_sha256"] != folder_prov["inputs_sha256"]


def test_split_whose_listed_files_are_all_missing_is_rejected_in_folder_and_archive(tmp_path):
  root, split_file, entries = _small_alfred(tmp_path)
  # the split file names valid_seen trials that the data does not hold (another ALFRED version)
  entries["valid_seen"] = [
    {"task": e["task"] + "_other", "repeat_idx": e["repeat_idx"]} for e in entries["valid_seen"]
  ]
  with open(split_file, "w") as f:
    json.dump(entries, f)
  archive = _tar(root, str(tmp_path / "alfred.tar.gz"))
  for source in (root, archive):
    results, provenance = alfred.load_alfred(source, split_file, ["train", "valid_seen"])
    assert provenance["absent_splits"] == [], source
    assert results["valid_seen"].examples == []
    assert len(results["valid_seen"].rejected) == len(entries["valid_seen"]) == 6
    _check_accounting(results["valid_seen"], entries["valid_seen"])


def test_directory_member_in_archive_is_rejected(tmp_path):
  root, split_file, entries = _small_alfred(tmp_path)
  task = entries["train"][0]["task"]
  _make_directory(_traj_path(root, "train", task))
  archive = _tar(root, str(tmp_path / "alfred.tar.gz"))
  results, _ = alfred.load_alfred(archive, split_file, ["train"])
  assert [(r.task, r.field) for r in results["train"].rejected] == [(task, "")] * 3
  assert "not a regular file" in results["train"].rejected[0].reason


# ============================================================================= dedup


def _independent_pddl_key(path):
  with open(path) as f:
    data = json.load(f)
  return tuple(
    (s["discrete_action"]["action"], tuple(s["discrete_action"]["args"]))
    for s in data["plan"]["high_pddl"]
    if s["discrete_action"]["action"] != "NoOp"
  )


def test_dedup_flags_exactly_validation_examples_whose_pddl_is_in_train(synthetic_alfred):
  root, split_file = synthetic_alfred
  entries = alfred.read_split_file(split_file)
  results, _ = alfred.load_alfred(root, split_file)
  train_keys = {_independent_pddl_key(_traj_path(root, "train", t)) for t, _ in entries["train"]}
  assert not any(e.pddl_in_train for e in results["train"].examples)
  for split in ("valid_seen", "valid_unseen"):
    expected = {
      (t, k)
      for t, k in entries[split]
      if _independent_pddl_key(_traj_path(root, split, t)) in train_keys
    }
    got = {(e.task, e.repeat_idx) for e in results[split].examples if e.pddl_in_train}
    assert got == expected
    assert 0 < len(got) < len(entries[split]), "the synthetic data must exercise both outcomes"
    counts = results[split].counts()
    assert counts["dedup_examples"] == len(entries[split]) - len(expected)
    assert counts["dedup_trajectories"] == len(
      {t for t, _ in entries[split]} - {t for t, _ in expected}
    )


def test_dedup_is_exact_sequence_equality(tmp_path):
  root, split_file, entries = _small_alfred(tmp_path, num_train=3, num_valid_seen=3)
  train_tasks = list(dict.fromkeys(e["task"] for e in entries["train"]))
  valid_tasks = list(dict.fromkeys(e["task"] for e in entries["valid_seen"]))
  with open(_traj_path(root, "train", train_tasks[0])) as f:
    train_high = json.load(f)["plan"]["high_pddl"]
  same = [dict(h) for h in train_high]
  reordered = same[:-1][::-1] + same[-1:]
  extra_noop = same[:1] + [{"discrete_action": {"action": "NoOp", "args": []}}] + same[1:]
  _edit_json(
    _traj_path(root, "valid_seen", valid_tasks[0]), _set(["plan", "high_pddl"], extra_noop)
  )
  _edit_json(_traj_path(root, "valid_seen", valid_tasks[1]), _set(["plan", "high_pddl"], reordered))
  _edit_json(_traj_path(root, "valid_seen", valid_tasks[2]), _set(["plan", "high_pddl"], same[1:]))
  results, _ = alfred.load_alfred(root, split_file, ["valid_seen"])
  flags = {e.task: e.pddl_in_train for e in results["valid_seen"].examples}
  assert flags == {valid_tasks[0]: True, valid_tasks[1]: False, valid_tasks[2]: False}


# ============================================================================= preprocess + shards


def test_preprocess_writes_shards_manifest_and_tokenizers(synthetic_data, synthetic_alfred):
  out, manifest = synthetic_data.data_dir, synthetic_data.manifest
  results, provenance = alfred.load_alfred(*synthetic_alfred)
  with open(os.path.join(out, "manifest.json")) as f:
    assert json.load(f) == manifest
  assert manifest["format"] == "alfred_text/1.0.0"
  assert manifest["provenance"] == provenance
  assert set(manifest["splits"]) == {"train", "valid_seen", "valid_unseen"}
  for split, result in results.items():
    assert manifest["splits"][split] == result.counts()
  for name in ("dataset_info.json", "features.json"):
    assert os.path.isfile(os.path.join(shards.shard_dir(out), name))
  tok = manifest["tokenizers"]
  assert set(tok) == {"spm", "words:all"} | {f"words:{v}" for v in preprocess.WORD_VIEWS}
  for spec, info in tok.items():
    assert os.path.isfile(os.path.join(out, info["path"]))
    assert tokenizers.load_tokenizer(spec, out).vocab_size == info["vocab_size"]
  assert 100 < tok["spm"]["vocab_size"] <= 300
  shared = set(tokenizers.load_tokenizer("words:all", out).words)
  for view in preprocess.WORD_VIEWS:  # the shared vocabulary is the union of the views'
    assert set(tokenizers.load_tokenizer(f"words:{view}", out).words) <= shared


def test_shards_hold_every_example_exactly(synthetic_data, synthetic_alfred):
  results, _ = alfred.load_alfred(*synthetic_alfred)
  for split, result in results.items():
    source = shards.open_split(synthetic_data.data_dir, split)
    assert len(source) == len(result.examples)
    stored = {}
    for i in range(len(source)):
      record = source[i]
      stored[record["example_id"].decode()] = record
    assert sorted(stored) == sorted(e.example_id for e in result.examples)
    for example in result.examples:
      want = shards.example_record(example)
      got = stored[example.example_id]
      assert set(got) == set(want)
      for key, value in want.items():
        stored_value = got[key]
        if key == "high_descs":
          stored_value = [h.decode() for h in stored_value]
        elif key == "frame_indices":
          stored_value = [int(x) for x in stored_value]
        elif isinstance(stored_value, bytes):
          stored_value = stored_value.decode()
        assert stored_value == value, (example.example_id, key)
      assert json.loads(got["pddl_params"]) == example.pddl_params


def test_field_source_equals_full_records(synthetic_data):
  fields = shards.TEXT_FIELDS + shards.SCALAR_INT_FIELDS + shards.TEXT_LIST_FIELDS
  for split in ("train", "valid_seen"):
    full = shards.open_split(synthetic_data.data_dir, split)
    fast = shards.open_split(synthetic_data.data_dir, split, fields)
    assert len(fast) == len(full)
    for i in range(0, len(full), 7):
      record, light = full[i], fast[i]
      assert set(light) == set(fields)
      for f in fields:
        want = tuple(record[f]) if f in shards.TEXT_LIST_FIELDS else record[f]
        assert light[f] == want, (i, f)
      assert len(light["high_descs"]) >= 1 and isinstance(light["high_descs"][0], bytes)


def test_open_split_errors(synthetic_data, tmp_path):
  with pytest.raises(FileNotFoundError, match="run python -m alfsum_jax.data.preprocess"):
    shards.open_split(str(tmp_path), "train")
  with pytest.raises(KeyError, match="not preprocessed"):
    shards.open_split(synthetic_data.data_dir, "tests_seen")
  with pytest.raises(KeyError, match="not scalar record fields"):
    shards.open_split(synthetic_data.data_dir, "train", ("summary", "frame_indices"))


def test_example_from_json_bytes_without_annotations():
  _, traj = synthetic.make_trajectory(3, seed=1)
  traj["turk_annotations"]["anns"] = []
  example = alfred.example_from_json_bytes(json.dumps(traj).encode())
  assert example.summary == "(none)"
  assert example.pddl == views.pddl_text(views.pddl_steps(traj["plan"]["high_pddl"]))
  assert example.num_low_actions == len(traj["plan"]["low_actions"])
  del traj["images"]
  with pytest.raises(AlfredError) as info:
    alfred.example_from_json_bytes(json.dumps(traj).encode(), path="robot.json")
  assert info.value.field == "images" and "robot.json" in str(info.value)


# ============================================================================= grain pipeline


@pytest.fixture(scope="module")
def spm(synthetic_data):
  return tokenizers.load_tokenizer("spm", synthetic_data.data_dir)


def _take(ds, n):
  it = iter(ds)
  return [next(it) for _ in range(n)]


def _order(batches):
  return np.concatenate([b["example_index"] for b in batches]).tolist()


SPEC = pipeline.PipelineSpec("actions_compact", "summary", batch_size=12)
TRAIN_SIZE = 60 * 3


def test_train_order_is_deterministic_per_seed(synthetic_data, spm):
  make = lambda seed: pipeline.train_dataset(synthetic_data.data_dir, SPEC, spm, spm, seed=seed)
  a, b, c = (_order(_take(make(s), 6)) for s in (0, 0, 1))
  assert a == b
  assert a != c
  assert a != sorted(a)


def test_train_epochs_are_permutations_in_different_orders(synthetic_data, spm):
  ds = pipeline.train_dataset(synthetic_data.data_dir, SPEC, spm, spm, seed=3)
  per_epoch = TRAIN_SIZE // SPEC.batch_size
  order = _order(_take(ds, 3 * per_epoch))
  epochs = [order[i * TRAIN_SIZE : (i + 1) * TRAIN_SIZE] for i in range(3)]
  for epoch in epochs:
    assert sorted(epoch) == list(range(TRAIN_SIZE))
  assert epochs[0] != epochs[1] and epochs[1] != epochs[2]


def _concat_chunks(chunks):
  """The global batch from the processes' chunks (rows in process order)."""
  return {
    k: np.concatenate([c[k] for c in chunks]) if np.ndim(chunks[0][k]) else chunks[0][k]
    for k in chunks[0]
  }


def test_train_processes_take_disjoint_chunks_of_the_same_global_batches(synthetic_data, spm):
  per_epoch = TRAIN_SIZE // SPEC.batch_size
  whole = _take(pipeline.train_dataset(synthetic_data.data_dir, SPEC, spm, spm, seed=0), per_epoch)
  parts = [
    _take(
      pipeline.train_dataset(
        synthetic_data.data_dir, SPEC, spm, spm, seed=0, process_index=p, process_count=2
      ),
      per_epoch,
    )
    for p in range(2)
  ]
  for i in range(per_epoch):
    for p in range(2):
      assert parts[p][i]["decoder_target_tokens"].shape[0] == SPEC.batch_size // 2
    # same shapes on every process, and together exactly the single-process batch
    _assert_batches_equal([_concat_chunks([parts[0][i], parts[1][i]])], [whole[i]])
  orders = [_order(parts[p]) for p in range(2)]
  assert set(orders[0]).isdisjoint(orders[1])
  assert sorted(orders[0] + orders[1]) == list(range(TRAIN_SIZE))
  with pytest.raises(ValueError, match="not divisible"):
    pipeline.train_dataset(synthetic_data.data_dir, SPEC, spm, spm, seed=0, process_count=5)


def _row_tokens(row):
  nonzero = np.flatnonzero(row)
  return row[: nonzero[-1] + 1].tolist() if len(nonzero) else []


def test_batches_padded_to_smallest_bucket_with_correct_masks(synthetic_data, spm):
  spec = pipeline.PipelineSpec(
    "actions_compact",
    "summary",
    source_buckets=(8, 16, 32, 48, 64, 128),
    target_buckets=(4, 8, 12, 16, 32),
    batch_size=4,
  )
  full = shards.open_split(synthetic_data.data_dir, "train")
  widths = set()
  for batch in _take(pipeline.train_dataset(synthetic_data.data_dir, spec, spm, spm, seed=1), 30):
    for tokens_key, view, buckets in (
      ("decoder_target_tokens", "summary", spec.target_buckets),
      ("encoder_input_tokens", "actions_compact", spec.source_buckets),
    ):
      tokens = batch[tokens_key]
      assert tokens.dtype == np.int32 and tokens.shape[1] in buckets
      longest = max(len(_row_tokens(r)) for r in tokens)
      assert tokens.shape[1] == min(b for b in buckets if b >= longest)
      widths.add((tokens_key, tokens.shape[1]))
      for row, index in zip(tokens, batch["example_index"]):
        text = full[int(index)][view].decode()
        assert _row_tokens(row) == spm.encode(text) + [EOS_ID]
    target = batch["decoder_target_tokens"]
    np.testing.assert_array_equal(batch["decoder_loss_weights"], (target != 0).astype(np.float32))
    assert batch["decoder_loss_weights"].dtype == np.float32
    np.testing.assert_array_equal(batch["decoder_input_tokens"][:, 0], 0)
    np.testing.assert_array_equal(batch["decoder_input_tokens"][:, 1:], target[:, :-1])
    assert batch["example_valid"].all() and not batch["target_truncated"].any()
  assert len({w for k, w in widths if k == "encoder_input_tokens"}) > 1, widths
  assert len({w for k, w in widths if k == "decoder_target_tokens"}) > 1, widths


def test_truncation_keeps_eos_and_is_counted(synthetic_data, spm):
  spec = pipeline.PipelineSpec(
    "actions", "instructions", source_buckets=(24,), target_buckets=(10,), batch_size=6
  )
  full = shards.open_split(synthetic_data.data_dir, "train")
  flags = []
  for batch in _take(pipeline.train_dataset(synthetic_data.data_dir, spec, spm, spm, seed=0), 5):
    for key, view, flag_key, limit in (
      ("decoder_target_tokens", "instructions", "target_truncated", 10),
      ("encoder_input_tokens", "actions", "source_truncated", 24),
    ):
      assert batch[key].shape[1] == limit
      for row, index, flag in zip(batch[key], batch["example_index"], batch[flag_key]):
        ids = spm.encode(full[int(index)][view].decode())
        assert bool(flag) == (len(ids) + 1 > limit)
        assert _row_tokens(row) == ids[: limit - 1] + [EOS_ID]
        flags.append(bool(flag))
  assert any(flags)


@pytest.mark.parametrize("dedup", [False, True])
@pytest.mark.parametrize("process_count", [1, 2])
def test_eval_covers_every_example_once_and_pads(synthetic_data, spm, dedup, process_count):
  spec = pipeline.PipelineSpec("pddl", "summary", batch_size=10)
  full = shards.open_split(synthetic_data.data_dir, "valid_seen")
  expected = [i for i in range(len(full)) if not (dedup and full[i]["pddl_in_train"])]
  assert len(expected) == (24 if dedup else 36)
  num_batches = -(-len(expected) // spec.batch_size)
  per_process = [
    list(
      pipeline.eval_dataset(
        synthetic_data.data_dir,
        spec,
        spm,
        spm,
        split="valid_seen",
        dedup=dedup,
        process_index=p,
        process_count=process_count,
      )
    )
    for p in range(process_count)
  ]
  for (
    batches
  ) in per_process:  # every process runs the same number of batches, even all-padding ones
    assert len(batches) == num_batches
    assert all(b["example_valid"].shape == (spec.batch_size // process_count,) for b in batches)
  rows = [
    _concat_chunks([per_process[p][i] for p in range(process_count)]) for i in range(num_batches)
  ]
  valid = np.concatenate([b["example_valid"] for b in rows])
  index = np.concatenate([b["example_index"] for b in rows])
  weights = np.concatenate([b["decoder_loss_weights"].any(axis=1) for b in rows])
  assert index[valid].tolist() == expected  # each once, in record order, none dropped
  assert valid.tolist() == [True] * len(expected) + [False] * (
    num_batches * spec.batch_size - len(expected)
  )
  assert (index[~valid] == -1).all()
  assert (weights == valid).all()  # padding rows carry no loss
  for b in rows:
    text_rows = b["decoder_target_tokens"][b["example_valid"]]
    for row, i in zip(text_rows, b["example_index"][b["example_valid"]]):
      assert _row_tokens(row) == spm.encode(full[int(i)]["summary"].decode()) + [EOS_ID]


def test_eval_max_examples_takes_a_prefix(synthetic_data, spm):
  spec = pipeline.PipelineSpec("pddl", "summary", batch_size=4)
  ds = pipeline.eval_dataset(
    synthetic_data.data_dir, spec, spm, spm, split="valid_seen", dedup=False, max_examples=6
  )
  batches = list(ds)
  assert len(batches) == 2
  index = np.concatenate([b["example_index"] for b in batches]).tolist()
  assert index == [0, 1, 2, 3, 4, 5, -1, -1]


def test_eval_dedup_default_follows_spec(synthetic_data, spm):
  for dedup_eval, n in ((True, 24), (False, 36)):
    spec = pipeline.PipelineSpec("pddl", "summary", batch_size=8, dedup_eval=dedup_eval)
    ds = pipeline.eval_dataset(synthetic_data.data_dir, spec, spm, spm, split="valid_seen")
    assert sum(int(b["example_valid"].sum()) for b in ds) == n
  indices, records = pipeline.eval_records(synthetic_data.data_dir, "valid_seen", dedup=True)
  assert len(indices) == len(records) == 24
  assert not any(r["pddl_in_train"] for r in records)


def test_frames_only_spec_has_no_encoder_tokens(synthetic_data, spm):
  spec = pipeline.PipelineSpec(None, "summary", batch_size=4)
  batch = _take(pipeline.train_dataset(synthetic_data.data_dir, spec, spm, spm, seed=0), 1)[0]
  assert "encoder_input_tokens" not in batch and "source_truncated" not in batch
  assert batch["decoder_target_tokens"].shape[0] == 4


def test_spec_validation():
  with pytest.raises(ValueError, match="source_view"):
    pipeline.PipelineSpec("frames", "summary")
  with pytest.raises(ValueError, match="target_view"):
    pipeline.PipelineSpec("pddl", "nothing")
  with pytest.raises(ValueError, match="increasing"):
    pipeline.PipelineSpec("pddl", "summary", source_buckets=(64, 32))
  with pytest.raises(ValueError, match="increasing"):
    pipeline.PipelineSpec("pddl", "summary", target_buckets=())
  with pytest.raises(ValueError, match="prefetch_batches"):
    pipeline.PipelineSpec("pddl", "summary", prefetch_batches=-1)


def _assert_batches_equal(a, b):
  assert len(a) == len(b)
  for x, y in zip(a, b):
    assert set(x) == set(y)
    for k in x:
      np.testing.assert_array_equal(x[k], y[k], err_msg=k)


@pytest.mark.parametrize("json_round_trip", [False, True])
def test_iterator_state_restores_identically(synthetic_data, spm, json_round_trip):
  make = lambda: iter(pipeline.train_dataset(synthetic_data.data_dir, SPEC, spm, spm, seed=7))
  it = make()
  for _ in range(17):  # past the first epoch boundary (15 batches)
    next(it)
  state = it.get_state()
  if json_round_trip:
    state = json.loads(json.dumps(state))
  continued = [next(it) for _ in range(6)]
  restored = make()
  restored.set_state(state)
  _assert_batches_equal([next(restored) for _ in range(6)], continued)
  fresh = make()
  _assert_batches_equal(
    _take(pipeline.train_dataset(synthetic_data.data_dir, SPEC, spm, spm, seed=7), 3),
    [next(fresh) for _ in range(3)],
  )


@pytest.mark.parametrize("threads, ahead", [(0, 0), (2, 3)])
def test_train_batches_made_ahead_are_bounded_and_in_order(synthetic_data, spm, threads, ahead):
  """At most ``prefetch_batches`` batches are made ahead of the consumer (grain's default would be 500)."""
  made = []

  def count(batch):
    made.append(int(batch["example_index"][0]))
    return batch

  spec = dataclasses.replace(SPEC, read_threads=threads, prefetch_batches=ahead)
  it = iter(
    pipeline.train_dataset(synthetic_data.data_dir, spec, spm, spm, seed=7, batch_maps=[count])
  )
  first = next(it)
  deadline = time.monotonic() + 10.0  # time for the background threads to fill their buffer
  while len(made) < 1 + ahead and time.monotonic() < deadline:
    time.sleep(0.01)
  time.sleep(0.3)  # and to overshoot it, were it unbounded
  assert len(made) <= 1 + ahead and (len(made) > 1) == (ahead > 0), (len(made), ahead)
  _assert_batches_equal(
    [first] + [next(it) for _ in range(4)],
    _take(pipeline.train_dataset(synthetic_data.data_dir, SPEC, spm, spm, seed=7), 5),
  )


# ============================================================================= tokenizers


def test_word_tokenizer_round_trips_every_view(synthetic_data, synthetic_alfred):
  results, _ = alfred.load_alfred(*synthetic_alfred, ["train"])
  for view in preprocess.WORD_VIEWS:
    tok = tokenizers.load_tokenizer(f"words:{view}", synthetic_data.data_dir)
    for example in results["train"].examples[:40]:
      text = getattr(example, view)
      ids = tok.encode(text)
      assert UNK_ID not in ids and min(ids) > EOS_ID
      assert tok.decode(ids) == text
      assert tok.decode(ids + [EOS_ID] + ids) == text  # stops at EOS
      assert tok.decode(ids + [PAD_ID] * 3) == text


def test_word_tokenizer_unknown_words_save_load(tmp_path):
  tok = tokenizers.WordTokenizer.build(
    ["Put the mug on the shelf.", "Put the apple in the fridge."]
  )
  assert tok.words[:3] == ["<pad>", "</s>", "<unk>"]
  assert tok.words[3:6] == ["the", ".", "Put"]  # by count (4, 2, 2), then by string
  ids = tok.encode("Put the zebra on the shelf.")
  assert ids[2] == UNK_ID and ids.count(UNK_ID) == 1
  assert tok.decode(ids) == "Put the <unk> on the shelf."
  assert tok.encode_batch(["the mug", "shelf"]) == [tok.encode("the mug"), tok.encode("shelf")]
  path = str(tmp_path / "w" / "words.json")
  tok.save(path)
  again = tokenizers.load_tokenizer(path)
  assert again.words == tok.words and again.encode("Put the mug.") == tok.encode("Put the mug.")
  assert len(tokenizers.WordTokenizer.build(["a b c d e f"], max_size=5).words) == 5
  with pytest.raises(tokenizers.TokenizerError, match="must start with"):
    tokenizers.WordTokenizer(["a", "b", "c"])
  (tmp_path / "bad.json").write_text("[1]")
  with pytest.raises(tokenizers.TokenizerError, match="field 'words'"):
    tokenizers.WordTokenizer.load(str(tmp_path / "bad.json"))


def test_run_tokenizer_copies_specs_and_hashes_from_one_verified_manifest(tmp_path):
  data_dir, run_dir = str(tmp_path / "data"), str(tmp_path / "run")
  assert tokenizers.run_specs(run_dir) is None and tokenizers.run_hashes(run_dir) is None
  tok = tokenizers.WordTokenizer.build(["Put the mug on the shelf."])
  tok.save(tokenizers.spec_file("words:summary", data_dir))
  manifest = tokenizers.snapshot(["words:summary", "hf:t5-small"], data_dir, run_dir)
  copy = os.path.join(run_dir, tokenizers.RUN_TOKENIZERS, "words_summary.json")
  assert tokenizers.run_specs(run_dir) == {"words:summary": copy, "hf:t5-small": "hf:t5-small"}
  digest = manifest["words:summary"]["sha256"]
  assert len(digest) == 64 and digest == tokenizers._sha256(copy)
  assert tokenizers.run_hashes(run_dir) == {"words:summary": digest, "hf:t5-small": None}
  with open(copy, "a") as fh:  # a changed copy: neither its path nor its hash is given out
    fh.write(" ")
  for read in (tokenizers.run_specs, tokenizers.run_hashes):
    with pytest.raises(tokenizers.TokenizerError, match="words_summary.json: sha256 .* corrupted"):
      read(run_dir)


def test_sentencepiece_round_trip_and_ids(synthetic_data, synthetic_alfred, spm):
  results, _ = alfred.load_alfred(*synthetic_alfred, ["train"])
  texts = [
    getattr(e, v)
    for e in results["train"].examples[:30]
    for v in ("summary", "pddl", "actions_compact")
  ]
  batch = spm.encode_batch(texts)
  for text, ids in zip(texts, batch):
    assert ids == spm.encode(text)
    assert all(i > UNK_ID for i in ids)
    assert spm.decode(ids) == text
    assert spm.decode(ids + [EOS_ID, 5, 6]) == text
  with pytest.raises(tokenizers.TokenizerError, match="not found"):
    tokenizers.load_tokenizer(str(synthetic_data.data_dir) + "/nope.model")
  with pytest.raises(tokenizers.TokenizerError, match="pass data_dir"):
    tokenizers.load_tokenizer("spm")
  with pytest.raises(tokenizers.TokenizerError, match="unknown tokenizer spec"):
    tokenizers.load_tokenizer("bpe")


def _hf_tokenizer(num_tokens, specials=("<pad>", "</s>", "<unk>")):
  from tokenizers import Tokenizer, models, pre_tokenizers
  from transformers import PreTrainedTokenizerFast

  vocab = {t: i for i, t in enumerate(specials)}
  vocab.update({f"w{i}": len(specials) + i for i in range(num_tokens - len(specials))})
  model = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
  model.pre_tokenizer = pre_tokenizers.Whitespace()
  return PreTrainedTokenizerFast(
    tokenizer_object=model, pad_token="<pad>", eos_token="</s>", unk_token="<unk>"
  )


def test_check_tokenizer_refuses_the_offline_placeholder(tmp_path):
  placeholder = _hf_tokenizer(100)
  assert len(placeholder) == 100
  with pytest.raises(tokenizers.TokenizerError, match="only 100 tokens.*offline placeholder"):
    tokenizers.check_tokenizer(placeholder, "t5-small")
  # the same through the loader, from a saved directory
  folder = str(tmp_path / "placeholder")
  placeholder.save_pretrained(folder)
  with pytest.raises(tokenizers.TokenizerError) as info:
    tokenizers.load_tokenizer(f"hf:{folder}")
  assert folder in str(info.value) and "placeholder" in str(info.value)


def test_check_tokenizer_accepts_a_plausible_vocabulary(tmp_path):
  real = _hf_tokenizer(1200)
  tokenizers.check_tokenizer(real, "real")
  tokenizers.check_tokenizer(real, "real", expected_vocab=1280)
  with pytest.raises(tokenizers.TokenizerError, match="model expects 32128"):
    tokenizers.check_tokenizer(real, "real", expected_vocab=32128)
  with pytest.raises(tokenizers.TokenizerError, match="pad/eos ids 0/1"):
    tokenizers.check_tokenizer(_hf_tokenizer(1200, ("</s>", "<pad>", "<unk>")), "swapped")
  folder = str(tmp_path / "real")
  real.save_pretrained(folder)
  tok = tokenizers.load_tokenizer(f"hf:{folder}")
  assert tok.vocab_size == 1200
  ids = tok.encode("w5 w17 w1100")
  assert ids == [8, 20, 1103]
  assert tok.encode_batch(["w5", "w6 w7"]) == [[8], [9, 10]]
  assert tok.decode(ids + [EOS_ID, 30]) == "w5 w17 w1100"


# ----------------------------------------------------------------------------- length-grouped batches

GROUPED = dataclasses.replace(
  SPEC,
  source_buckets=(16, 24, 32, 64, 128),
  target_buckets=(8, 12, 16, 24, 32),
  length_grouping=3,
  batch_size=7,
)  # 180 examples: 26 batches, 2 repeats


def test_length_grouped_epochs_hold_every_example_and_differ(synthetic_data, spm):
  ds = pipeline.train_dataset(synthetic_data.data_dir, GROUPED, spm, spm, seed=5)
  per_epoch = -(-TRAIN_SIZE // GROUPED.batch_size)
  order = _order(_take(ds, 3 * per_epoch))
  n = per_epoch * GROUPED.batch_size
  epochs = [order[i * n : (i + 1) * n] for i in range(3)]
  for epoch in epochs:
    assert sorted(set(epoch)) == list(range(TRAIN_SIZE))  # nobody left out
    assert len(epoch) - len(set(epoch)) == n - TRAIN_SIZE  # the last batch is filled with repeats
  assert epochs[0] != epochs[1] != epochs[2]
  same = _order(
    _take(pipeline.train_dataset(synthetic_data.data_dir, GROUPED, spm, spm, seed=5), per_epoch)
  )
  assert same == epochs[0]


def test_length_grouping_pads_less_than_random_batches(synthetic_data, spm):
  def padded_tokens(spec):
    batches = _take(pipeline.train_dataset(synthetic_data.data_dir, spec, spm, spm, seed=1), 26)
    return sum(b["decoder_target_tokens"].size for b in batches)

  grouped, plain = (
    padded_tokens(GROUPED),
    padded_tokens(dataclasses.replace(GROUPED, length_grouping=0)),
  )
  assert grouped < 0.9 * plain, (grouped, plain)


def test_length_grouped_order_sorts_within_windows():
  rng = np.random.default_rng(0)
  keys = np.stack(
    [rng.integers(0, 50, 103), rng.integers(0, 4, 103)], axis=1
  )  # last column most significant
  order = pipeline.LengthGroupedOrder(keys, batch_size=5, window_batches=4, seed=0)
  assert order.epoch_len == 105 and len(set(order.epoch(0).tolist())) == 103
  batches = order.epoch(0).reshape(-1, 5)
  # every batch is a contiguous slice of one sorted window: its major keys span a small range
  spans = [np.ptp(keys[b, 1]) for b in batches]
  assert np.mean(spans) < 1.0
  np.testing.assert_array_equal(order.epoch(1), pipeline.LengthGroupedOrder(keys, 5, 4, 0).epoch(1))
  assert [order[i] for i in range(210, 215)] == order.epoch(2)[:5].tolist()


def test_length_grouped_iterator_state_restores_identically(synthetic_data, spm):
  make = lambda: iter(pipeline.train_dataset(synthetic_data.data_dir, GROUPED, spm, spm, seed=7))
  it = make()
  for _ in range(30):  # past the first epoch boundary (26 batches)
    next(it)
  state = json.loads(json.dumps(it.get_state()))
  continued = [next(it) for _ in range(5)]
  restored = make()
  restored.set_state(state)
  _assert_batches_equal([next(restored) for _ in range(5)], continued)
