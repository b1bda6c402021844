"""ALFRED episodes: the official layout + split file -> one example per annotation.

Layout (``json_2.1.0``)::

    <root>/<split>/<task folder>/<trial>/traj_data.json

``root`` may also be a ``.tar``, ``.tar.gz``/``.tgz`` or ``.tar.xz`` archive of
that layout (with any leading folder such as ``json_2.1.0/``); it is streamed
once, never unpacked to disk.

The split file (``oct21.json``) decides membership: each entry
``{"task": "<task folder>/<trial>", "repeat_idx": k}`` is one example, the
annotation ``turk_annotations.anns[k]`` of that trajectory. Every entry of a
split that is present ends up as an :class:`Example` or as a
:class:`Rejected` with its path, field and reason; nothing is dropped
silently.
"""

from __future__ import annotations

import bz2
from collections.abc import Iterator, Sequence
import dataclasses
import hashlib
import json
import lzma
import os
import stat
import tarfile
from typing import Any
import zlib

from alfsum_jax.data import views

SPLITS = ("train", "valid_seen", "valid_unseen")
TRAJ_FILE = "traj_data.json"
# Input limits, far above real ALFRED (largest traj_data.json 0.86 MB; longest task_desc
# 164 characters, longest high_desc 292): anything beyond is corrupt, rejected with a reason.
MAX_FILE_BYTES = 64 * 2**20
MAX_TEXT_CHARS = 10_000
# oct21.json is 2.2 MB; a split file beyond this is not one.
MAX_SPLIT_FILE_BYTES = 256 * 2**20
INT32_RANGE = (-(2**31), 2**31 - 1)  # the shards store every integer field as int32


@dataclasses.dataclass(frozen=True)
class Trajectory:
  """The parts of one ``traj_data.json`` that every annotation shares."""

  task_type: str
  scene: int
  pddl_steps: tuple[tuple[str, tuple[str, ...]], ...]
  action_steps: tuple[str, ...]
  frame_indices: tuple[int, ...]
  num_images: int
  pddl_params: dict
  annotations: tuple[tuple[str, tuple[str, ...]], ...]  # (task_desc, high_descs)


@dataclasses.dataclass(frozen=True)
class Example:
  split: str
  task: str  # "<task folder>/<trial>"
  repeat_idx: int
  task_type: str
  scene: int
  summary: str
  instructions: str
  high_descs: tuple[str, ...]
  pddl: str
  actions: str
  actions_compact: str
  pddl_params: dict
  frame_indices: tuple[int, ...]  # num_low_actions + 1 (see views.frame_indices)
  num_images: int
  num_low_actions: int
  pddl_in_train: bool = False  # the paper's dedup removes these from validation

  @property
  def task_folder(self) -> str:
    return self.task.rsplit("/", 1)[0] if "/" in self.task else ""

  @property
  def trial(self) -> str:
    return self.task.rsplit("/", 1)[-1]

  @property
  def example_id(self) -> str:
    return f"{self.split}/{self.task}/{self.repeat_idx}"


@dataclasses.dataclass(frozen=True)
class Rejected:
  path: str
  reason: str
  field: str = ""
  split: str = ""
  task: str = ""
  repeat_idx: int = -1

  def to_json(self) -> dict:
    return dataclasses.asdict(self)


class AlfredError(ValueError):
  """Bad input, with the file and the field that is wrong."""

  def __init__(self, path: str, field: str, reason: str):
    where = f"{path}: field {field!r}" if field else path
    super().__init__(f"{where}: {reason}")
    self.path, self.field, self.reason = path, field, reason


# ----------------------------------------------------------------------------- split file


