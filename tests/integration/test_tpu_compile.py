"""``--mode=compile`` for a TPU topology on this CPU: the real train / eval / decode programs.

libtpu compiles for ``v5e:2x2`` (4 chips) without a TPU; it is in the ``tpu``
extra (``pip install -e '.[test,tpu]'``, as the README installs). Without it
these tests skip, saying so.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest
import support

from alfsum_jax import aot, config_lib

pytest.importorskip(
  "libtpu", reason="compiling for TPU topologies needs libtpu: pip install -e '.[test,tpu]'"
)
pytestmark = pytest.mark.tpu_compile
TOPOLOGY = "v5e:2x2"


def _config(path_arg: str, **overrides):
  config = config_lib.load_config_file(path_arg)
  config.data.data_dir = "/nonexistent"  # shapes only: vocabulary sizes come from the config
  config.compile.topology = TOPOLOGY
  config.compile.vocab_size = 300
  config.compile.source_vocab_size = 120
  config.update_from_flattened_dict(overrides)
  return config


def test_tiny_t5_train_eval_and_decode_compile_for_v5e(tmp_path):
  report = aot.run(_config("configs/t5.py:smoke"), str(tmp_path))
  assert report["device_kind"] == "TPU v5 lite" and report["chips"] == 4
  assert report["mesh"] == {"data": 4, "fsdp": 1} and report["kernels"] == "tpu"
  by_name = {p["name"]: p for p in report["programs"]}
  assert set(by_name) == {"train", "eval", "decode"}
  for p in by_name.values():
    m = p["memory"]
    assert m["argument"] > 0 and m["total"] >= m["argument"], (p["name"], m)
    assert p["roofline"]["fits"] and p["roofline"]["step_s"] > 0
  train = by_name["train"]
  assert train["memory"]["alias"] > 0, "the train state is donated"
  assert not train["sharded_params"], "data parallel: every parameter replicated"
  assert 0.5 < train["analytic_flops"] / train["flops"] < 1.5
  assert train["shapes"]["encoder_input_tokens"] == [8, 256]  # the largest source bucket
  written = json.loads((tmp_path / "compile" / "v5e_2x2.json").read_text())
  assert written["programs"][0]["memory"] == train["memory"]
  assert "FITS" in (tmp_path / "compile" / "v5e_2x2.md").read_text()


def test_fsdp_shards_the_parameters_the_config_asks_for(tmp_path):
  config = _config(
    "configs/t5.py:smoke", **{"mesh.fsdp": -1, "model.t5.d_ff": 256, "model.t5.scan_layers": True}
  )
  config.compile.programs = ("train",)
  report = aot.run(config, str(tmp_path))
  assert report["mesh"] == {"data": 1, "fsdp": 4}
  [train] = report["programs"]
  assert "['shared']['embedding']" in train["sharded_params"]
  assert any("mlp" in leaf for leaf in train["sharded_params"])
  assert train["cost_source"].startswith("XLA, unscanned 1- and 2-layer compiles")


def _collectives_of_whole_batch(hlo: str, rows: int) -> list[str]:
  """The collectives in ``hlo`` whose result has the global batch as its leading axis."""
  ops = "all-gather|all-reduce|reduce-scatter|all-to-all|collective-permute"
  pattern = re.compile(rf"= \w+\[{rows},[\d,]+\]\S* (?:{ops})(?:-start)?\(")
  return [line.strip()[:160] for line in hlo.splitlines() if pattern.search(line)]


def test_fsdp_keeps_every_chip_on_its_own_rows(monkeypatch):
  # A vocabulary of 302 does not split over 4 chips, so the embedding and the
  # head are sharded on d_model, their contracting axis: left alone, XLA's
  # partitioner met that by gathering whole-batch activations on every chip (a
  # flan-t5-xl step on v5e-256 moved 4x the bytes). The models' batch constraints
  # (contract.constrain_batch) keep each chip on its rows.
  rows = 20
  config = _config("configs/t5.py:smoke", **{"mesh.fsdp": -1, "model.t5.scan_layers": True})
  config.compile.vocab_size = 302
  compiler = aot.Compiler(config, aot.topology_devices(TOPOLOGY))
  hlo = compiler.lower_train(rows).compile().as_text()
  assert not _collectives_of_whole_batch(hlo, rows)
  assert "all-gather" in hlo  # the FSDP weights are gathered (the test sees collectives)

  from alfsum_jax.models import t5

  monkeypatch.setattr(t5, "constrain_batch", lambda x: x)
  unconstrained = aot.Compiler(config, aot.topology_devices(TOPOLOGY)).lower_train(rows)
  assert _collectives_of_whole_batch(unconstrained.compile().as_text(), rows)


def test_the_bigru_train_step_compiles_for_v5e(tmp_path):
  config = _config("configs/frames.py:smoke,input=images,target=summary")
  config.compile.programs = ("train",)
  report = aot.run(config, str(tmp_path))
  [train] = report["programs"]
  assert report["model"].startswith("rnn_frames") and train["memory"]["total"] > 0
  assert train["shapes"]["encoder_features"] == [8, 128, 7, 7, 512]


def test_a_wrong_topology_says_what_names_look_like():
  with pytest.raises(aot.CompileError, match=r"'v9:1x1' is not one libtpu knows .* v5e:2x4"):
    aot.topology_devices("v9:1x1")


def test_without_libtpu_the_error_says_what_to_install(monkeypatch):
  from jax.experimental import topologies

  def no_tpu(*args, **kwargs):
    raise RuntimeError("JAX TPU support not installed; cannot generate TPU topology.")

  monkeypatch.setattr(topologies, "get_topology_desc", no_tpu)
  with pytest.raises(aot.CompileError, match=r"needs libtpu: pip install -e '\.\[tpu\]'"):
    aot.topology_devices(TOPOLOGY)
  assert os.environ.get("JAX_PLATFORMS") == "cpu"  # conftest: the tests themselves run on CPU


def test_the_command_line_says_a_wrong_topology_in_one_line(tmp_path):
  workdir = tmp_path / "never"
  proc = subprocess.run(
    [sys.executable, "-m", "alfsum_jax.main", "--mode=compile", "--config", "configs/t5.py:smoke",
     "--config.compile.topology=v9:2x2", "--workdir", str(workdir)],
    cwd=support.REPO_ROOT, env=support.subprocess_env(), capture_output=True, text=True,
    timeout=300, check=False,
  )  # fmt: skip
  assert proc.returncode == 1, proc.stderr[-2000:]
  last = proc.stderr.strip().splitlines()[-1]
  assert last.startswith("--mode=compile: topology 'v9:2x2' is not one libtpu knows"), last
  assert "Traceback" not in proc.stderr and not workdir.exists()
