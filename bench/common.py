"""Shared helpers of the benchmarks: timing, tables, JSON, machine description, flags."""

from __future__ import annotations

from collections.abc import Callable
import json
import os
import platform
import statistics
import sys
import time
import types


def machine() -> dict:
  info = {
    "python": platform.python_version(),
    "cpu_count": os.cpu_count(),
    "machine": platform.machine(),
  }
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          info["cpu"] = line.split(":", 1)[1].strip()
          break
    with open("/proc/cpuinfo") as f:
      cpu_flags = next((line for line in f if line.startswith("flags")), "")
    info["amx_bf16"] = "amx_bf16" in cpu_flags
    info["avx512f"] = "avx512f" in cpu_flags
  except OSError:
    pass
  try:
    info["load_avg_1m"] = os.getloadavg()[0]
  except OSError:
    pass
  return info


def main_flags() -> types.SimpleNamespace:
  """The absl flags the running script (``__main__``) defines, parsed, as attributes.

  What a benchmark reads its settings from and records as ``args`` in its JSON:
  only its own flags, not absl's or JAX's.
  """
  from absl import flags

  defined = flags.FLAGS.get_flags_for_module(sys.argv[0])
  return types.SimpleNamespace(**{flag.name: flag.value for flag in defined})


def time_calls(
  fn: Callable[[], object], *, warmup: int, repeats: int, sync: Callable[[object], None]
) -> dict:
  """Median / min seconds of ``fn()`` after ``warmup`` calls; ``sync`` waits for the result."""
  for _ in range(warmup):
    sync(fn())
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    sync(fn())
    times.append(time.perf_counter() - start)
  return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats}


def interleaved(
  fns: dict[str, Callable[[], object]],
  syncs: dict[str, Callable],
  *,
  warmup: int,
  rounds: int,
  per_round: int = 1,
) -> dict[str, dict]:
  """Times several implementations alternately (a round of each in turn) so drift hits all alike."""
  for name, fn in fns.items():
    for _ in range(warmup):
      syncs[name](fn())
  times = {name: [] for name in fns}
  for _ in range(rounds):
    for name, fn in fns.items():
      for _ in range(per_round):
        start = time.perf_counter()
        syncs[name](fn())
        times[name].append(time.perf_counter() - start)
  return {
    name: {"median_s": statistics.median(t), "min_s": min(t), "n": len(t)}
    for name, t in times.items()
  }


def table(rows: list[dict], columns: list[str]) -> str:
  lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
  for row in rows:
    cells = []
    for c in columns:
      v = row.get(c, "")
      cells.append(f"{v:.3g}" if isinstance(v, float) else str(v))
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def write_json(path: str | None, payload: dict) -> None:
  if not path:
    return
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  with open(path, "w") as f:
    json.dump(payload, f, indent=1)


def jax_train_runner(module, tx, batch: dict, seed: int = 0):
  """A zero-argument callable running one donated, jitted alfsum_jax train step; and the state."""
  import jax

  from alfsum_jax import steps

  holder = {"state": steps.init_state(module, tx, batch, jax.random.PRNGKey(seed))}
  step = jax.jit(steps.make_train_step(module, tx), donate_argnums=0)
  device_batch = jax.device_put(batch)
  rng = jax.random.PRNGKey(seed + 1)

  def run():
    holder["state"], metrics = step(holder["state"], device_batch, rng)
    return metrics["loss"]

  return run, holder