def _parse_split_json(path: str) -> Any:
  """The split file's JSON value; every way it can be unreadable is an :class:`AlfredError`."""
  try:
    info = os.stat(path)
  except FileNotFoundError:
    raise AlfredError(path, "", "split file not found") from None
  except OSError as e:
    raise AlfredError(path, "", f"split file unreadable ({e.strerror or e})") from None
  # Only a regular file is opened: a directory, FIFO or device is named, never read.
  if stat.S_ISDIR(info.st_mode):
    raise AlfredError(path, "", "split file is a directory, expected a JSON file")
  if not stat.S_ISREG(info.st_mode):
    raise AlfredError(path, "", "split file is not a regular file (FIFO, socket or device)")
  if info.st_size > MAX_SPLIT_FILE_BYTES:
    raise AlfredError(
      path,
      "",
      f"split file of {info.st_size:,} bytes, more than the {MAX_SPLIT_FILE_BYTES:,} allowed",
    )
  try:
    with open(path, "rb") as f:
      raw = f.read()
  except OSError as e:  # a permission or I/O error
    raise AlfredError(path, "", f"split file unreadable ({e.strerror or e})") from None
  try:
    return json.loads(raw.decode("utf-8"))
  except UnicodeDecodeError as e:
    raise AlfredError(
      path, "", f"not a UTF-8 JSON split file ({e.reason} at byte {e.start})"
    ) from None
  except json.JSONDecodeError as e:
    raise AlfredError(
      path, "", f"not a UTF-8 JSON split file ({e.msg} at line {e.lineno} column {e.colno})"
    ) from None
  except RecursionError:
    raise AlfredError(path, "", "not a valid JSON split file (nested too deeply)") from None
  except ValueError as e:  # e.g. an integer literal of more than 4300 digits
    raise AlfredError(
      path, "", f"not a valid JSON split file ({views.printable(str(e))})"
    ) from None


def read_split_file(path: str) -> dict[str, list[tuple[str, int]]]:
  """``{split: [(task, repeat_idx), ...]}`` from an official split file."""
  data = _parse_split_json(path)
  if not isinstance(data, dict):
    raise AlfredError(path, "", "expected an object {split: [entries]}")
  out = {}
  for split, entries in data.items():
    if not isinstance(entries, list):
      raise AlfredError(path, split, "expected a list of {task, repeat_idx} entries")
    parsed = []
    for i, entry in enumerate(entries):
      field = f"{split}[{i}]"
      if not isinstance(entry, dict):
        raise AlfredError(path, field, "expected an object")
      task, repeat = entry.get("task"), entry.get("repeat_idx")
      if not isinstance(task, str) or not task.strip("/"):
        raise AlfredError(
          path, field + ".task", f"expected '<task folder>/<trial>', got {views.shorten(task)}"
        )
      if not isinstance(repeat, int) or isinstance(repeat, bool) or repeat < 0:
        raise AlfredError(
          path, field + ".repeat_idx", f"expected an int >= 0, got {views.shorten(repeat)}"
        )
      parsed.append((task, repeat))
    out[split] = parsed
  return out


# ----------------------------------------------------------------------------- sources


class _Missing:
  """Placeholder for a file that could not be read; carries the reason."""

  def __init__(self, reason: str):
    self.reason = reason


class DirectorySource:
  """Reads ``<root>/<split>/<task>/traj_data.json`` from an unpacked tree."""

  def __init__(self, root: str):
    self.root = _find_layout_root(root)
    self.description = os.path.abspath(root)

  def has_split(self, split: str) -> bool:
    return os.path.isdir(os.path.join(self.root, split))

  def path(self, split: str, task: str) -> str:
    return os.path.join(self.root, split, task, TRAJ_FILE)

  def read(self, split: str, tasks: Sequence[str]) -> Iterator[tuple[str, bytes | _Missing]]:
    for task in tasks:
      yield task, self._read_one(split, task)

  def _read_one(self, split: str, task: str) -> bytes | _Missing:
    # A split-file task must stay inside its split folder: no absolute path, no '..'.
    if os.path.isabs(task) or ".." in task.replace("\\", "/").split("/"):
      return _Missing("task path is absolute or contains '..' (outside the split folder)")
    path = self.path(split, task)
    try:
      info = os.stat(path)
      # Only regular files are opened: a FIFO would block forever, /dev/zero never end.
      if stat.S_ISDIR(info.st_mode):
        return _Missing("is a directory, expected a file")
      if not stat.S_ISREG(info.st_mode):
        return _Missing("not a regular file (FIFO, socket or device)")
      if info.st_size > MAX_FILE_BYTES:
        return _Missing(f"{info.st_size:,} bytes, larger than the {MAX_FILE_BYTES:,} allowed")
      with open(path, "rb") as f:
        return f.read()
    except FileNotFoundError:
      return _Missing(
        "file not found" + (" (dangling symbolic link)" if os.path.islink(path) else "")
      )
    except (OSError, ValueError) as e:  # ValueError: a task name that is not encodable as a path
      return _Missing(f"unreadable ({getattr(e, 'strerror', None) or e})")


