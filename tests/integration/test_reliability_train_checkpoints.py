"""Reliability of training II (issue #20): damaged checkpoints are found, named and skipped.

A tiny T5 (tests/integration/reliability_worker.py's config) trains ``NUM_STEPS`` steps in
process with a checkpoint every 2 steps, all kept (``[2, 4, 6, 8]``). Each case damages a copy
of that workdir the way a flaky disk, a bad copy or a hand edit would, in step 8's files, and
restores it as eval / predict / export do (nothing moved): a damaged step is reported with its
step and file and the newest step that verifies (6) is restored, said in one line; a harmless
change restores 8. Then end to end: training resumed over a bit-rotted newest checkpoint goes
on from the one before it and ends bitwise equal to the uninterrupted run; the NaN guard names
only a checkpoint that verifies; a run whose every checkpoint is damaged is refused; init_from
and load_for_inference fall back the same way; the read-only modes on a folder that does not
exist say so in one line and create nothing.
"""

from __future__ import annotations

import contextlib
import glob
import io
import json
import os
import random
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest
import reliability_worker as worker
import support

from alfsum_jax import checkpointing, experiment, train

REPO_ROOT = str(support.REPO_ROOT)
NUM_STEPS = 8


# ----------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def trained(synthetic_data, tmp_path_factory):
  """The uninterrupted run: checkpoints 2, 4, 6, 8, and the abstract state to restore into."""
  root = tmp_path_factory.mktemp("checkpoint_integrity")
  config_path = worker.write_config(
    str(root / "config.py"), REPO_ROOT, synthetic_data.data_dir, num_train_steps=NUM_STEPS,
    checkpoint_every=2, keep_checkpoints=4, log_every=4,
  )  # fmt: skip
  config = worker.load_config(config_path)
  workdir = root / "run"
  with contextlib.redirect_stdout(io.StringIO()):
    train.train_and_evaluate(config, str(workdir))
  exp = experiment.build(config)
  tx, _ = exp.optimizer()
  _, abstract, shardings = exp.state_setup(tx, jax.random.PRNGKey(0))
  target = checkpointing.abstract_like(abstract, shardings)
  assert steps_of(workdir) == [2, 4, 6, 8]
  return {"config": config, "config_path": config_path, "workdir": workdir, "target": target}


def steps_of(workdir) -> list[int]:
  folder = os.path.join(str(workdir), "checkpoints")
  return sorted(int(n) for n in os.listdir(folder) if n.isdigit())


def copy_run(trained, tmp_path, name="run"):
  workdir = tmp_path / name
  shutil.copytree(trained["workdir"], workdir)
  return workdir


def restore(trained, workdir, **kwargs):
  manager = checkpointing.make_manager(str(workdir), async_save=False, create=False)
  step, state, data = checkpointing.restore(manager, trained["target"], **kwargs)
  return step, jax.device_get(state), data


def tree_listing(workdir) -> list[tuple[str, int]]:
  return sorted(
    (os.path.relpath(p, workdir), os.path.getsize(p) if os.path.isfile(p) else -1)
    for p in glob.glob(f"{workdir}/**", recursive=True)
  )


def biggest_array_file(step_dir) -> str:
  return max(glob.glob(f"{step_dir}/state/ocdbt.process_0/d/*"), key=os.path.getsize)


