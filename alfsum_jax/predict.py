"""Summarize new inputs: a ``traj_data.json`` or a typed action log -> text."""

from __future__ import annotations

import dataclasses
import functools
import glob
import json
import os
import re
import stat
import time

import jax
import numpy as np
import tqdm

from alfsum_jax import decoding, evaluation, metric_writers
from alfsum_jax.contract import EOS_ID, model_inputs
from alfsum_jax.data import alfred, pipeline, stepwise, views
from alfsum_jax.experiment import Experiment

PLAN_STEPS = ("GotoLocation",)  # only the high-level plan moves by locations
LOW_STEPS = views.NAVIGATION_STEPS  # every action log has some
_PATH_SUFFIXES = (".json", ".jsonl", ".txt", ".log")
MAX_INPUT_BYTES = alfred.MAX_FILE_BYTES  # an input file larger than this is rejected unread
ECHO_CHARS = 2_000  # the most of an input that a row or a message echoes back


@dataclasses.dataclass
class Input:
  """One input to summarise: where it came from, what it was detected as, its model text."""

  id: str
  kind: str  # traj_data.json | pddl plan | action log | typed text | jsonl
  text: str = ""
  rejected: str = ""  # why it cannot be summarised ('' if it can)


def text_kind(text: str) -> str:
  """``'pddl plan'``, ``'action log'`` or ``'unknown'`` from the step names a text holds."""
  words = set(text.replace(",", " ").split())
  if words & set(PLAN_STEPS):
    return "pddl plan"
  if words & set(LOW_STEPS):
    return "action log"
  return "unknown"


def _typed(id_: str, text: str, view: str, kind: str | None = None) -> Input:
  text = text.strip()
  detected = text_kind(text)
  kind = kind or detected
  if not text:
    return Input(id_, kind, text, "empty input")
  wants = {"pddl": "pddl plan", "actions": "action log", "actions_compact": "action log"}.get(view)
  if wants and detected not in (wants, "unknown"):
    article = "an" if detected[0] in "aeiou" else "a"
    return Input(id_, kind, text, f"{article} {detected}, but this run reads {view!r} inputs")
  return Input(id_, kind, text)


def _from_file(path: str, view: str) -> list[Input]:
  try:
    info = os.stat(path)
    if not stat.S_ISREG(info.st_mode):  # a FIFO would block, a device never end
      return [Input(path, "file", rejected="not a regular file (FIFO, socket or device)")]
    if info.st_size > MAX_INPUT_BYTES:
      return [
        Input(
          path,
          "file",
          rejected=f"{info.st_size:,} bytes, more than the {MAX_INPUT_BYTES:,} allowed",
        )
      ]
    with open(path, "rb") as f:
      raw = f.read()
  except OSError as e:
    return [Input(path, "file", rejected=f"cannot read: {e.strerror or e}")]
  if not raw.strip():
    return [
      Input(path, "file", rejected="empty file" if not raw else "blank file (whitespace only)")
    ]
  if path.endswith(".jsonl"):
    return _from_jsonl(path, raw, view)
  if path.endswith(".json"):
    try:
      example = alfred.example_from_json_bytes(raw, path=path)
    except ValueError as e:  # names the file and the field
      return [Input(path, "traj_data.json", rejected=str(e))]
    return [Input(path, "traj_data.json", getattr(example, view))]
  try:
    text = raw.decode("utf-8")
  except UnicodeDecodeError as e:
    return [Input(path, "file", rejected=f"not UTF-8 text ({e.reason} at byte {e.start:,})")]
  if "\x00" in text:
    return [
      Input(path, "file", rejected=f"a binary file (NUL byte at character {text.index(chr(0)):,})")
    ]
  return [_typed(path, text, view)]


def _from_jsonl(path: str, raw: bytes, view: str) -> list[Input]:
  try:
    text = raw.decode("utf-8")
  except UnicodeDecodeError as e:  # no row is guessed from a damaged file
    return [Input(path, "jsonl", rejected=f"not UTF-8 ({e.reason} at byte {e.start:,})")]
  out = []
  for n, line in enumerate(text.splitlines(), 1):
    if not line.strip():
      continue
    where = f"{path}:{n}"
    try:
      row = json.loads(line)
    except RecursionError:
      out.append(Input(where, "jsonl", rejected="not JSON (nested too deeply)"))
      continue
    except ValueError as e:
      out.append(Input(where, "jsonl", rejected=f"not JSON ({views.printable(str(e))})"))
      continue
    if not isinstance(row, dict) or not isinstance(row.get("text"), str):
      out.append(Input(where, "jsonl", rejected="field 'text': expected a string"))
      continue
    row_id = row.get("id", where)
    out.append(
      _typed(
        row_id if isinstance(row_id, str) else views.shorten(row_id), row["text"], view, "jsonl"
      )
    )
  return out


