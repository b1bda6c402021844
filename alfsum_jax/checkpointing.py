"""Orbax checkpoints holding the train state, the data iterator and the config together.

One ``ocp.CheckpointManager`` per workdir (``<workdir>/checkpoints``) with four
items per step: ``state`` (params + optimizer state + step, restored with the
shardings of the current mesh), ``data`` (the grain iterator state, JSON),
``config`` (JSON, for the record) and ``checksums`` (JSON, below). Orbax writes
each step to a temporary folder and renames it only when complete, so a crash
during a save never leaves the latest readable checkpoint broken: an unfinished
step is ignored.

**Integrity.** A complete step can still be damaged later (bit rot, a truncated
copy, a stray folder, a hand edit). At save time every array of the state gets
a 64-bit checksum of its bytes, computed on the devices where it lives (one
jitted pass: nothing is gathered to a host, so sharded and multi-host states
are checksummed the same way), and the data iterator state a sha256; they are
the step's ``checksums`` item, written in the same atomic step. A restore
verifies the step before trusting it: the items are there, every file the
OCDBT tree of ``state/`` references exists and is long enough, orbax reads it,
and every restored array and the iterator state match their checksums. A step
that fails is reported with its step and file (the array's data file where it
is known), and the newest step that verifies is restored instead, said in one
line. Training moves the failed newer steps to ``<workdir>/checkpoints_damaged/``
(orbax would otherwise never save a step below them again); eval and predict
only skip them. A step saved before checksums existed is restored with a
warning ("unverified"), as it always was.

No pickles anywhere: arrays go through tensorstore/OCDBT, the rest is JSON.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import sys
from typing import Any

import jax
from jax.experimental import multihost_utils
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

CHECKPOINTS = "checkpoints"  # <workdir>/checkpoints
DAMAGED = "checkpoints_damaged"  # <workdir>/checkpoints_damaged: steps that failed verification
_ITEMS = ("state", "data", "config", "checksums")
_REQUIRED_ITEMS = ("state", "data")
CHECKSUM_FORMAT = "alfsum-checksums-v1"  # fmix32 x 2 lanes per array, sha256 of the data JSON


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
    if not os.path.isdir(workdir):
      raise CheckpointError(f"{workdir}: no such folder (is it a trained run?)")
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


# --------------------------------------------------------------------------- checksums


def array_names(tree: Any) -> list[str]:
  """Each leaf's name as orbax stores it (``opt_state.1.0.mu.encoder...``): the key of its
  checksum, and the prefix of its keys in the OCDBT files (where its file is looked up)."""

  def part(key) -> str:
    for attr in ("key", "name", "idx"):
      if hasattr(key, attr):
        return str(getattr(key, attr))
    return str(key)

  paths = jax.tree_util.tree_flatten_with_path(tree)[0]
  return [".".join(part(k) for k in path) for path, _ in paths]


def _fmix32(h, xp):
  """MurmurHash3's finaliser: every input bit flips each output bit with probability ~1/2."""
  h = h ^ (h >> 16)
  h = h * xp.uint32(0x85EBCA6B)
  h = h ^ (h >> 13)
  h = h * xp.uint32(0xC2B2AE35)
  return h ^ (h >> 16)


def _lanes(words, positions, xp):
  """Two 32-bit sums over an array's words: ``a`` catches any one changed word for sure (odd
  weights), ``b`` (position-mixed hashes) makes a multi-word change that cancels in ``a`` a
  2**-32 chance. Integer sums wrap the same in any order: the result is the same on any mesh."""
  a = xp.sum(words * (positions * xp.uint32(2) + xp.uint32(1)), dtype=xp.uint32)
  mixed = _fmix32(words ^ _fmix32(positions + xp.uint32(0x9E3779B9), xp), xp)
  return a, xp.sum(mixed, dtype=xp.uint32)


def _device_words(x: jax.Array) -> jax.Array:
  """The array's bit pattern as uint32 words, one per element (two for 8-byte elements)."""
  if x.dtype == jnp.bool_:
    x = x.astype(jnp.uint8)
  size = jnp.dtype(x.dtype).itemsize
  if size in (4, 8):
    return jax.lax.bitcast_convert_type(x, jnp.uint32)
  narrow = {1: jnp.uint8, 2: jnp.uint16}[size]
  return jax.lax.bitcast_convert_type(x, narrow).astype(jnp.uint32)


