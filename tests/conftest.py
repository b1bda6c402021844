"""Shared pytest fixtures.

Real ALFRED data lives in ``<repo>/../shared/alfred`` (see its README.md). Every
test that uses the ``alfred_shared`` fixture, directly or through another
fixture, is marked ``real_data`` and is skipped, with the reason, only when that
folder does not exist. A folder that exists but is incomplete is an error.

Expensive things are done once per session: reading the whole archive (no
unpacking), the real preprocessing of what it read, and a small synthetic dataset.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

os.environ.setdefault("HF_HUB_OFFLINE", "1")
# The tests run on the CPU even where libtpu is installed (the TPU tests compile for topologies,
# which works with this set, and nothing probes for a TPU chip or prints its warnings).
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Compiling for TPU topologies loads libtpu, which otherwise admits one process per host (the
# pytest-xdist workers, and any --mode=compile running beside the tests); there is no TPU here.
os.environ.setdefault("ALLOW_MULTIPLE_LIBTPU_LOAD", "1")
# One persistent XLA compilation cache for the whole session, subprocesses included: many tests
# compile the same tiny models, and a cached executable is the same program (bitwise results).
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # .ci/run sets one for all pytest-xdist workers
  import tempfile

  os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="alfsum_xla_cache_")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# The suite is bound by XLA:CPU compile time (a tiny T5 train step: 20-60 s here). LLVM's expensive
# passes buy runtime speed that these tiny programs do not need; without them the same tests
# took 30% less time (measured on the visual-row tests: 269 s -> 191 s).
# Dots and convolutions run in the same runtime libraries either way. ALFSUM_TEST_FULL_XLA_OPT=1
# keeps XLA's defaults. Tests that give a subprocess its own XLA_FLAGS prepend ALFSUM_TEST_XLA_FLAGS.
TEST_XLA_FLAGS = (
  ""
  if os.environ.get("ALFSUM_TEST_FULL_XLA_OPT") == "1"
  else "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
)
os.environ["ALFSUM_TEST_XLA_FLAGS"] = TEST_XLA_FLAGS
if TEST_XLA_FLAGS and TEST_XLA_FLAGS not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{TEST_XLA_FLAGS} {os.environ.get('XLA_FLAGS', '')}".strip()
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

import pytest  # noqa: E402  (after the environment above, before JAX is imported)

REPO_ROOT = pathlib.Path(__file__).resolve().parent.parent
ALFRED_SHARED = REPO_ROOT.parent / "shared" / "alfred"
ALFRED_ARCHIVE = "json_2.1.0-train-valid_seen.tar.xz"
ALFRED_SPLIT_FILE = "oct21.json"


# The longest test files, longest first (as seen in CI runs). ``pytest -n 2 --dist loadfile`` hands
# whole files to the two workers in collection order, so starting with these keeps one worker from
# being left alone with a long file at the end (longest-first scheduling).
LONG_FILES = (
  "test_visual_rows.py",
  "test_reliability_train.py",
  "test_train.py",
  "test_data_real.py",
  "test_multiprocess.py",
  "test_notebooks.py",
  "test_t5.py",
  "test_rnn_models.py",
  "test_steps.py",
)


def pytest_collection_modifyitems(items):
  for item in items:
    if "alfred_shared" in getattr(item, "fixturenames", ()):
      item.add_marker(pytest.mark.real_data)
    if "integration" in item.path.parts:
      item.add_marker(pytest.mark.integration)
  rank = {name: i for i, name in enumerate(LONG_FILES)}
  items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))  # stable within a file


# ----------------------------------------------------------------------------- real ALFRED data


@dataclasses.dataclass(frozen=True)
class AlfredShared:
  folder: pathlib.Path

  @property
  def archive(self) -> str:
    return str(self.folder / ALFRED_ARCHIVE)

  @property
  def split_file(self) -> str:
    return str(self.folder / ALFRED_SPLIT_FILE)


@pytest.fixture(scope="session")
def alfred_shared() -> AlfredShared:
  """The shared real-data folder (``.archive``, ``.split_file``); skips when absent."""
  if not ALFRED_SHARED.is_dir():
    pytest.skip(f"real ALFRED data not available: {ALFRED_SHARED} does not exist")
  shared = AlfredShared(ALFRED_SHARED)
  for path in (shared.archive, shared.split_file):
    assert os.path.isfile(path), f"{ALFRED_SHARED} exists but {path} is missing"
  return shared


@dataclasses.dataclass(frozen=True)
class Preprocessed:
  data_dir: str
  manifest: dict
  alfred_root: str
  split_file: str


@pytest.fixture(scope="session")
def real_loaded(alfred_shared):
  """``load_alfred`` straight from the shared archive (no unpacking): ``(results, provenance)``."""
  from alfsum_jax.data import alfred

  return alfred.load_alfred(alfred_shared.archive, alfred_shared.split_file)


@pytest.fixture(scope="session")
def real_preprocessed(alfred_shared, real_loaded, tmp_path_factory) -> Preprocessed:
  """The full real preprocessing (train + valid_seen shards, tokenizers, manifest) of ``real_loaded``.

  ``preprocess.preprocess`` is ``load_alfred`` + ``write_dataset``; the session's one load is
  reused here (the load through the command line is tested on a real sample in test_train.py).
  """
  from alfsum_jax.data import preprocess

  out = str(tmp_path_factory.mktemp("alfred_real_data"))
  manifest = preprocess.write_dataset(*real_loaded, out, show_progress=False)
  return Preprocessed(out, manifest, alfred_shared.archive, alfred_shared.split_file)


# ----------------------------------------------------------------------------- synthetic data

SYNTHETIC_SIZES = {
  "num_train": 60,
  "num_valid_seen": 12,
  "num_valid_unseen": 12,
  "num_annotations": 3,
}


@pytest.fixture(scope="session")
def synthetic_alfred(tmp_path_factory) -> tuple[str, str]:
  """``(alfred_root, split_file)`` of a small synthetic dataset (read-only: do not modify)."""
  from alfsum_jax.data import synthetic

  out = tmp_path_factory.mktemp("synthetic_alfred")
  return synthetic.write_synthetic_alfred(str(out), seed=0, **SYNTHETIC_SIZES)


@pytest.fixture(scope="session")
def synthetic_data(synthetic_alfred, tmp_path_factory) -> Preprocessed:
  """The synthetic dataset preprocessed (SentencePiece vocabulary ~300)."""
  from alfsum_jax.data import preprocess

  root, split_file = synthetic_alfred
  out = str(tmp_path_factory.mktemp("synthetic_data"))
  manifest = preprocess.preprocess(root, split_file, out, spm_vocab_size=300, show_progress=False)
  return Preprocessed(out, manifest, root, split_file)


def _train_quietly(config_spec: str, workdir: str, **overrides):
  """``(config, results)`` of a run of ``config_spec`` (``path:args``) trained in ``workdir``
  without its output, ``overrides`` set on the config first (dotted keys as ``a__b``)."""
  import contextlib
  import io

  from alfsum_jax import config_lib, train

  config = config_lib.load_config_file(config_spec)
  config.progress_bar = False
  config.update_from_flattened_dict({k.replace("__", "."): v for k, v in overrides.items()})
  with contextlib.redirect_stdout(io.StringIO()):
    return config, train.train_and_evaluate(config, workdir)


@pytest.fixture(scope="session")
def actions_pddl_run(synthetic_data, tmp_path_factory) -> str:
  """The workdir of a smoke compact actions -> PDDL run: the first stage of the pipeline tests."""
  workdir = str(tmp_path_factory.mktemp("actions_pddl"))
  data_dir = synthetic_data.data_dir
  _train_quietly(
    f"configs/t5.py:input=actions_compact,target=pddl,smoke,tokenizer=spm,data_dir={data_dir}",
    workdir,
  )
  return workdir


@pytest.fixture(scope="session")
def train_quietly():
  """Trains a config in a workdir without its output: ``train_quietly(spec, workdir, **set)``
  -> ``(config, results)``."""
  return _train_quietly
