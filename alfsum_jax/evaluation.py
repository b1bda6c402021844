"""Evaluation: teacher-forced loss, decoding, and the paper's metrics in both protocols.

Each ``config.evals`` entry names a split, whether to use the paper's dedup
subset, a cap on examples and decode overrides. Every example is decoded once
(padding rows are masked, never scored) and scored as ``single/*`` (per
annotation, its own reference), ``multi/*`` (per trajectory, all of its
annotations: the protocol whose BLEU matches the paper's scale) and the
headline ``paper/*`` (ROUGE from ``single``, BLEU from ``multi``: the one to
compare with the paper; :mod:`alfsum_jax.metrics`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import dataclasses
import functools
import json
import os
import time

import jax
from jax.experimental import multihost_utils
import numpy as np
import tqdm

from alfsum_jax import decoding, metrics, qa_metrics, retrieval, sharding, steps
from alfsum_jax.contract import EOS_ID, PAD_ID, model_inputs
from alfsum_jax.data import mixture, pipeline, qa_shards, stepwise, views
from alfsum_jax.experiment import Experiment

text = views.as_text  # a record field as str (shards hold bytes)


def references_by_trajectory(records: list[dict], target_view: str) -> dict[str, list[str]]:
  """Every annotation's ``target_view`` text, grouped by trajectory, in record order."""
  refs: dict[str, list[str]] = {}
  for record in records:
    refs.setdefault(text(record["task"]), []).append(text(record[target_view]))
  return refs