def _find_layout_root(root: str) -> str:
  """Accepts ``json_2.1.0`` itself or a folder holding it."""
  if any(os.path.isdir(os.path.join(root, s)) for s in SPLITS):
    return root
  nested = os.path.join(root, "json_2.1.0")
  return nested if os.path.isdir(nested) else root


class ArchiveDamaged(Exception):
  """Raised inside the tar stream: the archive is damaged at ``offset`` (a byte of the tar data)."""

  def __init__(self, offset: int, reason: str):
    super().__init__(reason)
    self.offset, self.reason = offset, reason


class _StrictTarInfo(tarfile.TarInfo):
  """A header that does not parse after the first member is an error, not the end of the archive.

  ``tarfile`` in stream mode (``r|``) returns "no more members" for an invalid header at any
  offset but 0, so a flipped bit in the middle of an archive would silently cut it short.
  Only the end-of-archive marker (a zero block) ends the iteration.
  """

  @classmethod
  def fromtarfile(cls, tarfile_):
    try:
      return super().fromtarfile(tarfile_)
    except tarfile.EOFHeaderError:
      raise
    except tarfile.EmptyHeaderError:
      raise ArchiveDamaged(
        tarfile_.offset, "the data ends without the end-of-archive marker (truncated)"
      ) from None
    except tarfile.TruncatedHeaderError:
      raise ArchiveDamaged(
        tarfile_.offset, "the data ends inside a member header (truncated)"
      ) from None
    except tarfile.HeaderError as e:
      raise ArchiveDamaged(tarfile_.offset, f"bad tar header ({e})") from None


_MAGIC = ((b"\x1f\x8b", "gzip"), (b"\xfd7zXZ\x00", "xz"), (b"BZh", "bzip2"))


class _Ended:
  """A finished decompressor with nothing left over (after zero padding)."""

  eof = True
  unused_data = b""


_ENDED = _Ended()


