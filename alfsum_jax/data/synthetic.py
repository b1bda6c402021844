r"""Small SYNTHETIC ALFRED trajectories in the exact ``traj_data.json`` schema.

For fast tests and for the offline quickstart. Every file says what it is:
``task_id`` starts with ``synthetic_`` and the top level has ``"synthetic":
true`` (ALFRED's loader ignores unknown keys, so do we). The plans follow
ALFRED's task types; the annotations are templates over the plan's objects,
so a model can learn them, with paraphrases so it is not trivial.

    python -m alfsum_jax.data.synthetic --out /tmp/synth   # writes json_2.1.0/ + oct21.json
"""

from __future__ import annotations

import json
import os
import random

from absl import app, flags

OBJECTS = (
  "apple",
  "mug",
  "book",
  "cellphone",
  "egg",
  "potato",
  "tomato",
  "pen",
  "vase",
  "watch",
  "candle",
  "bowl",
  "plate",
  "pencil",
  "keychain",
  "cup",
  "spatula",
  "lettuce",
)
RECEPTACLES = (
  "countertop",
  "diningtable",
  "shelf",
  "desk",
  "sidetable",
  "cabinet",
  "drawer",
  "sofa",
  "bed",
  "dresser",
  "coffeetable",
  "garbagecan",
)
CAMEL = {
  "cellphone": "CellPhone",
  "diningtable": "DiningTable",
  "sidetable": "SideTable",
  "countertop": "CounterTop",
  "coffeetable": "CoffeeTable",
  "garbagecan": "GarbageCan",
  "keychain": "KeyChain",
  "desklamp": "DeskLamp",
  "sinkbasin": "SinkBasin",
}
TASK_TYPES = (
  "pick_and_place_simple",
  "look_at_obj_in_light",
  "pick_heat_then_place_in_recep",
  "pick_cool_then_place_in_recep",
  "pick_clean_then_place_in_recep",
)
_TREAT = {
  "pick_heat_then_place_in_recep": ("HeatObject", "microwave", "heated", "Heat"),
  "pick_cool_then_place_in_recep": ("CoolObject", "fridge", "chilled", "Chill"),
  "pick_clean_then_place_in_recep": ("CleanObject", "sinkbasin", "rinsed", "Rinse"),
}

SUMMARY_TEMPLATES = {
  "pick_and_place_simple": (
    "Put a {o} on the {r}.",
    "Move the {o} to the {r}.",
    "Place a {o} on the {r}.",
  ),
  "look_at_obj_in_light": (
    "Examine the {o} under the lamp.",
    "Look at a {o} in the light of the lamp.",
    "Pick up the {o} and turn on the lamp.",
  ),
  "treated": (
    "Put a {adj} {o} on the {r}.",
    "{verb} the {o} and put it on the {r}.",
    "Place a {adj} {o} on the {r}.",
  ),
}


def _camel(name: str) -> str:
  return CAMEL.get(name, name.capitalize())


def _object_id(name: str, rng: random.Random) -> str:
  coords = "|".join(f"{rng.uniform(-3, 3):+06.2f}" for _ in range(3))
  return f"{_camel(name)}|{coords}"


def _nav(rng: random.Random) -> list[dict]:
  steps = (
    [("RotateLeft" if rng.random() < 0.5 else "RotateRight", {})] if rng.random() < 0.7 else []
  )
  steps += [("MoveAhead", {"moveMagnitude": 0.25})] * rng.randint(1, 6)
  if rng.random() < 0.4:
    steps.append(("LookDown", {}))
  return [{"action": a, "forceAction": True, **extra} for a, extra in steps]


