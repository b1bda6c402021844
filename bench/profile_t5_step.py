r"""Where a T5 train step's time goes: per-HLO-op times from a jax.profiler trace.

    python bench/profile_t5_step.py --dtype bfloat16 --top 40 --out_json bench/results/profile_bf16.json

Builds the same step as bench_t5_train.py (T5-small shape with the CPU kernels,
AdamW, dropout 0.1),
warms it up, traces ``--steps`` steps and sums the XLA:CPU thunk events by HLO
op name. Each op is classified (dot / fusion / copy / rng / ...) from the
compiled HLO, and dots are listed with their operand shapes, dtypes and
contracting dimensions, so the slow layouts show up by name.
"""

from __future__ import annotations

import collections
import os
import re
import sys
import tempfile

from absl import app, flags
import jax
import optax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import bench_t5_train
import common

from alfsum_jax import steps
from alfsum_jax.models import t5


def parse_hlo(hlo_text: str):
  """(instruction name -> defining line, computation name -> its instruction lines)."""
  ops, comps, current = {}, {}, None
  for line in hlo_text.splitlines():
    head = re.match(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s*\(.*\{\s*$", line)
    if head:
      current = head.group(1)
      comps[current] = []
      continue
    m = re.match(r"\s+(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)", line)
    if m:
      ops[m.group(1)] = m.group(2)
      if current is not None:
        comps[current].append(m.group(2))
  return ops, comps


def _op_name(line: str) -> str:
  name = re.search(r'op_name="([^"]*)"', line)
  return name.group(1) if name else ""


def _dot_detail(dot_line: str, ops: dict) -> str:
  out = re.sub(r"\{[0-9,]*\}", "", dot_line.split(" ")[0])
  lhs_c = re.search(r"lhs_contracting_dims=\{([0-9,]*)\}", dot_line)
  rhs_c = re.search(r"rhs_contracting_dims=\{([0-9,]*)\}", dot_line)
  batch = re.search(r"lhs_batch_dims=\{([0-9,]*)\}", dot_line)
  operands = re.search(r"dot\(([^)]*)\)", dot_line).group(1)
  types = [
    re.sub(r"\{[0-9,]*\}", "", ops.get(n, "?").split(" ")[0])
    for n in re.findall(r"%([\w.\-]+)", operands)
  ]
  return (
    f"{out} = dot({' x '.join(types)}) contract lhs{{{lhs_c.group(1) if lhs_c else ''}}} rhs{{{rhs_c.group(1) if rhs_c else ''}}}"
    + (f" batch{{{batch.group(1)}}}" if batch else "")
  )


def describe(line: str, ops: dict, comps: dict) -> tuple[str, str]:
  """(kind, detail) of one executed instruction; dots inside fusions are spelled out."""
  called = re.search(r"calls=%?([\w.\-]+)", line)
  body = comps.get(called.group(1), []) if called else []
  dots = [b for b in body if re.search(r"\bdot\(", b)]
  if re.search(r"\bdot\(", line):
    dots = [line]
  tail = _op_name(line)[-80:]
  if dots:
    return "dot", "; ".join(_dot_detail(d, ops) for d in dots) + f"  [{tail}]"
  kind = re.search(r"\b([a-z][a-z\-]*)\(", line)
  kind = kind.group(1) if kind else "other"
  if kind == "fusion":
    inner = collections.Counter(
      re.search(r"\b([a-z][a-z\-]*)\(", b).group(1)
      for b in body
      if re.search(r"\b([a-z][a-z\-]*)\(", b)
    )
    for k in ("rng-bit-generator", "scatter", "gather", "reduce", "transpose", "exponential"):
      if inner.get(k):
        kind = f"fusion({k})"
        break
    if "threefry" in tail or "random_bits" in tail or "bernoulli" in tail:
      kind = "fusion(rng)"
  short = re.sub(r", (metadata|backend_config)=.*", "", line)
  return kind, re.sub(r"\{[0-9,]*\}", "", short)[:110] + f"  [{tail}]"


def op_times(call, ops: dict, runs: int):
  """Traces ``runs`` calls of ``call()`` (which must block) with jax.profiler.

  Returns (wall seconds per call, {op: ns per call}, {op: events per call})
  for the XLA:CPU thunk events whose names are instructions in ``ops``.
  """
  import time

  from jax._src.profiler import ProfileData

  with tempfile.TemporaryDirectory() as tmp:
    t0 = time.perf_counter()
    with jax.profiler.trace(tmp):
      for _ in range(runs):
        call()
    wall = (time.perf_counter() - t0) / runs
    paths = [
      os.path.join(r, f) for r, _, fs in os.walk(tmp) for f in fs if f.endswith(".xplane.pb")
    ]
    data = ProfileData.from_file(paths[0])
  per_op, calls = collections.Counter(), collections.Counter()
  for plane in data.planes:
    for line in plane.lines:
      for ev in line.events:
        if ev.name in ops:
          per_op[ev.name] += ev.duration_ns / runs
          calls[ev.name] += 1 / runs
  return wall, per_op, calls


def summarize(per_op, calls, ops: dict, comps: dict, top: int):
  """(rows per kind, rows per op group): the same op of every layer summed, by share of the total."""
  total = sum(per_op.values())
  per_kind, groups = collections.Counter(), collections.Counter()
  counts, members = collections.Counter(), collections.Counter()
  for name, ns in per_op.items():
    kind, detail = describe(ops[name], ops, comps)
    per_kind[kind] += ns
    key = (kind, re.sub(r"layers_\d+", "layers_*", re.sub(r"%[\w\-]+\.\d+", "%_", detail)))
    groups[key] += ns
    counts[key] += calls[name]
    members[key] += 1
  kinds = [{"kind": k, "ms": v / 1e6, "share": v / total} for k, v in per_kind.most_common()]
  grows = [
    {
      "kind": k,
      "n": members[(k, d)],
      "calls": counts[(k, d)],
      "ms": ns / 1e6,
      "share": ns / total,
      "hlo": d,
    }
    for (k, d), ns in groups.most_common(top)
  ]
  return kinds, grows


def report(args, wall: float, per_op, calls, ops: dict, comps: dict, unit: str) -> None:
  """Prints the per-kind and per-op-group tables of one profile and writes them to ``args.out_json``.

  ``args``: the profiling script's flags (:func:`common.main_flags`), recorded in the JSON.
  """
  kinds, grows = summarize(per_op, calls, ops, comps, args.top)
  print(
    f"wall {wall:.3f} s/{unit}; sum of op events {sum(per_op.values()) / 1e9:.3f} s "
    "(threads overlap, so may differ)"
  )
  print(common.table(kinds, ["kind", "ms", "share"]))
  print(common.table(grows, ["kind", "calls", "ms", "share", "hlo"]))
  print(common.machine())
  common.write_json(
    args.out_json,
    {
      "machine": common.machine(),
      "args": vars(args),
      "wall_s": wall,
      "kinds_ms": {r["kind"]: r["ms"] for r in kinds},
      "top_groups": grows,
    },
  )


def main(argv):
  del argv
  args = common.main_flags()
  batch = bench_t5_train.make_batch(args.batch, args.src, args.tgt, bench_t5_train.VOCAB)
  cfg = bench_t5_train.ours_config(args.dtype, scan=False, remat=False)
  module, tx = t5.T5(cfg), optax.adamw(1e-4)
  state = steps.init_state(module, tx, batch, jax.random.PRNGKey(0))
  step = jax.jit(steps.make_train_step(module, tx), donate_argnums=0)
  device_batch = jax.device_put(batch)
  rng = jax.random.PRNGKey(1)
  compiled = step.lower(state, device_batch, rng).compile()
  hlo = compiled.as_text()
  if args.dump_hlo:
    with open(args.dump_hlo, "w") as f:
      f.write(hlo)
  ops, comps = parse_hlo(hlo)
  for _ in range(2):
    state, m = step(state, device_batch, rng)
    jax.block_until_ready(m)

  holder = {"state": state}

  def call():
    holder["state"], metrics = step(holder["state"], device_batch, rng)
    jax.block_until_ready(metrics)

  wall, per_op, calls = op_times(call, ops, args.steps)
  total = sum(per_op.values())
  kinds, grows = summarize(per_op, calls, ops, comps, args.top)
  rows = []
  for name, ns in per_op.most_common(args.top):
    kind, detail = describe(ops[name], ops, comps)
    rows.append({"op": name, "ms": ns / 1e6, "share": ns / total, "kind": kind, "hlo": detail})
  print(
    f"wall {wall:.2f} s/step; sum of op events {total / 1e9:.2f} s (threads overlap, so may differ)"
  )
  print(common.table(kinds, ["kind", "ms", "share"]))
  print(common.table(rows, ["op", "ms", "share", "kind", "hlo"]))
  # The same op in every layer, summed: layer indices and fusion numbers stripped.
  print(common.table(grows, ["kind", "n", "ms", "share", "hlo"]))
  payload = {
    "machine": common.machine(),
    "args": vars(args),
    "wall_s": wall,
    "kinds_ms": {r["kind"]: r["ms"] for r in kinds},
    "top_ops": rows,
    "top_groups": grows,
  }
  print(payload["machine"])
  common.write_json(args.out_json, payload)


def _define_flags() -> None:
  flags.DEFINE_string("dtype", "float32", "Compute dtype (parameters stay float32).")
  flags.DEFINE_integer("batch", 16, "Batch size.")
  flags.DEFINE_integer("src", 128, "Source length.")
  flags.DEFINE_integer("tgt", 32, "Target length.")
  flags.DEFINE_integer("steps", 1, "Traced train steps.")
  flags.DEFINE_integer("top", 40, "Rows of the per-op and per-op-group tables.")
  flags.DEFINE_string("dump_hlo", "", "Also write the compiled HLO here.")
  flags.DEFINE_string("out_json", "", "Also write the results here.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