class _VerifiedStream:
  """The decompressed bytes of a ``.tar.gz`` / ``.tar.xz`` / ``.tar.bz2``, checksums enforced.

  ``tarfile``'s own gzip stream never checks the CRC-32 and ISIZE trailer, and stops reading at
  the end-of-archive marker, before any trailer. Here zlib (gzip, wbits 31) and liblzma / libbz2
  check every stream's trailer (xz: the check of every block and the index), several
  concatenated streams are read in turn, and reading to the end of the file with a stream left
  unfinished is an error (a truncated file).
  """

  CHUNK = 1 << 16  # compressed bytes per read

  def __init__(self, raw, kind: str):
    self._raw, self.kind = raw, kind
    self._buf, self._off = b"", 0  # decompressed bytes not yet delivered: _buf[_off:]
    self.compressed_read = 0  # bytes of the file consumed
    self.position = 0  # decompressed bytes delivered
    self._done = False
    self._new()

  def _new(self) -> None:
    if self.kind == "gzip":
      self._dec = zlib.decompressobj(wbits=31)
    elif self.kind == "xz":
      self._dec = lzma.LZMADecompressor(format=lzma.FORMAT_XZ)
    else:
      self._dec = bz2.BZ2Decompressor()

  def _feed(self, data: bytes) -> bytes:
    try:
      return self._dec.decompress(data)
    except (zlib.error, lzma.LZMAError, OSError, EOFError) as e:
      raise ArchiveDamaged(
        self.position + len(self._buf) - self._off,
        f"corrupt {self.kind} data ({e}) in bytes {self.compressed_read - len(data):,} to "
        f"{self.compressed_read:,} of the compressed file",
      ) from None

  def _raw_read(self) -> bytes:
    data = self._raw.read(self.CHUNK)
    self.compressed_read += len(data)
    return data

  def _fill(self) -> bytes:
    """The next decompressed bytes (b"" at the verified end of the file)."""
    while True:
      if self._dec.eof:  # a stream ended: the file ends, pads with zeros, or a new stream begins
        leftover = self._dec.unused_data or self._raw_read()
        if not leftover:
          self._done = True
          return b""
        if self.kind != "bzip2":  # gzip tools and xz (stream padding) may add zero bytes
          leftover = leftover.lstrip(b"\x00")
        if not leftover:
          self._dec = _ENDED
          continue
        self._new()
        out = self._feed(leftover)
      else:
        data = self._raw_read()
        if not data:
          raise ArchiveDamaged(
            self.position + len(self._buf) - self._off,
            f"the compressed {self.kind} data ends early, after {self.compressed_read:,} bytes "
            "(truncated file)",
          )
        out = self._feed(data)
      if out:
        return out

  def read(self, size: int = -1) -> bytes:
    want = size if size >= 0 else float("inf")
    while len(self._buf) - self._off < want and not self._done:
      more = self._fill()
      self._buf = self._buf[self._off :] + more
      self._off = 0
    end = len(self._buf) if size < 0 else min(len(self._buf), self._off + size)
    out = self._buf[self._off : end]
    self._off = end
    self.position += len(out)
    return out

  def read_to_end(self) -> int | None:
    return _read_to_end(self)


def _read_to_end(stream) -> int | None:
  """Reads (and so verifies) the rest of ``stream``; the offset of its first non-zero byte."""
  first_nonzero = None
  while True:
    start = stream.position
    chunk = stream.read(_VerifiedStream.CHUNK)
    if not chunk:
      return first_nonzero
    stripped = chunk.lstrip(b"\x00")
    if stripped and first_nonzero is None:
      first_nonzero = start + len(chunk) - len(stripped)


class _PlainStream:
  """An uncompressed ``.tar`` read through the same interface as :class:`_VerifiedStream`."""

  kind = "tar"

  def __init__(self, raw):
    self._raw, self.position = raw, 0

  def read(self, size: int = -1) -> bytes:
    out = self._raw.read(size)
    self.position += len(out)
    return out

  def read_to_end(self) -> int | None:
    return _read_to_end(self)


def _open_stream(raw):
  head = raw.read(6)
  raw.seek(0)
  for magic, kind in _MAGIC:
    if head.startswith(magic):
      return _VerifiedStream(raw, kind)
  return _PlainStream(raw)


