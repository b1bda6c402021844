"""Reliability of the inputs (issue #7): corrupted trajectories, feature files and configs.

**Trajectories.** From the first ``NUM_REAL`` train trajectories of the shared ALFRED archive (read
with ``tarfile``, nothing else unpacked) the module builds one fake ALFRED root in which every
corrupted variant of ``CORPUS`` has its own trial folder, next to unmodified copies, and one split
file listing them all (train and valid_seen). ``preprocess(on_error='skip')`` must then report every
variant with its path, field and reason, process everything else, and account in the manifest for
every split-file entry: ``examples + rejected == entries`` per split, examples lost 0. The same
corpus is read from a ``.tar`` archive of the root, and with ``on_error='fail'`` each variant stops
the load with an error naming its path and field.

The policy the corpus pins down (see docs/RELIABILITY.md):

- a file that is not UTF-8 JSON, or whose structure is not ALFRED's (a missing key, a wrong type
  anywhere, an empty plan, a ``low_idx`` out of range) is rejected as a whole: one rejected entry per
  split-file entry of that file;
- an annotation whose text is unusable (empty after normalisation, more than
  ``alfred.MAX_TEXT_CHARS`` characters, a lone surrogate) rejects only its own entry;
- control characters are dropped and valid Unicode is kept (accepted);
- only regular files are read (a FIFO, a device or a directory is rejected without blocking), at most
  ``alfred.MAX_FILE_BYTES``; a split-file task may not leave its split folder (absolute, ``..``);
  a duplicated split-file entry is rejected once (it would give two examples with one id).

Tests run as root, where ``chmod 000`` does not stop a read: the unreadable case is simulated with a
FIFO, a dangling symlink, a symlink loop and a device, and the ``chmod 000`` variant is expected to be
read (it is rejected, "Permission denied", when the tests run as another user).

**Feature files** (``preprocess --features``): ``FEATURE_CORPUS``, including pickles whose
``__reduce__`` would create a marker file: the marker must not appear.

**Configs**: impossible values, which ``experiment.validate_config`` names before the workdir is
created or anything is compiled, and the ``key=value`` arguments of config files
(``config_lib.parse_arg``).

Everything here runs in this process; the same inputs through the command lines
(``python -m alfsum_jax.data.preprocess`` / ``alfsum_jax.main``) are in
tests/integration/test_cli_errors.py.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
import copy
import dataclasses
import json
import os
import pathlib
import pickle
import re
import tarfile
import time

from alfred_sample import first_listed_trajectories
import ml_collections
import numpy as np
import pytest
import support

from alfsum_jax import config_lib, experiment
from alfsum_jax.data import alfred, features, frames, preprocess, shards, views
from alfsum_jax.models import registry, t5

NUM_REAL = 4
TRAJ = alfred.TRAJ_FILE
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


# ============================================================================= real trajectories


@dataclasses.dataclass(frozen=True)
class Real:
  task: str  # "<task folder>/<trial>"
  raw: bytes

  @property
  def data(self) -> dict:
    return json.loads(self.raw)

  @property
  def folder(self) -> str:
    return self.task.split("/")[0]

  @property
  def trial(self) -> str:
    return self.task.split("/")[1]

  @property
  def num_anns(self) -> int:
    return len(self.data["turk_annotations"]["anns"])

  def summary(self, k: int) -> str:
    return views.normalize_text(self.data["turk_annotations"]["anns"][k]["task_desc"])


@pytest.fixture(scope="module")
def reals(alfred_shared) -> list[Real]:
  """The first NUM_REAL train trajectories of the archive that the split file lists."""
  out = [
    Real(task, raw)
    for task, raw in first_listed_trajectories(
      alfred_shared.archive, alfred_shared.split_file, NUM_REAL
    )
  ]
  assert len(out) == NUM_REAL
  for real in out:  # the corpus edits assume these
    assert (
      real.num_anns >= 3
      and len(real.data["images"]) > 6
      and len(real.data["plan"]["low_actions"]) > 3
    )
  return out


# ============================================================================= the trajectory corpus


@dataclasses.dataclass
class Ctx:
  root: pathlib.Path  # the fake ALFRED root (holds json_2.1.0/)
  outside: pathlib.Path  # a folder outside the root

  @property
  def layout(self) -> pathlib.Path:
    return self.root / "json_2.1.0"


@dataclasses.dataclass(frozen=True)
class Variant:
  """One corrupted (or deliberately odd but valid) input.

  ``write(path, real, ctx)`` creates what stands at ``<trial>/traj_data.json``. ``field`` is the
  field the rejection must name (a function of the clean data where it depends on it), ``None``
  when the variant must be accepted. ``repeats``: the rejected repeat_idx values (None: all).
  ``entries(task, real, ctx)``: split-file entries other than one per annotation of ``task``;
  ``rejects(entries)`` then says which of them are rejected.
  """

  name: str
  category: str
  write: Callable
  field: str | Callable[[dict], str] | None = None
  reason: str = ""
  repeats: tuple[int, ...] | None = None
  entries: Callable | None = None
  rejects: Callable | None = None
  check: Callable | None = None  # accepted with changed text: fn(summaries by repeat, real)
  split: str = "train"


def _node(data, keys):
  for k in keys:
    data = data[k]
  return data


def edit(*changes, ascii_only: bool = True):
  """A write() that applies ``(keys, value)`` changes (value ``DELETE`` removes the key) to the JSON."""

  def write(path, real, ctx):
    data = real.data
    for keys, value in changes:
      if callable(keys):
        keys = keys(data)
      parent = _node(data, keys[:-1])
      if value is DELETE:
        del parent[keys[-1]]
      else:
        parent[keys[-1]] = value(copy.deepcopy(parent[keys[-1]])) if callable(value) else value
    path.write_bytes(json.dumps(data, ensure_ascii=ascii_only).encode("utf-8"))

  return write


DELETE = object()
PLACEHOLDER = "@@REPLACED@@"


def raw(fn):
  """A write() of ``fn(raw bytes of the real file)``."""
  return lambda path, real, ctx: path.write_bytes(fn(real.raw))


def placeholder(keys, replacement: bytes):
  """Sets ``keys`` to a placeholder string, then swaps it for raw bytes (for invalid JSON/UTF-8)."""

  def write(path, real, ctx):
    data = real.data
    _node(data, keys[:-1])[keys[-1]] = PLACEHOLDER
    text = json.dumps(data).encode("utf-8")
    assert text.count(f'"{PLACEHOLDER}"'.encode()) == 1
    path.write_bytes(text.replace(f'"{PLACEHOLDER}"'.encode(), replacement))

  return write


def _interaction(data) -> int:
  return next(i for i, a in enumerate(data["plan"]["low_actions"]) if "objectId" in a["api_action"])


def _num_actions(data) -> int:
  return len(data["plan"]["low_actions"])


def _ann(k, *rest):
  return ["turk_annotations", "anns", k, *rest]


# --- filesystem writers


def _nothing(path, real, ctx):
  pass


def _directory(path, real, ctx):
  path.mkdir()


def _dangling_symlink(path, real, ctx):
  os.symlink(path.parent / "moved_away.json", path)


def _fifo(path, real, ctx):
  os.mkfifo(path)


def _dev_zero(path, real, ctx):
  os.symlink("/dev/zero", path)


def _symlink_loop(path, real, ctx):
  os.symlink(path.parent / "loop_b", path)
  os.symlink(path, path.parent / "loop_b")


def _chmod_000(path, real, ctx):
  path.write_bytes(real.raw)
  os.chmod(path, 0)


def _symlink_outside(path, real, ctx):
  target = ctx.outside / f"linked_{real.trial}.json"
  target.write_bytes(real.raw)
  os.symlink(target, path)


def _sparse_too_large(path, real, ctx):
  with open(path, "wb") as f:  # sparse: no disk used
    f.truncate(alfred.MAX_FILE_BYTES + 1)


def _absolute_target(path, real, ctx):  # a real file outside the root that an absolute task names
  target = ctx.outside / "absolute" / real.folder / real.trial
  target.mkdir(parents=True)
  (target / TRAJ).write_bytes(real.raw)


# --- split-file entry builders


def _all(task, real):
  return [(task, k) for k in range(real.num_anns)]


def _low_idx_one_too_large(path, real, ctx):
  data = real.data
  data["images"][3]["low_idx"] = _num_actions(data)  # valid range is [0, number of low actions)
  path.write_bytes(json.dumps(data).encode())


def _surrogate(text: str, at: int = 3) -> str:
  return text[:at] + "\ud800" + text[at:]


HUGE = 5_000_000
MAX = alfred.MAX_TEXT_CHARS

CORPUS: list[Variant] = [
  # --- truncated / not JSON
  Variant("truncated_half", "truncated", raw(lambda b: b[: len(b) // 2]), "", "not valid JSON"),
  Variant("truncated_last_byte", "truncated", raw(lambda b: b.rstrip()[:-1]), "", "not valid JSON"),
  Variant("truncated_to_one_byte", "truncated", raw(lambda b: b[:1]), "", "not valid JSON"),
  Variant("empty_file", "truncated", raw(lambda b: b""), "", "not valid JSON"),
  Variant(
    "truncated_inside_a_string",
    "truncated",
    raw(lambda b: b[: b.index(b"task_desc") + 15]),
    "",
    "not valid JSON",
  ),
  Variant(
    "trailing_garbage", "truncated", raw(lambda b: b + b"\n{}"), "", r"not valid JSON \(Extra data"
  ),
  Variant(
    "deeply_nested_arrays",
    "truncated",
    placeholder(["pddl_params", "extra"], b"[" * 100_000 + b"]" * 100_000),
    "",
    "nested too deeply",
  ),
  Variant(
    "integer_of_5000_digits",
    "truncated",
    placeholder(["scene", "scene_num"], b"9" * 5000),
    "",
    "not valid JSON .*digits",
  ),
  # --- encoding
  Variant(
    "invalid_utf8_byte",
    "encoding",
    placeholder(_ann(0, "task_desc"), b'"Put \xff the clock"'),
    "",
    "not UTF-8",
  ),
  Variant(
    "latin1_text",
    "encoding",
    placeholder(_ann(1, "task_desc"), b'"Caf\xe9 clock"'),
    "",
    "not UTF-8",
  ),
  Variant(
    "utf16_file", "encoding", raw(lambda b: b.decode("utf-8").encode("utf-16")), "", "not UTF-8"
  ),
  Variant("utf8_bom", "encoding", raw(lambda b: b"\xef\xbb\xbf" + b), "", "not valid JSON.*BOM"),
  Variant(
    "lone_surrogate_task_desc",
    "encoding",
    edit((_ann(1, "task_desc"), _surrogate)),
    "turk_annotations.anns[1].task_desc",
    "not encodable as UTF-8",
    (1,),
  ),
  Variant(
    "lone_surrogate_high_desc",
    "encoding",
    edit((_ann(2, "high_descs", 0), _surrogate)),
    "turk_annotations.anns[2].high_descs[0]",
    "not encodable as UTF-8",
    (2,),
  ),
  Variant(
    "lone_surrogate_action",
    "encoding",
    edit((["plan", "low_actions", 0, "api_action", "action"], _surrogate)),
    "plan.low_actions",
    "not encodable as UTF-8",
  ),
  Variant(
    "lone_surrogate_task_type",
    "encoding",
    edit((["task_type"], _surrogate)),
    "task_type",
    "not encodable as UTF-8",
  ),
  Variant(
    "control_characters_dropped",
    "encoding",
    edit((_ann(0, "task_desc"), lambda s: "\x00\x08" + s[:4] + "\x07" + s[4:] + "\x1b")),
    check=lambda got, real: got[0] == real.summary(0),
  ),
  Variant(
    "non_ascii_utf8_kept",
    "encoding",
    edit((_ann(1, "task_desc"), lambda s: s + " Café ☕"), ascii_only=False),
    check=lambda got, real: got[1].endswith("Café ☕") and got[1].startswith(real.summary(1)[:5]),
  ),
  Variant(
    "surrogate_pair_escape_kept",
    "encoding",
    edit((_ann(2, "task_desc"), lambda s: "\U0001f600 " + s)),
    check=lambda got, real: got[2].startswith("\U0001f600 "),
  ),
  # --- not an object / wrong types
  Variant(
    "top_level_list",
    "wrong_type",
    raw(lambda b: b"[" + b + b"]"),
    "",
    "expected a JSON object, got list",
  ),
  Variant("top_level_null", "wrong_type", raw(lambda b: b"null"), "", "got NoneType"),
  Variant("top_level_string", "wrong_type", raw(lambda b: b'"traj_data"'), "", "got str"),
  Variant(
    "plan_a_list", "wrong_type", edit((["plan"], lambda p: [p])), "plan", "expected dict, got list"
  ),
  Variant("plan_null", "wrong_type", edit((["plan"], None)), "plan", "expected dict, got NoneType"),
  Variant(
    "high_pddl_a_dict",
    "wrong_type",
    edit((["plan", "high_pddl"], lambda h: {"0": h[0]})),
    "plan.high_pddl",
    "expected list, got dict",
  ),
  Variant(
    "high_pddl_entry_a_string",
    "wrong_type",
    edit((["plan", "high_pddl", 0], "GotoLocation")),
    "plan.high_pddl[0]",
    "expected an object, got str",
  ),
  Variant(
    "pddl_action_an_int",
    "wrong_type",
    edit((["plan", "high_pddl", 0, "discrete_action", "action"], 3)),
    "plan.high_pddl[0].discrete_action.action",
    "expected str, got int",
  ),
  Variant(
    "pddl_args_a_string",
    "wrong_type",
    edit((["plan", "high_pddl", 0, "discrete_action", "args"], "desk")),
    "plan.high_pddl[0].discrete_action.args",
    "expected list, got str",
  ),
  Variant(
    "pddl_args_hold_an_int",
    "wrong_type",
    edit((["plan", "high_pddl", 0, "discrete_action", "args"], [7])),
    "plan.high_pddl[0].discrete_action.args",
    "expected a list of strings",
  ),
  Variant(
    "low_actions_a_dict",
    "wrong_type",
    edit((["plan", "low_actions"], lambda a: {"0": a[0]})),
    "plan.low_actions",
    "expected list, got dict",
  ),
  Variant(
    "low_actions_entries_strings",
    "wrong_type",
    edit((["plan", "low_actions"], lambda a: [x["api_action"]["action"] for x in a])),
    "plan.low_actions[0]",
    "expected an object, got str",
  ),
  Variant(
    "api_action_a_list",
    "wrong_type",
    edit((["plan", "low_actions", 1, "api_action"], ["MoveAhead"])),
    "plan.low_actions[1].api_action",
    "expected dict, got list",
  ),
  Variant(
    "api_action_name_an_int",
    "wrong_type",
    edit((["plan", "low_actions", 2, "api_action", "action"], 12)),
    "plan.low_actions[2].api_action.action",
    "expected str, got int",
  ),
  Variant(
    "object_id_an_int",
    "wrong_type",
    edit((lambda d: ["plan", "low_actions", _interaction(d), "api_action", "objectId"], 17)),
    lambda d: f"plan.low_actions[{_interaction(d)}].api_action.objectId",
    "expected str, got int",
  ),
  Variant(
    "images_a_dict",
    "wrong_type",
    edit((["images"], lambda im: {"0": im[0]})),
    "images",
    "expected list, got dict",
  ),
  Variant(
    "images_entries_strings",
    "wrong_type",
    edit((["images"], lambda im: [i["image_name"] for i in im])),
    "images[0]",
    "expected an object, got str",
  ),
  Variant(
    "low_idx_a_string",
    "wrong_type",
    edit((["images", 0, "low_idx"], "0")),
    "images[0].low_idx",
    "expected int, got str",
  ),
  Variant(
    "low_idx_a_float",
    "wrong_type",
    edit((["images", 1, "low_idx"], 0.0)),
    "images[1].low_idx",
    "expected int, got float",
  ),
  Variant(
    "low_idx_a_bool",
    "wrong_type",
    edit((["images", 2, "low_idx"], False)),
    "images[2].low_idx",
    "expected int, got bool",
  ),
  Variant(
    "scene_num_a_float",
    "wrong_type",
    edit((["scene", "scene_num"], float)),
    "scene.scene_num",
    "expected int, got float",
  ),
  Variant(
    "scene_num_a_string",
    "wrong_type",
    edit((["scene", "scene_num"], str)),
    "scene.scene_num",
    "expected int, got str",
  ),
  Variant(
    "scene_num_a_bool",
    "wrong_type",
    edit((["scene", "scene_num"], True)),
    "scene.scene_num",
    "expected int, got bool",
  ),
  Variant(
    "scene_num_nan",
    "wrong_type",
    edit((["scene", "scene_num"], float("nan"))),
    "scene.scene_num",
    "expected int, got float",
  ),
  Variant(
    "scene_a_list",
    "wrong_type",
    edit((["scene"], lambda s: [s])),
    "scene",
    "expected dict, got list",
  ),
  Variant(
    "task_type_an_int", "wrong_type", edit((["task_type"], 1)), "task_type", "expected str, got int"
  ),
  Variant(
    "pddl_params_a_list",
    "wrong_type",
    edit((["pddl_params"], [])),
    "pddl_params",
    "expected dict, got list",
  ),
  Variant(
    "turk_annotations_a_list",
    "wrong_type",
    edit((["turk_annotations"], lambda t: [t])),
    "turk_annotations",
    "expected dict, got list",
  ),
  Variant(
    "anns_a_dict",
    "wrong_type",
    edit((["turk_annotations", "anns"], lambda a: {"0": a[0]})),
    "turk_annotations.anns",
    "expected list, got dict",
  ),
  Variant(
    "annotation_a_string",
    "wrong_type",
    edit((_ann(1), "Put the clock on the desk.")),
    "turk_annotations.anns[1]",
    "expected an object, got str",
  ),
  Variant(
    "task_desc_an_int",
    "wrong_type",
    edit((_ann(0, "task_desc"), 5)),
    "turk_annotations.anns[0].task_desc",
    "expected str, got int",
  ),
  Variant(
    "task_desc_a_list",
    "wrong_type",
    edit((_ann(2, "task_desc"), lambda s: [s])),
    "turk_annotations.anns[2].task_desc",
    "expected str, got list",
  ),
  Variant(
    "high_descs_a_string",
    "wrong_type",
    edit((_ann(2, "high_descs"), " ".join)),
    "turk_annotations.anns[2].high_descs",
    "expected list, got str",
  ),
  Variant(
    "high_descs_hold_null",
    "wrong_type",
    edit((_ann(0, "high_descs", 1), None)),
    "turk_annotations.anns[0].high_descs",
    "expected a list of strings",
  ),
  # --- missing or empty
  Variant("no_plan", "missing_or_empty", edit((["plan"], DELETE)), "plan", "missing"),
  Variant(
    "plan_empty_object", "missing_or_empty", edit((["plan"], {})), "plan.high_pddl", "missing"
  ),
  Variant(
    "no_high_pddl",
    "missing_or_empty",
    edit((["plan", "high_pddl"], DELETE)),
    "plan.high_pddl",
    "missing",
  ),
  Variant(
    "high_pddl_empty",
    "missing_or_empty",
    edit((["plan", "high_pddl"], [])),
    "plan.high_pddl",
    "no step other than NoOp",
  ),
  Variant(
    "high_pddl_only_noop",
    "missing_or_empty",
    edit((["plan", "high_pddl"], [{"discrete_action": {"action": "NoOp", "args": []}}])),
    "plan.high_pddl",
    "no step other than NoOp",
  ),
  Variant(
    "no_discrete_action",
    "missing_or_empty",
    edit((["plan", "high_pddl", 1, "discrete_action"], DELETE)),
    "plan.high_pddl[1].discrete_action",
    "missing",
  ),
  Variant(
    "no_low_actions",
    "missing_or_empty",
    edit((["plan", "low_actions"], DELETE)),
    "plan.low_actions",
    "missing",
  ),
  Variant(
    "low_actions_empty",
    "missing_or_empty",
    edit((["plan", "low_actions"], [])),
    "plan.low_actions",
    "empty",
  ),
  Variant(
    "no_api_action",
    "missing_or_empty",
    edit((["plan", "low_actions", 2], {"high_idx": 0})),
    "plan.low_actions[2].api_action",
    "missing",
  ),
  Variant("no_images", "missing_or_empty", edit((["images"], DELETE)), "images", "missing"),
  Variant(
    "images_empty",
    "missing_or_empty",
    edit((["images"], [])),
    "images",
    "expected a non-empty list",
  ),
  Variant(
    "no_low_idx",
    "missing_or_empty",
    edit((["images", 0, "low_idx"], DELETE)),
    "images[0].low_idx",
    "missing",
  ),
  Variant("no_scene", "missing_or_empty", edit((["scene"], DELETE)), "scene", "missing"),
  Variant(
    "no_scene_num",
    "missing_or_empty",
    edit((["scene", "scene_num"], DELETE)),
    "scene.scene_num",
    "missing",
  ),
  Variant(
    "no_task_type", "missing_or_empty", edit((["task_type"], DELETE)), "task_type", "missing"
  ),
  Variant(
    "no_pddl_params", "missing_or_empty", edit((["pddl_params"], DELETE)), "pddl_params", "missing"
  ),
  Variant(
    "no_turk_annotations",
    "missing_or_empty",
    edit((["turk_annotations"], DELETE)),
    "turk_annotations",
    "missing",
  ),
  Variant(
    "no_anns",
    "missing_or_empty",
    edit((["turk_annotations", "anns"], DELETE)),
    "turk_annotations.anns",
    "missing",
  ),
  Variant(
    "anns_empty",
    "missing_or_empty",
    edit((["turk_annotations", "anns"], [])),
    "turk_annotations.anns",
    "repeat_idx [0-9] but only 0 annotation",
  ),
  Variant(
    "no_task_desc",
    "missing_or_empty",
    edit((_ann(1, "task_desc"), DELETE)),
    "turk_annotations.anns[1].task_desc",
    "missing",
  ),
  Variant(
    "no_high_descs",
    "missing_or_empty",
    edit((_ann(0, "high_descs"), DELETE)),
    "turk_annotations.anns[0].high_descs",
    "missing",
  ),
  # --- low_idx out of range
  Variant(
    "low_idx_negative",
    "low_idx_range",
    edit((["images", 5, "low_idx"], -1)),
    "images[5].low_idx",
    r"-1 out of range \[0, ",
  ),
  Variant(
    "low_idx_one_too_large",
    "low_idx_range",
    _low_idx_one_too_large,
    "images[3].low_idx",
    r"out of range \[0, ",
  ),
  Variant(
    "low_idx_huge",
    "low_idx_range",
    edit((["images", 4, "low_idx"], 10**12)),
    "images[4].low_idx",
    "out of range",
  ),
  Variant(
    "action_without_frame",
    "low_idx_range",
    edit((["images"], lambda im: [dict(i, low_idx=0) for i in im])),
    "images",
    r"no frame for low-level action\(s\) \[1, 2",
  ),
  # --- empty texts (annotation level)
  Variant(
    "task_desc_empty",
    "empty_text",
    edit((_ann(1, "task_desc"), "")),
    "turk_annotations.anns[1].task_desc",
    "empty",
    (1,),
  ),
  Variant(
    "task_desc_whitespace",
    "empty_text",
    edit((_ann(0, "task_desc"), " \t\n  ")),
    "turk_annotations.anns[0].task_desc",
    "empty",
    (0,),
  ),
  Variant(
    "task_desc_control_characters_only",
    "empty_text",
    edit((_ann(2, "task_desc"), "\x08\x07\x1b")),
    "turk_annotations.anns[2].task_desc",
    "empty",
    (2,),
  ),
  Variant(
    "high_descs_one_empty_string",
    "empty_text",
    edit((_ann(2, "high_descs"), [""])),
    "turk_annotations.anns[2].high_descs",
    "empty or holds an empty instruction",
    (2,),
  ),
  Variant(
    "high_descs_empty_list",
    "empty_text",
    edit((_ann(0, "high_descs"), [])),
    "turk_annotations.anns[0].high_descs",
    "empty or holds an empty instruction",
    (0,),
  ),
  Variant(
    "high_descs_one_blank_of_many",
    "empty_text",
    edit((_ann(1, "high_descs", 1), "  ")),
    "turk_annotations.anns[1].high_descs",
    "empty or holds an empty instruction",
    (1,),
  ),
  # --- huge texts and files (policy: rejected, see alfred.MAX_TEXT_CHARS / MAX_FILE_BYTES)
  Variant(
    "task_desc_5MB",
    "huge",
    edit((_ann(0, "task_desc"), "Put " + "x" * HUGE)),
    "turk_annotations.anns[0].task_desc",
    "5,000,004 characters, more than the 10,000 allowed",
    (0,),
  ),
  Variant(
    "high_desc_1MB",
    "huge",
    edit((_ann(1, "high_descs", 0), "go " * 350_000)),
    "turk_annotations.anns[1].high_descs[0]",
    "characters, more than the 10,000 allowed",
    (1,),
  ),
  Variant(
    "task_desc_one_over_the_limit",
    "huge",
    edit((_ann(2, "task_desc"), "y" * (MAX + 1))),
    "turk_annotations.anns[2].task_desc",
    "10,001 characters",
    (2,),
  ),
  Variant(
    "task_desc_at_the_limit",
    "huge",
    edit((_ann(2, "task_desc"), "z" * MAX)),
    check=lambda got, real: got[2] == "z" * MAX and got[0] == real.summary(0),
  ),
  Variant("file_over_64MiB", "huge", _sparse_too_large, "", "larger than the 67,108,864 allowed"),
  # --- split-file entries that point nowhere, or twice
  Variant(
    "task_folder_missing",
    "split_entries",
    _nothing,
    "",
    "file not found",
    entries=lambda task, real, ctx: [(f"no_such_task_folder/{real.trial}", 0)],
  ),
  Variant("trial_folder_without_file", "split_entries", _nothing, "", "file not found"),
  Variant(
    "task_without_trial",
    "split_entries",
    _nothing,
    "",
    "file not found",
    entries=lambda task, real, ctx: [("just_a_trial_name", 0)],
  ),
  Variant(
    "task_absolute_path",
    "split_entries",
    _absolute_target,
    "",
    "absolute or contains '..'",
    entries=lambda task, real, ctx: [(str(ctx.outside / "absolute" / real.folder / real.trial), 0)],
  ),
  Variant(
    "task_escapes_with_dotdot",
    "split_entries",
    _nothing,
    "",
    "absolute or contains '..'",
    entries=lambda task, real, ctx: [(f"../valid_seen/{real.folder}-copy/{real.trial}", 1)],
  ),
  Variant(
    "task_not_encodable",
    "split_entries",
    _nothing,
    "",
    "unreadable",
    entries=lambda task, real, ctx: [(f"bad\ud800folder/{real.trial}", 0)],
  ),
  Variant(
    "repeat_idx_far_beyond_annotations",
    "split_entries",
    raw(lambda b: b),
    "turk_annotations.anns",
    "repeat_idx 7 but only 3 annotation",
    entries=lambda task, real, ctx: _all(task, real) + [(task, 7)],
    rejects=lambda entries: [entries[-1]],
  ),
  Variant(
    "repeat_idx_one_beyond_annotations",
    "split_entries",
    raw(lambda b: b),
    "turk_annotations.anns",
    "repeat_idx 3 but only 3 annotation",
    entries=lambda task, real, ctx: _all(task, real) + [(task, 3)],
    rejects=lambda entries: [entries[-1]],
  ),
  Variant(
    "entry_listed_twice",
    "split_entries",
    raw(lambda b: b),
    "repeat_idx",
    "listed more than once",
    entries=lambda task, real, ctx: [(task, 0), (task, 1), (task, 1), (task, 2)],
    rejects=lambda entries: [entries[2]],
  ),
  # --- the file system
  Variant("directory_instead_of_file", "filesystem", _directory, "", "is a directory"),
  Variant(
    "dangling_symlink",
    "filesystem",
    _dangling_symlink,
    "",
    r"file not found \(dangling symbolic link\)",
  ),
  Variant("fifo_instead_of_file", "filesystem", _fifo, "", "not a regular file"),
  Variant("symlink_to_dev_zero", "filesystem", _dev_zero, "", "not a regular file"),
  Variant("symlink_loop", "filesystem", _symlink_loop, "", "unreadable .*symbolic links"),
  Variant(
    "chmod_000", "filesystem", _chmod_000, *((None, "") if IS_ROOT else ("", "Permission denied"))
  ),
  Variant("symlink_to_a_file_outside", "filesystem", _symlink_outside),
  # --- valid_seen: the same kinds of faults in another split (per-split accounting)
  Variant(
    "valid_truncated",
    "truncated",
    raw(lambda b: b[:1000]),
    "",
    "not valid JSON",
    split="valid_seen",
  ),
  Variant(
    "valid_no_images",
    "missing_or_empty",
    edit((["images"], DELETE)),
    "images",
    "missing",
    split="valid_seen",
  ),
  Variant(
    "valid_task_desc_empty",
    "empty_text",
    edit((_ann(0, "task_desc"), "")),
    "turk_annotations.anns[0].task_desc",
    "empty",
    (0,),
    split="valid_seen",
  ),
  Variant(
    "valid_missing_file", "split_entries", _nothing, "", "file not found", split="valid_seen"
  ),
  Variant(
    "valid_repeat_idx_beyond",
    "split_entries",
    raw(lambda b: b),
    "turk_annotations.anns",
    "repeat_idx 9 but only 3",
    entries=lambda task, real, ctx: _all(task, real) + [(task, 9)],
    rejects=lambda entries: [entries[-1]],
    split="valid_seen",
  ),
  Variant("valid_fifo", "filesystem", _fifo, "", "not a regular file", split="valid_seen"),
]

BY_NAME = {v.name: v for v in CORPUS}
assert len(BY_NAME) == len(CORPUS)
REJECTED_VARIANTS = [v.name for v in CORPUS if v.field is not None]


@dataclasses.dataclass
class Corpus:
  ctx: Ctx
  split_file: str
  entries: dict[str, list[tuple[str, int]]]  # the split file
  good: dict[str, list[tuple[str, int]]]  # entries of the unmodified copies
  by_variant: dict[str, list[tuple[str, int]]]  # variant -> its entries
  real_of: dict[str, Real]  # variant -> the real trajectory it breaks
  expected_rejects: dict[str, list[tuple[str, int]]]  # variant -> entries that must be rejected

  def path(self, split: str, task: str) -> str:
    return os.path.join(str(self.ctx.layout), split, task, TRAJ)


def build_corpus(reals: list[Real], base: pathlib.Path) -> Corpus:
  ctx = Ctx(base / "alfred", base / "outside")
  ctx.outside.mkdir(parents=True)
  entries = {"train": [], "valid_seen": [], "valid_unseen": []}
  good = {"train": [], "valid_seen": []}
  for real in reals:  # unmodified copies: train under their own names, valid_seen as "-copy"
    for split, task in (("train", real.task), ("valid_seen", f"{real.folder}-copy/{real.trial}")):
      folder = ctx.layout / split / task
      folder.mkdir(parents=True)
      (folder / TRAJ).write_bytes(real.raw)
      good[split] += _all(task, real)
  by_variant, real_of, expected = {}, {}, {}
  for i, v in enumerate(CORPUS):
    real = reals[i % len(reals)]
    task = f"{real.folder}-{v.name}/{real.trial}"
    folder = ctx.layout / v.split / task
    folder.mkdir(parents=True)
    v.write(folder / TRAJ, real, ctx)
    mine = v.entries(task, real, ctx) if v.entries else _all(task, real)
    by_variant[v.name], real_of[v.name] = mine, real
    if v.field is None:
      expected[v.name] = []
    elif v.rejects:
      expected[v.name] = v.rejects(mine)
    else:
      expected[v.name] = [e for e in mine if v.repeats is None or e[1] in v.repeats]
  # Split file order: interleave good copies and variants so that skipping is exercised mid-stream.
  for split in ("train", "valid_seen"):
    variant_entries = [e for v in CORPUS if v.split == split for e in by_variant[v.name]]
    half = len(good[split]) // 2
    entries[split] = good[split][:half] + variant_entries + good[split][half:]
  split_file = base / "split.json"
  split_file.write_text(
    json.dumps({s: [{"task": t, "repeat_idx": r} for t, r in e] for s, e in entries.items()})
  )
  return Corpus(ctx, str(split_file), entries, good, by_variant, real_of, expected)


@pytest.fixture(scope="module")
def corpus(reals, tmp_path_factory) -> Corpus:
  return build_corpus(reals, tmp_path_factory.mktemp("corrupted_alfred"))


def _expected_field(variant: Variant, real: Real) -> str:
  return variant.field(real.data) if callable(variant.field) else variant.field


def check_report(
  corpus: Corpus,
  rejected: dict[str, list[dict]],
  examples: dict[str, list[tuple[str, int]]],
  path_of: Callable[[str, str], str],
  *,
  reasons: bool = True,
  fs_differs: bool = False,
) -> dict:
  """Asserts the rejected / example accounting; returns per-category figures."""
  figures = collections.defaultdict(lambda: collections.Counter())
  rejected_by_entry = collections.defaultdict(list)
  for split, rows in rejected.items():
    for r in rows:
      rejected_by_entry[(split, r["task"], r["repeat_idx"])].append(r)
  expected_rejected = collections.Counter()
  for v in CORPUS:
    real = corpus.real_of[v.name]
    want = corpus.expected_rejects[v.name]
    tar_fs = fs_differs and v.category in ("filesystem", "split_entries") and not want
    if tar_fs and v.name != "chmod_000":  # in an archive a symlink is not a file: rejected
      want = corpus.by_variant[v.name]
    for task, repeat in want:
      expected_rejected[(v.split, task, repeat)] += 1
      rows = rejected_by_entry.get((v.split, task, repeat), [])
      assert rows, f"{v.name}: entry ({task}, {repeat}) is not reported as rejected"
      for row in rows:
        assert row["path"] == path_of(v.split, task), (v.name, row)
        assert row["split"] == v.split
        if reasons and not (fs_differs and v.category in ("filesystem", "split_entries")):
          assert row["field"] == _expected_field(v, real), (v.name, row)
          assert re.search(v.reason, row["reason"]), (v.name, row["reason"][:300])
        assert row["reason"], (v.name, row)
    figures[v.category]["variants"] += 1
    figures[v.category]["rejected_entries"] += len(want)
    figures[v.category]["accepted_entries"] += len(corpus.by_variant[v.name]) - len(want)
  got_rejected = collections.Counter({k: len(v) for k, v in rejected_by_entry.items()})
  unexpected = sorted(set(got_rejected) - set(expected_rejected))
  assert not unexpected, f"rejected but expected to be processed: {unexpected[:5]}"
  assert got_rejected == expected_rejected
  # Everything else is an example, exactly once.
  for split in ("train", "valid_seen"):
    want = collections.Counter(corpus.entries[split]) - collections.Counter(
      {(t, r): n for (s, t, r), n in expected_rejected.items() if s == split}
    )
    got = collections.Counter(examples[split])
    lost, extra = want - got, got - want
    assert not lost, f"{split}: examples lost: {sorted(lost)[:5]}"
    assert not extra, f"{split}: unexpected examples: {sorted(extra)[:5]}"
    assert sum(got.values()) + sum(
      1 for (s, _, _) in expected_rejected.elements() if s == split
    ) == len(corpus.entries[split])
  return figures


def test_corpus_size(corpus):
  counts = collections.Counter(v.category for v in CORPUS)
  print(
    "\ncorrupted traj_data.json variants per category:",
    dict(counts),
    "total",
    len(CORPUS),
    f"({len(REJECTED_VARIANTS)} to reject, {len(CORPUS) - len(REJECTED_VARIANTS)} to accept)",
  )
  assert len(REJECTED_VARIANTS) >= 50
  assert sum(len(e) for e in corpus.entries.values()) == sum(
    len(e) for e in corpus.by_variant.values()
  ) + sum(len(e) for e in corpus.good.values())


@pytest.fixture(scope="module")
def preprocessed(corpus, tmp_path_factory):
  out = str(tmp_path_factory.mktemp("corrupted_out"))
  start = time.perf_counter()
  manifest = preprocess.preprocess(
    str(corpus.ctx.root),
    corpus.split_file,
    out,
    on_error="skip",
    spm_vocab_size=0,
    show_progress=False,
  )
  return out, manifest, time.perf_counter() - start


def test_skip_reports_every_variant_and_loses_no_example(corpus, preprocessed):
  out, manifest, seconds = preprocessed
  with open(os.path.join(out, "manifest.json")) as f:
    assert json.load(f) == manifest
  splits = manifest["splits"]
  assert set(splits) == {"train", "valid_seen"}
  assert manifest["provenance"]["absent_splits"] == ["valid_unseen"]
  for split, counts in splits.items():
    assert counts["entries"] == len(corpus.entries[split])
    assert counts["examples"] + counts["rejected_count"] == counts["entries"], split
    assert counts["rejected_count"] == len(counts["rejected"])
  examples = {}
  for split in splits:  # what the shards hold, not only what the manifest says
    source = shards.open_split(out, split, ("task", "repeat_idx", "summary"))
    rows = [source[i] for i in range(len(source))]
    assert len(rows) == splits[split]["examples"]
    examples[split] = [(r["task"].decode(), int(r["repeat_idx"])) for r in rows]
    summaries = {(r["task"].decode(), int(r["repeat_idx"])): r["summary"].decode() for r in rows}
    for v in CORPUS:  # the texts of the processed entries are the real ones (or the checked change)
      if v.split != split:
        continue
      real = corpus.real_of[v.name]
      got = {
        k[1]: s for k, s in summaries.items() if k[0] in {t for t, _ in corpus.by_variant[v.name]}
      }
      if v.check:
        assert v.check(got, real), (v.name, {k: s[:80] for k, s in got.items()})
      else:
        assert all(s == real.summary(k) for k, s in got.items()), v.name
  figures = check_report(
    corpus, {s: c["rejected"] for s, c in splits.items()}, examples, corpus.path
  )
  total_rejected = sum(c["rejected_count"] for c in splits.values())
  print(
    f"\npreprocess(on_error='skip') of {len(CORPUS)} variants + {NUM_REAL} real copies x 2 splits "
    f"in {seconds:.1f} s: entries {sum(c['entries'] for c in splits.values())}, examples "
    f"{sum(c['examples'] for c in splits.values())}, rejected {total_rejected}, examples lost 0"
  )
  for category, c in figures.items():
    print(
      f"  {category:18s} variants {c['variants']:3d}  rejected entries {c['rejected_entries']:3d}  "
      f"processed entries {c['accepted_entries']:3d}"
    )


def test_archive_reads_like_the_folder(corpus, preprocessed, tmp_path):
  """The same corpus as a .tar: content faults give the same reports; file-system oddities
  (symlinks, FIFO, directory) are members that are not regular files, rejected too."""
  _, manifest, _ = preprocessed
  archive = tmp_path / "corrupted.tar"
  with tarfile.open(archive, "w") as tar:
    tar.add(corpus.ctx.layout, arcname="json_2.1.0")
  results, _ = alfred.load_alfred(
    str(archive), corpus.split_file, ("train", "valid_seen"), on_error="skip"
  )
  rejected = {s: [r.to_json() for r in res.rejected] for s, res in results.items()}
  examples = {s: [(e.task, e.repeat_idx) for e in res.examples] for s, res in results.items()}
  check_report(
    corpus,
    rejected,
    examples,
    lambda split, task: f"{archive}!{split}/{task}/{TRAJ}",
    fs_differs=True,
  )
  for split, res in results.items():  # content variants: identical reports in both layouts
    folder = {
      (r["task"], r["repeat_idx"]): (r["field"], r["reason"])
      for r in manifest["splits"][split]["rejected"]
    }
    for v in CORPUS:
      if v.split == split and v.category not in ("filesystem", "split_entries"):
        for r in res.rejected:
          if (r.task, r.repeat_idx) in set(corpus.by_variant[v.name]):
            assert (r.field, r.reason) == folder[(r.task, r.repeat_idx)], v.name
    assert len(res.examples) + len(res.rejected) == len(corpus.entries[split])


def _fail_split_file(corpus: Corpus, tmp_path, *names: str) -> tuple[str, tuple[str, ...]]:
  """Good entries first, then the entries of ``names`` in order."""
  entries = {"train": list(corpus.good["train"]), "valid_seen": []}
  for name in names:
    v = BY_NAME[name]
    entries[v.split] += corpus.by_variant[name]
  path = tmp_path / "split_fail.json"
  path.write_text(
    json.dumps({s: [{"task": t, "repeat_idx": r} for t, r in e] for s, e in entries.items()})
  )
  return str(path), ("train", "valid_seen") if entries["valid_seen"] else ("train",)


@pytest.mark.parametrize("name", REJECTED_VARIANTS)
def test_fail_stops_at_the_bad_file_naming_path_and_field(corpus, tmp_path, name):
  v = BY_NAME[name]
  split_file, splits = _fail_split_file(corpus, tmp_path, name)
  with pytest.raises(alfred.AlfredError) as info:
    alfred.load_alfred(str(corpus.ctx.root), split_file, splits, on_error="fail")
  first_task, _ = corpus.expected_rejects[name][0]
  err = info.value
  assert err.path == corpus.path(v.split, first_task)
  assert err.field == _expected_field(v, corpus.real_of[name])
  assert re.search(v.reason, err.reason), err.reason[:300]
  message = str(err)
  assert err.path in message and (not err.field or repr(err.field) in message)


def test_fail_stops_at_the_first_of_two_bad_files_and_writes_no_manifest(corpus, tmp_path):
  split_file, splits = _fail_split_file(corpus, tmp_path, "plan_a_list", "truncated_half")
  out = tmp_path / "out"
  with pytest.raises(alfred.AlfredError) as info:
    preprocess.preprocess(
      str(corpus.ctx.root),
      split_file,
      str(out),
      splits,
      on_error="fail",
      spm_vocab_size=0,
      show_progress=False,
    )
  assert info.value.field == "plan" and "-plan_a_list/" in info.value.path
  assert "truncated_half" not in str(info.value)
  assert not (out / "manifest.json").exists()


# ============================================================================= feature files


class MarkerPayload:
  """Unpickling this calls ``open(marker, 'w')``, which creates the marker file."""

  def __init__(self, marker: str):
    self.marker = marker

  def __reduce__(self):
    return (open, (self.marker, "w"))


def _torch():
  return pytest.importorskip("torch")


def _feats(n, seed=0, dtype=np.float32):
  rng = np.random.default_rng(seed)
  return np.maximum(rng.normal(size=(n, 512, 7, 7)), 0).astype(dtype)


def _save(obj_fn):
  def write(path, real, ctx):
    torch = _torch()
    torch.save(obj_fn(torch, real, ctx), path)

  return write


def _n_actions(real):
  return len(real.data["plan"]["low_actions"])


def _n_images(real):
  return len(real.data["images"])


def _malicious_torch(path, real, ctx):
  _torch().save(MarkerPayload(str(ctx.outside / f"pwned_{path.parent.parent.name}")), path)


def _malicious_raw_pickle(path, real, ctx):
  with open(path, "wb") as f:
    pickle.dump(MarkerPayload(str(ctx.outside / f"pwned_{path.parent.parent.name}")), f)


def _malicious_inside_dict(path, real, ctx):
  torch = _torch()
  payload = MarkerPayload(str(ctx.outside / f"pwned_{path.parent.parent.name}"))
  torch.save({"feat": torch.zeros(2, 512, 7, 7), "hook": payload}, path)


def _legacy_format(path, real, ctx):
  torch = _torch()
  torch.save(
    torch.from_numpy(_feats(_n_actions(real) + 1, 4)), path, _use_new_zipfile_serialization=False
  )


def _truncated_zip(path, real, ctx):
  torch = _torch()
  torch.save(torch.from_numpy(_feats(_n_actions(real) + 1, 5)), path)
  data = path.read_bytes()
  path.write_bytes(data[: len(data) // 2])


def _fs(fn):
  return lambda path, real, ctx: fn(path, real, ctx)


@dataclasses.dataclass(frozen=True)
class FeatureVariant:
  name: str
  write: Callable
  field: str | None = None  # None: accepted
  reason: str = ""
  frames: Callable | None = None  # accepted: the expected float32 [F, 512, 7, 7] before selection
  malicious: bool = False


FEATURE_CORPUS = [
  FeatureVariant("missing_file", _fs(_nothing), "file", "not found"),
  FeatureVariant("directory", _fs(_directory), "file", "not a regular file"),
  FeatureVariant("dangling_symlink", _fs(_dangling_symlink), "file", "not found"),
  FeatureVariant("fifo", _fs(_fifo), "file", "not a regular file"),
  FeatureVariant(
    "empty_file", lambda p, r, c: p.write_bytes(b""), "pickle", "refused or unreadable"
  ),
  FeatureVariant(
    "random_bytes",
    lambda p, r, c: p.write_bytes(os.urandom(4096)),
    "pickle",
    "refused or unreadable",
  ),
  FeatureVariant("truncated_zip", _truncated_zip, "pickle", "refused or unreadable"),
  FeatureVariant(
    "shape_3d",
    _save(lambda t, r, c: t.zeros(_n_actions(r) + 1, 512, 7)),
    "shape",
    r"expected \[num_frames>=1, 512, 7, 7\]",
  ),
  FeatureVariant(
    "shape_256_channels",
    _save(lambda t, r, c: t.zeros(_n_actions(r) + 1, 256, 7, 7)),
    "shape",
    "got .*256, 7, 7",
  ),
  FeatureVariant(
    "shape_nhwc",
    _save(lambda t, r, c: t.zeros(_n_actions(r) + 1, 7, 7, 512)),
    "shape",
    "got .*7, 7, 512",
  ),
  FeatureVariant(
    "zero_frames", _save(lambda t, r, c: t.zeros(0, 512, 7, 7)), "shape", r"got \[0, 512, 7, 7\]"
  ),
  FeatureVariant("scalar", _save(lambda t, r, c: t.tensor(1.0)), "shape", r"got \[\]"),
  FeatureVariant(
    "int_tensor",
    _save(lambda t, r, c: t.zeros(_n_actions(r) + 1, 512, 7, 7, dtype=t.int32)),
    "dtype",
    "expected a float tensor, got torch.int32",
  ),
  FeatureVariant(
    "bool_tensor",
    _save(lambda t, r, c: t.zeros(_n_actions(r) + 1, 512, 7, 7, dtype=t.bool)),
    "dtype",
    "got torch.bool",
  ),
  FeatureVariant(
    "dict_not_tensor",
    _save(lambda t, r, c: {"feat": t.zeros(_n_actions(r) + 1, 512, 7, 7)}),
    "tensor",
    "expected a torch.Tensor, got dict",
  ),
  FeatureVariant(
    "list_of_tensors", _save(lambda t, r, c: [t.zeros(512, 7, 7)] * 3), "tensor", "got list"
  ),
  FeatureVariant(
    "numpy_array_pickle", _save(lambda t, r, c: _feats(_n_actions(r) + 1)), "pickle", "weights_only"
  ),
  FeatureVariant(
    "malicious_torch_save", _malicious_torch, "pickle", "weights_only", malicious=True
  ),
  FeatureVariant(
    "malicious_raw_pickle", _malicious_raw_pickle, "pickle", "refused or unreadable", malicious=True
  ),
  FeatureVariant(
    "malicious_inside_dict", _malicious_inside_dict, "pickle", "weights_only", malicious=True
  ),
  FeatureVariant(
    "frames_match_neither",
    _save(lambda t, r, c: t.from_numpy(_feats(_n_actions(r) + 3))),
    "num_frames",
    "feature frames, but the trajectory has",
  ),
  FeatureVariant(
    "one_frame_more_than_images",
    _save(lambda t, r, c: t.from_numpy(_feats(_n_images(r) + 1))),
    "num_frames",
    "feature frames, but the trajectory has",
  ),
  FeatureVariant(
    "nan_values",
    _save(lambda t, r, c: t.full((_n_actions(r) + 1, 512, 7, 7), float("nan"))),
    "values",
    "non-finite values in",
  ),
  FeatureVariant(
    "inf_value",
    _save(
      lambda t, r, c: t.from_numpy(_feats(_n_actions(r) + 1)).index_put_(
        (t.tensor([1]),), t.tensor(float("inf"))
      )
    ),
    "values",
    "non-finite values in 1 of",
  ),
  # accepted
  FeatureVariant(
    "actions_plus_one_float32",
    _save(lambda t, r, c: t.from_numpy(_feats(_n_actions(r) + 1, 1))),
    frames=lambda r: _feats(_n_actions(r) + 1, 1),
  ),
  FeatureVariant(
    "one_per_image_float32",
    _save(lambda t, r, c: t.from_numpy(_feats(_n_images(r), 2))),
    frames=lambda r: _feats(_n_images(r), 2),
  ),
  FeatureVariant(
    "float16",
    _save(lambda t, r, c: t.from_numpy(_feats(_n_actions(r) + 1, 3, np.float16))),
    frames=lambda r: _feats(_n_actions(r) + 1, 3, np.float16),
  ),
  FeatureVariant(
    "bfloat16",
    _save(lambda t, r, c: t.from_numpy(_feats(_n_actions(r) + 1, 6)).to(t.bfloat16)),
    frames=lambda r: (
      _torch()
      .from_numpy(_feats(_n_actions(r) + 1, 6))
      .to(_torch().bfloat16)
      .to(_torch().float32)
      .numpy()
    ),
  ),
  FeatureVariant(
    "float64",
    _save(lambda t, r, c: t.from_numpy(_feats(_n_actions(r) + 1, 7, np.float64))),
    frames=lambda r: _feats(_n_actions(r) + 1, 7, np.float64),
  ),
  FeatureVariant(
    "legacy_torch_format", _legacy_format, frames=lambda r: _feats(_n_actions(r) + 1, 4)
  ),
  FeatureVariant(
    "non_contiguous",
    _save(
      lambda t, r, c: t.from_numpy(
        np.ascontiguousarray(np.swapaxes(_feats(_n_actions(r) + 1, 8), 0, 1))
      ).transpose(0, 1)
    ),
    frames=lambda r: _feats(_n_actions(r) + 1, 8),
  ),
  FeatureVariant(
    "requires_grad",
    _save(lambda t, r, c: t.from_numpy(_feats(_n_actions(r) + 1, 9)).requires_grad_()),
    frames=lambda r: _feats(_n_actions(r) + 1, 9),
  ),
]
FEATURES_BY_NAME = {v.name: v for v in FEATURE_CORPUS}
assert len(FEATURES_BY_NAME) == len(FEATURE_CORPUS)


@dataclasses.dataclass
class FeatureCorpus:
  ctx: Ctx
  split_file: str
  features_root: pathlib.Path
  real: Real
  task_of: dict[str, str]

  def feat_path(self, name: str) -> str:
    return os.path.join(str(self.features_root), "train", self.task_of[name], features.FEAT_FILE)


@pytest.fixture(scope="module")
def feature_corpus(reals, tmp_path_factory) -> FeatureCorpus:
  _torch()
  base = tmp_path_factory.mktemp("corrupted_features")
  ctx = Ctx(base / "alfred", base / "outside")
  ctx.outside.mkdir()
  real = min(reals, key=lambda r: len(r.data["images"]))  # the smallest feature files
  features_root = base / "features"
  task_of, entries = {}, []
  for v in FEATURE_CORPUS:
    task = f"{real.folder}-feat-{v.name}/{real.trial}"
    task_of[v.name] = task
    folder = ctx.layout / "train" / task
    folder.mkdir(parents=True)
    (folder / TRAJ).write_bytes(real.raw)
    feat_dir = features_root / "train" / task
    feat_dir.mkdir(parents=True)
    v.write(feat_dir / features.FEAT_FILE, real, ctx)
    entries += _all(task, real)
  split_file = base / "split.json"
  split_file.write_text(json.dumps({"train": [{"task": t, "repeat_idx": r} for t, r in entries]}))
  return FeatureCorpus(ctx, str(split_file), features_root, real, task_of)


def _markers(fc: FeatureCorpus) -> list[str]:
  return sorted(p.name for p in fc.ctx.outside.glob("pwned_*"))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_feature_files_skip_reports_every_bad_file(feature_corpus, tmp_path):
  fc = feature_corpus
  out = str(tmp_path / "out")
  start = time.perf_counter()
  manifest = preprocess.preprocess(
    str(fc.ctx.root),
    fc.split_file,
    out,
    ("train",),
    on_error="skip",
    spm_vocab_size=0,
    features_root=str(fc.features_root),
    show_progress=False,
  )
  seconds = time.perf_counter() - start
  assert _markers(fc) == [], "a malicious pickle ran code"
  n_anns = fc.real.num_anns
  text = manifest["splits"]["train"]
  assert (
    text["examples"] == len(FEATURE_CORPUS) * n_anns and text["rejected_count"] == 0
  )  # text is intact
  summary = manifest["frames"]["train"]
  bad = [v for v in FEATURE_CORPUS if v.field is not None]
  good = [v for v in FEATURE_CORPUS if v.field is None]
  by_task = {r["task"]: r for r in summary["rejected"]}
  assert len(summary["rejected"]) == summary["rejected_count"] == len(bad)
  for v in bad:
    r = by_task[fc.task_of[v.name]]
    assert (r["path"], r["field"]) == (fc.feat_path(v.name), v.field), (v.name, r)
    assert re.search(v.reason, r["reason"]), (v.name, r["reason"][:300])
  assert summary["trajectories"] == len(good)
  assert summary["examples_without_frames"] == len(bad) * n_anns
  store = frames.FrameStore(out, "train")
  data = fc.real.data
  indices = views.frame_indices(data["images"], _n_actions(fc.real))
  for v in good:
    want = v.frames(fc.real).astype(np.float32)
    if want.shape[0] != _n_actions(fc.real) + 1:
      want = want[list(indices)]
    want = np.transpose(want, (0, 2, 3, 1)).astype(np.float16)
    got = store.get(fc.task_of[v.name])
    assert got.shape == (_n_actions(fc.real) + 1, 7, 7, 512) and np.array_equal(got, want), v.name
  print(
    f"\npreprocess --features over {len(FEATURE_CORPUS)} feature files ({len(bad)} bad, "
    f"{sum(v.malicious for v in bad)} malicious) in {seconds:.1f} s: {len(good)} with frames, "
    f"{len(bad)} rejected with path+field, no marker file created"
  )


def test_malicious_payloads_are_live(feature_corpus):
  """The refusal above is the loader's doing: an unsafe load of the same files runs the payload."""
  fc = feature_corpus
  torch = _torch()
  for name in ("malicious_raw_pickle", "malicious_torch_save"):
    path = fc.feat_path(name)
    if name == "malicious_raw_pickle":
      with open(path, "rb") as f:
        pickle.load(f)
    else:
      torch.load(path, weights_only=False)
  assert len(_markers(fc)) == 2


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_feature_files_fail_stops_at_the_first_bad_file(feature_corpus, tmp_path):
  fc = feature_corpus
  order = ["actions_plus_one_float32", "int_tensor", "malicious_torch_save", "shape_3d"]
  entries = [{"task": fc.task_of[n], "repeat_idx": 0} for n in order]
  split_file = tmp_path / "split.json"
  split_file.write_text(json.dumps({"train": entries}))
  out = tmp_path / "out"
  with pytest.raises(features.FeatureError) as info:
    preprocess.preprocess(
      str(fc.ctx.root),
      str(split_file),
      str(out),
      ("train",),
      on_error="fail",
      spm_vocab_size=0,
      features_root=str(fc.features_root),
      show_progress=False,
    )
  assert (info.value.path, info.value.field) == (fc.feat_path("int_tensor"), "dtype")
  assert fc.feat_path("int_tensor") in str(info.value)
  assert not (out / "manifest.json").exists()


