"""The automatic Table-2 flagger against hand-labelled summaries."""

import json

import pytest

from alfsum_jax import error_analysis as ea

HEAT_SLICE = ea.Gold.from_record(
  "pick_heat_then_place_in_recep",
  {
    "object_target": "Potato",
    "parent_target": "SinkBasin",
    "toggle_target": "",
    "mrecep_target": "",
    "object_sliced": True,
  },
  "GotoLocation countertop, PickupObject butterknife, GotoLocation potato, SliceObject potato, "
  "GotoLocation microwave, PutObject butterknife microwave, GotoLocation fridge, PickupObject potato, "
  "GotoLocation microwave, HeatObject potato, GotoLocation sinkbasin, PutObject potato sinkbasin",
)
LIGHT = ea.Gold.from_record(
  "look_at_obj_in_light",
  {
    "object_target": "AlarmClock",
    "parent_target": "",
    "toggle_target": "DeskLamp",
    "mrecep_target": "",
    "object_sliced": False,
  },
  "GotoLocation dresser, PickupObject alarmclock, GotoLocation desklamp, ToggleObject desklamp",
)
TWO = ea.Gold.from_record(
  "pick_two_obj_and_place",
  {
    "object_target": "SoapBottle",
    "parent_target": "Drawer",
    "toggle_target": "",
    "mrecep_target": "",
    "object_sliced": False,
  },
  "GotoLocation dresser, PickupObject soapbottle, GotoLocation drawer, PutObject soapbottle drawer, "
  "GotoLocation countertop, PickupObject soapbottle, GotoLocation drawer, PutObject soapbottle drawer",
)
SIMPLE = ea.Gold.from_record(
  "pick_and_place_simple",
  {
    "object_target": "CellPhone",
    "parent_target": "Bed",
    "toggle_target": "",
    "mrecep_target": "",
    "object_sliced": False,
  },
  "GotoLocation desk, PickupObject cellphone, GotoLocation bed, PutObject cellphone bed",
)
COOL = ea.Gold.from_record(
  "pick_cool_then_place_in_recep",
  {
    "object_target": "Mug",
    "parent_target": "CoffeeMachine",
    "toggle_target": "",
    "mrecep_target": "",
    "object_sliced": False,
  },
  "GotoLocation countertop, PickupObject mug, GotoLocation fridge, CoolObject mug, "
  "GotoLocation coffeemachine, PutObject mug coffeemachine",
)

# (gold, summary, hand labels: the error kinds a careful reader finds)
LABELLED = [
  (HEAT_SLICE, "Place a cooked potato slice in the sink.", set()),
  (HEAT_SLICE, "Put a heated slice of potato in the sink basin.", set()),
  (HEAT_SLICE, "Put a potato slice in the sink.", {"action"}),  # the heating is missing
  (HEAT_SLICE, "Put a chilled potato slice in the sink.", {"action"}),
  (HEAT_SLICE, "Place a cooked potato slice in the fridge.", {"place"}),
  (HEAT_SLICE, "Put a cooked apple slice in the sink.", {"object", "extra"}),
  (HEAT_SLICE, "Put a warm potato slice on a plate in the sink.", {"extra"}),
  (LIGHT, "Look at an alarm clock under the lamp.", set()),
  (LIGHT, "Pick up the clock and turn on the light.", set()),
  (LIGHT, "Examine a book by the light of a lamp.", {"object", "extra"}),
  (LIGHT, "Put the alarm clock on the desk.", {"action", "place", "extra"}),
  (TWO, "Put two bottles of soap in a drawer.", set()),
  (TWO, "Move both soap bottles to the drawer.", set()),
  (TWO, "Put a soap bottle in the drawer.", {"object"}),  # miscounted
  (TWO, "Put two soap bottles in the cabinet.", {"place", "extra"}),
  (SIMPLE, "Put a phone on the bed.", set()),
  (SIMPLE, "Move the cell phone from the desk to the bed.", set()),
  (SIMPLE, "Put two phones on the bed.", {"object"}),
  (SIMPLE, "Put the remote on the bed.", {"object", "extra"}),
  (SIMPLE, "Put a heated cell phone on the bed.", {"action"}),
  (SIMPLE, "Put the phone on the sofa.", {"place", "extra"}),
  (COOL, "Put a chilled mug in the coffee maker.", set()),
  (COOL, "Place a cold cup in the coffee machine.", set()),
  (COOL, "Put a mug in the coffee machine.", {"action"}),
  (COOL, "Put a rinsed mug in the coffee machine.", {"action"}),
]