class TarSource:
  """Streams a tar archive of the layout once, keeping only the wanted files.

  The archive is verified as a whole while it is read: the compression checksums (gzip CRC-32
  and size, xz block checks, bzip2 CRCs), every tar header (a bad one after the first member is
  an error naming its byte offset in the tar data, not a silent end), and the end: only zero
  blocks may follow the end-of-archive marker. A damaged archive is an :class:`AlfredError`
  whatever ``on_error`` says: which of its members the damage changed cannot be known.
  """

  def __init__(self, archive: str):
    self.archive = archive
    self.description = os.path.abspath(archive)
    self._files: dict[tuple[str, str], bytes | _Missing] | None = None

  def _load(self, wanted: set[tuple[str, str]]) -> None:
    files: dict[tuple[str, str], bytes | _Missing] = {}
    splits: set[str] = set()
    stream = None
    try:
      with open(self.archive, "rb") as raw:
        stream = _open_stream(raw)
        with tarfile.open(fileobj=stream, mode="r|", tarinfo=_StrictTarInfo) as tar:
          for member in tar:
            parts = member.name.strip("/").split("/")
            if len(parts) < 4 or parts[-1] != TRAJ_FILE:
              continue
            key = (parts[-4], f"{parts[-3]}/{parts[-2]}")
            splits.add(key[0])  # present even if none of its wanted files is (as a folder would be)
            if key not in wanted:
              continue
            if key in files:  # an appended copy (tar -r) would silently replace the first
              files[key] = _Missing(
                f"more than one member for this file in the archive (again at byte "
                f"{member.offset:,} of the tar data)"
              )
              continue
            if not member.isfile():
              files[key] = _Missing("not a regular file in the archive")
              continue
            if member.size > MAX_FILE_BYTES:
              files[key] = _Missing(
                f"{member.size:,} bytes, larger than the {MAX_FILE_BYTES:,} allowed"
              )
              continue
            handle = tar.extractfile(member)
            files[key] = handle.read() if handle else _Missing("unreadable archive member")
          end = tar.offset  # the end-of-archive marker
          # tarfile's stream holds read-ahead bytes: what it buffered past the marker, then the rest
          buffered = tar.fileobj.buf if hasattr(tar.fileobj, "buf") else b""
          buffered_start = stream.position - len(buffered)
          stripped = buffered.lstrip(b"\x00")
          trailing = buffered_start + len(buffered) - len(stripped) if stripped else None
          later = stream.read_to_end()
          trailing = trailing if trailing is not None else later
          if trailing is not None and trailing >= end + tarfile.BLOCKSIZE:
            raise ArchiveDamaged(
              trailing,
              "data after the end-of-archive marker (a damaged header or a second archive)",
            )
    except ArchiveDamaged as e:
      raise AlfredError(
        self.archive, "", f"damaged archive at byte {e.offset:,} of the tar data: {e.reason}"
      ) from None
    except (tarfile.TarError, OSError, EOFError) as e:
      where = f" (near byte {stream.position:,} of the tar data)" if stream is not None else ""
      raise AlfredError(self.archive, "", f"cannot read the archive{where} ({e})") from None
    self._files = files
    self._splits = splits

  def prepare(self, wanted: set[tuple[str, str]]) -> None:
    if self._files is None:
      self._load(wanted)

  def has_split(self, split: str) -> bool:
    assert self._files is not None, "call prepare() first"
    return split in self._splits

  def path(self, split: str, task: str) -> str:
    return f"{self.archive}!{split}/{task}/{TRAJ_FILE}"

  def read(self, split: str, tasks: Sequence[str]) -> Iterator[tuple[str, bytes | _Missing]]:
    assert self._files is not None, "call prepare() first"
    for task in tasks:
      yield task, self._files.pop((split, task), _Missing("not in the archive"))


def open_source(root: str) -> DirectorySource | TarSource:
  if os.path.isdir(root):
    return DirectorySource(root)
  if not os.path.exists(root):
    raise AlfredError(
      root, "", "ALFRED root not found (expected a json_2.1.0 folder or a .tar.* archive)"
    )
  if root.endswith(".7z"):
    raise AlfredError(
      root, "", "7z archives are not streamed: unpack with `7z x` and pass the folder"
    )
  try:
    with open(root, "rb") as f:
      head = f.read(6)
  except OSError as e:
    raise AlfredError(root, "", f"unreadable ({e.strerror or e})") from None
  # A compressed file is checked as it is read (a damaged one is named there, with the offset);
  # an uncompressed one must start with a tar header.
  if not any(head.startswith(magic) for magic, _ in _MAGIC) and not tarfile.is_tarfile(root):
    raise AlfredError(
      root, "", "not a folder and not a tar archive (.tar, .tar.gz, .tar.xz, .tar.bz2)"
    )
  return TarSource(root)


# ----------------------------------------------------------------------------- parsing