def _plan(task_type: str, obj: str, recep: str, start: str, rng: random.Random):
  """High-level steps [(action, args)] and low-level api actions per high step."""
  obj_id, recep_id, start_id = (_object_id(n, rng) for n in (obj, recep, start))
  high = [("GotoLocation", [start]), ("PickupObject", [obj])]
  low = [_nav(rng), [{"action": "PickupObject", "objectId": obj_id}]]
  if task_type == "look_at_obj_in_light":
    lamp_id = _object_id("desklamp", rng)
    high += [("GotoLocation", ["desklamp"]), ("ToggleObject", ["desklamp"])]
    low += [_nav(rng), [{"action": "ToggleObjectOn", "objectId": lamp_id}]]
    return high, low
  if task_type in _TREAT:
    action, appliance, _, _ = _TREAT[task_type]
    app_id = _object_id(appliance, rng)
    high += [("GotoLocation", [appliance]), (action, [obj])]
    low += [
      _nav(rng),
      [
        {"action": "OpenObject", "objectId": app_id},
        {
          "action": "PutObject",
          "objectId": obj_id,
          "receptacleObjectId": app_id,
          "forceAction": True,
        },
        {"action": "CloseObject", "objectId": app_id},
        {"action": "OpenObject", "objectId": app_id},
        {"action": "PickupObject", "objectId": obj_id},
        {"action": "CloseObject", "objectId": app_id},
      ],
    ]
  high += [("GotoLocation", [recep]), ("PutObject", [obj, recep])]
  low += [
    _nav(rng),
    [
      {
        "action": "PutObject",
        "objectId": obj_id,
        "receptacleObjectId": recep_id,
        "forceAction": True,
        "placeStationary": True,
      }
    ],
  ]
  return high, low


def _annotation(task_type, obj, recep, start, high, rng):
  if task_type in _TREAT:
    _, appliance, adj, verb = _TREAT[task_type]
    summary = rng.choice(SUMMARY_TEMPLATES["treated"]).format(o=obj, r=recep, adj=adj, verb=verb)
  else:
    summary = rng.choice(SUMMARY_TEMPLATES[task_type]).format(o=obj, r=recep)
  descs = []
  for action, args in high:
    if action == "GotoLocation":
      descs.append(
        rng.choice(("Go to the {}.", "Walk to the {}.", "Turn and go to the {}.")).format(args[0])
      )
    elif action == "PickupObject":
      descs.append(
        rng.choice(("Pick up the {}.", "Take the {} from the " + start + ".")).format(args[0])
      )
    elif action == "PutObject":
      descs.append(rng.choice(("Put the {} on the {}.", "Place the {} on the {}.")).format(*args))
    elif action == "ToggleObject":
      descs.append("Turn on the lamp.")
    else:
      descs.append(f"{action.replace('Object', '').capitalize()} the {args[0]} in the {appliance}.")
  return {
    "task_desc": summary,
    "high_descs": descs,
    "votes": [1, 1, 1],
    "assignment_id": "synthetic",
  }