@pytest.mark.parametrize("gold, summary, expected", LABELLED, ids=[s for _, s, _ in LABELLED])
def test_flags_match_hand_labels(gold, summary, expected):
  flags = ea.flag(summary, gold)
  assert {k for k, v in flags.items() if v} == expected


def test_mentions_prefer_the_longest_phrase():
  found = ea.mentions("put the soap bottle by the coffee table")
  assert frozenset({"SoapBottle"}) in found
  assert frozenset({"CoffeeTable"}) in found
  assert all("Bottle" not in "".join(k) or k == frozenset({"SoapBottle"}) for k in found)


def test_summarize_gives_percentages_like_table_2():
  flags = [ea.flag(s, g) for g, s, _ in LABELLED]
  table = ea.summarize(flags)
  clean = sum(1 for _, _, e in LABELLED if not e)
  assert table["num_examples"] == len(LABELLED)
  assert table["no_errors"] == pytest.approx(100.0 * clean / len(LABELLED))
  assert table["object"] == pytest.approx(
    100.0 * sum("object" in e for _, _, e in LABELLED) / len(LABELLED)
  )


def test_analyze_rows_reads_records():
  record = {
    "task_type": b"pick_and_place_simple",
    "pddl": b"GotoLocation desk, PickupObject cellphone, GotoLocation bed, PutObject cellphone bed",
    "pddl_params": b'{"object_target": "CellPhone", "parent_target": "Bed", "toggle_target": "", '
    b'"mrecep_target": "", "object_sliced": false}',
  }
  rows, table = ea.analyze_rows(
    [
      {"example_id": "x", "prediction": "Put the phone on the sofa."},
      {"example_id": "x", "prediction": "Put a phone on the bed."},
    ],
    {"x": record},
  )
  assert rows[0]["errors"] == {"action": False, "object": False, "place": True, "extra": True}
  assert table["no_errors"] == 50.0 and table["place"] == 50.0


def test_analyze_file_on_a_predictions_file(synthetic_data, tmp_path):
  from alfsum_jax.data import shards

  source = shards.open_split(
    synthetic_data.data_dir, "valid_seen", fields=("example_id", "summary")
  )
  rows = [
    {
      "example_id": source[i]["example_id"].decode(),
      "reference": source[i]["summary"].decode(),
      "prediction": "Put the zebra in the volcano.",
    }
    for i in range(3)
  ]
  path = tmp_path / "predictions_valid_seen.jsonl"
  path.write_text("".join(json.dumps(r) + "\n" for r in rows))
  preds = ea.analyze_file(str(path), synthetic_data.data_dir)
  refs = ea.analyze_file(str(path), synthetic_data.data_dir, on_references=True)
  assert preds["num_examples"] == refs["num_examples"] == 3
  assert preds["no_errors"] == 0.0 and preds["object"] == 100.0  # names no object of the plan
  assert refs["no_errors"] > preds["no_errors"]
  # An id the data does not have is an error naming the file, not a silent skip.
  path.write_text(json.dumps({**rows[0], "example_id": "nope"}) + "\n")
  with pytest.raises(KeyError, match="predictions_valid_seen.jsonl: 1 example ids"):
    ea.analyze_file(str(path), synthetic_data.data_dir)
  path.write_text(json.dumps({"example_id": "x"}) + "\n")
  with pytest.raises(ValueError, match=r"predictions_valid_seen.jsonl:1: no 'prediction'"):
    ea.analyze_file(str(path), synthetic_data.data_dir)