# ============================================================================= configs


def _smoke_config():
  config = config_lib.load_config_file("configs/t5.py:smoke")
  experiment.validate_config(config)  # the baseline is valid
  return config


def impossible_values(devices: int) -> dict:
  """dotted key -> (value, what the error must say), for a run on ``devices`` devices."""
  return {
    "data.batch_size": (0, "config.data.batch_size=0: expected an integer >= 1"),
    "model.t5.num_heads": (-1, "config.model.t5.num_heads=-1: expected an integer >= 1"),
    "model.t5.d_model": (-64, "config.model.t5.d_model=-64: expected an integer >= 1"),
    "model.t5.size": ("huge", "config.model.t5.size='huge': expected one of"),
    "model.t5.dropout_rate": (
      1.5,
      "config.model.t5.dropout_rate=1.5: expected a finite number in [0, 1)",
    ),
    "model.t5.dtype": ("float8", "config.model.t5.dtype='float8': expected one of"),
    "model.name": ("gpt", "config.model.name='gpt': expected one of"),
    "model.kernels": ("gpu", "config.model.kernels='gpu': expected one of"),
    "data.source_buckets": (
      (64, 64),
      "config.data.source_buckets=(64, 64): expected strictly increasing",
    ),
    "data.target_buckets": (
      (128, 32),
      "config.data.target_buckets=(128, 32): expected strictly increasing",
    ),
    "data.source_view": (
      "images_and_more",
      "config.data.source_view='images_and_more': expected one of",
    ),
    "data.target_view": ("poem", "config.data.target_view='poem': expected one of"),
    "num_train_steps": (0, "config.num_train_steps=0: expected an integer >= 1"),
    "log_every": (0, "config.log_every=0: expected an integer >= 1"),
    "checkpoint_every": (-1, "config.checkpoint_every=-1: expected an integer >= 1"),
    "keep_checkpoints": (0, "config.keep_checkpoints=0: expected an integer >= 1"),
    "accum_steps": (3, "config.data.batch_size=8: not divisible by accum_steps=3"),
    "optimizer.learning_rate": (
      float("nan"),
      "config.optimizer.learning_rate=nan: expected a finite number",
    ),
    "optimizer.name": ("adamx", "config.optimizer.name='adamx': expected one of"),
    "optimizer.schedule": ("cosinus", "config.optimizer.schedule='cosinus': expected one of"),
    "optimizer.warmup_steps": (-5, "config.optimizer.warmup_steps=-5: expected an integer >= 0"),
    "mesh.fsdp": (
      devices + 1,
      f"config.mesh.fsdp={devices + 1}: does not divide the {devices} devices",
    ),
    "mesh.data": (
      devices * 4,
      f"config.mesh.data={devices * 4}: mesh.data x mesh.fsdp must equal the {devices} devices",
    ),
    "decode.beam_size": (0, "config.decode.beam_size=0: expected an integer >= 1"),
  }


