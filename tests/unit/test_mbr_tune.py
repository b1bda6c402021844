"""mbr_tune: MBR's choice made again from saved pools, and the checks on a pools file."""

from __future__ import annotations

import json

import pytest

from alfsum_jax import decoding, evaluation, mbr_tune

BASE = decoding.DecodeSettings(
  max_len=10, mbr_samples=2, retrieved=2, mbr_references="both", mbr_sample_weight=0.2,
  retrieved_sharpness=8.0, mbr_likelihood=0.01,
)  # fmt: skip


def _payload():
  """Two annotations of one trajectory; the pool: the output, two samples, two annotations."""
  pool = dict(
    texts=["put a knife on the table", "put a knife on the table", "place a knife on a table",
           "put the knife on the table", "place a fork on a desk"],
    origins=["output", "sample", "sample", "retrieved", "retrieved"],
    overlap=[0.0, 0.0, 0.0, 0.9, 0.2],
    rank=[-1, -1, -1, 0, 1],
    log_prob=[-2.0, -2.0, -9.0, -3.0, -1.0],
    length=[7, 7, 7, 7, 7],
  )  # fmt: skip
  rows = [
    dict(example_id=f"e{i}", task="t0", repeat_idx=i, reference=ref, references=refs, pool=pool)
    for i, (ref, refs) in enumerate(
      [("put the knife on the table", ["put the knife on the table", "place a knife down"])] * 2
    )
  ]
  for row in rows:
    row["prediction"] = pool["texts"][evaluation.mbr_pick(pool, BASE)]
    row["mbr_kept"] = "x"
  return dict(format=evaluation.POOLS_FORMAT, decode=BASE.as_dict(), split="valid_seen",
              dedup=True, rows=rows)  # fmt: skip


def _write(tmp_path, payload, name="pools.json"):
  path = tmp_path / name
  path.write_text(json.dumps(payload))
  return str(path)


def test_grid_values_are_read_as_their_fields_and_unknown_fields_are_refused():
  assert mbr_tune.parse_grid(["mbr_likelihood=0, 0.01", "retrieved=5", "mbr_utility=rouge2"]) == {
    "mbr_likelihood": [0.0, 0.01], "retrieved": [5], "mbr_utility": ["rouge2"],
  }  # fmt: skip
  with pytest.raises(ValueError, match="'epsilon' cannot be chosen again from saved pools"):
    mbr_tune.parse_grid(["epsilon=0.1"])
  with pytest.raises(ValueError, match="expected int values for retrieved"):
    mbr_tune.parse_grid(["retrieved=2.5"])
  with pytest.raises(ValueError, match="expected name=value"):
    mbr_tune.parse_grid(["mbr_likelihood"])


def test_a_variant_resets_what_its_changes_leave_unread():
  v = mbr_tune.variant(BASE, {"mbr_likelihood": 0.0})
  assert v.mbr_likelihood_alpha == 0.5 and v.mbr_sample_weight == 0.2
  v = mbr_tune.variant(BASE, {"mbr_references": "samples"})
  assert (v.mbr_sample_weight, v.retrieved_sharpness) == (0.5, 0.0)
  # a value the others leave unread is reset, so a grid's product names only real settings
  v = mbr_tune.variant(BASE, {"mbr_likelihood": 0.0, "mbr_likelihood_alpha": 1.0})
  assert v == mbr_tune.variant(BASE, {"mbr_likelihood": 0.0})
  with pytest.raises(ValueError, match="mbr_sample_weight 2.0: expected a share in"):
    mbr_tune.variant(BASE, {"mbr_sample_weight": 2.0})


