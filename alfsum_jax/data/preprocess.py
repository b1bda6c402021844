r"""ALFRED -> ArrayRecord shards of text views, tokenizers and a manifest.

    python -m alfsum_jax.data.preprocess \
        --alfred_root ../shared/alfred/json_2.1.0-train-valid_seen.tar.xz \
        --split_file ../shared/alfred/oct21.json --out data/alfred

``--alfred_root`` is a ``json_2.1.0`` folder (or a folder holding one) or a
``.tar.*`` archive of it. Every split of ``--splits`` that is present is
written; absent ones (e.g. ``valid_unseen`` before it is downloaded) are listed
in the manifest under ``absent_splits``. ``--on_error=skip`` (default) records
each bad input in the manifest's ``rejected`` list and goes on;
``--on_error=fail`` stops at the first one.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
import datetime
import json
import os
import shutil
import sys
import time

from absl import app, flags
import tqdm

from alfsum_jax.data import alfred, features, frames, shards, tokenizers, views

WORD_VIEWS = ("summary", "instructions", "pddl", "actions", "actions_compact")


def _define_flags() -> None:
  """Flags exist only when run as a script, so importing this module never clashes."""
  flags.DEFINE_string("alfred_root", None, "json_2.1.0 folder or .tar.* archive.", required=True)
  flags.DEFINE_string("split_file", None, "Official split file (oct21.json).", required=True)
  flags.DEFINE_string("out", None, "Output folder.", required=True)
  flags.DEFINE_list("splits", list(alfred.SPLITS), "Splits to write (when present).")
  flags.DEFINE_enum("on_error", "skip", ["skip", "fail"], "Bad input: record and go on, or stop.")
  flags.DEFINE_integer("spm_vocab_size", 4000, "SentencePiece vocabulary size (0: none).")
  flags.DEFINE_integer("word_min_count", 1, "Min train count of a word in a word vocabulary.")
  flags.DEFINE_string(
    "features",
    None,
    "Folder of ALFRED feat_conv.pt files (<split>/<task>/feat_conv.pt) to add frames.",
  )


def train_texts(examples: Sequence[alfred.Example]) -> list[str]:
  """Distinct train texts of every view, in a stable order (tokenizer training input)."""
  seen: dict[str, None] = {}
  for e in examples:
    for text in (e.summary, *e.high_descs, e.pddl, e.actions_compact):
      seen.setdefault(text, None)
  return list(seen)


def build_tokenizers(
  train: Sequence[alfred.Example], out_dir: str, spm_vocab_size: int, word_min_count: int
) -> dict:
  tok_dir = tokenizers.tokenizer_dir(out_dir)
  os.makedirs(tok_dir, exist_ok=True)
  info = {}
  if spm_vocab_size:
    path = tokenizers.train_sentencepiece(
      train_texts(train), os.path.join(tok_dir, "spm.model"), spm_vocab_size
    )
    info["spm"] = {
      "path": os.path.relpath(path, out_dir),
      "vocab_size": tokenizers.SentencePieceTokenizer(path).vocab_size,
    }
  counts = {view: tokenizers.count_words(getattr(e, view) for e in train) for view in WORD_VIEWS}
  counts["all"] = sum(counts.values(), collections.Counter())  # one vocabulary for T5 (shared)
  for view, view_counts in counts.items():
    vocab = tokenizers.WordTokenizer.from_counts(view_counts, min_count=word_min_count)
    path = os.path.join(tok_dir, f"words_{view}.json")
    vocab.save(path)
    info[f"words:{view}"] = {"path": os.path.relpath(path, out_dir), "vocab_size": vocab.vocab_size}
  return info


def preprocess(
  alfred_root: str,
  split_file: str,
  out_dir: str,
  splits: Sequence[str] = alfred.SPLITS,
  *,
  on_error: str = "skip",
  spm_vocab_size: int = 4000,
  word_min_count: int = 1,
  features_root: str | None = None,
  show_progress: bool = True,
) -> dict:
  """Runs the whole preprocessing; returns the manifest (also written to ``out/manifest.json``).

  The output folder and the features folder are checked before the (long) load: an output that
  cannot be written, or a features folder that does not exist (a typo would otherwise reject
  every trajectory's frames one by one), is a :class:`DatasetError` naming it.
  """
  check_paths(out_dir, features_root)
  start = time.perf_counter()
  progress = (
    (lambda **kw: tqdm.tqdm(unit="traj", dynamic_ncols=True, **kw)) if show_progress else None
  )
  results, provenance = alfred.load_alfred(
    alfred_root, split_file, splits, on_error=on_error, progress_factory=progress
  )
  if not results:
    raise alfred.AlfredError(alfred_root, "", f"none of the splits {list(splits)} is present")
  return write_dataset(
    results,
    provenance,
    out_dir,
    spm_vocab_size=spm_vocab_size,
    word_min_count=word_min_count,
    features_root=features_root,
    on_error=on_error,
    show_progress=show_progress,
    load_s=time.perf_counter() - start,
  )


class DatasetError(ValueError):
  """The inputs were read, but what is left cannot make a dataset (e.g. an empty train split).

  The manifest, with every rejected input and its reason, is written before this is raised."""


def check_paths(out_dir: str, features_root: str | None = None) -> None:
  """Raises :class:`DatasetError` unless ``out_dir`` can be written (it, or the nearest folder
  above it that exists) and ``features_root``, when given, is a folder. Creates nothing."""
  if features_root is not None and not os.path.isdir(features_root):
    what = "not a folder" if os.path.exists(features_root) else "not found"
    raise DatasetError(f"{features_root}: --features folder {what}")
  probe = os.path.abspath(out_dir)
  while not os.path.lexists(probe):
    probe = os.path.dirname(probe)
  if not os.path.isdir(probe):
    where = "is" if probe == os.path.abspath(out_dir) else f"is under {probe}, which is"
    raise DatasetError(f"{out_dir}: the output folder {where} not a folder")
  if not os.access(probe, os.W_OK | os.X_OK):
    raise DatasetError(
      f"{out_dir}: the output folder cannot be written ({probe}: permission denied)"
    )


def check_records(results: dict, on_error: str = "skip") -> None:
  """Rejects (``skip``) or raises on (``fail``) every example that the shards cannot store.

  :func:`shards.check_record` encodes each example as the writer will, so a value that would
  fail inside TFDS (an integer beyond int32, ...) costs its own entry, never the whole run.
  """
  spec = shards._features()
  for result in results.values():
    bad = []
    for example in result.examples:
      try:
        shards.check_record(example, spec)
      except shards.RecordError as e:
        bad.append((example, e.field, e.reason))
      except Exception as e:  # isolated: one example, reported with the reason
        bad.append((example, "", alfred.unexpected_reason(e)))
      if bad and on_error == "fail":
        example, field, reason = bad[0]
        raise alfred.AlfredError(result.paths.get(example.task, example.task), field, reason)
    result.reject_examples(bad)


def write_dataset(
  results: dict,
  provenance: dict,
  out_dir: str,
  *,
  spm_vocab_size: int = 4000,
  word_min_count: int = 1,
  features_root: str | None = None,
  on_error: str = "skip",
  show_progress: bool = True,
  load_s: float = 0.0,
) -> dict:
  """Writes shards, tokenizers, frames and the manifest of already loaded splits (``load_alfred``'s output).

  The manifest is written whatever happens after loading: when a later step fails (an empty
  train split, a tokenizer that cannot be trained, a full disk) it is written with ``status:
  "failed"`` and the ``error``, so the rejected inputs and their reasons are never lost, and the
  error is raised again. The manifest, shards, frames and tokenizers of an earlier run in
  ``out_dir`` are removed first: they would describe or mix with what is being replaced.
  """
  start = time.perf_counter() - load_s
  os.makedirs(out_dir, exist_ok=True)
  manifest_path = os.path.join(out_dir, "manifest.json")
  # What an earlier run wrote would describe, or mix with, the outputs being replaced: removed
  # first, so a run that fails leaves its failed manifest and nothing stale beside it.
  if os.path.lexists(manifest_path):
    os.remove(manifest_path)
  for stale in (shards.BUILDER_NAME, frames.frames_dir(""), tokenizers.tokenizer_dir("")):
    shutil.rmtree(os.path.join(out_dir, stale), ignore_errors=True)
  manifest = {
    "format": f"{shards.BUILDER_NAME}/{shards.VERSION}",
    "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    "status": "running",
    "provenance": provenance,
    "splits": {},
    "tokenizers": {},
    "frames": None,
    "timing_s": {},
  }

  def write_manifest() -> None:
    manifest["splits"] = {s: r.counts() for s, r in results.items()}
    manifest["timing_s"]["total"] = round(time.perf_counter() - start, 2)
    tmp = manifest_path + ".tmp"
    with open(tmp, "w") as f:
      json.dump(manifest, f, indent=1)
    os.replace(tmp, manifest_path)

  try:
    check_records(results, on_error)
    if "train" in results and not results["train"].examples:
      raise DatasetError(
        f"{out_dir}: train has 0 usable examples "
        f"({len(results['train'].rejected)} rejected, see manifest.json)"
      )
    examples = {s: r.examples for s, r in results.items() if r.examples}
    shards.write_shards(examples, out_dir)
    write_s = time.perf_counter() - start - load_s
    if "train" in results:
      manifest["tokenizers"] = build_tokenizers(
        results["train"].examples, out_dir, spm_vocab_size, word_min_count
      )
    if features_root:
      manifest["frames"] = frames.write_frames(
        features_root, results, out_dir, on_error=on_error, show_progress=show_progress
      )
  except BaseException as e:
    # --on_error=fail stops at the first bad input with no manifest (the error is the report);
    # otherwise the counts and reasons so far are kept with the error.
    if on_error == "fail" and isinstance(e, (alfred.AlfredError, features.FeatureError)):
      raise
    manifest["status"] = "failed"
    manifest["error"] = views.printable(f"{type(e).__name__}: {e}", 2000)
    write_manifest()
    raise
  manifest["status"] = "complete"
  manifest["timing_s"].update(load=round(load_s, 2), write_shards=round(write_s, 2))
  write_manifest()
  return manifest


def summary_table(manifest: dict) -> str:
  rows = [
    "| split | trajectories | examples | dedup trajectories | dedup examples | rejected |",
    "|---|---|---|---|---|---|",
  ]
  for split, c in manifest["splits"].items():
    rows.append(
      f"| {split} | {c['trajectories']} | {c['examples']} | {c['dedup_trajectories']} | "
      f"{c['dedup_examples']} | {c['rejected_count']} |"
    )
  return "\n".join(rows)


def main(argv):
  del argv
  f = flags.FLAGS
  try:
    manifest = preprocess(
      f.alfred_root,
      f.split_file,
      f.out,
      f.splits,
      on_error=f.on_error,
      spm_vocab_size=f.spm_vocab_size,
      word_min_count=f.word_min_count,
      features_root=f.features,
    )
  except (alfred.AlfredError, features.FeatureError, DatasetError) as e:  # the path and field
    print(f"error: {views.printable(str(e), 2000)}", file=sys.stderr)
    return 2
  print(summary_table(manifest))
  show = views.printable
  for split, c in manifest["splits"].items():
    for r in c["rejected"][:20]:  # paths, fields and reasons hold text from the inputs
      print(
        f"rejected [{show(split)}] {show(r['path'])}: {show(r['field']) or '-'}: {show(r['reason'])}"
      )
    if c["rejected_count"] > 20:
      print(f"... {c['rejected_count'] - 20} more in manifest.json")
  if manifest["provenance"]["absent_splits"]:
    print("absent splits:", ", ".join(manifest["provenance"]["absent_splits"]))
  print(f"wrote {f.out} in {manifest['timing_s']['total']:.1f} s")
  return 0


if __name__ == "__main__":
  _define_flags()
  app.run(main)