def _device_positions(shape: tuple[int, ...]) -> jax.Array:
  """Each element's row-major index (mod 2**32), built from iotas: no reshape of a sharded array."""
  positions, stride = jnp.zeros(shape, jnp.uint32), 1
  for axis in reversed(range(len(shape))):
    iota = jax.lax.broadcasted_iota(jnp.uint32, shape, axis)
    positions = positions + iota * jnp.uint32(stride & 0xFFFFFFFF)
    stride *= shape[axis]
  return positions


@jax.jit
def _device_lanes(leaves: list) -> list:
  out = []
  for x in leaves:
    words = _device_words(x)
    out.append(jnp.stack(_lanes(words, _device_positions(words.shape), jnp)))
  return out


def host_checksum(x: np.ndarray) -> str:
  """The checksum of a host array (the reference for the device computation; verification of
  a checkpoint read into host memory)."""
  x = np.ascontiguousarray(x)
  size = x.dtype.itemsize
  words = x.view({1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint32}[size])
  words = words.astype(np.uint32).ravel()
  with np.errstate(over="ignore"):
    a, b = _lanes(words, np.arange(words.size, dtype=np.uint32), np)
  return f"{int(a):08x}{int(b):08x}"


def array_checksums(tree: Any) -> dict[str, str]:
  """``{array name: checksum}`` of a tree of jax arrays, computed where the arrays live."""
  leaves = jax.tree.leaves(tree)
  lanes = jax.device_get(_device_lanes(leaves))
  return {n: f"{int(a):08x}{int(b):08x}" for n, (a, b) in zip(array_names(tree), lanes)}


def data_checksum(data_state: dict) -> str:
  return hashlib.sha256(json.dumps(data_state, sort_keys=True).encode()).hexdigest()


def checksum_record(step: int, state: Any, data_state: dict) -> dict:
  """The ``checksums`` item of a step."""
  shapes = {
    n: {"shape": list(np.shape(x)), "dtype": str(x.dtype)}
    for n, x in zip(array_names(state), jax.tree.leaves(state))
  }
  sums = array_checksums(state)
  return {
    "format": CHECKSUM_FORMAT,
    "step": int(step),
    "arrays": {n: {**shapes[n], "checksum": sums[n]} for n in sums},
    "data": data_checksum(data_state),
  }


# --------------------------------------------------------------------------- save


def save(
  manager: ocp.CheckpointManager,
  step: int,
  state: Any,
  data_state: dict | None,
  config_json: dict,
  *,
  force: bool = False,
) -> bool:
  data_state = data_state or {}
  args = ocp.args.Composite(
    state=ocp.args.StandardSave(state),
    data=ocp.args.JsonSave(data_state),
    config=ocp.args.JsonSave(config_json),
    checksums=ocp.args.JsonSave(checksum_record(step, state, data_state)),
  )
  return manager.save(step, args=args, force=force)


# --------------------------------------------------------------------------- verification


def _rel(path: str) -> str:
  """A path inside a checkpoint folder as ``checkpoints/<step>/...`` (what a message shows)."""
  parts = os.path.normpath(path).split(os.sep)
  if CHECKPOINTS in parts:
    return os.path.join(*parts[len(parts) - parts[::-1].index(CHECKPOINTS) - 1 :])
  return path


def _parse_location(location: str) -> tuple[str, int, int]:
  """``value:<prefix>:<file>:<offset>:<length>`` (or ``btreenode:...``) -> (relative file, offset,
  length), as ``tensorstore.ocdbt.dump`` writes references to data files."""
  body = location.split(":", 1)[1]
  place, offset, length = body.rsplit(":", 2)
  prefix, _, name = place.partition(":")
  return prefix + name, int(offset), int(length)


