r"""MBR's choice made again, without decoding, from the pools an eval saved.

    python -m alfsum_jax.main --mode=eval --workdir runs/X ... --config.decode.mbr_samples=16 \
      --config.eval_save_pools=true          # writes runs/X/eval/pools_<split>_<tag>.json
    python -m alfsum_jax.mbr_tune runs/X/eval/pools_*.json \
      --grid mbr_sample_weight=0.1,0.2,0.3 --grid mbr_likelihood=0,0.005,0.01

A pools file holds, per example, every candidate MBR chose from (the model's
output, its samples, the retrieved train annotations with their trajectories'
overlap and rank) with the model's log-probability of each
(:func:`alfsum_jax.evaluation.choose_candidates`). Each setting of the grid (the
product of the ``--grid`` values over the file's own decode settings) chooses
again by :func:`alfsum_jax.evaluation.mbr_pick`, the rule the eval itself runs,
and is scored in both protocols; with several files (draws of the samples,
``--config.decode.seed``), the table gives their mean. Its first row is each
file's own setting, and the tool checks it makes the eval's predictions again.

What the grid can change: how the expectation is weighed (``mbr_references``,
``mbr_sample_weight``, ``retrieved_sharpness``), the model's judgement
(``mbr_likelihood``, ``mbr_likelihood_alpha``), the utility (``mbr_utility``),
and fewer candidates than were saved: ``retrieved`` (the nearest K'
trajectories of the K saved) and ``mbr_samples`` (the first N' of the N saved
samples: a draw of N', not the one an N'-sample eval would make). The
sampler's own settings (epsilon, temperature, seed) need a new eval. Choosing
on a split is model selection on it: do it on valid_seen only.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
import dataclasses
import itertools
import json
import os

from absl import app, flags

from alfsum_jax import decoding, evaluation, metrics

# The fields a saved pool can choose again under, and how a grid value is read.
TUNABLE = {
  "mbr_references": str,
  "mbr_sample_weight": float,
  "retrieved_sharpness": float,
  "mbr_likelihood": float,
  "mbr_likelihood_alpha": float,
  "mbr_utility": str,
  "retrieved": int,
  "mbr_samples": int,
}
HEADLINE = (
  "paper/rouge1_recall", "paper/rouge2_recall", "paper/rougeL_f1", "paper/bleu",
  "paper/bleu1_precision",
)  # fmt: skip


def parse_grid(specs: Iterable[str]) -> dict[str, list]:
  """``['name=v1,v2', ...]`` -> ``{name: [v1, v2]}``, each value read as its field's type."""
  grid: dict[str, list] = {}
  for spec in specs:
    name, sep, values = spec.partition("=")
    name = name.strip()
    if not sep or not values.strip():
      raise ValueError(f"--grid {spec!r}: expected name=value[,value...]")
    if name not in TUNABLE:
      raise ValueError(
        f"--grid {spec!r}: {name!r} cannot be chosen again from saved pools; expected one of "
        f"{sorted(TUNABLE)}"
      )
    try:
      grid[name] = [TUNABLE[name](v.strip()) for v in values.split(",")]
    except ValueError:
      raise ValueError(
        f"--grid {spec!r}: expected {TUNABLE[name].__name__} values for {name}"
      ) from None
  return grid


def settings_of(payload: dict, path: str = "pools") -> decoding.DecodeSettings:
  """The decode settings a pools file was made with."""
  fields = {f.name for f in dataclasses.fields(decoding.DecodeSettings)}
  unknown = sorted(set(payload["decode"]) - fields)
  if unknown:
    raise ValueError(f"{path}: field 'decode': unknown settings {unknown}")
  try:
    return decoding.DecodeSettings(**payload["decode"])
  except (TypeError, ValueError) as e:
    raise ValueError(f"{path}: field 'decode': {e}") from None


def variant(base: decoding.DecodeSettings, changes: dict) -> decoding.DecodeSettings:
  """``base`` with ``changes``; a field the others leave unread goes back to its default (the
  sample weight without 'both', the length exponent without the judgement, the sharpness
  with the samples alone), as the settings' checks ask, so a grid's product never names a
  setting that cannot be (two that differ only there are one setting: :func:`tune` scores
  it once)."""
  values = {**dataclasses.asdict(base), **changes}
  defaults = {f.name: f.default for f in dataclasses.fields(decoding.DecodeSettings)}
  if values["mbr_references"] != "both":
    values["mbr_sample_weight"] = defaults["mbr_sample_weight"]
  if not values["mbr_likelihood"]:
    values["mbr_likelihood_alpha"] = defaults["mbr_likelihood_alpha"]
  if values["mbr_references"] == "samples":
    values["retrieved_sharpness"] = 0.0
  return decoding.DecodeSettings(**values)


def check_within(base: decoding.DecodeSettings, settings: decoding.DecodeSettings, path: str):
  """Fewer candidates than were saved can be chosen from, never more."""
  for field in ("retrieved", "mbr_samples"):
    if getattr(settings, field) > getattr(base, field):
      raise ValueError(
        f"{path}: {field} {getattr(settings, field)}: the pools hold {getattr(base, field)}; "
        f"a larger {field} needs a new eval"
      )
  if settings.mbr_samples < 1:
    raise ValueError(f"{path}: mbr_samples {settings.mbr_samples}: expected at least 1")


