"""The Colab notebooks run headless (nbclient + the venv's ipykernel) on tiny settings.

They run in order in one temporary folder, as a person would: quickstart.ipynb
writes synthetic data and a trained run, explore_alfred.ipynb reads synthetic
ALFRED (the download of real ALFRED is tried and skipped: offline), summarize.ipynb
trains its own tiny run (none is given) and loads it. The kernel is the
``python3`` kernelspec of the interpreter running the tests (jupyter_client
starts it with ``sys.executable``); a setup cell prints which interpreter and
which ``alfsum_jax`` it uses, and the test checks both. The notebooks' JSON is
also checked to be exactly what ``colabs/build_notebooks.py`` writes.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time

import nbformat
import pytest
import support

nbclient = pytest.importorskip(
  "nbclient", reason="nbclient is in the 'test' extra: pip install -e '.[test]'"
)

REPO_ROOT = str(support.REPO_ROOT)
COLABS = os.path.join(REPO_ROOT, "colabs")
ORDER = ("quickstart.ipynb", "explore_alfred.ipynb", "summarize.ipynb")
TINY = {
  "ALFSUM_NUM_TRAIN": "60",
  "ALFSUM_NUM_VALID": "12",
  "ALFSUM_SPM_VOCAB": "300",
  "ALFSUM_STEPS": "6",
  "ALFSUM_EVAL_EXAMPLES": "8",
  "ALFSUM_EXPLORE_DATA": "download",  # offline here: the download is skipped, saying so
  "ALFSUM_DATA_ROOT": "data",
  "ALFSUM_WORKDIR": "runs/quickstart",
  "ALFSUM_SUMMARIZE_WORKDIR": "runs/summarize_own",  # none there: the notebook trains its own
  "HF_HUB_OFFLINE": "1",
  "JAX_PLATFORMS": "cpu",
}


def _builder():
  spec = importlib.util.spec_from_file_location(
    "build_notebooks", os.path.join(COLABS, "build_notebooks.py")
  )
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


def outputs_text(cell) -> str:
  parts = []
  for out in cell.get("outputs", []):
    if out.output_type == "stream":
      parts.append(out.text)
    elif out.output_type in ("execute_result", "display_data"):
      parts.append(out.data.get("text/markdown", "") + out.data.get("text/plain", ""))
    elif out.output_type == "error":
      parts.append("\n".join(out.traceback))
  return "".join(parts)


def notebook_text(nb) -> str:
  return "\n".join(outputs_text(c) for c in nb.cells if c.cell_type == "code")


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
  work = tmp_path_factory.mktemp("notebooks")
  env = dict(
    TINY,
    ALFSUM_CACHE_DIR=str(work / "jax_cache"),
    PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", ""),
  )
  runs, seconds = {}, {}
  with pytest.MonkeyPatch.context() as mp:  # the kernel inherits this process's environment
    if os.environ.get("ALFSUM_TEST_XLA_FLAGS"):
      mp.setenv("XLA_FLAGS", os.environ["ALFSUM_TEST_XLA_FLAGS"])
    else:
      mp.delenv("XLA_FLAGS", raising=False)
    for key, value in env.items():
      mp.setenv(key, value)
    for name in ORDER:
      nb = nbformat.read(os.path.join(COLABS, name), as_version=4)
      client = nbclient.NotebookClient(
        nb,
        kernel_name="python3",
        timeout=300,
        allow_errors=False,
        resources={"metadata": {"path": str(work)}},
      )
      start = time.perf_counter()
      try:
        client.execute()
      except nbclient.exceptions.CellExecutionError as e:
        pytest.fail(f"{name}: a cell failed:\n{str(e)[-4000:]}")
      seconds[name] = time.perf_counter() - start
      runs[name] = nb
  print(
    "\nnotebook run times: "
    + ", ".join(f"{n} {s:.0f} s" for n, s in seconds.items())
    + f", total {sum(seconds.values()):.0f} s"
  )
  return {"work": work, "nb": runs, "seconds": seconds}


def test_notebooks_are_what_the_generator_writes():
  builder = _builder()
  assert set(builder.NOTEBOOKS) == set(ORDER)
  for name in ORDER:
    with open(os.path.join(COLABS, name)) as f:
      text = f.read()
    nbformat.validate(nbformat.reads(text, as_version=4))
    assert text == nbformat.writes(builder.build(name)) + "\n", (
      f"{name} is stale: run python colabs/build_notebooks.py"
    )


def test_notebooks_start_with_parameters_and_are_saved_without_outputs():
  for name in ORDER:
    nb = nbformat.read(os.path.join(COLABS, name), as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert "parameters" in code[0].metadata.get("tags", []), name
    assert all(not c.outputs and c.execution_count is None for c in code), name


@pytest.mark.parametrize("name", ORDER)
def test_notebook_uses_this_interpreter_and_checkout(executed, name):
  setup = outputs_text(executed["nb"][name].cells[2])
  assert f"python: {sys.executable}\n" in setup, setup
  assert f"alfsum_jax: {os.path.join(REPO_ROOT, 'alfsum_jax', '__init__.py')}" in setup, setup
  assert "Colab: False" in setup


def test_quickstart_trains_evaluates_and_plots(executed):
  nb = executed["nb"]["quickstart.ipynb"]
  text = notebook_text(nb)
  assert "| train | 60 | 180 |" in text, "the preprocessing summary table"
  assert "6 steps, pddl -> summary" in text
  assert text.count("| model | protocol | R-1 R | R-2 R | R-L F1 | BLEU | BLEU-1 |") >= 2, (
    "the metrics table after training and after run_eval"
  )
  assert any(
    out.get("data", {}).get("image/png") for c in nb.cells for out in c.get("outputs", [])
  ), "the learning curves image"
  assert (
    "predictions; the first 10:" in text and "| input (PDDL) | reference | prediction |" in text
  )
  work = executed["work"]
  assert (work / "runs" / "quickstart" / "curves.png").is_file()
  assert (work / "runs" / "quickstart" / "eval" / "metrics_valid_seen_dedup_greedy.json").is_file()


def test_explore_shows_views_lengths_and_dedup(executed):
  nb = executed["nb"]["explore_alfred.ipynb"]
  text = notebook_text(nb)
  assert "skipped the ALFRED download (<urlopen error" in text and "SYNTHETIC data from" in text
  for view in ("summary", "instructions", "pddl", "actions", "actions_compact"):
    assert f"{view:>16}: " in text
  assert "| view | words mean | words p50 | tokens mean |" in text
  assert (
    "| split | trajectories | examples | dedup trajectories | dedup examples | removed |" in text
  )
  assert any(
    out.get("data", {}).get("image/png") for c in nb.cells for out in c.get("outputs", [])
  ), "the length histograms"


def test_summarize_stands_alone_and_summarizes(executed):
  text = notebook_text(executed["nb"]["summarize.ipynb"])
  assert "no trained run in runs/summarize_own: training the quickstart's tiny model" in text
  assert "step 6: pddl -> summary" in text, "restored the run it trained, from its own config"
  assert "trajectory\n  input (pddl): GotoLocation" in text
  assert "typed log\n  input (pddl): GotoLocation countertop, PickupObject mug" in text
  assert text.count("\n  summary: ") == 2