def _ocdbt_files(item_dir: str) -> dict[str, list[tuple[str, int, int]]]:
  """``{array name: [(file, offset, length), ...]}`` of an OCDBT item folder, its b-tree nodes
  under ``""``; {} for a folder that is not OCDBT or a tensorstore without ``ocdbt.dump``.
  Raises, naming the file, where the manifest or a b-tree node does not decode."""
  import tensorstore as ts

  dump = getattr(getattr(ts, "ocdbt", None), "dump", None)
  manifest = os.path.join(item_dir, "manifest.ocdbt")
  if dump is None or not os.path.isfile(manifest):
    return {}
  kvstore = ts.KvStore.open({"driver": "file", "path": item_dir + os.sep}).result()

  def read(location: str | None, path: str):
    try:
      return dump(kvstore, location).result() if location else dump(kvstore).result()
    except Exception as e:  # garbage where a manifest or a b-tree node should be
      raise CheckpointError(f"{_rel(path)}: unreadable ({_first_line(e)})") from None

  files: dict[str, list[tuple[str, int, int]]] = {}
  pending = [v["root"]["location"] for v in read(None, manifest)["versions"][-1:]]
  while pending:
    location = pending.pop()
    rel, offset, length = _parse_location(location)
    files.setdefault("", []).append((rel, offset, length))
    path = os.path.join(item_dir, rel)
    if not os.path.isfile(path) or os.path.getsize(path) < offset + length:
      return files  # reported as missing / truncated by the caller
    for entry in read(location, path)["entries"]:
      if "indirect_value" in entry:
        key = entry["key"].decode(errors="replace")
        files.setdefault(key.split("/", 1)[0], []).append(_parse_location(entry["indirect_value"]))
      elif "node" in entry or "location" in entry:  # an interior node of a taller tree
        pending.append(entry.get("node") or entry["location"])
  return files


def _check_files(step_dir: str) -> dict[str, list[str]]:
  """Raises on a missing item, a JSON file that does not parse or a missing / short data file;
  returns each array's files. Cheap (no array is read), and orbax never starts on a step it
  would fail on half-way (its failed reads leave asyncio noise on stderr)."""
  if not os.path.isdir(step_dir):
    raise CheckpointError(f"{_rel(step_dir)}: no such checkpoint step")
  for item in _REQUIRED_ITEMS:
    if not os.path.isdir(os.path.join(step_dir, item)):
      raise CheckpointError(f"{_rel(step_dir)}: no {item}/ item (an empty or incomplete step)")
  bad = _invalid_json_files(step_dir)
  if bad:  # orbax would fail on it too, later, with a message that names no file
    raise CheckpointError(f"{', '.join(bad)}: not valid JSON")
  state_dir = os.path.join(step_dir, "state")
  where: dict[str, list[str]] = {}
  needs: dict[str, dict[str, int]] = {}  # file -> {array: the byte its data ends at}
  for name, entries in _ocdbt_files(state_dir).items():
    for rel, offset, length in entries:
      where.setdefault(name, []).append(_rel(os.path.join(state_dir, rel)))
      ends = needs.setdefault(rel, {})
      ends[name] = max(ends.get(name, 0), offset + length)
  for rel, ends in sorted(needs.items()):
    path = os.path.join(state_dir, rel)
    size = os.path.getsize(path) if os.path.isfile(path) else None
    lost = sorted(n or "the OCDBT b-tree" for n, end in ends.items() if size is None or end > size)
    if lost:
      what = f"{len(lost)} arrays, e.g. {lost[0]}" if len(lost) > 1 else lost[0]
      if size is None:
        raise CheckpointError(f"{_rel(path)}: missing (it holds {what})")
      raise CheckpointError(f"{_rel(path)}: truncated to {size} bytes ({what} end beyond it)")
  return where


def _first_line(e: BaseException) -> str:
  """The innermost cause of an exception, first line, short: orbax wraps tensorstore's precise
  message ("Error reading ... in OCDBT database at ...") in one that prints a whole spec."""
  while e.__cause__ is not None or (e.__context__ is not None and not e.args):
    e = e.__cause__ or e.__context__
  text = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
  return text[:300]


def _invalid_json_files(step_dir: str) -> list[str]:
  """The JSON files of a step that orbax reads to restore and that do not parse."""
  candidates = [os.path.join(step_dir, "state", "_METADATA")]
  candidates += [os.path.join(step_dir, item, "metadata") for item in ("data", "checksums")]
  arrays = os.path.join(step_dir, "state", "array_metadatas")
  if os.path.isdir(arrays):
    candidates += [os.path.join(arrays, n) for n in sorted(os.listdir(arrays))]
  bad = []
  for path in candidates:
    if os.path.isfile(path):
      try:
        with open(path, "rb") as f:
          json.loads(f.read())
      except ValueError:
        bad.append(_rel(path))
  return bad