IMPOSSIBLE_KEYS = sorted(impossible_values(1))


def _set_key(config, dotted, value):
  *parents, leaf = dotted.split(".")
  node = config
  for p in parents:
    node = node[p]
  node[leaf] = value


def _must_not_run(*args, **kwargs):
  raise AssertionError("compiled or built before the config was validated")


@pytest.mark.parametrize("key", IMPOSSIBLE_KEYS)
def test_impossible_value_is_named_before_anything_is_built(key, tmp_path, monkeypatch):
  import jax

  from alfsum_jax import train

  config = _smoke_config()
  value, fragment = impossible_values(jax.device_count())[key]
  _set_key(config, key, value)
  for name in ("jit", "eval_shape"):
    monkeypatch.setattr(train.jax, name, _must_not_run)
  monkeypatch.setattr(train, "check_workdir", _must_not_run)
  monkeypatch.setattr(train.experiment, "build", _must_not_run)
  workdir = tmp_path / "never"
  with pytest.raises(experiment.ConfigError) as info:
    train.train_and_evaluate(config, str(workdir))
  assert fragment in str(info.value), str(info.value)
  assert not workdir.exists()


def test_several_impossible_values_are_named_in_one_error():
  config = _smoke_config()
  for key in ("data.batch_size", "model.t5.num_heads", "optimizer.name"):
    _set_key(config, key, impossible_values(1)[key][0])
  with pytest.raises(experiment.ConfigError, match=r"invalid config \(3 problems\)") as info:
    experiment.validate_config(config, device_count=1, process_count=1)
  for key in ("data.batch_size", "model.t5.num_heads", "optimizer.name"):
    assert impossible_values(1)[key][1] in str(info.value)