class Evaluator:
  """Runs evaluations of one experiment (each program jitted once per shape)."""

  def __init__(self, exp: Experiment):
    self.exp = exp
    self.batch_sharding = sharding.batch_sharding(exp.mesh)
    repl = sharding.replicated(exp.mesh)
    self.eval_step = jax.jit(
      sharding.under_mesh(steps.make_eval_step(exp.module), exp.mesh), out_shardings=repl
    )
    self._decoders: dict[decoding.DecodeSettings, object] = {}
    self._replicated = repl
    score = functools.partial(decoding.candidate_log_probs, exp.module)
    self._scorer = jax.jit(sharding.under_mesh(score, exp.mesh), out_shardings=repl)

  def scorer(self, variables, gbatch) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """``fn(pool_BxCxT)``: :func:`decoding.candidate_log_probs` of ``gbatch``'s rows (every
    process holds the whole pool: it goes in replicated)."""

    def score(pool_BxCxT: np.ndarray):
      pool = jax.make_array_from_callback(
        pool_BxCxT.shape, self._replicated, lambda index: pool_BxCxT[index]
      )
      return jax.device_get(self._scorer(variables, gbatch, pool))

    return score

  def decoder(self, settings: decoding.DecodeSettings):
    if settings not in self._decoders:
      fn = decoding.batch_decoder(self.exp.module, settings)
      self._decoders[settings] = jax.jit(sharding.under_mesh(fn, self.exp.mesh))
    return self._decoders[settings]

  def evaluate(
    self,
    variables,
    split: str,
    *,
    dedup: bool = True,
    max_examples: int = 0,
    decode: decoding.DecodeSettings | None = None,
    task: str | None = None,
    row: str | None = None,
    keep_pools: bool = False,
  ) -> tuple[dict, list[dict]]:
    """``(metrics, rows)``: rows hold id, input, reference and prediction per example.

    ``variables``: ``{'params': ..., **model_state}`` (``TrainState.variables``);
    ``decode``: the experiment's settings unless given; ``task``: another task of the
    experiment's data (a joint model on ``summarize`` or ``qa``; ``data.qa_shards``);
    ``row``: the one row of a multi-task model to score (``data.mixture``); ``keep_pools``
    (MBR decoding): each row also holds ``mbr_pool``, the :func:`choose_candidates` record MBR chose
    from, with the model's log-probability of every candidate, and ``references``, every
    annotation of its trajectory (:func:`write_mbr_pools`).
    """
    exp = self.exp
    spec = dataclasses.replace(exp.spec, task=task) if task else exp.spec
    if spec.task == mixture.MIXTURE:
      if row not in spec.mixture_rows:
        raise ValueError(
          f"eval {split}: a multi-task model is scored one row at a time: set the eval's row to "
          f"one of {spec.mixture_rows} (got {row!r})"
        )
      spec = dataclasses.replace(spec, mixture_rows=(row,), mixture_repeats=(1,))
    settings = decode or exp.decode
    data_dir = exp.config.data.data_dir
    indices, records = pipeline.eval_records(data_dir, split, dedup, spec)
    if spec.task == stepwise.STEPWISE and max_examples:  # a cap counts annotations, not steps
      max_examples = _steps_of_first(records, max_examples)
    ds = pipeline.eval_dataset(
      data_dir, spec, exp.source_tok, exp.target_tok, split=split, dedup=dedup,
      max_examples=max_examples, process_index=jax.process_index(),
      process_count=jax.process_count(), batch_maps=exp.batch_maps(split),
    )  # fmt: skip
    position = {index: i for i, index in enumerate(indices)}
    chosen = indices[: max_examples or len(indices)]
    sums: dict[str, float] = {}
    predicted: dict[int, np.ndarray] = {}
    origins: dict[int, str] = {}  # which MBR candidate each example kept
    pool_of: dict[int, dict] = {}  # with keep_pools: what MBR chose from
    keep_pools = bool(keep_pools and settings.mbr_samples)
    if keep_pools and spec.task == stepwise.STEPWISE:
      raise ValueError(
        f"eval {split}: MBR pools are kept per decoded example, and a step-wise run's rows are "
        f"its steps joined: keep_pools needs a run that decodes one text per annotation"
      )
    check_retrieval(exp, settings, spec)
    decoder = self.decoder(settings)
    batches = -(-len(chosen) // exp.spec.batch_size)
    show = jax.process_index() == 0 and exp.config.progress_bar
    start = time.perf_counter()
    cut = pipeline.TruncationCounter(split, spec)
    for local in tqdm.tqdm(ds, total=batches, desc=f"eval {split}", unit="batch", disable=not show):
      cut.update(local)
      gbatch = sharding.global_batch(model_inputs(local), exp.mesh)
      for k, v in jax.device_get(self.eval_step(variables, gbatch)).items():
        sums[k] = sums.get(k, 0.0) + float(v)
      tokens = np.asarray(multihost_utils.process_allgather(decoder(variables, gbatch), tiled=True))
      example_index = sharding.global_batch({"i": local["example_index"]}, exp.mesh)["i"]
      example_index = np.asarray(multihost_utils.process_allgather(example_index, tiled=True))
      sources = None
      if settings.retrieved:  # each row's input text: the retrieval query
        sources = [
          retrieval_query(spec, records[position[i]]) if i >= 0 else "" for i in example_index
        ]
      wants_scores = settings.mbr_likelihood or keep_pools
      scorer = self.scorer(variables, gbatch) if wants_scores else None
      pools = [] if keep_pools else None
      tokens, kept = choose_candidates(exp, tokens, settings, sources, spec, scorer, pools)
      for pool, index in zip(pools or [], example_index):
        if index >= 0:
          pool_of[int(index)] = pool
      for row, index, origin in zip(tokens, example_index, kept):
        if index >= 0:
          predicted[int(index)] = row
          origins[int(index)] = origin
    missing = [i for i in chosen if i not in predicted]
    if missing:
      raise RuntimeError(
        f"eval {split}: {len(missing)} example(s) were not decoded (first: {missing[0]})"
      )
    rows = []
    for index in chosen:
      record = records[position[index]]
      source = exp.spec.source_view
      rows.append(
        {
          "example_id": text(record["example_id"]),
          "task": text(record["task"]),
          "repeat_idx": int(record["repeat_idx"]),
          "input": text(record[source]) if source else "(frames)",
          "reference": text(record[exp.spec.target_view]),
          "prediction": exp.target_tok.decode(predicted[index]),
          **({"mbr_kept": origins[index]} if settings.mbr_samples else {}),
          **({"type": text(record["type"]), "question": text(record["question"])}
             if spec.task in qa_shards.TASKS[1:] else {}),
        }
      )  # fmt: skip
    if spec.task == stepwise.STEPWISE:  # one row per annotation, its steps' outputs joined
      rows = join_steps(rows, [records[position[i]] for i in chosen])
      one_each = {text(r["example_id"]): r for r in records}.values()  # one record per annotation
      references = references_by_trajectory(list(one_each), "instructions")
    else:
      references = references_by_trajectory(records, exp.spec.target_view)
    if keep_pools:
      for r, index in zip(rows, chosen):
        r.update(mbr_pool=pool_of[index], references=references[r["task"]])
    seconds = time.perf_counter() - start
    if jax.process_index() == 0 and not show:  # cluster logs: one line per eval
      print(f"eval {split}: {len(rows)} examples decoded in {seconds:.1f} s "
            f"({len(rows) / max(seconds, 1e-9):.1f}/s, {settings.tag})", flush=True)  # fmt: skip
    result = metrics.score_protocols(rows, references)
    if spec.task in ("qa", "joint"):
      result.update(qa_metrics.score(rows))
    weight = max(sums.get("weight_sum", 0.0), 1.0)
    counts = np.asarray([cut.stats.source_truncated, cut.stats.target_truncated], np.int64)
    counts = np.asarray(multihost_utils.process_allgather(counts)).reshape(-1, 2).sum(0)
    result.update(source_truncated=int(counts[0]), target_truncated=int(counts[1]))
    result.update(
      decode_seconds_per_example=seconds / max(len(rows), 1),
      loss=sums.get("loss_sum", 0.0) / weight,
      accuracy=sums.get("correct_sum", 0.0) / weight,
      split=split,
      dedup=bool(dedup),
      beam_size=settings.beam_size,
      max_decode_len=settings.max_len,
      length_penalty=settings.length_penalty,
      no_repeat_ngram=settings.no_repeat_ngram,
      mbr_samples=settings.mbr_samples,
      retrieved=settings.retrieved,
      mbr_likelihood=settings.mbr_likelihood,
      decode_tag=settings.tag,
    )
    if settings.mbr_samples:  # how often MBR kept the usual output, a sample, a train annotation
      kept = [origins[i] for i in chosen]
      result.update({f"mbr_kept_{k}": kept.count(k) / max(len(kept), 1)
                     for k in ("output", "sample", "retrieved")})  # fmt: skip
    return result, rows

  def run_all(self, variables, step: int, writer) -> dict:
    """Every ``config.evals`` entry, written to ``writer``; returns the results by name."""
    config = self.exp.config
    out = {}
    for name, ecfg in config.evals.items():
      settings = self.exp.decode_settings(
        beam_size=ecfg.get("beam_size"), max_len=ecfg.get("max_decode_len")
      )
      result, rows = self.evaluate(
        variables,
        ecfg.split,
        dedup=ecfg.dedup,
        max_examples=ecfg.max_examples,
        decode=settings,
        task=ecfg.get("task"),
        row=ecfg.get("row"),
      )
      writer.write_scalars(step, result, prefix=f"eval/{name}/")
      writer.write_samples(step, name, rows[: config.num_samples_logged])
      out[name] = result
      if jax.process_index() == 0:
        print(f"\n[step {step}] eval {name}: " + format_brief(result), flush=True)
    return out


def _steps_of_first(records: list[dict], annotations: int) -> int:
  """How many step records the first ``annotations`` annotations of ``records`` hold."""
  seen: set[str] = set()
  for i, record in enumerate(records):
    seen.add(text(record["example_id"]))
    if len(seen) > annotations:
      return i
  return len(records)


def join_steps(step_rows: list[dict], step_records: list[dict]) -> list[dict]:
  """A step-wise eval's rows (data.stepwise): one per annotation, in order, its ``prediction``
  the steps' outputs joined, ``reference`` the annotation's instructions, ``input`` the plan,
  ``step_predictions`` each step's output. Raises if an annotation's steps are incomplete."""
  joined: dict[str, dict] = {}
  for row, record in zip(step_rows, step_records):
    entry = joined.setdefault(row["example_id"], {
      **row, "input": text(record["source"]), "reference": text(record["instructions"]),
      "num_steps": int(record["num_steps"]), "step_predictions": {},
    })  # fmt: skip
    entry["step_predictions"][int(record["step"])] = row["prediction"]
  for key, entry in joined.items():
    if sorted(entry["step_predictions"]) != list(range(entry["num_steps"])):
      raise RuntimeError(
        f"step-wise eval: annotation {key} has steps {sorted(entry['step_predictions'])} of "
        f"{entry['num_steps']}"
      )
    outputs = [entry["step_predictions"][j] for j in range(entry["num_steps"])]
    entry.update(step_predictions=outputs, prediction=stepwise.join(outputs))
  return list(joined.values())


def retrieval_views(spec) -> tuple[str, str] | None:
  """The (input, target) views whose train pairs lend retrieved hypotheses to ``spec``'s
  outputs: a plain text row's, or the one row of a multi-task spec; None for any other."""
  if spec.task == qa_shards.TASKS[0] and spec.source_view:
    return spec.source_view, spec.target_view
  if spec.task == mixture.MIXTURE and len(spec.mixture_rows) == 1:
    return mixture.row_views(spec.mixture_rows[0])
  return None


def retrieval_query(spec, record: dict) -> str:
  """A record's input text as :func:`retrieval_views`' input view holds it (no task prefix)."""
  if spec.task == mixture.MIXTURE:
    return mixture.unprompt(retrieval_views(spec)[1], text(record[mixture.SOURCE_VIEW]))
  return text(record[spec.source_view])


def check_retrieval(exp: Experiment, settings, spec=None) -> None:
  """Raises unless ``settings.retrieved`` can run on ``spec`` (the experiment's unless given):
  a text row (a trajectory's input view -> its target view), whose train split lends the
  hypotheses; a multi-task model one row at a time."""
  spec = spec or exp.spec
  if settings.retrieved and retrieval_views(spec) is None:
    raise ValueError(
      f"decode.retrieved {settings.retrieved}: retrieved hypotheses need a text row (task "
      f"{qa_shards.TASKS[0]!r} with a text input view, or one row of a multi-task model); this "
      f"run has task {spec.task!r}, input view {spec.source_view or '(frames)'!r}: set "
      f"decode.retrieved=0"
    )


def choose_candidates(
  exp: Experiment,
  tokens: np.ndarray,
  settings,
  sources: Sequence[str] | None = None,
  spec=None,
  scorer: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
  records: list | None = None,
) -> tuple[np.ndarray, list[str]]:
  """``(tokens_BxT, origins)``: the output each row keeps and where it came from.

  Plain decoding's tokens_BxT are kept as they are (``output``). MBR's tokens_BxCxT (the usual
  output, then the samples) -> the candidate :func:`mbr_pick` keeps from each row's record:
  ``output``, ``sample`` or, with ``settings.retrieved = K``, ``retrieved``: one of the train
  annotations of the K trajectories nearest to the row's input text (``sources``, one per row).

  A record (plain JSON; appended to ``records`` when given, one per row) holds each candidate's
  ``texts`` and ``origins`` in the order output, samples, retrieved annotations; for a retrieved
  one, the ``overlap`` with the input of the nearest train trajectory that holds it and that
  trajectory's ``rank`` (0 = nearest; the views of ``spec``, the experiment's unless given,
  found by ``settings.retrieval`` or the spec's ``retrieval``: :func:`retrieval_views`), encoded
  with the target tokenizer; a retrieved text longer than the decode length is not a candidate
  (the model could not have written it either). With ``scorer``
  (``scorer(pool_BxCxT) -> (log_prob_BxC, length_BxC)``, :func:`decoding.candidate_log_probs`
  on this batch), also each candidate's ``log_prob`` and ``length``, which
  ``settings.mbr_likelihood`` > 0 needs; a saved record lets another setting choose again
  without decoding (``python -m alfsum_jax.mbr_tune``).
  """
  if tokens.ndim == 2:
    return tokens, ["output"] * len(tokens)
  index = None
  if settings.retrieved:
    if sources is None or len(sources) != len(tokens):
      raise ValueError(
        f"decode.retrieved: {len(tokens)} rows need their input texts, got "
        f"{'none' if sources is None else len(sources)}"
      )
    check_retrieval(exp, settings, spec)
    by = settings.retrieval or (spec or exp.spec).retrieval
    views_ = retrieval_views(spec or exp.spec)
    index = retrieval.train_index(exp.config.data.data_dir, *views_, retrieval=by)
  if settings.mbr_likelihood and scorer is None:
    raise ValueError(
      f"decode.mbr_likelihood {settings.mbr_likelihood}: the candidates need the model's "
      f"log-probabilities (a scorer), and none was given"
    )
  length = tokens.shape[-1]
  pools = []
  for b, candidates in enumerate(tokens):
    pool = list(candidates)
    origins = ["output"] + ["sample"] * (len(pool) - 1)
    overlap, rank = [0.0] * len(pool), [-1] * len(pool)
    if index is not None and sources[b]:
      for target, (score, at) in index.nearest_targets(sources[b], settings.retrieved).items():
        ids = [*exp.target_tok.encode(target), EOS_ID]
        if len(ids) <= length:
          pool.append(np.pad(np.asarray(ids, candidates.dtype), (0, length - len(ids))))
          origins.append("retrieved")
          overlap.append(score)
          rank.append(at)
    texts = [exp.target_tok.decode(c) for c in pool]
    record = dict(texts=texts, origins=origins, overlap=overlap, rank=rank)
    pools.append((pool, record))
  if scorer is not None:
    for (_, record), (log_prob, counted) in zip(
      pools, _candidate_log_probs(scorer, [pool for pool, _ in pools])
    ):
      record.update(log_prob=[float(x) for x in log_prob], length=[int(x) for x in counted])
  chosen, origins = [], []
  for pool, record in pools:
    pick = mbr_pick(record, settings)
    chosen.append(pool[pick])
    origins.append(record["origins"][pick])
    if records is not None:
      records.append(record)
  return np.stack(chosen), origins


def mbr_pick(record: dict, settings, cache: dict | None = None) -> int:
  """The index in ``record`` (:func:`choose_candidates`) of the candidate MBR keeps under ``settings``.

  The candidates are the output, the first ``settings.mbr_samples`` samples and the retrieved
  annotations of trajectories ranked below ``settings.retrieved``. ``settings.mbr_references``
  says what the expected utility is taken over: the model's ``samples``, the ``retrieved``
  annotations (people's phrasings of similar plans) or ``both`` (``settings.mbr_sample_weight``
  of the expectation over the samples, the rest over the annotations); without retrieved
  texts, the samples. ``settings.retrieved_sharpness`` p > 0 weighs each annotation by its
  trajectory's overlap to the power p, so the nearest neighbours' phrasings count more;
  ``settings.mbr_likelihood`` adds :func:`decoding.likelihood_bonus` of each candidate's
  ``log_prob`` to its expected utility. Ties go to the model's own output. ``cache``: kept
  across calls on one record (:func:`metrics.mbr_choose`).
  """
  origins, texts = record["origins"], record["texts"]
  samples = [i for i, o in enumerate(origins) if o == "sample"][: settings.mbr_samples]
  extra = [
    i for i, o in enumerate(origins) if o == "retrieved" and record["rank"][i] < settings.retrieved
  ]
  power = settings.retrieved_sharpness
  extra_weights = [record["overlap"][i] ** power if power else 1.0 for i in extra]
  alike = not power or not sum(extra_weights)  # (none overlaps at all)
  # the pseudo-references come last (metrics.mbr_choose); ties go to the model's own output
  if settings.mbr_references == "samples" or not extra:
    order, references, weights = [0, *extra, *samples], len(samples), None
  else:
    order, references = [0, *samples, *extra], len(extra)
    total = sum(extra_weights)
    weights = None if alike else [w / total for w in extra_weights]
    if settings.mbr_references == "both":  # mbr_sample_weight of the expectation on the samples
      share = settings.mbr_sample_weight
      references += len(samples)
      ours = (
        [(1 - share) / len(extra)] * len(extra) if alike else [(1 - share) * w for w in weights]
      )
      weights = [share / len(samples)] * len(samples) + ours
  bonus = None
  if settings.mbr_likelihood:
    if "log_prob" not in record:
      raise ValueError(
        f"decode.mbr_likelihood {settings.mbr_likelihood}: this MBR pool holds no "
        f"log-probabilities of its candidates (it was made without the model's scorer)"
      )
    log_prob = np.asarray(record["log_prob"], np.float64)[order]
    bonus = decoding.likelihood_bonus(log_prob, np.asarray(record["length"])[order], settings)
  candidates = [texts[i] for i in order]
  pick = metrics.mbr_choose(candidates, references, settings.mbr_utility, weights, bonus, cache)
  return order[pick]


# Candidate counts and lengths are padded to multiples of these, so the scorer compiles for a
# few shapes only.
_POOL_QUANTUM, _LENGTH_QUANTUM = 16, 8


def _candidate_log_probs(
  scorer, pools: list[list[np.ndarray]]
) -> list[tuple[np.ndarray, np.ndarray]]:
  """Each row's candidates' ``(log_prob, length)``, from one scorer call over all rows: each
  distinct candidate of a row once (samples repeat), cut after the longest one's last token,
  the pools padded with all-PAD candidates, which are never read."""
  distinct, where = [], []  # per row: its distinct candidates; each candidate's index among them
  for pool in pools:
    index: dict[bytes, int] = {}
    row, at = [], []
    for candidate in pool:
      key = candidate.tobytes()
      if key not in index:
        index[key] = len(row)
        row.append(candidate)
      at.append(index[key])
    distinct.append(row)
    where.append(at)
  num = -(-max(len(row) for row in distinct) // _POOL_QUANTUM) * _POOL_QUANTUM
  padded = np.full((len(pools), num, pools[0][0].shape[-1]), PAD_ID, pools[0][0].dtype)
  for b, row in enumerate(distinct):
    padded[b, : len(row)] = np.stack(row)
  used = np.flatnonzero((padded != PAD_ID).any(axis=(0, 1)))  # the columns any candidate fills
  length = -(-(int(used[-1]) + 1 if used.size else 1) // _LENGTH_QUANTUM) * _LENGTH_QUANTUM
  padded = padded[..., : min(length, padded.shape[-1])]
  log_prob, counted = (np.asarray(x) for x in scorer(padded))
  return [(log_prob[b, where[b]], counted[b, where[b]]) for b in range(len(pools))]


def write_eval_outputs(out_dir: str, name: str, result: dict, rows: list[dict]) -> tuple[str, str]:
  os.makedirs(out_dir, exist_ok=True)
  metrics_path = os.path.join(out_dir, f"metrics_{name}.json")
  with open(metrics_path, "w") as f:
    json.dump(result, f, indent=1, default=str)
  preds_path = os.path.join(out_dir, f"predictions_{name}.jsonl")
  with open(preds_path, "w") as f:
    for row in rows:
      f.write(json.dumps(row) + "\n")
  return metrics_path, preds_path


POOLS_FORMAT = "alfsum_jax/mbr_pools/1"


def split_pools(rows: list[dict]) -> tuple[list[dict], list[dict]]:
  """``evaluate(..., keep_pools=True)``'s rows -> (the rows as without it, the pool rows)."""
  plain = [{k: v for k, v in r.items() if k not in ("mbr_pool", "references")} for r in rows]
  pooled = [
    {k: r[k] for k in ("example_id", "task", "repeat_idx", "reference", "prediction", "mbr_kept")}
    | {"references": r["references"], "pool": r["mbr_pool"]}
    for r in rows
  ]
  return plain, pooled


def write_mbr_pools(path: str, settings, split: str, dedup: bool, pool_rows: list[dict]) -> str:
  """The candidates MBR chose from, per example, as one JSON file (``python -m
  alfsum_jax.mbr_tune`` chooses again from it under other settings)."""
  payload = dict(
    format=POOLS_FORMAT, decode=settings.as_dict(), split=split, dedup=bool(dedup), rows=pool_rows
  )
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  with open(path, "w") as f:
    json.dump(payload, f)
  return path


def read_mbr_pools(path: str) -> dict:
  """A :func:`write_mbr_pools` file, checked: names the file and the field that is wrong."""
  with open(path) as f:
    try:
      payload = json.load(f)
    except json.JSONDecodeError as e:
      raise ValueError(f"{path}: not a JSON file of MBR pools ({e})") from None
  if not isinstance(payload, dict) or payload.get("format") != POOLS_FORMAT:
    got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
    raise ValueError(f"{path}: field 'format': expected {POOLS_FORMAT!r}, got {got!r}")
  for field, kind in (("decode", dict), ("rows", list), ("split", str)):
    if not isinstance(payload.get(field), kind):
      raise ValueError(f"{path}: field {field!r}: expected a {kind.__name__}")
  need = ("texts", "origins", "overlap", "rank")
  for n, row in enumerate(payload["rows"]):
    pool = row.get("pool") if isinstance(row, dict) else None
    if not isinstance(pool, dict) or any(not isinstance(pool.get(k), list) for k in need):
      raise ValueError(f"{path}: rows[{n}].pool: expected lists {list(need)}")
    sizes = {k: len(pool[k]) for k in (*need, "log_prob", "length") if k in pool}
    if len(set(sizes.values())) != 1 or not pool["texts"] or pool["origins"][0] != "output":
      raise ValueError(
        f"{path}: rows[{n}].pool: expected one entry per candidate in each list, the model's "
        f"output first (got lengths {sizes})"
      )
    for field in ("task", "reference", "prediction"):
      if not isinstance(row.get(field), str):
        raise ValueError(f"{path}: rows[{n}].{field}: expected a string")
    if not isinstance(row.get("references"), list) or not row["references"]:
      raise ValueError(f"{path}: rows[{n}].references: expected the trajectory's annotations")
  return payload


def format_brief(result: dict) -> str:
  keys = (
    "loss", "paper/rouge1_recall", "paper/rouge2_recall", "paper/rougeL_f1", "paper/bleu",
    "paper/bleu1_precision", "qa/em", "qa/f1",
  )  # fmt: skip
  brief = " ".join(f"{k}={result[k]:.3f}" for k in keys if k in result)
  return brief + f" n={result.get('num_examples', 0)}"
