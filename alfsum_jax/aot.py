r"""``--mode=compile``: the programs a run would execute, compiled for a TPU topology on this host.

    python -m alfsum_jax.main --mode=compile --workdir runs/compile_base \
      --config configs/t5.py:size=base --config.compile.topology=v5e:2x4

Builds the experiment on the topology's devices (``jax.experimental.topologies``;
no TPU needed, libtpu compiles), then lowers and compiles the same train, eval
and decode steps that ``--mode=train`` jits (same config, mesh, shardings,
donation, dtypes; the largest bucket of each input) from abstract arrays only:
no parameter is materialised. For each program it reports XLA's per-chip memory
(arguments, outputs, temp) against the chip's HBM, XLA's FLOP and byte counts
beside the analytic FLOP count, and a roofline step time from the chip's
published peak bf16 FLOP/s and HBM bandwidth. ``compile.find_max_batch``
finds, by compiling, the largest global train batch that fits. Results go to
``<workdir>/compile/<topology>.json`` and ``.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import resource
import sys
import time
from typing import Any

import jax
import ml_collections
import numpy as np

from alfsum_jax import checkpointing, experiment, sharding, train
from alfsum_jax.evaluation import Evaluator
from alfsum_jax.models import t5

GiB = 2**30


@dataclasses.dataclass(frozen=True)
class Chip:
  """Published per-chip figures (Google Cloud TPU documentation, the system architecture pages)."""

  name: str
  hbm_bytes: int
  peak_bf16_flops: float
  hbm_bytes_per_s: float


# Keyed by jax's device_kind. v4 and v5p are compiled as megacore (one device per chip).
CHIPS = {
  "TPU v4": Chip("v4", 32 * GiB, 275e12, 1200e9),
  "TPU v5 lite": Chip("v5e", 16 * GiB, 197e12, 819e9),
  "TPU v5": Chip("v5p", 95 * GiB, 459e12, 2765e9),
  "TPU v6 lite": Chip("v6e", 32 * GiB, 918e12, 1640e9),
}
MEGACORE = ("v4", "v5p")
ALFRED_TRAIN_EXAMPLES = 21_023  # annotations of the official train split (docs/RESULTS.md)


class CompileError(RuntimeError):
  """A topology that cannot be compiled for here, said in one line."""


def topology_devices(topology: str) -> list:
  """The devices of a TPU topology such as ``v5e:2x4``, ``v4:2x2x1`` or ``v5p:4x4x4``."""
  try:
    from jax.experimental import topologies
  except ImportError as e:  # pragma: no cover - every jax of the pinned range has it
    raise CompileError(f"this jax ({jax.__version__}) has no jax.experimental.topologies") from e
  kwargs = {"chip_config_name": "megacore"} if topology.split(":")[0] in MEGACORE else {}
  try:
    return list(topologies.get_topology_desc(topology, "tpu", **kwargs).devices)
  except RuntimeError as e:  # jax.errors.JaxRuntimeError is one
    message = str(e).strip()
    if "TPU support not installed" in message:
      raise CompileError(
        f"compiling for {topology!r} needs libtpu: pip install -e '.[tpu]' "
        f"(or pip install 'jax[tpu]=={jax.__version__}')"
      ) from None
    if "lockfile" in message:
      raise CompileError(
        f"another process holds libtpu ({message.splitlines()[0]}); on a host without TPU "
        "chips, set ALLOW_MULTIPLE_LIBTPU_LOAD=1 to compile beside it"
      ) from None
    raise CompileError(
      f"topology {topology!r} is not one libtpu knows ({message.splitlines()[0]}); names are "
      f"<chip>:<chips per axis>, e.g. v5e:2x4, v4:2x2x2, v5p:4x4x4, v6e:4x4"
    ) from None


def stack_is_unlimited() -> bool:
  return resource.getrlimit(resource.RLIMIT_STACK)[0] == resource.RLIM_INFINITY


def reexec_with_unlimited_stack(module: str, args: list[str]) -> None:
  """Re-executes this process with an unlimited stack, if it has not one and may raise it.

  libtpu's compiler recurses deeply on rematerialised scans and overflows the
  usual 8 MiB stack (a SIGSEGV, not an exception); only a limit set before the
  process starts helps, hence ``main --mode=compile`` calls this first.
  """
  soft, hard = resource.getrlimit(resource.RLIMIT_STACK)
  if soft == resource.RLIM_INFINITY or hard != resource.RLIM_INFINITY:
    return
  resource.setrlimit(resource.RLIMIT_STACK, (resource.RLIM_INFINITY, hard))
  os.execv(sys.executable, [sys.executable, "-m", module, *args])


def _memory(compiled) -> dict[str, int]:
  m = compiled.memory_analysis()
  fields = (
    "argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes",
    "alias_size_in_bytes", "generated_code_size_in_bytes",
  )  # fmt: skip
  out = {f.replace("_size_in_bytes", ""): int(getattr(m, f, 0) or 0) for f in fields}
  peak = getattr(m, "peak_memory_in_bytes", None)
  # Donated inputs alias outputs: they are counted once.
  out["total"] = int(peak) if peak else out["argument"] + out["output"] - out["alias"] + out["temp"]
  return out


def _first_line(message: str) -> str:
  return message.strip().splitlines()[0][:300]


_GIGS = re.compile(r"required for [^(]*\(([0-9.]+)G\)")


def _oom_memory(message: str) -> dict[str, int]:
  """What a RESOURCE_EXHAUSTED compile error says the program needed (temporaries, GiB)."""
  match = _GIGS.search(message)
  needed = int(float(match.group(1)) * GiB) if match else 0
  keys = ("argument", "output", "temp", "alias", "generated_code")
  return dict(dict.fromkeys(keys, 0), temp=needed, total=needed)


def _cost(compiled) -> dict[str, float]:
  analysis = compiled.cost_analysis()
  if isinstance(analysis, list | tuple):
    analysis = analysis[0] if analysis else {}
  analysis = analysis or {}
  return {
    "flops": float(analysis.get("flops", 0.0)),
    "bytes": float(analysis.get("bytes accessed", 0.0)),
  }


@dataclasses.dataclass
class Program:
  """One compiled program, per chip.

  ``xla_flops`` / ``xla_bytes`` are XLA's cost analysis, which counts a loop
  body once (scanned layers, GRU time steps, decode steps). ``flops`` /
  ``bytes`` are the costs the roofline uses: for scanned T5 layers, XLA's
  costs of the same program unscanned with 1 and 2 layers, extrapolated
  linearly to the model's depth (``cost_source`` says which).
  """

  name: str
  global_batch: int
  shapes: dict[str, list[int]]
  memory: dict[str, int]
  xla_flops: float
  xla_bytes: float
  analytic_flops: float  # per chip; 0 where no analytic count exists (decode)
  compile_s: float
  flops: float = 0.0
  bytes: float = 0.0
  cost_source: str = "XLA"
  sharded_params: list[str] = dataclasses.field(default_factory=list)  # over the fsdp axis
  out_of_memory: str = ""  # XLA's refusal, when the program cannot fit the chip

  def __post_init__(self):
    self.flops = self.flops or self.xla_flops
    self.bytes = self.bytes or self.xla_bytes

  @property
  def fits(self) -> bool:
    return not self.out_of_memory

  def roofline(self, chip: Chip | None) -> dict[str, Any]:
    if chip is None:
      return {}
    if self.out_of_memory:
      return {"fits": False, "hbm_fraction": self.memory["total"] / chip.hbm_bytes}
    compute_s = max(self.flops, self.analytic_flops) / chip.peak_bf16_flops
    memory_s = self.bytes / chip.hbm_bytes_per_s
    return {
      "fits": True,
      "hbm_fraction": self.memory["total"] / chip.hbm_bytes,
      "compute_s": compute_s,
      "memory_s": memory_s,
      "step_s": max(compute_s, memory_s),
      "bound": "compute" if compute_s >= memory_s else "HBM bandwidth",
    }


def _abstract(tree, shardings):
  return checkpointing.abstract_like(tree, shardings)


class Compiler:
  """Compiles an experiment's train, eval and decode programs on a device set."""

  def __init__(self, config: ml_collections.ConfigDict, devices: list, load_tokenizers=None):
    data_dir = config.data.data_dir
    if load_tokenizers is None:
      load_tokenizers = os.path.isdir(os.path.join(data_dir, "tokenizers"))
    self.config, self.devices = config, devices
    self.exp = experiment.build(
      config, devices=devices, load_tokenizers=load_tokenizers, load_weights=False
    )
    self.vocab_from = "tokenizers of " + data_dir if load_tokenizers else "config / checkpoint"
    self.tx, self.lr_fn = self.exp.optimizer()
    rng = jax.random.PRNGKey(0)
    _, self.abstract_state, self.state_shardings = self.exp.state_setup(self.tx, rng)
    self.repl = sharding.replicated(self.exp.mesh)
    self.batch_sharding = sharding.batch_sharding(self.exp.mesh)
    self.evaluator = Evaluator(self.exp)

  def _batch(self, rows: int, keys=None) -> dict:
    shapes = self.exp.batch_shapes(rows, bucket=-1)
    return {
      k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=self.batch_sharding)
      for k, v in shapes.items()
      if keys is None or k in keys
    }

  def _finish(self, name, rows, batch, lowered_fn, analytic_global: float) -> Program:
    chips = len(self.exp.mesh.devices.flat)
    shapes = {k: list(v.shape) for k, v in batch.items()}
    start = time.perf_counter()
    try:
      compiled = lowered_fn().compile()
    except jax.errors.JaxRuntimeError as e:
      if "RESOURCE_EXHAUSTED" not in str(e):
        raise
      # XLA refuses a program that cannot fit: the error says how much it needed.
      return Program(
        name=name, global_batch=rows, shapes=shapes, memory=_oom_memory(str(e)), xla_flops=0.0,
        xla_bytes=0.0, analytic_flops=analytic_global / chips,
        compile_s=round(time.perf_counter() - start, 1), out_of_memory=_first_line(str(e)),
      )  # fmt: skip
    elapsed = time.perf_counter() - start
    cost = _cost(compiled)
    params = compiled.input_shardings[0][0]
    params = params.params if hasattr(params, "params") else params.get("params", {})
    sharded = [
      jax.tree_util.keystr(path)
      for path, s in jax.tree_util.tree_leaves_with_path(params)
      if "fsdp" in jax.tree.leaves(tuple(s.spec))
    ]
    return Program(
      name=name,
      global_batch=rows,
      shapes=shapes,
      memory=_memory(compiled),
      xla_flops=cost["flops"],
      xla_bytes=cost["bytes"],
      analytic_flops=analytic_global / chips,
      compile_s=round(elapsed, 1),
      sharded_params=sharded,
    )

  def lower_train(self, rows: int):
    """The train step of ``--mode=train`` lowered for a global batch of ``rows``."""
    step = train.make_train_step(self.exp, self.tx, self.lr_fn, self.state_shardings)
    state = _abstract(self.abstract_state, self.state_shardings)
    rng = jax.ShapeDtypeStruct((2,), np.uint32, sharding=self.repl)
    return step.lower(state, self._batch(rows), rng)

  def train(self, rows: int) -> Program:
    batch = self._batch(rows)
    flops = self.exp.train_step_flops({k: v.shape for k, v in batch.items()})
    return self._finish("train", rows, batch, lambda: self.lower_train(rows), flops)

  def _variables(self):
    state = _abstract(self.abstract_state, self.state_shardings)
    return state.variables

  def eval(self, rows: int) -> Program:
    batch = self._batch(rows)
    flops = self.exp.train_step_flops({k: v.shape for k, v in batch.items()}) / 3
    variables = self._variables()
    return self._finish(
      "eval", rows, batch, lambda: self.evaluator.eval_step.lower(variables, batch), flops
    )

  def decode(self, rows: int) -> Program:
    keys = ("encoder_input_tokens", "encoder_features", "encoder_feature_mask", "example_valid")
    batch = self._batch(rows, keys)
    decoder = self.evaluator.decoder(self.exp.decode)
    variables = self._variables()
    return self._finish("decode", rows, batch, lambda: decoder.lower(variables, batch), 0.0)

  def t5_config(self):
    if not self.exp.family.uses_t5:
      return None
    cfg = self.exp.module.config
    return getattr(cfg, "t5", cfg)

  def with_layer_costs(self, program: Program) -> Program:
    """``program`` with flops / bytes per layer extrapolated (scanned T5 train / eval only)."""
    t5_cfg = self.t5_config()
    if not program.fits:
      return program
    if program.name == "decode" or t5_cfg is None:
      program.cost_source = "XLA (loop bodies counted once)"
      return program
    if not t5_cfg.scan_layers:
      return program
    if t5_cfg.num_layers != t5_cfg.num_decoder_layers:
      program.cost_source = "XLA (scanned layers counted once: encoder and decoder depths differ)"
      return program
    costs = {}
    for layers in (1, 2):
      config = ml_collections.ConfigDict(self.config.to_dict())
      config.init_from = ""
      config.model.t5.update({k: getattr(t5_cfg, k) for k in t5.SHAPE_FIELDS})
      # remat off: libtpu's compiler crashed (SIGSEGV) on unscanned rematerialised layers
      config.model.t5.update(
        num_layers=layers, num_decoder_layers=layers, scan_layers=False, remat=False
      )
      source = self.exp.source_tok.vocab_size if self.exp.source_tok else t5_cfg.vocab_size
      config.compile.update(vocab_size=t5_cfg.vocab_size, source_vocab_size=source)
      small = Compiler(config, self.devices, load_tokenizers=False)
      costs[layers] = getattr(small, program.name)(program.global_batch)
    per_layer_flops = costs[2].xla_flops - costs[1].xla_flops
    per_layer_bytes = costs[2].xla_bytes - costs[1].xla_bytes
    depth = t5_cfg.num_layers
    program.flops = costs[1].xla_flops + (depth - 1) * per_layer_flops
    program.bytes = costs[1].xla_bytes + (depth - 1) * per_layer_bytes
    program.cost_source = f"XLA, unscanned 1- and 2-layer compiles extrapolated to {depth} layers"
    if t5_cfg.remat:
      program.cost_source += " (without remat: its recomputation is not counted)"
    return program

  def max_train_batch(
    self, hbm_bytes: int, start: int, limit: int
  ) -> tuple[int, int, list[Program]]:
    """``(fits, refused, tried)``: a global train batch that fits and a larger one XLA refuses.

    Batches are multiples of the chips (times ``accum_steps``). Memory is close
    to ``a + b * batch``: two compiles predict the largest batch, and compiles
    around the prediction bracket it to within an eighth (``refused`` is 0 when
    ``limit`` fits). ``fits`` is 0 if even one row per chip does not.
    """
    unit = len(self.exp.mesh.devices.flat) * self.exp.config.accum_steps
    limit = max(unit, limit // unit * unit)
    tried: dict[int, Program] = {}

    def fits(n: int) -> bool:
      if n not in tried:
        tried[n] = self.train(n)
      return tried[n].fits and tried[n].memory["total"] <= hbm_bytes

    def result(lo: int, hi: int):
      return lo, hi, [tried[k] for k in sorted(tried)]

    def round_down(n: float) -> int:
      return max(unit, int(n) // unit * unit)

    lo = min(limit, round_down(start))
    while not fits(lo):  # halve until something fits
      if lo == unit:
        return result(0, unit)
      lo = round_down(lo // 2)
    if lo == limit:
      return result(lo, 0)
    hi = min(limit, 2 * lo)
    if fits(hi):
      a, b = tried[lo].memory["total"], tried[hi].memory["total"]
      slope = (b - a) / (hi - lo)
      target = 0.96 * hbm_bytes  # XLA keeps some HBM for itself (v5e: 15.75 of 16 GiB usable)
      guess = limit if slope <= 0 else min(limit, max(hi, round_down(hi + (target - b) / slope)))
      lo = hi
      while fits(guess):  # the prediction fits: step up until something is refused
        lo = guess
        if guess == limit:
          return result(lo, 0)
        guess = min(limit, round_down(guess * 1.125) + unit)
      hi = guess
    while hi - lo > max(unit, round_down(lo / 8)):  # lo fits, hi is refused
      mid = round_down((lo + hi) / 2)
      lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return result(lo, hi)


def _table(report: dict) -> str:
  chip = report["chip"]
  lines = [
    f"### {report['topology']}: {report['chips']} x {report['device_kind']}, mesh {report['mesh']}, "
    f"{report['kernels']} kernels",
    "",
    f"{report['model']}; {report['params']:,} parameters.",
    "",
    "| program | global batch | args GiB | out GiB | temp GiB | peak GiB | HBM | TFLOP | "
    "analytic TFLOP | GB accessed | roofline ms | bound | compile s |",
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
  ]
  notes = []
  for p in report["programs"]:
    m, r = p["memory"], p.get("roofline") or {}
    fit = ("FITS" if r["fits"] else "DOES NOT FIT") + f" ({r['hbm_fraction']:.0%})" if r else "-"
    analytic = f"{p['analytic_flops'] / 1e12:.3f}" if p["analytic_flops"] else "-"
    roof = f"{r['step_s'] * 1e3:.1f} | {r['bound']}" if r.get("step_s") else "- | -"
    lines.append(
      f"| {p['name']} | {p['global_batch']} | {m['argument'] / GiB:.2f} | {m['output'] / GiB:.2f} "
      f"| {m['temp'] / GiB:.2f} | {m['total'] / GiB:.2f} | {fit} | {p['flops'] / 1e12:.3f} | "
      f"{analytic} | {p['bytes'] / 1e9:.1f} | {roof} | {p['compile_s']} |"
    )
    notes.append(f"{p['name']}: {p['out_of_memory'] or p['cost_source']}")
  lines.append("")
  lines.append("Per chip. FLOPs and bytes: " + "; ".join(notes) + ".")
  if chip:
    lines.append(
      f"Chip: {chip['hbm_bytes'] / GiB:.0f} GiB HBM, {chip['peak_bf16_flops'] / 1e12:.0f} bf16 "
      f"TFLOP/s, {chip['hbm_bytes_per_s'] / 1e9:.0f} GB/s (published); roofline = max(FLOPs / peak, "
      "bytes / bandwidth), a lower bound on the step time."
    )
  if report.get("max_train_batch") is not None:
    tried = ", ".join(
      f"{t['global_batch']}: {t['total_bytes'] / GiB:.2f} GiB" + ("" if t["fits"] else " (refused)")
      for t in report["batch_search"]
    )
    refused = report.get("refused_train_batch")
    bound = f", {refused} does not" if refused else " (the search limit)"
    lines.append(
      f"Global train batch that fits, by compiling: **{report['max_train_batch']}**{bound} "
      f"(per chip, each batch tried: {tried})."
    )
  if report.get("epoch_s"):
    lines.append(
      f"One epoch of ALFRED train ({report['epoch_examples']:,} examples, largest bucket) at the "
      f"roofline: {report['epoch_s'] / 60:.1f} min."
    )
  return "\n".join(lines) + "\n"


def run(config: ml_collections.ConfigDict, workdir: str) -> dict:
  """Compiles ``config.compile.programs`` for ``config.compile.topology``; writes JSON + Markdown."""
  ccfg = config.compile
  topology = ccfg.topology
  devices = topology_devices(topology) if topology else jax.devices()
  kind = devices[0].device_kind
  chip = CHIPS.get(kind)
  compiler = Compiler(config, devices)
  exp = compiler.exp
  rows = config.data.batch_size
  if not stack_is_unlimited() and getattr(compiler.t5_config(), "remat", False):
    raise CompileError(
      "remat programs overflow libtpu's compiler on an 8 MiB stack: run under "
      "`ulimit -s unlimited` (python -m alfsum_jax.main --mode=compile sets it itself)"
    )
  programs = [compiler.with_layer_costs(getattr(compiler, name)(rows)) for name in ccfg.programs]
  report: dict[str, Any] = {
    "topology": topology or f"local ({devices[0].platform})",
    "device_kind": kind,
    "chips": len(devices),
    "mesh": dict(exp.mesh.shape),
    "kernels": exp.kernels,
    "model": f"{config.model.name} {_model_name(exp)}",
    "params": int(sum(math.prod(x.shape) for x in jax.tree.leaves(compiler.abstract_state.params))),
    "vocab_from": compiler.vocab_from,
    "chip": dataclasses.asdict(chip) if chip else None,
    "jax": jax.__version__,
  }
  if ccfg.find_max_batch and chip is not None:
    best, refused, tried = compiler.max_train_batch(chip.hbm_bytes, rows, ccfg.max_batch_limit)
    report["max_train_batch"] = best
    report["refused_train_batch"] = refused
    report["batch_search"] = [
      {"global_batch": p.global_batch, "total_bytes": p.memory["total"], "fits": p.fits}
      for p in tried
    ]
  report["programs"] = [dict(dataclasses.asdict(p), roofline=p.roofline(chip)) for p in programs]
  train_prog = next((p for p in report["programs"] if p["name"] == "train"), None)
  if train_prog and train_prog["roofline"].get("step_s"):
    report["epoch_examples"] = ALFRED_TRAIN_EXAMPLES
    steps = math.ceil(ALFRED_TRAIN_EXAMPLES / rows)
    report["epoch_s"] = steps * train_prog["roofline"]["step_s"]
  table = _table(report)
  if jax.process_index() == 0:
    out = os.path.join(workdir, "compile")
    os.makedirs(out, exist_ok=True)
    stem = (topology or "local").replace(":", "_")
    with open(os.path.join(out, f"{stem}.json"), "w") as f:
      json.dump(report, f, indent=1)
    with open(os.path.join(out, f"{stem}.md"), "w") as f:
      f.write(table)
    print(table)
  return report


def _model_name(exp) -> str:
  cfg = exp.module.config
  t5_cfg = getattr(cfg, "t5", cfg) if exp.family.uses_t5 else None
  if t5_cfg is not None:
    return (
      f"d_model {t5_cfg.d_model}, {t5_cfg.num_layers}+{t5_cfg.num_decoder_layers} layers, "
      f"{t5_cfg.dtype.name} compute, scan={t5_cfg.scan_layers}, remat={t5_cfg.remat}"
    )
  return f"hidden {cfg.hidden}, {cfg.num_layers} layers"