def _looks_like_path(spec: str) -> bool:
  """A mistyped path must be an error, never summarised as text: anything with a path separator,
  an input suffix, a leading ``~`` or ``.``, or a single word that is no ALFRED step name."""
  if "\n" in spec:
    return False
  if os.sep in spec or "\\" in spec or spec.endswith(_PATH_SUFFIXES) or spec.startswith(("~", ".")):
    return True
  return _single_word_no_step(spec)


# One ALFRED step name: GotoLocation, PickupObject, ToggleObjectOn, MoveAhead, RotateLeft, LookDown...
_STEP_NAME = re.compile(r"[A-Z][a-z]+(Location|Object(On|Off)?|Ahead|Left|Right|Up|Down)")


def _single_word_no_step(spec: str) -> bool:
  return not any(c.isspace() for c in spec) and not _STEP_NAME.fullmatch(spec.strip(","))


def collect_inputs(spec: str, view: str) -> list[Input]:
  """Every input that ``config.predict_input`` names, in a stable order.

  ``spec``: a ``traj_data.json``; a text file (a PDDL plan or an action log);
  a ``.jsonl`` of ``{"id", "text"}`` rows; a folder (every ``traj_data.json``,
  ``.txt``, ``.log`` and ``.jsonl`` under it); a glob; or else the text itself.
  Something that looks like a path but names nothing is an error, never text.
  """
  spec = spec.strip()
  if spec.startswith("~"):
    spec = os.path.expanduser(spec)
  shown = views.shorten(spec)
  if os.path.isdir(spec):
    paths = sorted(
      os.path.join(root, name)
      for root, _, names in os.walk(spec)
      for name in names
      if name == "traj_data.json" or name.endswith((".txt", ".log", ".jsonl"))
    )
    if not paths:
      raise FileNotFoundError(f"predict_input {shown}: a folder with no input files in it")
  elif any(c in spec for c in "*?[") and "\n" not in spec:
    paths = sorted(p for p in glob.glob(spec, recursive=True) if os.path.isfile(p))
    if not paths:
      raise FileNotFoundError(f"predict_input {shown}: the pattern matches no file")
  elif os.path.exists(spec) and not os.path.isdir(spec):
    paths = [spec]  # a FIFO or device is rejected by _from_file, never opened
  elif _looks_like_path(spec):
    single_word = _single_word_no_step(spec)
    raise FileNotFoundError(
      f"predict_input {shown}: no such file or folder"
      + (" (and not a plan or an action log: one word that is no step name)" if single_word else "")
    )
  else:
    return [_typed("typed", spec, view, "typed text")]
  return [inp for path in paths for inp in _from_file(path, view)]


def source_text(path_or_text: str, view: str) -> str:
  """The model input of one trajectory file, text file or typed text."""
  [inp] = collect_inputs(path_or_text, view)
  if inp.rejected:
    raise ValueError(f"{views.printable(inp.id)}: {views.printable(inp.rejected, ECHO_CHARS)}")
  return inp.text


def _element(index: int, ids: list[int]) -> dict:
  return {
    "index": index,
    "source": np.asarray(ids, np.int32),
    "source_truncated": False,
    "target": np.asarray([EOS_ID], np.int32),
    "target_truncated": False,
  }


def encode_sources(exp: Experiment, texts: list[str]) -> list[tuple[list[int], bool]]:
  """Each text's source ids, EOS-ended and cut to the largest source bucket, and whether cut."""
  return [pipeline.with_eos(exp.source_tok.encode(t), exp.spec.source_buckets[-1]) for t in texts]


def predict_tokens(
  exp: Experiment,
  variables,
  texts: list[str],
  settings: decoding.DecodeSettings | None = None,
  progress: bool = False,
) -> list[np.ndarray]:
  """The generated token ids of each input text (EOS included), batch by batch.

  ``variables``: ``{'params': ..., **model_state}`` (``experiment.load_for_inference``);
  ``settings``: the experiment's decode settings unless given.
  """
  sources = [ids for ids, _ in encode_sources(exp, texts)]
  return decode_sources(exp, variables, sources, settings, progress, texts=texts)