def rot_array(step_dir, prefix: str = "") -> None:
  """64 bytes of bit rot inside the bytes of the largest array named ``prefix...`` (the OCDBT
  tree says where; the arrays' order in a data file changes from run to run)."""
  state_dir = os.path.join(str(step_dir), "state")
  refs = checkpointing._ocdbt_files(state_dir)
  rel, offset, length = max(
    (ref for name, entries in refs.items() if name and name.startswith(prefix) for ref in entries),
    key=lambda ref: ref[2],
  )
  with open(os.path.join(state_dir, rel), "r+b") as f:
    f.seek(offset + length // 2)
    chunk = f.read(64)
    f.seek(offset + length // 2)
    f.write(bytes(b ^ 0x5A for b in chunk))


def bit_rot(path, count: int = 64) -> None:
  """``count`` bytes in the middle of a file flipped (the size stays the same)."""
  data = bytearray(open(path, "rb").read())
  rng = random.Random(path)
  start = len(data) // 2
  for i in range(start, min(start + count, len(data))):
    data[i] ^= rng.randrange(1, 256)
  open(path, "wb").write(bytes(data))


def truncate(path) -> None:
  with open(path, "r+b") as f:
    f.truncate(os.path.getsize(path) // 2)


def write(path, text: str) -> None:
  with open(path, "w") as f:
    f.write(text)


def assert_bitwise_equal(a, b, what: str) -> None:
  leaves_a, tree_a = jax.tree.flatten(a)
  leaves_b, tree_b = jax.tree.flatten(b)
  assert tree_a == tree_b, what
  unequal = [i for i, (x, y) in enumerate(zip(leaves_a, leaves_b)) if not np.array_equal(x, y)]
  assert not unequal, f"{what}: {len(unequal)} of {len(leaves_a)} arrays differ"


# ----------------------------------------------------------------------------- the damage matrix

# name -> (damage of checkpoints/<8> (a function of the step folder), restored step, what the
# report names: the file, then the reason)
DAMAGES = {
  "bit rot in an array file (64 bytes, same size)": (
    rot_array, 6, ("state/ocdbt.process_0/d/", "(corrupted)")),
  "truncated array file": (
    lambda d: truncate(biggest_array_file(d)), 6, ("state/ocdbt.process_0/d/", ": truncated to ")),
  "missing array file": (
    lambda d: os.remove(biggest_array_file(d)), 6, ("state/ocdbt.process_0/d/", ": missing (it holds ")),
  "missing state item": (
    lambda d: shutil.rmtree(f"{d}/state"), 6, ("checkpoints/8:", "no state/ item")),
  "missing data item": (
    lambda d: shutil.rmtree(f"{d}/data"), 6, ("checkpoints/8:", "no data/ item")),
  "garbage state/_METADATA": (
    lambda d: write(f"{d}/state/_METADATA", "garbage{"), 6, ("checkpoints/8/state/_METADATA", "not valid JSON")),
  "garbage array metadata": (
    lambda d: write(f"{d}/state/array_metadatas/process_0", "\x00" * 40), 6,
    ("checkpoints/8/state/array_metadatas/process_0", "not valid JSON")),
  "garbage data iterator JSON": (
    lambda d: write(f"{d}/data/metadata", '{"next_index": '), 6, ("checkpoints/8/data/metadata", "not valid JSON")),
  "data iterator state edited (valid JSON)": (
    lambda d: write(f"{d}/data/metadata", json.dumps({"next_index": 3})), 6,
    ("checkpoints/8/data", "iterator state does not match its checksum")),
  "garbage checksums JSON": (
    lambda d: write(f"{d}/checksums/metadata", "[1, 2"), 6, ("checkpoints/8/checksums/metadata", "not valid JSON")),
  "checksums of another step": (
    lambda d: shutil.copyfile(f"{d}/../6/checksums/metadata", f"{d}/checksums/metadata"), 6,
    ("checkpoints/8/checksums", "step 6, expected 'alfsum-checksums-v1' step 8")),
  "garbage OCDBT manifest": (
    lambda d: write(f"{d}/state/manifest.ocdbt", "garbage"), 6, ("checkpoints/8/state/manifest.ocdbt", "unreadable")),
  "bit rot in the OCDBT b-tree node": (
    lambda d: bit_rot(glob.glob(f"{d}/state/d/*")[0], 16), 6, ("checkpoints/8/state/d/", "unreadable")),
  "an empty stray step folder 9": (
    lambda d: os.makedirs(f"{d}/../9"), 8, ("checkpoints/9:", "no state/ item")),
  # harmless: orbax does not need these files to restore, and the arrays verify
  "garbage _CHECKPOINT_METADATA": (lambda d: write(f"{d}/_CHECKPOINT_METADATA", "garbage{"), 8, None),
  "garbage per-process OCDBT manifest": (
    lambda d: write(f"{d}/state/ocdbt.process_0/manifest.ocdbt", "garbage"), 8, None),
  "a stray file beside the steps": (lambda d: write(f"{d}/../notes.txt", "hello"), 8, None),
}  # fmt: skip


@pytest.mark.parametrize("case", list(DAMAGES))
def test_a_damaged_checkpoint_is_named_and_the_newest_good_one_restored(
  trained, tmp_path, capsys, case
):
  damage, expected_step, named = DAMAGES[case]
  workdir = copy_run(trained, tmp_path)
  damage(str(workdir / "checkpoints" / "8"))
  before = tree_listing(workdir)
  capsys.readouterr()
  step, state, data = restore(trained, workdir)
  err = capsys.readouterr().err
  assert step == expected_step == int(state.step)
  _, reference, reference_data = restore(trained, trained["workdir"], step=expected_step)
  assert_bitwise_equal(state, reference, f"{case}: restored state")
  assert data == reference_data
  assert tree_listing(workdir) == before, "restoring read-only moved or wrote something"
  if named is None:
    assert "fails verification" not in err, err
    outcome = "kept (restored step 8, verified)"
  else:
    failed = 9 if expected_step == 8 else 8
    [report] = [line for line in err.splitlines() if "fails verification" in line]
    file, reason = named
    assert report.startswith(f"warning: checkpoint step {failed} fails verification: "), report
    assert file in report and reason in report, report
    fallback = f"restored checkpoint step {expected_step}, the newest that verifies (not {failed})"
    assert fallback in err, err
    outcome = f"rejected: {report.split(': ', 2)[2][:150]}"
  print(f"\n{case}: {outcome}")


def test_a_checkpoint_without_checksums_is_restored_with_a_warning(trained, tmp_path, capsys):
  workdir = copy_run(trained, tmp_path)
  shutil.rmtree(workdir / "checkpoints" / "8" / "checksums")  # as runs before issue #20 saved it
  capsys.readouterr()
  step, _, _ = restore(trained, workdir)
  err = capsys.readouterr().err
  assert step == 8
  assert "checkpoint step 8 has no checksums (saved before they were written): restored " \
    "unverified" in err, err  # fmt: skip


def test_an_explicit_step_that_fails_is_an_error_not_a_fallback(trained, tmp_path):
  workdir = copy_run(trained, tmp_path)
  rot_array(workdir / "checkpoints" / "8")
  with pytest.raises(checkpointing.CheckpointError, match=r"\(corrupted\)"):
    restore(trained, workdir, step=8)


# ----------------------------------------------------------------------------- end to end


def _train(config, workdir, **patches) -> str:
  out = io.StringIO()
  with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out):
    for name, value in patches.items():
      owner, _, attr = name.rpartition(".")
      mp.setattr(getattr(train, owner), attr, value)
    train.train_and_evaluate(config, str(workdir))
  return out.getvalue()


def test_resume_over_a_bit_rotted_newest_checkpoint_is_bitwise_the_uninterrupted_run(
  trained, tmp_path, capsys
):
  """A run stopped after step 6 whose step 6 then rots: the restart resumes at 4, moves 6 aside
  (orbax would never save a step below it), and ends at 8 exactly as the uninterrupted run."""
  workdir = copy_run(trained, tmp_path)
  shutil.rmtree(workdir / "checkpoints" / "8")
  rot_array(workdir / "checkpoints" / "6")
  capsys.readouterr()
  out = _train(trained["config"], workdir)
  err = capsys.readouterr().err
  assert f"resumed {workdir} at step 4" in out, out
  assert "warning: checkpoint step 6 fails verification: checkpoints/6/state/ocdbt" in err, err
  damaged = workdir / checkpointing.DAMAGED
  assert f"restored checkpoint step 4, the newest that verifies (not 6; moved to {damaged})" in err
  assert sorted(os.listdir(damaged)) == ["6"] and steps_of(workdir) == [2, 4, 6, 8]
  step, state, data = restore(trained, workdir)
  _, reference, reference_data = restore(trained, trained["workdir"])
  assert step == NUM_STEPS
  assert_bitwise_equal(state, reference, "state after resuming over a rotted checkpoint")
  assert data == reference_data
  print("\nbit-rotted step 6: resumed at 4, step 6 moved aside, step 8 bitwise the uninterrupted")


def test_the_nan_guard_names_only_a_checkpoint_that_verifies(trained, tmp_path):
  """Step 6 is saved, then rots on disk; NaN at step 7, found at the step-8 log: the guard reads
  the checkpoints back and names step 4, not the last one it wrote."""
  config = worker.load_config(trained["config_path"])
  config.async_checkpoints = False  # step 6 is on disk when step 7 starts
  workdir = tmp_path / "nan"
  handed_over = train.sharding.global_batch
  calls = [0]

  def rot_then_poison(local, mesh):
    calls[0] += 1
    if calls[0] == 7:
      rot_array(workdir / "checkpoints" / "6")
      local = dict(local, decoder_loss_weights=np.full_like(local["decoder_loss_weights"], np.nan))
    return handed_over(local, mesh)

  with pytest.raises(train.NonFiniteLossError) as info:
    _train(config, workdir, **{"sharding.global_batch": rot_then_poison})
  message = str(info.value)
  assert "at step 7" in message, message
  assert "The last good checkpoint is step 4 (verified, in " in message, message
  assert steps_of(workdir) == [2, 4, 6]  # the guard reads, it moves nothing


def test_a_run_whose_every_checkpoint_is_damaged_is_refused(trained, tmp_path, capsys):
  workdir = copy_run(trained, tmp_path)
  for step in (2, 4, 6, 8):
    truncate(biggest_array_file(workdir / "checkpoints" / str(step)))
  before = tree_listing(workdir)
  with pytest.raises(checkpointing.CheckpointError) as info:
    _train(trained["config"], workdir)
  assert str(info.value).startswith(f"{workdir / 'checkpoints'}: no checkpoint verifies (step 8: ")
  assert "step 2: checkpoints/2/state/ocdbt.process_0/d/" in str(info.value)
  assert not (workdir / checkpointing.DAMAGED).exists()
  after = [e for e in tree_listing(workdir) if e[0] != train.LOCK_FILE]
  assert after == [e for e in before if e[0] != train.LOCK_FILE], "a refused run wrote something"


def test_init_from_and_inference_fall_back_to_the_newest_good_checkpoint(trained, tmp_path, capsys):
  workdir = copy_run(trained, tmp_path)
  rot_array(workdir / "checkpoints" / "8", "params.")
  before = tree_listing(workdir)
  capsys.readouterr()
  params = checkpointing.restore_params(str(workdir), trained["target"].params)
  err = capsys.readouterr().err
  assert f"init_from {workdir} checkpoint step 8 fails verification" in err, err
  _, reference, _ = restore(trained, trained["workdir"], step=6)
  assert_bitwise_equal(jax.device_get(params), reference.params, "init_from params")
  _, variables, step = experiment.load_for_inference(trained["config"], str(workdir))
  assert step == 6 and "restored checkpoint step 6" in capsys.readouterr().err
  assert_bitwise_equal(jax.device_get(variables["params"]), reference.params, "eval params")
  assert tree_listing(workdir) == before


def _main(*args, cwd):
  return subprocess.run(
    [sys.executable, "-m", "alfsum_jax.main", *args],
    cwd=cwd, env=support.subprocess_env(JAX_PLATFORMS="cpu"), capture_output=True, text=True,
    timeout=300, check=False,
  )  # fmt: skip


def test_read_only_modes_on_a_missing_or_damaged_run_say_so_and_create_nothing(trained, tmp_path):
  damaged = copy_run(trained, tmp_path, "damaged")
  for step in (2, 4, 6, 8):
    shutil.rmtree(damaged / "checkpoints" / str(step) / "state")
  elsewhere = tmp_path / "elsewhere"
  elsewhere.mkdir()
  before = tree_listing(tmp_path)
  missing = tmp_path / "no_run"
  cases = [
    ("eval", missing, f"--mode=eval: {missing}: no such folder (is it a trained run?)"),
    ("predict", missing, f"--mode=predict: {missing}: no such folder (is it a trained run?)"),
    ("export", missing, f"--mode=export: {missing}: no such folder (is it a trained run?)"),
    ("eval", damaged, f"--mode=eval: {damaged / 'checkpoints'}: no checkpoint verifies (step 8: "),
  ]
  for mode, workdir, expected in cases:
    proc = _main(
      f"--mode={mode}", "--config", trained["config_path"], "--workdir", str(workdir),
      "--config.predict_input=GotoLocation desk", f"--config.export_dir={tmp_path / 'export'}",
      cwd=str(elsewhere),
    )  # fmt: skip
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode == 1 and last.startswith(expected), (mode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr
  assert tree_listing(tmp_path) == before, "a read-only mode created something"