def parse_trajectory(raw: bytes) -> Trajectory:
  """Parses ``traj_data.json`` bytes; raises :class:`views.FieldError`."""
  try:
    text = raw.decode("utf-8")
  except UnicodeDecodeError as e:
    raise views.FieldError("", f"not UTF-8 ({e.reason} at byte {e.start})") from None
  try:
    data = json.loads(text)
  except json.JSONDecodeError as e:
    raise views.FieldError(
      "", f"not valid JSON ({e.msg} at line {e.lineno} column {e.colno})"
    ) from None
  except RecursionError:
    raise views.FieldError("", "not valid JSON (nested too deeply)") from None
  except ValueError as e:  # e.g. an integer literal of more than 4300 digits
    raise views.FieldError("", f"not valid JSON ({e})") from None
  if not isinstance(data, dict):
    raise views.FieldError("", f"expected a JSON object, got {type(data).__name__}")
  req = views._require
  plan = req(data, "plan", dict, "plan")
  pddl = views.pddl_steps(req(plan, "high_pddl", list, "plan.high_pddl"))
  actions = views.action_steps(req(plan, "low_actions", list, "plan.low_actions"))
  images = req(data, "images", list, "images")
  frames = views.frame_indices(images, len(actions))
  scene = req(req(data, "scene", dict, "scene"), "scene_num", int, "scene.scene_num")
  check_int32(scene, "scene.scene_num")
  anns = req(
    req(data, "turk_annotations", dict, "turk_annotations"), "anns", list, "turk_annotations.anns"
  )
  annotations = []
  for i, ann in enumerate(anns):
    where = f"turk_annotations.anns[{i}]"
    desc = req(ann, "task_desc", str, where + ".task_desc")
    highs = req(ann, "high_descs", list, where + ".high_descs")
    if not all(isinstance(h, str) for h in highs):
      raise views.FieldError(where + ".high_descs", "expected a list of strings")
    annotations.append((desc, tuple(highs)))
  task_type = req(data, "task_type", str, "task_type")
  for field, text in (
    ("task_type", task_type),
    ("plan.high_pddl", views.pddl_text(pddl)),
    ("plan.low_actions", views.actions_text(actions)),
  ):
    _check_text(text, field, max_chars=None)
  return Trajectory(
    task_type=task_type,
    scene=scene,
    pddl_steps=pddl,
    action_steps=actions,
    frame_indices=frames,
    num_images=len(images),
    pddl_params=req(data, "pddl_params", dict, "pddl_params"),
    annotations=tuple(annotations),
  )


def check_int32(value: int, field: str) -> None:
  """The shards store integers as int32: a value outside that range is rejected, never wrapped."""
  if not INT32_RANGE[0] <= value <= INT32_RANGE[1]:
    raise views.FieldError(
      field, f"{views.shorten(value)} is outside the int32 range the shards store it in"
    )


def _check_text(text: str, field: str, max_chars: int | None = MAX_TEXT_CHARS) -> None:
  """Rejects a text that the shards cannot store (a lone surrogate, e.g. JSON ``"\\ud800"``) or
  that is implausibly long for an annotation (see ``MAX_TEXT_CHARS``)."""
  if max_chars is not None and len(text) > max_chars:
    raise views.FieldError(field, f"{len(text):,} characters, more than the {max_chars:,} allowed")
  try:
    text.encode("utf-8")
  except UnicodeEncodeError as e:
    raise views.FieldError(
      field, f"not encodable as UTF-8 ({e.reason}: {text[e.start]!r} at character {e.start})"
    ) from None