def test_batch_not_divisible_by_the_device_count():
  config = _smoke_config()  # batch 8
  experiment.validate_config(config, device_count=4, process_count=2)
  with pytest.raises(experiment.ConfigError, match=r"batch_size=8: not divisible by the 3 devices"):
    experiment.validate_config(config, device_count=3, process_count=1)
  with pytest.raises(
    experiment.ConfigError, match=r"batch_size=8: not divisible by the 3 processes"
  ):
    experiment.validate_config(config, device_count=24, process_count=3)


def test_pretrained_size_needs_init_from():
  config = _smoke_config()
  config.model.t5.size = registry.PRETRAINED
  with pytest.raises(
    experiment.ConfigError,
    match="config.model.t5.size='pretrained': takes the shapes of init_from, which is not set",
  ):
    experiment.validate_config(config, device_count=1, process_count=1)


def test_unset_model_sizes_mean_the_named_size():
  """Shape fields are None unless overridden: None takes ``model.t5.size``'s value."""
  config = _smoke_config()
  cfg = config.model.t5
  assert cfg.size == "tiny"
  assert all(cfg[k] is None for k in t5.SHAPE_FIELDS)
  tiny = t5.SIZES["tiny"]
  built = registry.t5_config(cfg, 100, None, "xla")
  assert (built.d_model, built.num_heads, built.d_ff) == (
    tiny["d_model"],
    tiny["num_heads"],
    tiny["d_ff"],
  )
  assert built.vocab_size == 100 and built.dropout_rate == cfg.dropout_rate
  cfg.num_heads = 2  # an override replaces that field only
  experiment.validate_config(config, device_count=1, process_count=1)
  built = registry.t5_config(cfg, 100, None, "xla")
  assert (built.num_heads, built.d_model) == (2, tiny["d_model"])