def make_trajectory(
  index: int, seed: int, num_annotations: int = 3, plan_of: int | None = None
) -> tuple[str, dict]:
  """``(task folder, traj_data dict)``; deterministic in ``(index, seed, plan_of)``.

  ``plan_of``: take the task (type, objects, scene), hence the high-level PDDL,
  of trajectory ``plan_of``; the low-level actions and annotations stay this one's.
  """
  rng = random.Random(seed * 100_003 + index)
  choice_rng = rng if plan_of is None else random.Random(seed * 100_003 + plan_of)
  task_type = choice_rng.choice(TASK_TYPES)
  obj = choice_rng.choice(OBJECTS)
  recep, start = choice_rng.sample(RECEPTACLES, 2)
  scene = choice_rng.randint(1, 30)
  high, low_per_step = _plan(task_type, obj, recep, start, rng)
  high_pddl, low_actions, images = [], [], []
  for h, ((action, args), lows) in enumerate(zip(high, low_per_step)):
    high_pddl.append(
      {
        "discrete_action": {"action": action, "args": args},
        "high_idx": h,
        "planner_action": {"action": action},
      }
    )
    for api in lows:
      low_idx = len(low_actions)
      low_actions.append(
        {"api_action": api, "discrete_action": {"action": api["action"], "args": {}}, "high_idx": h}
      )
      for _ in range(rng.randint(1, 3)):
        images.append({"high_idx": h, "image_name": f"{len(images):09d}.png", "low_idx": low_idx})
  high_pddl.append(
    {
      "discrete_action": {"action": "NoOp", "args": []},
      "high_idx": len(high),
      "planner_action": {"action": "End", "value": 1},
    }
  )
  images.append(dict(images[-1], image_name=f"{len(images):09d}.png"))
  anns = [_annotation(task_type, obj, recep, start, high, rng) for _ in range(num_annotations)]
  target = "DeskLamp" if task_type == "look_at_obj_in_light" else ""
  folder = f"{task_type}-{_camel(obj)}-None-{_camel(recep)}-{scene}"
  traj = {
    "synthetic": True,
    "task_id": f"synthetic_{seed}_{index:05d}",
    "task_type": task_type,
    "scene": {"scene_num": scene, "floor_plan": f"FloorPlan{scene}"},
    "pddl_params": {
      "object_target": _camel(obj),
      "parent_target": "" if target else _camel(recep),
      "toggle_target": target,
      "mrecep_target": "",
      "object_sliced": False,
    },
    "plan": {"high_pddl": high_pddl, "low_actions": low_actions},
    "images": images,
    "turk_annotations": {"anns": anns},
  }
  return folder, traj


def write_synthetic_alfred(
  out_dir: str,
  *,
  num_train: int = 60,
  num_valid_seen: int = 12,
  num_valid_unseen: int = 12,
  seed: int = 0,
  num_annotations: int = 3,
) -> tuple[str, str]:
  """Writes ``out/json_2.1.0/<split>/<task>/<trial>/traj_data.json`` and ``out/oct21.json``.

  Returns ``(alfred_root, split_file)``. Validation plans are drawn from the
  same distribution as train, and every third validation trajectory repeats the
  task of a train trajectory (same high-level PDDL, other low-level actions), so
  the dedup has something to remove.
  """
  root = os.path.join(out_dir, "json_2.1.0")
  split_entries = {
    "train": [],
    "valid_seen": [],
    "valid_unseen": [],
    "tests_seen": [],
    "tests_unseen": [],
  }
  sizes = {"train": num_train, "valid_seen": num_valid_seen, "valid_unseen": num_valid_unseen}
  index = 0
  for split, count in sizes.items():
    for k in range(count):
      plan_of = k % num_train if split != "train" and num_train and k % 3 == 0 else None
      folder, traj = make_trajectory(index, seed, num_annotations, plan_of=plan_of)
      task = f"{folder}/trial_T{seed:04d}{index:08d}"
      path = os.path.join(root, split, task)
      os.makedirs(path, exist_ok=True)
      with open(os.path.join(path, "traj_data.json"), "w") as f:
        json.dump(traj, f)
      split_entries[split] += [{"task": task, "repeat_idx": r} for r in range(num_annotations)]
      index += 1
  split_file = os.path.join(out_dir, "oct21.json")
  with open(split_file, "w") as f:
    json.dump(split_entries, f)
  return root, split_file


def _define_flags() -> None:
  # Defined only when run as a script: at import time they would clash with
  # preprocess.py's --out when both modules are imported in one process.
  flags.DEFINE_string("out", None, "Output folder.", required=True)
  flags.DEFINE_integer("num_train", 60, "Train trajectories.")
  flags.DEFINE_integer("num_valid", 12, "valid_seen and valid_unseen trajectories each.")
  flags.DEFINE_integer("seed", 0, "Seed.")


def main(argv):
  del argv
  f = flags.FLAGS
  root, split_file = write_synthetic_alfred(
    f.out,
    num_train=f.num_train,
    num_valid_seen=f.num_valid,
    num_valid_unseen=f.num_valid,
    seed=f.seed,
  )
  print(f"wrote SYNTHETIC ALFRED data: {root} and {split_file}")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
