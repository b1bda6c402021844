"""Automatic error analysis of generated summaries (the paper's Table 2, for every prediction).

The paper inspected 50 summaries per model by hand and counted four kinds of
error. This module flags the same four against the trajectory's
``pddl_params`` and high-level plan, with a lexicon of ALFRED object and
receptacle types and the words annotators use for them:

``action``  the main action is wrong: the summary names a treatment the plan
            does not contain (heat / cool / clean / turn on a light / slice),
            or omits the plan's treatment while naming another;
``object``  the target object is not named (by any of its words) or is
            miscounted (``two`` / ``both`` for a one-object task, or a
            two-object task described with neither);
``place``   the destination (``parent_target``, or the lamp for
            look-at-in-light tasks) is not named while another place is;
``extra``   the summary names an object or place that occurs nowhere in the
            plan (a hallucinated detail).

Mentions are found by matching lexicon phrases (longest first) on lower-cased
words; a generic word such as "table" or "lamp" maps to every type it can
denote and counts as correct when the right type is among them. The flagger
is checked against hand-labelled examples in ``tests/unit/test_error_analysis.py``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
import dataclasses
import json
import re

from absl import app, flags

from alfsum_jax.data import shards

# ALFRED type -> the words annotators use for it (each type's own name is added automatically).
SYNONYMS: dict[str, tuple[str, ...]] = {
  "AlarmClock": ("alarm clock", "clock", "alarm"),
  "Apple": ("apple",),
  "AppleSliced": ("apple slice", "slice of apple", "sliced apple", "apple piece"),
  "ArmChair": ("armchair", "arm chair", "chair"),
  "BaseballBat": ("baseball bat", "bat"),
  "BasketBall": ("basketball", "basket ball", "ball"),
  "BathtubBasin": ("bathtub", "tub", "bath"),
  "Bed": ("bed",),
  "Book": ("book",),
  "Bowl": ("bowl",),
  "Box": ("box", "cardboard box"),
  "Bread": ("bread", "loaf"),
  "BreadSliced": ("bread slice", "slice of bread", "sliced bread", "toast"),
  "ButterKnife": ("butter knife", "knife"),
  "Cabinet": ("cabinet", "cupboard", "cabinets"),
  "Candle": ("candle",),
  "Cart": ("cart",),
  "CD": ("cd", "disc", "compact disc"),
  "CellPhone": ("cell phone", "cellphone", "phone", "mobile phone", "smartphone"),
  "Cloth": ("cloth", "rag", "washcloth"),
  "CoffeeMachine": ("coffee machine", "coffee maker"),
  "CoffeeTable": ("coffee table", "table"),
  "CounterTop": ("counter", "countertop", "counter top", "kitchen counter"),
  "CreditCard": ("credit card", "card"),
  "Cup": ("cup", "glass"),
  "Desk": ("desk", "table"),
  "DeskLamp": ("desk lamp", "lamp", "light"),
  "DiningTable": ("dining table", "table", "kitchen table"),
  "DishSponge": ("sponge", "dish sponge"),
  "Drawer": ("drawer", "drawers"),
  "Dresser": ("dresser", "chest of drawers", "dresser top"),
  "Egg": ("egg",),
  "FloorLamp": ("floor lamp", "lamp", "light"),
  "Fork": ("fork",),
  "Fridge": ("fridge", "refrigerator", "freezer"),
  "GarbageCan": (
    "garbage can",
    "trash can",
    "trash",
    "garbage",
    "bin",
    "trash bin",
    "waste basket",
    "wastebasket",
  ),
  "Glassbottle": ("glass bottle", "bottle"),
  "HandTowel": ("hand towel", "towel"),
  "HandTowelHolder": ("towel holder", "towel rack"),
  "Kettle": ("kettle", "tea kettle", "teapot"),
  "KeyChain": ("keys", "key", "key chain", "keychain"),
  "Knife": ("knife",),
  "Ladle": ("ladle",),
  "Laptop": ("laptop", "computer"),
  "Lettuce": ("lettuce",),
  "LettuceSliced": ("lettuce slice", "slice of lettuce", "sliced lettuce"),
  "Microwave": ("microwave",),
  "Mug": ("mug", "cup", "coffee mug"),
  "Newspaper": ("newspaper", "paper"),
  "Ottoman": ("ottoman", "footstool"),
  "Pan": ("pan", "frying pan", "skillet"),
  "Pen": ("pen",),
  "Pencil": ("pencil",),
  "PepperShaker": ("pepper shaker", "pepper"),
  "Pillow": ("pillow",),
  "Plate": ("plate", "dish"),
  "Plunger": ("plunger",),
  "Pot": ("pot",),
  "Potato": ("potato",),
  "PotatoSliced": ("potato slice", "slice of potato", "sliced potato"),
  "RemoteControl": ("remote", "remote control", "controller"),
  "Safe": ("safe",),
  "SaltShaker": ("salt shaker", "salt"),
  "Shelf": ("shelf", "shelves", "shelving"),
  "SideTable": ("side table", "end table", "nightstand", "night stand", "table"),
  "Sink": ("sink",),
  "SinkBasin": ("sink", "basin", "sink basin"),
  "SoapBar": ("soap", "bar of soap", "soap bar"),
  "SoapBottle": ("soap bottle", "soap", "bottle", "lotion", "dispenser"),
  "Sofa": ("sofa", "couch"),
  "Spatula": ("spatula",),
  "Spoon": ("spoon",),
  "SprayBottle": ("spray bottle", "spray", "bottle"),
  "Statue": ("statue", "figurine", "sculpture"),
  "StoveBurner": ("stove", "burner", "stove top"),
  "TennisRacket": ("tennis racket", "racket", "racquet"),
  "TissueBox": ("tissue box", "tissues", "tissue"),
  "Toilet": ("toilet",),
  "ToiletPaper": ("toilet paper", "roll", "toilet roll"),
  "ToiletPaperHanger": ("toilet paper holder", "toilet paper hanger"),
  "Tomato": ("tomato",),
  "TomatoSliced": ("tomato slice", "slice of tomato", "sliced tomato"),
  "Towel": ("towel",),
  "TowelHolder": ("towel holder", "towel rack", "towel bar"),
  "TVStand": ("tv stand", "television stand", "tv table"),
  "Vase": ("vase",),
  "Watch": ("watch",),
  "WateringCan": ("watering can",),
  "WineBottle": ("wine bottle", "wine", "bottle"),
}

TREATMENTS = {
  "heat": ("heat", "heated", "heats", "warm", "warmed", "cook", "cooked", "hot", "microwaved"),
  "cool": (
    "cool",
    "cooled",
    "chill",
    "chilled",
    "cold",
    "refrigerate",
    "refrigerated",
    "freeze",
    "frozen",
  ),
  "clean": ("clean", "cleaned", "rinse", "rinsed", "wash", "washed"),
  "light": ("lamp", "light", "examine", "inspect", "look at", "turn on", "switch on", "lit"),
  "slice": ("slice", "sliced", "slices", "cut", "piece", "pieces", "chop", "chopped"),
}
TASK_TREATMENT = {
  "pick_heat_then_place_in_recep": "heat",
  "pick_cool_then_place_in_recep": "cool",
  "pick_clean_then_place_in_recep": "clean",
  "look_at_obj_in_light": "light",
}
TWO_WORDS = ("two", "both", "2", "pair", "second", "another", "other")
ERROR_KINDS = ("action", "object", "place", "extra")

_WORD = re.compile(r"[a-z0-9]+")


def _phrases() -> list[tuple[tuple[str, ...], frozenset[str]]]:
  table: dict[tuple[str, ...], set[str]] = {}
  for kind, words in SYNONYMS.items():
    for phrase in words + (kind.lower(),):
      table.setdefault(tuple(_WORD.findall(phrase)), set()).add(kind)
  return sorted(((p, frozenset(k)) for p, k in table.items()), key=lambda x: -len(x[0]))


_PHRASES = _phrases()


def words(text: str) -> list[str]:
  return _WORD.findall(text.lower())


def mentions(text: str) -> list[frozenset[str]]:
  """Lexicon mentions, longest phrases first, non-overlapping; each a set of possible types."""
  toks = words(text)
  used = [False] * len(toks)
  found = []
  for phrase, kinds in _PHRASES:
    n = len(phrase)
    for i in range(len(toks) - n + 1):
      if not any(used[i : i + n]) and tuple(toks[i : i + n]) == phrase:
        used[i : i + n] = [True] * n
        found.append(kinds)
  return found


def _has_any(text_words: Sequence[str], joined: str, vocab: Iterable[str]) -> bool:
  for w in vocab:
    if (" " in w and f" {w} " in joined) or (" " not in w and w in text_words):
      return True
  return False


def treatments(text: str) -> set[str]:
  toks = words(text)
  joined = " " + " ".join(toks) + " "
  return {name for name, vocab in TREATMENTS.items() if _has_any(toks, joined, vocab)}


def _base(kind: str) -> str:
  return kind[: -len("Sliced")] if kind.endswith("Sliced") else kind


@dataclasses.dataclass(frozen=True)
class Gold:
  task_type: str
  object_target: str
  parent_target: str
  toggle_target: str
  mrecep_target: str
  sliced: bool
  plan_types: frozenset[str]  # every type named anywhere in the plan (lower-cased)

  @classmethod
  def from_record(cls, task_type: str, pddl_params: dict | str, pddl: str) -> Gold:
    params = json.loads(pddl_params) if isinstance(pddl_params, str) else pddl_params
    plan_words = {w for step in pddl.split(",") for w in step.split()[1:]}
    names = {
      p.lower()
      for p in (
        params.get("object_target"),
        params.get("parent_target"),
        params.get("toggle_target"),
        params.get("mrecep_target"),
      )
      if p
    }
    return cls(
      task_type=task_type,
      object_target=params.get("object_target") or "",
      parent_target=params.get("parent_target") or "",
      toggle_target=params.get("toggle_target") or "",
      mrecep_target=params.get("mrecep_target") or "",
      sliced=bool(params.get("object_sliced")),
      plan_types=frozenset(plan_words | names),
    )


def _in_plan(kinds: frozenset[str], gold: Gold) -> bool:
  return any(k.lower() in gold.plan_types or _base(k).lower() in gold.plan_types for k in kinds)


def flag(prediction: str, gold: Gold) -> dict[str, bool]:
  """The four error flags of one prediction."""
  found = mentions(prediction)
  said = treatments(prediction) & {"heat", "cool", "clean", "light"}
  wanted = TASK_TREATMENT.get(gold.task_type)
  slice_claim = "slice" in treatments(prediction) and not gold.sliced
  action = bool(said - {wanted}) or (wanted is not None and wanted not in said) or slice_claim

  target = {gold.object_target, _base(gold.object_target)} - {""}
  named_target = any(k in target or _base(k) in target for kinds in found for k in kinds)
  toks = set(words(prediction))
  says_two = bool(toks & set(TWO_WORDS))
  if gold.task_type == "pick_two_obj_and_place":
    miscounted = not (says_two or _plural(prediction, gold.object_target))
  else:
    miscounted = bool(toks & {"two", "both", "2", "pair"})
  obj = not named_target or miscounted

  places = {gold.parent_target, gold.toggle_target, gold.mrecep_target} - {""}
  other_mentions = [
    kinds for kinds in found if not any(k in target or _base(k) in target for k in kinds)
  ]
  place = (
    bool(places) and bool(other_mentions) and not any(kinds & places for kinds in other_mentions)
  )

  extra = any(not _in_plan(kinds, gold) for kinds in found)
  return {"action": action, "object": obj, "place": place, "extra": extra}


def _kinds(found: list[frozenset[str]]) -> set[str]:
  return {k for kinds in found for k in kinds}


def _plural(text: str, kind: str) -> bool:
  toks = words(text)
  return any(
    t.endswith("s") and t[:-1] in {w for s in SYNONYMS.get(_base(kind), ()) for w in s.split()}
    for t in toks
  )


def summarize(flags: Sequence[dict[str, bool]]) -> dict[str, float]:
  """Percentages as in the paper's Table 2 (an example may have several errors)."""
  n = max(len(flags), 1)
  out = {"no_errors": 100.0 * sum(not any(f.values()) for f in flags) / n}
  for kind in ERROR_KINDS:
    out[kind] = 100.0 * sum(f[kind] for f in flags) / n
  out["num_examples"] = len(flags)
  return out