def test_configs_saved_with_a_preset_and_zero_sizes_still_build():
  """A run's config from before ``model.t5.size`` (``preset``; a size of 0 is the preset's) builds
  the T5 that the same settings give now."""
  saved = ml_collections.ConfigDict(support.legacy_t5_block(num_heads=2))
  config = _smoke_config()
  config.model.t5.num_heads = 2
  now = registry.t5_config(config.model.t5, 100, None, "xla")
  assert registry.t5_config(saved, 100, None, "xla") == now
  assert (now.num_heads, now.d_model) == (2, t5.SIZES["tiny"]["d_model"])


@pytest.mark.parametrize(
  "arg, expected",
  [
    ("", False),
    ("smoke", True),
    ("smoke=1", True),
    ("smoke=Yes", True),
    ("smoke=TRUE", True),
    ("smoke=0", False),
    ("smoke=no", False),
    ("smoke=False", False),
  ],
)
def test_parse_arg_booleans(arg, expected):
  assert config_lib.parse_arg(arg, smoke=False, size="small").smoke is expected


@pytest.mark.parametrize("value", ["ture", "2", "on", "y", "none"])
def test_parse_arg_rejects_a_boolean_that_is_no_boolean(value):
  expected = f"config argument smoke='{value}': expected one of ['0', '1', 'false', 'no', 'true',"
  with pytest.raises(ValueError, match=re.escape(expected)):
    config_lib.parse_arg(f"smoke={value}", smoke=False)