def test_tune_chooses_by_hand_and_its_first_row_is_the_files_own(tmp_path):
  path = _write(tmp_path, _payload())
  entries = mbr_tune.tune([path, path], {"mbr_likelihood": [0.0, 100.0], "retrieved": [1, 2]})
  assert [e["changes"] for e in entries] == [
    {}, {"mbr_likelihood": 0.0, "retrieved": 1}, {"mbr_likelihood": 0.0, "retrieved": 2},
    {"mbr_likelihood": 100.0, "retrieved": 1}, {"mbr_likelihood": 100.0, "retrieved": 2},
  ]  # fmt: skip
  payload = _payload()

  def chosen(changes):
    rows = mbr_tune.rechoose(payload, mbr_tune.variant(BASE, changes))
    assert len({(r["prediction"], r["mbr_kept"]) for r in rows}) == 1
    return rows[0]["prediction"], rows[0]["mbr_kept"]

  # without the judge, rank 0's annotation alone (sharpness 8: .9 ** 8 against .2 ** 8) weighs
  # .8 of the expectation, the two samples .1 each. The output: 1 (its twin, a sample) * .1 +
  # 4/6 * .1 + 5/6 * .8 = .833; the annotation, itself left out: (5/6 * .1 + 3/6 * .1) / .2 = .667
  assert chosen(entries[1]["changes"]) == ("put a knife on the table", "output")
  assert entries[1]["mean"]["paper/rougeL_f1"] == pytest.approx(5 / 6)  # against its reference
  assert entries[1]["mean"]["kept_output"] == 1.0
  # lam 100 drowns the utilities: the likeliest candidate, rank 1's annotation (log p -1), once
  # retrieved=2 lets it in; with retrieved=1, the output (-2)
  assert chosen(entries[3]["changes"]) == ("put a knife on the table", "output")
  assert chosen(entries[4]["changes"]) == ("place a fork on a desk", "retrieved")
  assert entries[4]["mean"]["kept_retrieved"] == 1.0
  assert len(entries[0]["per_file"]) == 2
  other = _payload()
  other["decode"]["seed"] = 1
  assert mbr_tune.labels_of([path, "b.json"], [payload, other]) == ["seed 0", "seed 1"]
  assert mbr_tune.labels_of([path, "b.json"], [payload, payload]) == ["pools.json", "b.json"]
  text = mbr_tune.table(entries, ["seed 0", "seed 1"])
  assert "| R-L seed 0 | R-L seed 1 |" in text.splitlines()[0]
  assert text.splitlines()[2].startswith("| (each file's own) |")
  assert "| mbr_likelihood=0.0, retrieved=1 | 0.833 |" in text  # R-1 recall 5/6 too
  with pytest.raises(ValueError, match="mbr_samples 3: the pools hold 2"):
    mbr_tune.tune([path], {"mbr_samples": [3]})
  # the length exponent is unread without the judgement: lam 0 is one setting, scored once
  entries = mbr_tune.tune([path], {"mbr_likelihood": [0.0, 1.0], "mbr_likelihood_alpha": [0.5, 1]})
  assert [e["changes"] for e in entries[1:]] == [
    {"mbr_likelihood": 0.0, "mbr_likelihood_alpha": 0.5},
    {"mbr_likelihood": 1.0, "mbr_likelihood_alpha": 0.5},
    {"mbr_likelihood": 1.0, "mbr_likelihood_alpha": 1.0},
  ]


@pytest.mark.parametrize(
  "breaks, message",
  [
    (lambda p: p.update(format="other/1"), "field 'format': expected 'alfsum_jax/mbr_pools/1'"),
    (lambda p: p.pop("decode"), "field 'decode': expected a dict"),
    (lambda p: p["rows"][1]["pool"]["rank"].pop(), r"rows\[1\].pool: expected one entry per"),
    (lambda p: p["rows"][0]["pool"].pop("texts"), r"rows\[0\].pool: expected lists"),
    (lambda p: p["rows"][0].update(references=[]), r"rows\[0\].references: expected"),
    (lambda p: p["rows"][1].pop("task"), r"rows\[1\].task: expected a string"),
    (lambda p: p["decode"].update(beams=2), "field 'decode': unknown settings \\['beams'\\]"),
  ],
)
def test_a_broken_pools_file_is_refused_naming_the_file_and_field(tmp_path, breaks, message):
  payload = _payload()
  payload["rows"] = json.loads(json.dumps(payload["rows"]))  # rows no longer share one pool
  breaks(payload)
  path = _write(tmp_path, payload)
  with pytest.raises(ValueError, match=message) as e:
    mbr_tune.tune([path], {})
  assert path in str(e.value)


def test_a_file_that_is_not_json_is_refused(tmp_path):
  path = tmp_path / "pools.json"
  path.write_text("{not json")
  with pytest.raises(ValueError, match="not a JSON file of MBR pools"):
    evaluation.read_mbr_pools(str(path))