def _orbax_restore(manager, step: int, args: dict, where: dict[str, list[str]]) -> Any:
  step_dir = os.path.join(str(manager.directory), str(step))
  try:
    return manager.restore(step, args=ocp.args.Composite(**args))
  except Exception as e:  # orbax raises bare Exception, ValueError, KeyError, JSONDecodeError...
    message = _first_line(e)
    key = re.search(r'Error reading "([^"/]+)/', message)  # tensorstore names the array's key
    files = sorted(set(where.get(key.group(1), []))) if key else []
    raise CheckpointError(f"{', '.join(files) or _rel(step_dir)}: {message}") from None


def _compare(step: int, step_dir: str, record, sums: dict, data, where) -> None:
  """Raises on the first array (or the iterator state) whose checksum is not the saved one."""
  record = record if isinstance(record, dict) else {}
  saved = record.get("arrays") if isinstance(record.get("arrays"), dict) else {}
  if record.get("format") != CHECKSUM_FORMAT or record.get("step") != step or not saved:
    raise CheckpointError(
      f"{_rel(step_dir)}/checksums: format {record.get('format')!r} step {record.get('step')!r}, "
      f"expected {CHECKSUM_FORMAT!r} step {step}"
    )
  for name, value in sums.items():
    entry = saved.get(name)
    expected = entry.get("checksum") if isinstance(entry, dict) else None
    if expected != value:
      files = ", ".join(sorted(set(where.get(name, [])))) or f"{_rel(step_dir)}/state"
      said = "no checksum was saved for it" if expected is None else f"saved {expected}"
      raise CheckpointError(f"{files}: array {name} has checksum {value}, {said} (corrupted)")
  if data is not None and record.get("data") != data_checksum(data):
    raise CheckpointError(f"{_rel(step_dir)}/data: iterator state does not match its checksum")


@dataclasses.dataclass
class _Restored:
  step: int
  state: Any
  data: dict | None
  verified: bool  # False: a step saved before checksums (restored, nothing to compare)


def _state_args(abstract_state: Any, *, host: bool = False, params_only: bool = False):
  """How orbax reads ``state``: onto the target shardings, or (``host``) as numpy arrays;
  ``params_only``: ``{'params': abstract}`` out of a whole state (``init_from``)."""
  if host:
    args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), abstract_state)
  elif params_only:
    args = jax.tree.map(lambda x: ocp.ArrayRestoreArgs(sharding=x.sharding), abstract_state)
  else:
    return ocp.args.StandardRestore(abstract_state)
  return ocp.args.PyTreeRestore(item=abstract_state, restore_args=args, partial_restore=params_only)


def _restore_step(manager, step: int, state_args, *, data: bool = True, host: bool = False):
  """Restores and verifies one step (``host``: numpy arrays, checksummed on the host)."""
  step_dir = os.path.join(str(manager.directory), str(step))
  where = _check_files(step_dir)
  has_sums = os.path.isdir(os.path.join(step_dir, "checksums"))
  args = {"state": state_args}
  if data:
    args["data"] = ocp.args.JsonRestore()
  if has_sums:
    args["checksums"] = ocp.args.JsonRestore()
  restored = _orbax_restore(manager, step, args, where)
  data_state = restored.data if data else None
  if has_sums:
    if host:
      leaves = [np.asarray(x) for x in jax.tree.leaves(restored.state)]
      sums = dict(zip(array_names(restored.state), map(host_checksum, leaves)))
    else:
      sums = array_checksums(restored.state)
    _compare(step, step_dir, restored.checksums, sums, data_state, where)
  return _Restored(step, restored.state, data_state, verified=has_sums)


def _agreed(ok: bool) -> bool:
  """Whether every process restored its part of a step (each reads only its own shards)."""
  if jax.process_count() == 1:
    return ok
  return bool(np.all(multihost_utils.process_allgather(np.asarray(ok))))


def _say(line: str) -> None:
  if jax.process_index() == 0:
    print(line, file=sys.stderr, flush=True)


