"""Which kernels a program is built with, chosen by the platform it is compiled for.

Some code paths exist because they run faster somewhere: custom VJPs that keep
dots in row-major form, hash dropout, a beam cache that is never reordered, a
chunked top-k, a two-pass argmax, a written-out GRU backward. Each kernel set
turns on the ones measured to pay on its platform: ``cpu`` (XLA:CPU timings,
docs/PERFORMANCE.md), ``tpu`` (compiled TPU programs, docs/SCALING.md) and
``xla``, the plain forms t5x writes, for platforms nothing was measured on
(GPU). ``auto`` picks by the platform compiled for, which for ``--mode=compile``
is the TPU being planned for, not the CPU doing the compiling. Every set gives
the same results.
"""

from __future__ import annotations

# fast_matmul / fast_dropout: T5's fast_ops projections and hash dropout; beam_layout: T5's
# (models.interface.BeamLayout); chunked_top_k / two_pass_argmax: decoding's; custom_gru_vjp: rnn's.
KERNEL_SETS = {
  "cpu": dict(
    fast_matmul=True, fast_dropout=True, beam_layout="addressed", chunked_top_k=True,
    two_pass_argmax=True, custom_gru_vjp=True,
  ),
  "tpu": dict(
    fast_matmul=False, fast_dropout=True, beam_layout="addressed", chunked_top_k=True,
    two_pass_argmax=False, custom_gru_vjp=True,
  ),
  "xla": dict(
    fast_matmul=False, fast_dropout=False, beam_layout="tiled", chunked_top_k=False,
    two_pass_argmax=False, custom_gru_vjp=False,
  ),
}  # fmt: skip
KERNELS = ("auto", *KERNEL_SETS)
_BY_PLATFORM = {"cpu": "cpu", "tpu": "tpu"}


def resolve_kernels(setting: str, platform: str) -> str:
  """The kernel set of a config's ``model.kernels`` on ``platform`` (cpu, tpu, gpu, ...)."""
  if setting not in KERNELS:
    raise ValueError(f"model.kernels: expected one of {KERNELS}, got {setting!r}")
  if setting != "auto":
    return setting
  return _BY_PLATFORM.get(platform, "xla")


def kernel_set(kernels: str) -> dict[str, object]:
  if kernels not in KERNEL_SETS:
    raise ValueError(f"kernels: expected one of {tuple(KERNEL_SETS)}, got {kernels!r}")
  return KERNEL_SETS[kernels]
