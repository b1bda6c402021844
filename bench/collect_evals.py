r"""The paper-protocol table of every eval a run has written (``<workdir>/eval/metrics_*.json``).

    python bench/collect_evals.py runs/ps_bf16 [runs/other ...] [--split valid_seen_dedup]

One row per metrics file: the decode / averaging tag, the five columns in the
"paper" protocol (ROUGE per annotation, BLEU against all of a trajectory's
annotations), best-of-references R-L beside them for reference only, and the
decode cost per example. Used for the ablation rows of docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import glob
import json
import os

COLUMNS = ("rouge1_recall", "rouge2_recall", "rougeL_f1", "bleu", "bleu1_precision")


def rows_of(workdir: str, split: str) -> list[dict]:
  rows = []
  prefix = os.path.join(workdir, "eval", f"metrics_{split}_")
  for path in sorted(glob.glob(prefix + "*.json")):
    with open(path) as f:
      result = json.load(f)
    if "paper/rougeL_f1" not in result:
      continue  # written before the paper protocol was a field
    rows.append(
      {
        "run": os.path.basename(os.path.normpath(workdir)),
        "tag": path[len(prefix) : -len(".json")],
        "step": result.get("checkpoint_step", ""),
        **{c: result[f"paper/{c}"] for c in COLUMNS},
        "best_of_refs_rougeL": result.get("multi/rougeL_f1", float("nan")),
        "s_per_example": result.get("decode_seconds_per_example", float("nan")),
      }
    )
  return rows


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("workdirs", nargs="+")
  parser.add_argument("--split", default="valid_seen_dedup")
  args = parser.parse_args()
  header = ["run", "decode", "step", "R-1 R", "R-2 R", "R-L F1", "BLEU", "BLEU-1"]
  header += ["(best-of-refs R-L)", "decode s/example"]
  print("| " + " | ".join(header) + " |")
  print("|" + "---|" * len(header))
  for workdir in args.workdirs:
    for r in rows_of(workdir, args.split):
      cells = [r["run"], r["tag"], str(r["step"])] + [f"{r[c]:.3f}" for c in COLUMNS]
      cells += [f"{r['best_of_refs_rougeL']:.3f}", f"{r['s_per_example']:.3f}"]
      print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
  main()
