r"""Benchmark of the data package on the real ALFRED data; prints a markdown table.

    python bench/bench_data.py                       # preprocess the archive once, then measure
    python bench/bench_data.py --data_dir data/alfred   # reuse existing shards (no preprocessing)

Measures, on one process:

- the tokenize + batch training pipeline (``pipeline.train_dataset``, SentencePiece,
  batch 64) for ``pddl``, ``actions`` and ``actions_compact`` -> ``summary``:
  examples/s after a warm-up, the median of a few timed runs (target >= 5,000);
- its parts, to see where the time goes: the raw ``FieldSource`` read rate of the
  same fields and SentencePiece encoding of the source view alone;
- the peer: TFDS's own full-record decoding (``open_split(..., fields=None)``);
- the full preprocessing of train + valid_seen from the archive (target <= 120 s).
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time

from absl import app, flags, logging

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from alfsum_jax.data import pipeline, preprocess, shards, tokenizers

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(os.path.dirname(REPO), "shared", "alfred")

BATCH = 64
VIEWS = ("pddl", "actions", "actions_compact")
PIPELINE_TARGET = 5_000  # examples/s
PREPROCESS_TARGET = 120.0  # seconds


def _median_rate(fn, items_per_run: int, runs: int) -> tuple[float, list[float]]:
  rates = []
  for _ in range(runs):
    start = time.perf_counter()
    fn()
    rates.append(items_per_run / (time.perf_counter() - start))
  return statistics.median(rates), rates


def bench_pipeline(data_dir: str, tok, view: str, *, batches: int, runs: int, warmup: int) -> dict:
  spec = pipeline.PipelineSpec(view, "summary", batch_size=BATCH)
  start = time.perf_counter()
  it = iter(pipeline.train_dataset(data_dir, spec, tok, tok, seed=0))
  setup_s = time.perf_counter() - start
  for _ in range(warmup):
    next(it)
  stats = {"truncated": 0, "rows": 0, "width": []}

  def run():
    for _ in range(batches):
      b = next(it)
      stats["truncated"] += int(b["source_truncated"].sum())
      stats["rows"] += len(b["source_truncated"])
      stats["width"].append(b["encoder_input_tokens"].shape[1])

  median, rates = _median_rate(run, batches * BATCH, runs)
  return {
    "ex_per_s": median,
    "runs": rates,
    "setup_s": setup_s,
    "source_truncated_frac": stats["truncated"] / stats["rows"],
    "mean_source_width": statistics.mean(stats["width"]),
  }


def bench_reads(data_dir: str, tok, view: str, *, n: int, runs: int) -> dict:
  fields = pipeline._fields(pipeline.PipelineSpec(view, "summary"))
  fast = shards.open_split(data_dir, "train", fields)
  order = [(i * 7919) % len(fast) for i in range(n)]  # scattered like a shuffle
  field_rate, _ = _median_rate(lambda: [fast[i] for i in order], n, runs)
  texts = [fast[i][view].decode() for i in order]
  encode_rate, _ = _median_rate(lambda: [tok.encode(t) for t in texts], n, runs)
  return {"field_source_ex_per_s": field_rate, "spm_encode_ex_per_s": encode_rate}


def bench_tfds_decode(data_dir: str, *, n: int, runs: int) -> float:
  full = shards.open_split(data_dir, "train")
  order = [(i * 7919) % len(full) for i in range(n)]
  rate, _ = _median_rate(lambda: [full[i] for i in order], n, runs)
  return rate


def main(argv) -> int:
  del argv
  if not flags.FLAGS["verbosity"].present:  # tfds' INFO lines would drown the tables
    logging.set_verbosity(logging.WARNING)
  os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the data's own tokenizers only: never the hub
  args = flags.FLAGS
  results: dict = {
    "batch_size": BATCH,
    "cpu_count": os.cpu_count(),
    "load_avg_start": os.getloadavg(),
  }
  tmp = None
  if args.data_dir:
    data_dir = args.data_dir
    shards.read_manifest(data_dir)  # fails clearly when it is not a preprocessing output
    results["preprocess"] = None
  else:
    tmp = tempfile.TemporaryDirectory(prefix="bench_data_")
    data_dir = tmp.name
    start, cpu_start = time.perf_counter(), time.process_time()
    manifest = preprocess.preprocess(
      args.alfred_root,
      args.split_file,
      data_dir,
      splits=("train", "valid_seen"),
      show_progress=False,
    )
    results["preprocess"] = {
      "seconds": time.perf_counter() - start,
      "cpu_seconds": time.process_time() - cpu_start,
      "source": args.alfred_root,
      "timing_s": manifest["timing_s"],
      "examples": {s: c["examples"] for s, c in manifest["splits"].items()},
    }
  results["data_dir"] = data_dir

  tok = tokenizers.load_tokenizer("spm", data_dir)
  n_reads = args.batches * BATCH
  results["tfds_full_decode_ex_per_s"] = bench_tfds_decode(data_dir, n=n_reads, runs=args.runs)
  results["views"] = {}
  for view in VIEWS:
    row = bench_pipeline(
      data_dir, tok, view, batches=args.batches, runs=args.runs, warmup=args.warmup
    )
    row.update(bench_reads(data_dir, tok, view, n=n_reads, runs=args.runs))
    results["views"][view] = row
  results["load_avg_end"] = os.getloadavg()

  print(table(results))
  if args.out_json:
    with open(args.out_json, "w") as f:
      json.dump(results, f, indent=1)
  if tmp is not None:
    tmp.cleanup()
  return 0


def table(results: dict) -> str:
  ok = lambda good: "yes" if good else "**no**"
  tfds_rate = results["tfds_full_decode_ex_per_s"]
  lines = [
    f"Pipeline: tokenize + batch (SentencePiece, batch {results['batch_size']}, one process, median of runs)",
    "",
    "| source -> summary | pipeline ex/s | >= 5,000 | FieldSource read ex/s | SPM encode (source) ex/s "
    "| TFDS full decode ex/s (peer) | dataset setup s | source truncated | mean source width |",
    "|---|---|---|---|---|---|---|---|---|",
  ]
  for view, r in results["views"].items():
    lines.append(
      f"| {view} | {r['ex_per_s']:,.0f} | {ok(r['ex_per_s'] >= PIPELINE_TARGET)} | "
      f"{r['field_source_ex_per_s']:,.0f} | {r['spm_encode_ex_per_s']:,.0f} | {tfds_rate:,.0f} | "
      f"{r['setup_s']:.1f} | "
      f"{100 * r['source_truncated_frac']:.1f}% | {r['mean_source_width']:.0f} |"
    )
  pre = results["preprocess"]
  lines.append("")
  if pre is None:
    lines.append("Preprocessing: skipped (reused --data_dir)")
  else:
    t = pre["timing_s"]
    lines += [
      "| preprocessing (train + valid_seen) | seconds | <= 120 s |",
      "|---|---|---|",
      f"| total, from `{os.path.basename(pre['source'])}` | {pre['seconds']:.1f} | {ok(pre['seconds'] <= PREPROCESS_TARGET)} |",
      f"| (CPU time of this process, all threads) | {pre['cpu_seconds']:.1f} | |",
      f"| of which: read + parse | {t['load']:.1f} | |",
      f"| of which: write ArrayRecord shards | {t['write_shards']:.1f} | |",
      f"| of which: tokenizers (SentencePiece + word vocabularies) | {t['total'] - t['load'] - t['write_shards']:.1f} | |",
    ]
  lines.append("")
  lines.append(
    f"{results['cpu_count']} CPUs; load average {results['load_avg_start'][0]:.1f} at start, "
    f"{results['load_avg_end'][0]:.1f} at end (the machine is shared)."
  )
  return "\n".join(lines)


def _define_flags() -> None:
  flags.DEFINE_string(
    "alfred_root",
    os.path.join(SHARED, "json_2.1.0-train-valid_seen.tar.xz"),
    "json_2.1.0 folder or .tar.* archive (default: the shared archive).",
  )
  flags.DEFINE_string("split_file", os.path.join(SHARED, "oct21.json"), "The split file.")
  flags.DEFINE_string(
    "data_dir",
    None,
    "Existing preprocessing output to reuse (skips the preprocessing benchmark).",
  )
  flags.DEFINE_string("out_json", None, "Also write the results here.")
  flags.DEFINE_integer("batches", 40, "Batches per timed pipeline run.")
  flags.DEFINE_integer("runs", 5, "Timed runs (the median is reported).")
  flags.DEFINE_integer("warmup", 10, "Warm-up batches.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
