"""Checkpoint averaging: the mean of the parameters of a run's newest checkpoints.

Averaging the weights of the last few checkpoints of one run (Vaswani et al.
2017 average the last 5-20; Popel & Bojar 2018 measure it) smooths the noise of
the final steps much as an exponential moving average would, with nothing to
change in training: ``--config.average_checkpoints=N`` on eval, predict or
export averages the newest N checkpoints the run kept (``keep_checkpoints``
must have kept them). The mean is taken in float32 and cast back to each
parameter's dtype; model state other than the parameters is the newest one's.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from alfsum_jax import checkpointing


def newest_steps(workdir: str, count: int, up_to: int | None = None) -> list[int]:
  """The newest ``count`` complete checkpoint steps (at most ``up_to``), oldest first; all of
  them must exist."""
  manager = checkpointing.make_manager(workdir, async_save=False, create=False)
  steps = sorted(s for s in manager.all_steps() if up_to is None or s <= up_to)
  if count > len(steps):
    raise checkpointing.CheckpointError(
      f"{workdir}: average_checkpoints={count} but the run kept {len(steps)} checkpoint(s) "
      f"(steps {steps}); train with --config.keep_checkpoints >= {count}"
    )
  return steps[-count:]


def mean_params(trees: list[Any]) -> Any:
  """Element-wise mean of parameter pytrees of one structure, in float32, in the first's dtypes."""
  if not trees:
    raise ValueError("nothing to average")
  structure = jax.tree.structure(trees[0])
  for tree in trees[1:]:
    if jax.tree.structure(tree) != structure:
      raise ValueError("checkpoints to average have different parameter trees")

  def mean(*leaves):
    total = sum(jnp.asarray(x, jnp.float32) for x in leaves)
    return (total / len(leaves)).astype(leaves[0].dtype)

  return jax.tree.map(mean, *trees)


def average_newest(
  workdir: str, abstract_params: Any, count: int, newest_step: int, newest_params: Any
) -> tuple[Any, list[int]]:
  """``(params, steps)``: the mean params of ``newest_step`` (its ``newest_params``, already
  restored) and the ``count - 1`` checkpoints of ``workdir`` before it."""
  steps = newest_steps(workdir, count, up_to=newest_step)
  older = [checkpointing.restore_params(workdir, abstract_params, step) for step in steps[:-1]]
  return mean_params([*older, newest_params]), steps
