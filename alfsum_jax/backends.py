"""Which kernels a program is built with: the CPU-tuned forms or XLA's plain ones.

Some code paths exist because XLA:CPU runs them faster (custom VJPs that keep
dots in row-major form, a beam cache that is never reordered, a chunked top-k);
accelerators get the plain forms t5x and MaxText write. ``auto`` picks by the
platform the program is compiled for, which for ``--mode=compile`` is the TPU
being planned for, not the CPU doing the compiling. docs/SCALING.md has the
compiled TPU numbers behind each choice.
"""

from __future__ import annotations

KERNELS = ("auto", "cpu", "xla")


def resolve_kernels(setting: str, platform: str) -> str:
  """``'cpu'`` or ``'xla'`` for a config's ``model.kernels`` on ``platform`` (cpu, tpu, gpu)."""
  if setting not in KERNELS:
    raise ValueError(f"model.kernels: expected one of {KERNELS}, got {setting!r}")
  if setting != "auto":
    return setting
  return "cpu" if platform == "cpu" else "xla"