def make_example(traj: Trajectory, split: str, task: str, repeat_idx: int) -> Example:
  """The example of annotation ``repeat_idx``; raises :class:`views.FieldError`."""
  if repeat_idx >= len(traj.annotations):
    raise views.FieldError(
      "turk_annotations.anns",
      f"repeat_idx {repeat_idx} but only {len(traj.annotations)} annotation(s)",
    )
  desc, highs = traj.annotations[repeat_idx]
  where = f"turk_annotations.anns[{repeat_idx}]"
  summary = views.normalize_text(desc)
  if not summary:
    raise views.FieldError(where + ".task_desc", "empty")
  _check_text(summary, where + ".task_desc")
  high_descs = tuple(views.normalize_text(h) for h in highs)
  if not high_descs or not all(high_descs):
    raise views.FieldError(where + ".high_descs", "empty or holds an empty instruction")
  for j, high in enumerate(high_descs):
    _check_text(high, f"{where}.high_descs[{j}]")
  return Example(
    split=split,
    task=task,
    repeat_idx=repeat_idx,
    task_type=traj.task_type,
    scene=traj.scene,
    summary=summary,
    instructions=" ".join(high_descs),
    high_descs=high_descs,
    pddl=views.pddl_text(traj.pddl_steps),
    actions=views.actions_text(traj.action_steps),
    actions_compact=views.actions_compact_text(traj.action_steps),
    pddl_params=traj.pddl_params,
    frame_indices=traj.frame_indices,
    num_images=traj.num_images,
    num_low_actions=len(traj.action_steps),
  )


# ----------------------------------------------------------------------------- splits


@dataclasses.dataclass
class SplitResult:
  split: str
  examples: list[Example]
  rejected: list[Rejected]
  pddl_keys: dict[str, tuple]  # task -> dedup key, for every parsed trajectory
  entries: int
  paths: dict[str, str] = dataclasses.field(
    default_factory=dict
  )  # task -> the file it was read from

  def reject_examples(self, bad: Sequence[tuple[Example, str, str]]) -> None:
    """Moves examples found unusable after loading (``(example, field, reason)``) to ``rejected``."""
    ids = {id(e) for e, _, _ in bad}
    self.examples = [e for e in self.examples if id(e) not in ids]
    for e, field, reason in bad:
      path = self.paths.get(e.task, e.task)
      self.rejected.append(Rejected(path, reason, field, self.split, e.task, e.repeat_idx))

  @property
  def trajectories(self) -> int:
    return len({e.task for e in self.examples})

  def counts(self) -> dict[str, Any]:
    kept = [e for e in self.examples if not e.pddl_in_train]
    return {
      "entries": self.entries,
      "trajectories": self.trajectories,
      "examples": len(self.examples),
      "dedup_trajectories": len({e.task for e in kept}),
      "dedup_examples": len(kept),
      "rejected_count": len(self.rejected),
      "rejected": [r.to_json() for r in self.rejected],
    }


def load_split(
  source,
  split: str,
  entries: Sequence[tuple[str, int]],
  *,
  on_error: str = "skip",
  hasher=None,
  progress=None,
) -> SplitResult:
  """Parses every trajectory of ``entries`` once and makes one example per entry.

  ``on_error='fail'`` raises :class:`AlfredError` at the first bad input;
  ``'skip'`` records it in ``rejected`` and continues.
  """
  if on_error not in ("skip", "fail"):
    raise ValueError(f"on_error must be 'skip' or 'fail', got {on_error!r}")
  by_task: dict[str, list[int]] = {}
  duplicates = []  # a repeated (task, repeat_idx) entry would give two examples with one id
  for task, repeat in entries:
    if repeat in by_task.get(task, ()):
      duplicates.append((task, repeat))
    else:
      by_task.setdefault(task, []).append(repeat)
  result = SplitResult(split, [], [], {}, len(entries))

  def reject(task, repeats, field, reason):
    path = source.path(split, task)
    if on_error == "fail":
      raise AlfredError(path, field, reason)
    for repeat in repeats:
      result.rejected.append(Rejected(path, reason, field, split, task, repeat))

  for task, repeat in duplicates:
    reject(
      task,
      [repeat],
      "repeat_idx",
      f"split-file entry (task, repeat_idx {repeat}) listed more than once",
    )

  for task, raw in source.read(split, list(by_task)):
    repeats = by_task[task]
    if progress is not None:
      progress.update(1)
    if isinstance(raw, _Missing):
      reject(task, repeats, "", raw.reason)
      continue
    if hasher is not None:
      hasher.update(task.encode())
      hasher.update(hashlib.sha256(raw).digest())
    try:
      traj = parse_trajectory(raw)
    except views.FieldError as e:
      reject(task, repeats, e.field, e.reason)
      continue
    except Exception as e:  # one bad file never costs the run (isolated, reported)
      reject(task, repeats, "", unexpected_reason(e))
      continue
    result.pddl_keys[task] = traj.pddl_steps
    result.paths[task] = source.path(split, task)
    for repeat in repeats:
      try:
        result.examples.append(make_example(traj, split, task, repeat))
      except views.FieldError as e:
        reject(task, [repeat], e.field, e.reason)
      except Exception as e:  # as above, for one annotation
        reject(task, [repeat], "", unexpected_reason(e))
  return result


