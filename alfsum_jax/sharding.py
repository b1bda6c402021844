"""Device mesh and sharding rules: one code path from 1 CPU to a TPU pod.

The mesh has two axes, ``data`` and ``fsdp`` (-1 on one of them: the devices the
other leaves). Batches are split over both
(every device holds a distinct slice of the global batch). Parameters and
optimizer state are replicated, or with ``fsdp > 1`` each array's largest
axis divisible by the ``fsdp`` size is sharded over it (ZeRO-3 style; XLA
inserts the all-gathers and reduce-scatters).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
import numpy as np

from alfsum_jax.contract import BATCH_AXES


def resolve_mesh_shape(data: int, fsdp: int, n: int) -> tuple[int, int]:
  """``(data, fsdp)`` for ``n`` devices; -1 on one axis takes the devices the other leaves.

  ``fsdp=-1``: every device shards the parameters (``data`` 1 unless given).
  """
  if fsdp == -1:
    fsdp = n // data if data not in (-1, 0) and n % data == 0 else n
  if data == -1 and fsdp >= 1 and n % fsdp == 0:
    data = n // fsdp
  return data, fsdp


def make_mesh(data: int = -1, fsdp: int = 1, devices=None) -> Mesh:
  devices = list(jax.devices() if devices is None else devices)
  n = len(devices)
  data, fsdp = resolve_mesh_shape(data, fsdp, n)
  if fsdp < 1 or n % fsdp:
    raise ValueError(f"mesh.fsdp={fsdp} must divide the {n} devices")
  if data * fsdp != n:
    raise ValueError(f"mesh data={data} x fsdp={fsdp} != {n} devices")
  return Mesh(np.asarray(devices).reshape(data, fsdp), BATCH_AXES)


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P(BATCH_AXES))


def under_mesh(fn, mesh: Mesh):
  """``fn`` traced under ``mesh``'s abstract mesh, for the models' ``contract.constrain_batch``."""

  @functools.wraps(fn)
  def traced(*args, **kwargs):
    with jax.sharding.use_abstract_mesh(mesh.abstract_mesh):
      return fn(*args, **kwargs)

  return traced


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def param_spec(shape: tuple[int, ...], fsdp_size: int, min_size: int = 2**14) -> P:
  """Shards the largest axis divisible by ``fsdp_size``; small arrays stay replicated."""
  if fsdp_size == 1 or int(np.prod(shape, dtype=np.int64)) < min_size:
    return P()
  for axis in sorted(range(len(shape)), key=lambda a: -shape[a]):
    if shape[axis] % fsdp_size == 0:
      spec = [None] * len(shape)
      spec[axis] = "fsdp"
      return P(*spec)
  return P()


def state_shardings(abstract_state: Any, mesh: Mesh) -> Any:
  fsdp = mesh.shape["fsdp"]
  return jax.tree.map(
    lambda x: NamedSharding(mesh, param_spec(tuple(x.shape), fsdp)), abstract_state
  )


def global_batch(local_batch: dict[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
  """Assembles each process's slice of the batch into global arrays."""
  sharding = batch_sharding(mesh)
  return {
    k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
    for k, v in local_batch.items()
  }
