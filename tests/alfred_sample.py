"""A small sample of the real ALFRED archive for tests: a folder in the official layout + split file."""

from __future__ import annotations

import json
import os
import subprocess
import tarfile


def small_alfred_sample(
  archive: str,
  split_file: str,
  out_dir: str,
  counts=(("train", 40), ("valid_seen", 15)),
  extra: tuple[tuple[str, str], ...] = (),
):
  """Extracts the first trajectories of each split that the split file lists, plus the ``extra``
  ``(split, task)`` ones (archive order, GNU tar); writes a matching split file with only
  their entries. Returns ``(alfred_root, split_file)``."""
  with open(split_file) as f:
    entries = json.load(f)
  wanted = dict(counts)
  listed = {s: {e["task"] for e in entries[s]} for s in wanted}
  chosen: dict[str, list[str]] = {s: [] for s in wanted}
  missing_extra = set(extra)
  # GNU tar lists (and later extracts) the 1.3 GB archive in seconds; Python's tarfile, reading
  # every member header in Python, took ~40 s for the same pass.
  names = subprocess.run(
    ["tar", "-tJf", archive], check=True, capture_output=True, text=True
  ).stdout.split("\n")
  members = []
  for name in names:
    parts = name.split("/")  # json_2.1.0/<split>/<task folder>/<trial>/traj_data.json
    if len(parts) != 5 or parts[-1] != "traj_data.json":
      continue
    split, task = parts[1], "/".join(parts[2:4])
    if (split, task) in missing_extra:
      missing_extra.discard((split, task))
    elif not (split in wanted and len(chosen[split]) < wanted[split] and task in listed[split]):
      continue
    chosen.setdefault(split, []).append(task)
    members.append(name)
    if not missing_extra and all(len(chosen[s]) >= wanted[s] for s in wanted):
      break
  os.makedirs(out_dir, exist_ok=True)
  subprocess.run(
    [
      "tar",
      "-xJf",
      archive,
      "-C",
      out_dir,
      "--no-same-owner",
      "--no-same-permissions",
      "--",
      *members,
    ],
    check=True,
  )
  assert not missing_extra, missing_extra
  assert all(len(chosen[s]) >= wanted[s] for s in wanted), {s: len(v) for s, v in chosen.items()}
  reduced = {s: [e for e in entries[s] if e["task"] in set(chosen.get(s, ()))] for s in entries}
  reduced_path = os.path.join(out_dir, "split_sample.json")
  with open(reduced_path, "w") as f:
    json.dump(reduced, f)
  return os.path.join(out_dir, "json_2.1.0"), reduced_path


def pack(folder: str, out_path: str) -> str:
  """``folder`` as a ``.tar.xz`` whose top-level entry is the folder's own name."""
  with tarfile.open(out_path, "w:xz", preset=0) as tar:
    tar.add(folder, arcname=os.path.basename(folder.rstrip("/")))
  return out_path


def first_listed_trajectories(archive: str, split_file: str, count: int, split: str = "train"):
  """``[(task, raw traj_data.json bytes)]`` of the first ``count`` trajectories of ``split`` in
  the archive that the split file lists (archive order)."""
  with open(split_file) as f:
    listed = {e["task"] for e in json.load(f)[split]}
  out = []
  with tarfile.open(archive, "r|xz") as tar:
    for member in tar:
      parts = member.name.split("/")  # json_2.1.0/<split>/<task folder>/<trial>/traj_data.json
      if (
        len(parts) == 5 and parts[1] == split and parts[-1] == "traj_data.json" and member.isfile()
      ):
        task = "/".join(parts[2:4])
        if task in listed:
          out.append((task, tar.extractfile(member).read()))
          if len(out) == count:
            break
  return out
