"""Orbax checkpoints holding the train state, the data iterator and the config together.

One ``ocp.CheckpointManager`` per workdir (``<workdir>/checkpoints``) with three
items per step: ``state`` (params + optimizer state + step, restored with the
shardings of the current mesh), ``data`` (the grain iterator state, JSON) and
``config`` (JSON, for the record). Orbax writes each step to a temporary
folder and renames it only when complete, so a crash during a save never
leaves the latest readable checkpoint broken: an unfinished step is ignored.

No pickles anywhere: arrays go through tensorstore/OCDBT, the rest is JSON.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import orbax.checkpoint as ocp

CHECKPOINTS = "checkpoints"  # <workdir>/checkpoints
_ITEMS = ("state", "data", "config")


class CheckpointError(RuntimeError):
  pass


def checkpoint_dir(workdir: str) -> str:
  return os.path.abspath(os.path.join(workdir, CHECKPOINTS))


def make_manager(
  workdir: str,
  *,
  keep: int = 3,
  async_save: bool = True,
  save_interval_steps: int = 1,
  create: bool = True,
) -> ocp.CheckpointManager:
  """The manager of ``<workdir>/checkpoints``; with ``create=False`` it must exist already."""
  directory = checkpoint_dir(workdir)
  if not create and not os.path.isdir(directory):
    raise CheckpointError(f"{workdir}: no {CHECKPOINTS}/ folder (is it a trained run?)")
  options = ocp.CheckpointManagerOptions(
    max_to_keep=keep,
    save_interval_steps=save_interval_steps,
    enable_async_checkpointing=async_save,
    create=create,
    cleanup_tmp_directories=create,
  )
  return ocp.CheckpointManager(directory, options=options, item_names=_ITEMS)


def latest_step(workdir: str) -> int | None:
  """The newest complete checkpoint step of a workdir, or None; creates nothing."""
  if not os.path.isdir(checkpoint_dir(workdir)):
    return None
  return make_manager(workdir, async_save=False, create=False).latest_step()


def save(
  manager: ocp.CheckpointManager,
  step: int,
  state: Any,
  data_state: dict | None,
  config_json: dict,
  *,
  force: bool = False,
) -> bool:
  args = ocp.args.Composite(
    state=ocp.args.StandardSave(state),
    data=ocp.args.JsonSave(data_state or {}),
    config=ocp.args.JsonSave(config_json),
  )
  return manager.save(step, args=args, force=force)


def restore(
  manager: ocp.CheckpointManager, abstract_state: Any, step: int | None = None
) -> tuple[int, Any, dict]:
  """Restores ``(step, state, data_state)``; ``abstract_state`` carries the target shardings."""
  step = manager.latest_step() if step is None else step
  if step is None:
    raise CheckpointError(f"{manager.directory}: no checkpoint to restore")
  args = ocp.args.Composite(
    state=ocp.args.StandardRestore(abstract_state), data=ocp.args.JsonRestore()
  )
  try:
    restored = manager.restore(step, args=args)
  except (FileNotFoundError, ValueError, KeyError) as e:
    raise CheckpointError(f"{manager.directory}: cannot restore step {step}: {e}") from e
  return step, restored.state, restored.data


def abstract_like(tree: Any, shardings: Any) -> Any:
  return jax.tree.map(
    lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings
  )


def restore_params(workdir: str, abstract_params: Any, step: int | None = None) -> Any:
  """Params only from another run's workdir (``init_from``), optimizer state ignored."""
  manager = make_manager(workdir, async_save=False, create=False)
  step = manager.latest_step() if step is None else step
  if step is None:
    raise CheckpointError(f"{workdir}: no checkpoint found under {CHECKPOINTS}/")
  restore_args = jax.tree.map(
    lambda x: ocp.ArrayRestoreArgs(sharding=x.sharding), {"params": abstract_params}
  )
  args = ocp.args.PyTreeRestore(
    item={"params": abstract_params}, restore_args=restore_args, partial_restore=True
  )
  restored = manager.restore(step, args=ocp.args.Composite(state=args))
  return restored.state["params"]


def config_to_json(config) -> dict:
  return json.loads(config.to_json_best_effort())