def rechoose(payload: dict, settings: decoding.DecodeSettings, caches=None) -> list[dict]:
  """The pools file's rows with the prediction and origin ``settings`` choose (``caches``: one
  dict per row, kept across settings: each utility is computed once)."""
  rows = []
  caches = caches or [None] * len(payload["rows"])
  for row, cache in zip(payload["rows"], caches):
    pick = evaluation.mbr_pick(row["pool"], settings, cache)
    rows.append(
      dict(
        task=row["task"],
        reference=row["reference"],
        prediction=row["pool"]["texts"][pick],
        mbr_kept=row["pool"]["origins"][pick],
      )
    )
  return rows


def score(payload: dict, rows: Sequence[dict]) -> dict:
  """Both protocols over ``rows`` (references: every annotation of each trajectory), with the
  share of examples that kept the output, a sample or a retrieved annotation."""
  references = {r["task"]: r["references"] for r in payload["rows"]}
  result = metrics.score_protocols(rows, references)
  kept = [r["mbr_kept"] for r in rows]
  result.update({f"kept_{k}": kept.count(k) / len(kept) for k in ("output", "sample", "retrieved")})
  return result


def _check_own(path: str, payload: dict, own: list[dict]) -> None:
  """Refuses a file whose own settings do not choose what its eval chose."""
  wrong = [n for n, (r, saved) in enumerate(zip(own, payload["rows"]))
           if r["prediction"] != saved["prediction"]]  # fmt: skip
  if wrong:
    raise ValueError(
      f"{path}: its own settings choose otherwise than its eval did on {len(wrong)} of "
      f"{len(own)} rows (first: rows[{wrong[0]}]): the file does not match its settings"
    )


def tune(
  paths: Sequence[str], grid: dict[str, list], payloads: Sequence[dict] | None = None
) -> list[dict]:
  """One entry per setting (the files' own first, then the grid's product in order): its
  changes and the mean over ``paths`` of every figure, with each file's figures.
  ``payloads``: the files already read (:func:`evaluation.read_mbr_pools`), else read here."""
  payloads = payloads or [evaluation.read_mbr_pools(p) for p in paths]
  bases = [settings_of(payload, path) for payload, path in zip(payloads, paths)]
  caches = [[{} for _ in payload["rows"]] for payload in payloads]
  names = list(grid)
  changes_list = [{}] + [dict(zip(names, values)) for values in itertools.product(*grid.values())]
  out, seen = [], set()
  for changes in changes_list:
    try:
      resolved = tuple(variant(base, changes) for base in bases)
    except ValueError as e:
      raise ValueError(f"setting {changes}: {e}") from None
    if resolved in seen:  # the same setting as an earlier entry's (an unread field differs)
      continue
    seen.add(resolved)
    per_file = []
    for payload, base, settings, path, cache in zip(payloads, bases, resolved, paths, caches):
      check_within(base, settings, path)
      rows = rechoose(payload, settings, cache)
      if not changes:  # the file's own setting comes first: it must choose as its eval did
        _check_own(path, payload, rows)
      per_file.append(score(payload, rows))
    keys = [k for k, v in per_file[0].items() if isinstance(v, float)]
    mean = {k: sum(r[k] for r in per_file) / len(per_file) for k in keys}
    out.append(dict(changes=changes, mean=mean, per_file=per_file))
  return out


def table(entries: Sequence[dict], labels: Sequence[str]) -> str:
  """A markdown table: each setting, the mean headline figures, each file's R-L (headed by
  ``labels``, one per file: :func:`labels_of`), the shares kept."""
  head = ["setting", "R-1 R", "R-2 R", "R-L F1", "BLEU", "BLEU-1"]
  head += [f"R-L {label}" for label in labels] if len(labels) > 1 else []
  head += ["kept output / sample / retrieved"]
  lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for e in entries:
    name = ", ".join(f"{k}={v}" for k, v in e["changes"].items()) or "(each file's own)"
    cells = [name, *(f"{e['mean'][k]:.3f}" for k in HEADLINE)]
    if len(labels) > 1:
      cells += [f"{r['paper/rougeL_f1']:.3f}" for r in e["per_file"]]
    cells.append(
      " / ".join(f"{e['mean'][f'kept_{k}']:.2f}" for k in ("output", "sample", "retrieved"))
    )
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def labels_of(paths: Sequence[str], payloads: Sequence[dict]) -> list[str]:
  """What tells the files apart: each one's sample seed where those differ, else its name."""
  seeds = [payload["decode"].get("seed") for payload in payloads]
  if len(set(seeds)) == len(seeds):
    return [f"seed {s}" for s in seeds]
  return [os.path.basename(p) for p in paths]


def _define_flags():
  flags.DEFINE_multi_string(
    "grid", [], "name=v1,v2,...: a field of the decode settings and the values to try "
    f"(one of {sorted(TUNABLE)}); several --grid flags make a product."
  )  # fmt: skip
  flags.DEFINE_string("out", "", "Also write every setting's figures here, as JSON.")


def main(argv):
  paths = argv[1:]
  if not paths:
    raise app.UsageError("give one or more pools files (eval/pools_*.json)")
  f = flags.FLAGS
  try:
    payloads = [evaluation.read_mbr_pools(p) for p in paths]
    entries = tune(paths, parse_grid(f.grid), payloads)
  except (ValueError, OSError) as e:
    raise SystemExit(f"mbr_tune: {e}") from None
  print(table(entries, labels_of(paths, payloads)))
  if f.out:
    with open(f.out, "w") as out:
      json.dump(dict(pools=list(paths), settings=entries), out, indent=1)
    print(f"wrote {f.out}")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