def test_parse_arg_rejects_unknown_keys_and_wrong_numbers():
  with pytest.raises(KeyError, match="config argument 'smok' unknown"):
    config_lib.parse_arg("smok", smoke=False)
  with pytest.raises(ValueError, match="invalid literal for int"):
    config_lib.parse_arg("steps=1e3", steps=10)
  args = config_lib.parse_arg("steps=30,lr=0.5,name=x", steps=10, lr=1.0, name="")
  assert (args.steps, args.lr, args.name) == (30, 0.5, "x")


def test_load_config_file_gives_what_config_gives_main(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)  # a relative path is also found in the checkout
  config = config_lib.load_config_file("configs/t5.py:smoke")
  assert config.model.t5.size == "tiny" and config.data.batch_size == 8
  assert config_lib.load_config_file("configs/t5.py").model.t5.size == "small"
  with pytest.raises(ValueError, match="smoke='ture'"):
    config_lib.load_config_file("configs/t5.py:smoke=ture")
  with pytest.raises(
    FileNotFoundError,
    match="configs/nope.py.*shipped configs: frames, multitask, pipeline, pretrain",
  ):
    config_lib.load_config_file("configs/nope.py:smoke")
  # a shipped config by name; another folder's t5.py is not the shipped one
  assert config_lib.load_config_file("t5:smoke").to_dict() == config.to_dict()
  assert config_lib.resolve_config_path("t5.py:size=base").endswith("configs/t5.py:size=base")
  with pytest.raises(FileNotFoundError, match="'elsewhere/t5.py' not found"):
    config_lib.resolve_config_path("elsewhere/t5.py")
  (tmp_path / "t5.py").write_text("def get_config(arg):\n  return None\n")
  assert config_lib.resolve_config_path("t5.py:smoke") == "t5.py:smoke"  # a file here wins