def analyze_rows(rows: Sequence[dict], records_by_id: dict[str, dict]) -> tuple[list[dict], dict]:
  """Flags every prediction row (``example_id``, ``prediction``) against its record."""
  flagged = []
  for row in rows:
    rec = {
      k: v.decode() if isinstance(v, bytes) else v
      for k, v in records_by_id[row["example_id"]].items()
    }
    gold = Gold.from_record(rec["task_type"], rec["pddl_params"], rec["pddl"])
    flagged.append({**row, "errors": flag(row["prediction"], gold)})
  return flagged, summarize([r["errors"] for r in flagged])


def records_by_id(data_dir: str, split: str, ids: Iterable[str]) -> dict[str, dict]:
  """The shard records of ``split`` whose ``example_id`` is in ``ids`` (what the flags read)."""
  source = shards.open_split(
    data_dir, split, fields=("example_id", "task_type", "pddl_params", "pddl")
  )
  wanted, records = set(ids), {}
  for i in range(len(source)):
    rec = source[i]
    key = rec["example_id"].decode()
    if key in wanted:
      records[key] = rec
  return records


def analyze_file(
  predictions_path: str, data_dir: str, split: str = "valid_seen", *, on_references: bool = False
) -> dict:
  """Table-2 percentages for a ``main --mode=eval`` predictions JSONL (or its references)."""
  rows = []
  with open(predictions_path, encoding="utf-8") as f:
    for line_no, line in enumerate(f, 1):
      if not line.strip():
        continue
      row = json.loads(line)
      for key in ("example_id", "prediction", "reference"):
        if key not in row:
          raise ValueError(
            f"{predictions_path}:{line_no}: no {key!r} field (a main --mode=eval predictions file?)"
          )
      rows.append({**row, "prediction": row["reference"]} if on_references else row)
  wanted = {r["example_id"] for r in rows}
  records = records_by_id(data_dir, split, wanted)
  missing = sorted(wanted - set(records))
  if missing:
    raise KeyError(
      f"{predictions_path}: {len(missing)} example ids not in {data_dir} split {split} "
      f"(first: {missing[0]})"
    )
  return analyze_rows(rows, records)[1]


def _define_flags() -> None:
  flags.DEFINE_string(
    "predictions", None, "predictions_<split>[_dedup].jsonl written by main --mode=eval.",
    required=True,
  )  # fmt: skip
  flags.DEFINE_string("data_dir", "data/alfred", "Preprocessed data (the split's records).")
  flags.DEFINE_string("split", "valid_seen", "Split the predictions are of.")
  flags.DEFINE_bool("references", False, "Flag the human references instead of the predictions.")


def main(argv):
  del argv
  f = flags.FLAGS
  summary = analyze_file(f.predictions, f.data_dir, f.split, on_references=f.references)
  print("| no errors | action | object | place | extra | n |\n|---|---|---|---|---|---|")
  cells = " | ".join(f"{summary[k]:.1f}" for k in ("no_errors",) + tuple(ERROR_KINDS))
  print(f"| {cells} | {summary['num_examples']} |")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