def decode_sources(
  exp: Experiment,
  variables,
  sources: list[list[int]],
  settings: decoding.DecodeSettings | None = None,
  progress: bool = False,
  texts: list[str] | None = None,
) -> list[np.ndarray]:
  """:func:`predict_tokens` of already encoded sources (:func:`encode_sources`); ``texts``:
  the sources' input texts, which retrieved MBR hypotheses (``decode.retrieved``) need."""
  spec = exp.spec
  settings = settings or exp.decode
  evaluation.check_retrieval(exp, settings)
  fn = jax.jit(decoding.batch_decoder(exp.module, settings))
  score = jax.jit(functools.partial(decoding.candidate_log_probs, exp.module))
  rows = spec.batch_size
  outputs = []
  starts = range(0, len(sources), rows)
  if progress:
    starts = tqdm.tqdm(starts, desc="predict", unit="batch", dynamic_ncols=True)
  for start in starts:
    chunk = sources[start : start + rows]
    elements = [_element(i, ids) for i, ids in enumerate(chunk)]
    elements += [_element(-1, [])] * (rows - len(chunk))
    batch = model_inputs(pipeline.PadBatch(spec)(elements))
    queries = None
    if texts is not None:
      queries = texts[start : start + rows] + [""] * (rows - len(chunk))
    scorer = None
    if settings.mbr_likelihood:
      scorer = functools.partial(score, variables, batch)
    tokens, _ = evaluation.choose_candidates(
      exp, np.asarray(fn(variables, batch)), settings, queries, scorer=scorer
    )
    for row in tokens[: len(chunk)]:
      ends = np.flatnonzero(row == EOS_ID)
      outputs.append(row[: ends[0] + 1] if len(ends) else row)
  return outputs


def predict_texts(
  exp: Experiment, variables, texts: list[str], settings: decoding.DecodeSettings | None = None
) -> list[str]:
  """Decodes one output text per input text (see :func:`predict_tokens`)."""
  return [exp.target_tok.decode(t) for t in predict_tokens(exp, variables, texts, settings)]


def echo_row(inp: Input) -> dict:
  """What a row echoes of an input: its id and text without control characters, each cut to
  ``ECHO_CHARS`` (``input_chars``: the length of the whole text the model read)."""
  return {
    "id": views.printable(inp.id, ECHO_CHARS),
    "kind": inp.kind,
    "input": views.printable(inp.text, ECHO_CHARS),
    "input_chars": len(inp.text),
  }


def _outputs(
  exp: Experiment,
  variables,
  texts: list[str],
  progress: bool,
  settings: decoding.DecodeSettings | None = None,
):
  """Per input text: (output text, generated tokens, whether the input was cut). A step-wise
  run (data.stepwise) decodes one marked plan per step and joins the steps' outputs."""
  stepped = exp.spec.task == stepwise.STEPWISE
  groups = [stepwise.prompts(t, exp.spec.step_context) for t in texts] if stepped else None
  sources = [p for g in groups for p in g] if groups is not None else texts
  encoded = encode_sources(exp, sources)
  tokens = decode_sources(
    exp, variables, [ids for ids, _ in encoded], settings, progress=progress, texts=sources
  )
  decoded = [(exp.target_tok.decode(t), len(t), cut) for t, (_, cut) in zip(tokens, encoded)]
  if groups is None:
    return decoded
  out, start = [], 0
  for group in groups:
    parts, start = decoded[start : start + len(group)], start + len(group)
    out.append((stepwise.join([p[0] for p in parts]), sum(p[1] for p in parts),
                any(p[2] for p in parts)))  # fmt: skip
  return out


def output_texts(
  exp: Experiment, variables, texts: list[str], settings: decoding.DecodeSettings | None = None
) -> list[str]:
  """One output per input text, as ``--mode=predict`` writes it (a step-wise run: the steps'
  outputs joined); ``settings``: the run's decode settings unless given."""
  return [text for text, _, _ in _outputs(exp, variables, texts, False, settings)]


def predict_inputs(exp: Experiment, variables, inputs: list[Input], progress: bool = False):
  """``(rows, report)``: one output row per input (rejected ones included, with the reason)
  and per input kind how many were read, summarised, truncated and rejected."""
  spec = exp.spec
  target = pipeline.run_views(spec.task, spec.source_view, spec.target_view)[1]
  longest = spec.source_buckets[-1]
  ok = [inp for inp in inputs if not inp.rejected]
  start = time.perf_counter()
  outputs = iter(_outputs(exp, variables, [inp.text for inp in ok], progress))
  seconds = time.perf_counter() - start
  rows, report = [], {}
  for inp in inputs:
    counts = report.setdefault(
      inp.kind, {"read": 0, "summarised": 0, "truncated": 0, "rejected": 0}
    )
    counts["read"] += 1
    row = echo_row(inp)
    if inp.rejected:
      counts["rejected"] += 1
      rows.append({**row, target: None, "rejected": views.printable(inp.rejected, ECHO_CHARS)})
      continue
    text, num_tokens, truncated = next(outputs)
    counts["summarised"] += 1
    counts["truncated"] += int(truncated)
    rows.append({**row, target: text, "num_tokens": num_tokens, "truncated": truncated})
  summary = {
    "kinds": report,
    "seconds": round(seconds, 2),
    "inputs_per_sec": round(len(ok) / seconds, 2) if ok and seconds > 0 else 0.0,
    "max_source_tokens": longest,
  }
  return rows, summary


def report_table(summary: dict) -> str:
  keys = ["input kind", "read", "summarised", "truncated", "rejected"]
  rows = [{"input kind": kind, **counts} for kind, counts in sorted(summary["kinds"].items())]
  return metric_writers.markdown_table(keys, rows)