def unexpected_reason(error: BaseException) -> str:
  """The reason recorded for an exception that no check foresaw (type and message, shortened)."""
  return f"unexpected {type(error).__name__}: {views.printable(str(error))}"


def mark_train_overlap(result: SplitResult, train_keys: set[tuple]) -> SplitResult:
  """Flags the validation examples whose PDDL sequence also occurs in train."""
  result.examples = [
    dataclasses.replace(e, pddl_in_train=result.pddl_keys[e.task] in train_keys)
    for e in result.examples
  ]
  return result


def load_alfred(
  root: str,
  split_file: str,
  splits: Sequence[str] = SPLITS,
  *,
  on_error: str = "skip",
  progress_factory=None,
) -> tuple[dict[str, SplitResult], dict]:
  """Loads every requested split that is present; returns results and provenance.

  Splits with no folder at all under ``root`` (e.g. ``valid_unseen`` when only
  train + valid_seen are downloaded) are reported as absent, not rejected.
  Validation splits are flagged against train (the paper's dedup), so train
  is always read when a validation split is requested.
  """
  entries = read_split_file(split_file)
  unknown = [s for s in splits if s not in entries]
  if unknown:
    raise AlfredError(
      split_file, unknown[0], f"split not in the split file (has {sorted(entries)})"
    )
  wanted_splits = list(
    dict.fromkeys((["train"] if any(s != "train" for s in splits) else []) + list(splits))
  )
  source = open_source(root)
  if isinstance(source, TarSource):
    source.prepare({(s, t) for s in wanted_splits for t, _ in entries[s]})
  hasher = hashlib.sha256()
  with open(split_file, "rb") as f:
    hasher.update(hashlib.sha256(f.read()).digest())
  results: dict[str, SplitResult] = {}
  absent = []
  for split in wanted_splits:
    if not source.has_split(split):
      absent.append(split)
      continue
    tasks = {t for t, _ in entries[split]}
    bar = progress_factory(total=len(tasks), desc=split) if progress_factory else None
    results[split] = load_split(
      source, split, entries[split], on_error=on_error, hasher=hasher, progress=bar
    )
    if bar is not None:
      bar.close()
  if "train" in results:
    train_keys = set(results["train"].pddl_keys.values())
    for split, result in results.items():
      if split != "train":
        mark_train_overlap(result, train_keys)
  elif any(s != "train" for s in results):
    raise AlfredError(
      root, "train", "the train split is needed for the validation dedup but is absent"
    )
  provenance = {
    "source": source.description,
    "split_file": os.path.abspath(split_file),
    "inputs_sha256": hasher.hexdigest(),
    "absent_splits": absent,
  }
  return {s: r for s, r in results.items() if s in splits}, provenance


def example_from_json_bytes(
  raw: bytes,
  *,
  split: str = "predict",
  task: str = "input/trajectory",
  repeat_idx: int = 0,
  path: str = "<bytes>",
) -> Example:
  """One example from a single ``traj_data.json`` (``main --mode=predict``)."""
  try:
    traj = parse_trajectory(raw)
    if not traj.annotations:  # a robot log has no human annotation: views only
      traj = dataclasses.replace(traj, annotations=(("(none)", ("(none)",)),))
    return make_example(traj, split, task, min(repeat_idx, len(traj.annotations) - 1))
  except views.FieldError as e:
    raise AlfredError(path, e.field, e.reason) from None
