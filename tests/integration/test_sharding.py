"""One CPU device against eight fake ones (data parallel and FSDP): the same training.

The fake-device flag (``--xla_force_host_platform_device_count``) must be set
before JAX initialises, so the runs are this file as a script in subprocesses:

    XLA_FLAGS=--xla_force_host_platform_device_count=8 python tests/integration/test_sharding.py --meshes 8x1,4x2

No matmul-precision flag is set: CPU float32 dots are float32; the 1e-5 slack
is for the different summation order of the cross-device reductions.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time

from absl import app, flags
import jax
import numpy as np
import support

from alfsum_jax import optim, sharding, steps
from alfsum_jax.models import t5

STEPS = 5  # train steps compared across device counts
GLOBAL_BATCH = 16
VOCAB = 512  # the embedding is big enough (512 x 64) to be FSDP-sharded
TOL = 1e-5


def tiny_t5_config(dropout_rate: float = 0.1, vocab_size: int = VOCAB):
  """``configs/t5.py:smoke``'s T5 (the 'tiny' size), with d_ff 256 so that the MLP kernels
  (64 x 256 = 2**14 entries) are large enough for ``sharding.param_spec`` to shard them too."""
  return t5.T5Config.from_size("tiny", vocab_size=vocab_size, dropout_rate=dropout_rate, d_ff=256)


def run_sharded_steps(mesh_data: int, mesh_fsdp: int, num_steps: int = STEPS) -> dict:
  """``num_steps`` train steps of the tiny T5 on a (data, fsdp) mesh, jitted as train.py does."""
  # Gated GELU, not ReLU: with a kinked activation a pre-activation within
  # rounding of 0 can flip between reduction orders, and Adam turns that flip
  # into a full-size update difference within a few steps (measured: 1e-4 in
  # an MLP kernel after 3 steps, 4e-4 relative in the grad norm after 5), which
  # would hide the rounding-level agreement this comparison is about.
  module = t5.T5(dataclasses.replace(tiny_t5_config(), feed_forward_proj="gated-gelu"))
  tx, lr_fn = optim.make_optimizer(support.optimizer_config(warmup_steps=2, learning_rate=3e-3), 20)
  mesh = sharding.make_mesh(mesh_data, mesh_fsdp, devices=jax.devices()[: mesh_data * mesh_fsdp])
  batches = support.make_batches(num_steps)
  rng = jax.random.PRNGKey(0)

  def init_fn(rng):
    return steps.init_state(module, tx, batches[0], rng)

  abstract = jax.eval_shape(init_fn, rng)
  state_shardings = sharding.state_shardings(abstract, mesh)
  batch_sharding, repl = sharding.batch_sharding(mesh), sharding.replicated(mesh)
  state = jax.jit(init_fn, out_shardings=state_shardings)(rng)
  train_step = jax.jit(
    steps.make_train_step(module, tx, learning_rate_fn=lr_fn),
    in_shardings=(state_shardings, batch_sharding, repl),
    out_shardings=(state_shardings, repl),
    donate_argnums=0,
  )
  sharded_leaves = [
    jax.tree_util.keystr(path)
    for path, s in jax.tree_util.tree_leaves_with_path(state_shardings.params)
    if "fsdp" in tuple(s.spec)
  ]
  losses, grad_norms = [], []
  for batch in batches:
    state, metrics = train_step(state, sharding.global_batch(batch, mesh), jax.random.PRNGKey(1))
    metrics = jax.device_get(metrics)
    losses.append(float(metrics["loss"]))
    grad_norms.append(float(metrics["grad_norm"]))
  embedding = state.params["shared"]["embedding"]
  return {
    "mesh": {"data": mesh_data, "fsdp": mesh_fsdp},
    "devices": len(mesh.devices.flat),
    "losses": losses,
    "grad_norms": grad_norms,
    "sharded_param_leaves": sharded_leaves,
    "embedding_devices": len(embedding.sharding.device_set),
    "embedding_shard_shape": list(embedding.addressable_shards[0].data.shape),
    "param_abs_sum": float(
      sum(np.abs(np.asarray(x, np.float64)).sum() for x in jax.tree.leaves(state.params))
    ),
  }


# ---- 1 device vs 8 fake CPU devices (data parallel and FSDP)


def _start_helper(device_count: int, meshes: str) -> subprocess.Popen:
  flags_ = os.environ.get("ALFSUM_TEST_XLA_FLAGS", "")
  env = support.subprocess_env(
    JAX_PLATFORMS="cpu",
    XLA_FLAGS=f"{flags_} --xla_force_host_platform_device_count={device_count}",
  )
  return subprocess.Popen(
    [sys.executable, os.path.abspath(__file__), "--meshes", meshes],
    env=env,
    cwd=support.REPO_ROOT,
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )


def _helper_result(proc: subprocess.Popen, device_count: int) -> dict:
  stdout, stderr = proc.communicate(timeout=900)
  assert proc.returncode == 0, (
    f"helper failed ({proc.returncode}):\n{stdout[-3000:]}\n{stderr[-5000:]}"
  )
  [line] = [x for x in stdout.splitlines() if x.startswith("RESULT ")]
  result = json.loads(line[len("RESULT ") :])
  assert result["device_count"] == device_count
  return result


def test_one_device_and_eight_devices_give_the_same_losses():
  start = time.perf_counter()
  # The same helper script twice, concurrently: 1 CPU device, and 8 fake ones (two meshes).
  procs = {1: _start_helper(1, "1x1"), 8: _start_helper(8, "8x1,4x2")}
  try:
    [single] = _helper_result(procs[1], 1)["runs"]
    data_parallel, fsdp = _helper_result(procs[8], 8)["runs"]
  finally:
    for proc in procs.values():
      if proc.poll() is None:
        proc.kill()
        proc.wait()
  elapsed = time.perf_counter() - start
  assert data_parallel["devices"] == fsdp["devices"] == 8 and single["devices"] == 1
  # FSDP really shards: the embedding is split over the 2 fsdp devices of each data row.
  assert not data_parallel["sharded_param_leaves"]
  assert "['shared']['embedding']" in fsdp["sharded_param_leaves"]
  assert any("mlp" in leaf for leaf in fsdp["sharded_param_leaves"]), fsdp["sharded_param_leaves"]
  assert fsdp["embedding_shard_shape"] == [VOCAB // 2, 64]
  assert single["losses"][-1] < single["losses"][0]  # it trains
  report = {}
  for name, run in (("data=8", data_parallel), ("data=4,fsdp=2", fsdp)):
    loss_diff = float(np.max(np.abs(np.subtract(run["losses"], single["losses"]))))
    report[name] = loss_diff
    assert loss_diff < TOL, f"{name}: losses {run['losses']} vs 1 device {single['losses']}"
    np.testing.assert_allclose(run["grad_norms"], single["grad_norms"], rtol=1e-4, err_msg=name)
    np.testing.assert_allclose(
      run["param_abs_sum"], single["param_abs_sum"], rtol=1e-5, err_msg=name
    )
  print(
    f"\n1 vs 8 devices, {STEPS} steps, max |loss diff|: {report}; losses {single['losses']}; "
    f"{elapsed:.1f} s"
  )


def main(argv):
  del argv
  meshes = flags.FLAGS.meshes.split(",")
  out = [run_sharded_steps(*map(int, m.split("x"))) for m in meshes]
  print("RESULT " + json.dumps({"device_count": jax.device_count(), "runs": out}))


if __name__ == "__main__":
  flags.DEFINE_string("meshes", "1x1", "Comma-separated DATAxFSDP meshes.")
  app.run(main)