def _quarantine(manager, steps: list[int]) -> str:
  """Moves failed steps out of ``checkpoints/`` (kept for inspection, never deleted)."""
  root = os.path.join(os.path.dirname(str(manager.directory)), DAMAGED)
  if jax.process_index() == 0:
    os.makedirs(root, exist_ok=True)
    for step in steps:
      target, n = os.path.join(root, str(step)), 0
      while os.path.exists(target):
        n += 1
        target = os.path.join(root, f"{step}.{n}")
      shutil.move(os.path.join(str(manager.directory), str(step)), target)
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices("alfsum_jax checkpoint quarantine")
  manager.reload()
  return root


def _restore_newest(manager, state_args, step, *, quarantine=False, data=True, what="checkpoint"):
  """The newest step that verifies (or ``step``, which must), each failure said on one line."""
  steps = [step] if step is not None else sorted(manager.all_steps(), reverse=True)
  if not steps:
    raise CheckpointError(f"{manager.directory}: no checkpoint to restore")
  failed: list[tuple[int, str]] = []
  for candidate in steps:
    try:
      restored, error = _restore_step(manager, candidate, state_args, data=data), None
    except CheckpointError as e:
      restored, error = None, str(e)
    if not _agreed(error is None):
      failed.append((candidate, error or "another process could not restore its part"))
      _say(f"warning: {what} step {candidate} fails verification: {failed[-1][1]}")
      continue
    if not restored.verified:
      _say(f"warning: {what} step {candidate} has no checksums (saved before they were "
           "written): restored unverified")  # fmt: skip
    if failed:
      moved = f"; moved to {_quarantine(manager, [s for s, _ in failed])}" if quarantine else ""
      newer = ", ".join(str(s) for s, _ in failed)
      _say(f"restored {what} step {candidate}, the newest that verifies (not {newer}{moved})")
    return restored
  listed = "; ".join(f"step {s}: {e}" for s, e in failed)
  raise CheckpointError(f"{manager.directory}: no checkpoint verifies ({listed})")


def restore(
  manager: ocp.CheckpointManager,
  abstract_state: Any,
  step: int | None = None,
  *,
  quarantine: bool = False,
) -> tuple[int, Any, dict]:
  """Restores ``(step, state, data_state)`` of the newest step that verifies (or of ``step``,
  which must); ``abstract_state`` carries the target shardings. ``quarantine``: move the failed
  newer steps to ``<workdir>/checkpoints_damaged`` (training: orbax saves no step below them)."""
  restored = _restore_newest(manager, _state_args(abstract_state), step, quarantine=quarantine)
  return restored.step, restored.state, restored.data


def newest_good_step(
  manager: ocp.CheckpointManager, abstract_state: Any
) -> tuple[int | None, bool, list]:
  """``(step, verified, [(newer step, why it failed), ...])`` of the newest checkpoint that
  restores and verifies, read into host memory (the devices hold a diverged state); step None
  where none does. Moves and says nothing."""
  workdir = os.path.dirname(str(manager.directory))
  manager = make_manager(workdir, async_save=False, create=False)  # its own handler for numpy
  args, failed = _state_args(abstract_state, host=True), []
  for step in sorted(manager.all_steps(), reverse=True):
    try:
      return step, _restore_step(manager, step, args, host=True).verified, failed
    except CheckpointError as e:
      failed.append((step, str(e)))
  return None, False, failed


def verify_step(workdir: str, abstract_state: Any, step: int) -> bool:
  """Raises :class:`CheckpointError` where ``step`` of a run fails verification; False where
  it has no checksums to compare (older runs). Reads into host memory, writes nothing."""
  manager = make_manager(workdir, async_save=False, create=False)
  return _restore_step(manager, step, _state_args(abstract_state, host=True), host=True).verified


def abstract_like(tree: Any, shardings: Any) -> Any:
  return jax.tree.map(
    lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings
  )


def restore_params(workdir: str, abstract_params: Any, step: int | None = None) -> Any:
  """Params only from another run's workdir (``init_from``), optimizer state ignored; the
  newest step whose params verify."""
  manager = make_manager(workdir, async_save=False, create=False)
  if step is None and manager.latest_step() is None:
    raise CheckpointError(f"{workdir}: no checkpoint found under {CHECKPOINTS}/")
  args = _state_args({"params": abstract_params}, params_only=True)
  what = f"init_from {workdir} checkpoint"
  return _restore_newest(manager, args, step, data=False, what=what).state["params"]


def config_to_json(config) -> dict:
  return json.loads(config.to_json_best_effort())
