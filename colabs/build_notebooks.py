r"""Writes the Colab notebooks of this folder from the cell texts below (run after editing them).

    python colabs/build_notebooks.py            # rewrites colabs/*.ipynb
    python colabs/build_notebooks.py --check    # exit 1 if a notebook differs from this file

The notebooks call library functions only (``train.train_and_evaluate``,
``runner.run_eval``, ``predict.predict_texts``, ...); a first "parameters" cell
reads ``ALFSUM_*`` environment variables, so a test can make them tiny. Cells
are saved without outputs and with stable ids, so a diff of a notebook is a
diff of its code.
"""

from __future__ import annotations

import os
import sys

from absl import app, flags
import nbformat
from nbformat import v4

HERE = os.path.dirname(os.path.abspath(__file__))

# ----------------------------------------------------------------------------- shared cells

SETUP = r'''# Setup. On Colab: clone the repository and install it (a minute). Locally (a checkout installed
# with `pip install -e .`): nothing to install, the checkout is used as it is.
import os, pathlib, subprocess, sys

IN_COLAB = "google.colab" in sys.modules
if IN_COLAB:
  REPO = pathlib.Path("/content/alfsum_jax")
  if not REPO.exists():
    if "YOUR_ORG" in REPO_URL:
      raise RuntimeError("Set REPO_URL in the parameters cell to the alfsum_jax git repository "
                         "(or upload a checkout to /content/alfsum_jax).")
    subprocess.run(["git", "clone", "--depth=1", REPO_URL, str(REPO)], check=True)
  subprocess.run([sys.executable, "-m", "pip", "install", "-q", "-e", str(REPO)], check=True)
  sys.path.insert(0, str(REPO))   # an editable install is on sys.path only after a restart

import alfsum_jax
import jax

if not IN_COLAB:
  REPO = pathlib.Path(alfsum_jax.__file__).resolve().parent.parent
assert (REPO / "configs").is_dir(), f"{REPO} is not an alfsum_jax checkout (no configs/ folder)"
jax.config.update("jax_compilation_cache_dir", os.path.abspath(CACHE_DIR))   # re-runs skip compiling


from alfsum_jax import config_lib


def load_config(path, arg=""):
  """``get_config(arg)`` of a config file of the checkout, as ``--config path:arg`` gives it to main."""
  return config_lib.load_config_file(f"{REPO / path}:{arg}")


print(f"python: {sys.executable}\nalfsum_jax: {alfsum_jax.__file__}\n"
      f"jax {jax.__version__}: {jax.device_count()} {jax.devices()[0].platform} device(s); Colab: {IN_COLAB}")'''

COMMON_PARAMETERS = r"""REPO_URL = os.environ.get("ALFSUM_REPO_URL", "https://github.com/YOUR_ORG/alfsum_jax.git")   # Colab only
CACHE_DIR = os.environ.get("ALFSUM_CACHE_DIR", "jax_cache")   # persistent compilation cache"""

MARKDOWN_TABLE = r'''from IPython.display import Markdown, display


def markdown_table(header, rows):
  """Shows rows as a Markdown table (no pandas needed)."""
  cell = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v).replace("|", "/")
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
  display(Markdown("\n".join(lines)))'''


def _parameters(body: str) -> str:
  return (
    "# Parameters: edit here, or set the ALFSUM_* environment variables (the tests make the run tiny).\n"
    "import os\n\n" + body.strip() + "\n" + COMMON_PARAMETERS
  )


# ----------------------------------------------------------------------------- quickstart

QUICKSTART = [
  (
    "markdown",
    r"""# alfsum_jax quickstart: train a small T5 to summarize robot trajectories

This notebook runs the project's offline quickstart step by step with library calls:

1. write a small **synthetic** ALFRED-format dataset (`alfsum_jax.data.synthetic`) and preprocess it into
   ArrayRecord shards and a SentencePiece tokenizer (`alfsum_jax.data.preprocess`);
2. train a small T5 from scratch, PDDL plan -> one-sentence summary (`alfsum_jax.train.train_and_evaluate`
   with `configs/quickstart.py`);
3. evaluate it in the paper's protocol (`alfsum_jax.runner.run_eval`), plot the learning curves and show
   predictions next to the human references.

The synthetic data only checks that everything works; for the paper's experiments preprocess the real
ALFRED `json_2.1.0` (see README.md) and use `configs/t5.py`. The defaults take a few CPU minutes; any
accelerator runtime is faster. To train again from step 0, delete `WORKDIR` first (a run resumes from its
last checkpoint).""",
  ),
  (
    "parameters",
    _parameters(r"""
NUM_TRAIN = int(os.environ.get("ALFSUM_NUM_TRAIN", 600))      # synthetic train trajectories (3 annotations each)
NUM_VALID = int(os.environ.get("ALFSUM_NUM_VALID", 40))       # valid_seen and valid_unseen trajectories each
SPM_VOCAB = int(os.environ.get("ALFSUM_SPM_VOCAB", 600))      # SentencePiece vocabulary size
STEPS = int(os.environ.get("ALFSUM_STEPS", 600))              # train steps (global batch 32)
EVAL_EXAMPLES = int(os.environ.get("ALFSUM_EVAL_EXAMPLES", 0))  # periodic eval on this many (0: all)
DATA_ROOT = os.environ.get("ALFSUM_DATA_ROOT", "colab_data")
WORKDIR = os.environ.get("ALFSUM_WORKDIR", "runs/colab_quickstart")
"""),
  ),
  ("code", SETUP),
  ("markdown", "## 1. Data: synthetic trajectories -> shards + tokenizer"),
  (
    "code",
    r"""import tensorflow_datasets as tfds
from alfsum_jax.data import preprocess, synthetic

tfds.disable_progress_bar()   # the shard writer's bars; the summary table below says what was written
DATA_DIR = os.path.join(DATA_ROOT, "synthetic")
alfred_root, split_file = synthetic.write_synthetic_alfred(
    os.path.join(DATA_ROOT, "synthetic_raw"), num_train=NUM_TRAIN, num_valid_seen=NUM_VALID,
    num_valid_unseen=NUM_VALID)
manifest = preprocess.preprocess(alfred_root, split_file, DATA_DIR, spm_vocab_size=SPM_VOCAB, show_progress=False)
print(preprocess.summary_table(manifest))
print("tokenizers:", {name: info["vocab_size"] for name, info in manifest["tokenizers"].items()})""",
  ),
  (
    "markdown",
    r"""## 2. Train

`configs/quickstart.py` is the README's main command (`python -m alfsum_jax.main --config
configs/quickstart.py`); here the same config is built in Python and a few fields are changed.
`train_and_evaluate` writes checkpoints, `metrics.jsonl`, TensorBoard events and `curves.png` under
`WORKDIR` and returns the last evaluation.""",
  ),
  (
    "code",
    r"""from alfsum_jax import runner, train

config = load_config("configs/quickstart.py", f"data_dir={DATA_DIR},steps={STEPS}")
config.log_every = max(1, min(config.log_every, STEPS // 10))
config.evals.valid_seen.max_examples = EVAL_EXAMPLES
print(f"model {config.model.name} {dict(config.model.t5)}\nbatch {config.data.batch_size}, "
      f"{config.num_train_steps} steps, {config.data.source_view} -> {config.data.target_view}")
result = train.train_and_evaluate(config, WORKDIR)
runner.print_tables(result)""",
  ),
  ("markdown", "## 3. Learning curves"),
  (
    "code",
    r"""from IPython.display import Image
from alfsum_jax import metric_writers

png = metric_writers.plot_curves(WORKDIR)
display(Image(filename=png))
train_rows = [r for r in metric_writers.read_metrics(WORKDIR) if "train/loss" in r]
print("step  train/loss  tokens/s")
for r in train_rows[-5:]:
  print(f"{r['step']:4d}  {r['train/loss']:10.4f}  {r['train/tokens_per_sec']:8.0f}")""",
  ),
  (
    "markdown",
    r"""## 4. Evaluate

`run_eval` is `main --mode=eval`: the last checkpoint on `config.eval_split` (valid_seen, the paper's
dedup subset), both metric protocols, `eval/metrics_*.json` and one prediction per example in
`eval/predictions_*.jsonl`.""",
  ),
  ("code", r"""eval_result = runner.run_eval(config, WORKDIR)"""),
  (
    "code",
    MARKDOWN_TABLE
    + r"""


import json

with open(os.path.join(WORKDIR, "eval", "predictions_valid_seen_dedup_greedy.jsonl")) as f:
  predictions = [json.loads(line) for line in f]
print(f"{len(predictions)} predictions; the first 10:")
markdown_table(["input (PDDL)", "reference", "prediction"],
               [(p["input"][:90], p["reference"], p["prediction"]) for p in predictions[:10]])""",
  ),
]

# ----------------------------------------------------------------------------- explore ALFRED

EXPLORE = [
  (
    "markdown",
    r"""# Exploring ALFRED's text views

What the models read and write, measured: the text views of one episode (`alfsum_jax.data.views`), the
lengths of summaries, instructions, PDDL plans and low-level actions in words and in SentencePiece
tokens, how many inputs the configs' largest buckets truncate, and the paper's validation dedup.

It reads the real ALFRED data in `../shared/alfred` (next to the checkout) when it is there, or any
`json_2.1.0` folder / `.tar.*` archive given as `ALFRED_ROOT`; otherwise it makes **synthetic** data.""",
  ),
  (
    "parameters",
    _parameters(r"""
DATA = os.environ.get("ALFSUM_EXPLORE_DATA", "auto")           # auto | real | synthetic
ALFRED_ROOT = os.environ.get("ALFSUM_ALFRED_ROOT", "")          # json_2.1.0 folder or .tar.* archive
SPLIT_FILE = os.environ.get("ALFSUM_SPLIT_FILE", "")            # oct21.json
NUM_SYNTHETIC = int(os.environ.get("ALFSUM_NUM_TRAIN", 300))    # synthetic train trajectories
SPM_VOCAB = int(os.environ.get("ALFSUM_SPM_VOCAB", 4000))       # as the preprocessing's default
"""),
  ),
  ("code", SETUP),
  (
    "code",
    r"""import time
from alfsum_jax.data import alfred, synthetic

shared = REPO.parent / "shared" / "alfred"
if DATA == "real" or (DATA == "auto" and (ALFRED_ROOT or shared.is_dir())):
  root = ALFRED_ROOT or str(shared / "json_2.1.0-train-valid_seen.tar.xz")
  split_file = SPLIT_FILE or str(shared / "oct21.json")
  SOURCE = "real ALFRED"
else:
  root, split_file = synthetic.write_synthetic_alfred("explore_synthetic", num_train=NUM_SYNTHETIC,
                                                      num_valid_seen=max(NUM_SYNTHETIC // 10, 6),
                                                      num_valid_unseen=max(NUM_SYNTHETIC // 10, 6))
  SOURCE = "SYNTHETIC"
start = time.perf_counter()
results, provenance = alfred.load_alfred(root, split_file, alfred.SPLITS)
print(f"{SOURCE} data from {provenance['source']} in {time.perf_counter() - start:.0f} s; "
      f"absent splits: {provenance['absent_splits'] or 'none'}")
for split, result in results.items():
  print(f"{split}: {len(result.examples)} examples of {result.trajectories} trajectories, "
        f"{len(result.rejected)} rejected")""",
  ),
  ("markdown", "## One episode, every text view"),
  (
    "code",
    r"""train_examples = results["train"].examples
example = train_examples[0]
same_trajectory = [e for e in train_examples if e.task == example.task]
print(f"task {example.task} ({example.task_type}, scene {example.scene})")
print(f"{example.num_low_actions} low-level actions, {len(example.frame_indices)} frames "
      f"(one per action + the stop frame) of {example.num_images} images\n")
for view in ("summary", "instructions", "pddl", "actions", "actions_compact"):
  print(f"{view:>16}: {getattr(example, view)}\n")
print("the other annotations of this trajectory:")
for e in same_trajectory:
  print(f"  [{e.repeat_idx}] {e.summary}")""",
  ),
  (
    "markdown",
    r"""## Lengths in words and in SentencePiece tokens

Tokens as the T5 models see them: a SentencePiece model trained on the train texts, as the
preprocessing does. "truncated" counts texts (+ EOS) longer than the largest bucket of `configs/t5.py`
for that view, which the input pipeline cuts.""",
  ),
  (
    "code",
    MARKDOWN_TABLE
    + r"""


import tempfile
import numpy as np
from alfsum_jax.data import preprocess, tokenizers

spm_path = tokenizers.train_sentencepiece(preprocess.train_texts(train_examples),
                                          os.path.join(tempfile.mkdtemp(), "spm.model"), SPM_VOCAB)
spm = tokenizers.SentencePieceTokenizer(spm_path)
largest_bucket = {
    "summary": load_config("configs/t5.py", "target=summary").data.target_buckets[-1],
    "instructions": load_config("configs/t5.py", "target=instructions").data.target_buckets[-1],
    "pddl": load_config("configs/t5.py", "input=pddl").data.source_buckets[-1],
    "actions": load_config("configs/t5.py", "input=actions").data.source_buckets[-1],
    "actions_compact": load_config("configs/t5.py", "input=actions").data.source_buckets[-1],
}
lengths, rows = {}, []
for view, bucket in largest_bucket.items():
  texts = [getattr(e, view) for e in train_examples]
  words = np.array([len(tokenizers.split_words(t)) for t in texts])
  pieces = np.array([len(ids) for ids in spm.encode_batch(texts)])
  lengths[view] = pieces
  rows.append((view, words.mean(), int(np.percentile(words, 50)), pieces.mean(), int(np.percentile(pieces, 50)),
               int(np.percentile(pieces, 90)), int(np.percentile(pieces, 99)), int(pieces.max()), bucket,
               f"{np.mean(pieces + 1 > bucket):.2%}"))
print(f"train split, {len(train_examples)} annotations; SentencePiece vocabulary {spm.vocab_size}")
markdown_table(["view", "words mean", "words p50", "tokens mean", "p50", "p90", "p99", "max",
                "largest bucket", "truncated"], rows)""",
  ),
  (
    "code",
    r"""import matplotlib.pyplot as plt

fig, axes = plt.subplots(1, 4, figsize=(16, 3.2))
for ax, view in zip(axes, ("summary", "instructions", "pddl", "actions")):
  ax.hist(lengths[view], bins=40)
  ax.axvline(largest_bucket[view], color="red", linestyle="--", label="largest bucket")
  ax.set_title(f"{view} ({SOURCE})", fontsize=10)
  ax.set_xlabel("SentencePiece tokens")
  ax.legend(fontsize=8)
axes[0].set_ylabel("train annotations")
fig.tight_layout()
plt.show()""",
  ),
  (
    "markdown",
    r"""## The paper's dedup

A validation trajectory whose high-level PDDL sequence (the `(action, args)` steps without `NoOp`) also
occurs in train is removed; on the real valid_seen this leaves 244 of 820 annotations (70 of 251
trajectories).""",
  ),
  (
    "code",
    r"""import collections

rows = []
for split, result in results.items():
  c = result.counts()
  removed = 1 - c["dedup_examples"] / max(c["examples"], 1)
  rows.append((split, c["trajectories"], c["examples"], c["dedup_trajectories"], c["dedup_examples"],
               f"{removed:.1%}"))
markdown_table(["split", "trajectories", "examples", "dedup trajectories", "dedup examples", "removed"], rows)
train_plans = collections.Counter(results["train"].pddl_keys.values())
print(f"train: {len(train_plans)} distinct PDDL plans for {len(results['train'].pddl_keys)} trajectories; "
      f"the most repeated plan occurs {max(train_plans.values())} times")
if "valid_seen" in results:
  by_type = collections.defaultdict(lambda: [0, 0])
  for e in results["valid_seen"].examples:
    by_type[e.task_type][0] += 1
    by_type[e.task_type][1] += not e.pddl_in_train
  markdown_table(["valid_seen task type", "examples", "kept by the dedup"],
                 sorted((t, n, kept) for t, (n, kept) in by_type.items()))""",
  ),
]

# ----------------------------------------------------------------------------- summarize

SUMMARIZE = [
  (
    "markdown",
    r"""# Summarize a robot's trajectory

Load a trained model and summarize what a robot did:

- a run of this project: `experiment.load_for_inference(config, WORKDIR)` restores the last checkpoint
  (`quickstart.ipynb` writes one to `runs/colab_quickstart`);
- or a Hugging Face T5 directory (e.g. a fine-tuned t5-base saved with `save_pretrained`, with its
  `spiece.model` / `tokenizer.json`): `configs/t5.py:init_from=DIR`, which loads it with
  `t5_hf.from_pretrained` and its own tokenizer.

The input is an ALFRED `traj_data.json` (its PDDL plan or low-level actions, whichever view the model
reads) or a log typed in that view. Decoding is `alfsum_jax.predict.predict_texts` with the run's
decode settings (greedy, or beam search with `BEAM_SIZE > 1`).""",
  ),
  (
    "parameters",
    _parameters(r"""
WORKDIR = os.environ.get("ALFSUM_WORKDIR", "runs/colab_quickstart")          # a trained run
CONFIG_FILE = os.environ.get("ALFSUM_CONFIG_FILE", "configs/quickstart.py")   # the config it was trained with
CONFIG_ARG = os.environ.get("ALFSUM_CONFIG_ARG", "data_dir=colab_data/synthetic")
HF_T5_DIR = os.environ.get("ALFSUM_HF_T5_DIR", "")       # instead of WORKDIR: a Hugging Face T5 directory
TRAJECTORY = os.environ.get("ALFSUM_TRAJECTORY", "")     # a traj_data.json; empty: a new synthetic one
TYPED_LOG = os.environ.get("ALFSUM_TYPED_LOG", "")       # empty: an example in the model's input view
BEAM_SIZE = int(os.environ.get("ALFSUM_BEAM_SIZE", 1))
"""),
  ),
  ("code", SETUP),
  (
    "code",
    r"""from alfsum_jax import experiment

if HF_T5_DIR:   # a pretrained / fine-tuned Hugging Face T5 and its tokenizer, through t5_hf.from_pretrained
  config = load_config("configs/t5.py", f"input=pddl,target=summary,init_from={HF_T5_DIR}")
  exp = experiment.build(config)   # reads the checkpoint with t5_hf.from_pretrained
  variables, step = {"params": exp.pretrained_params}, "(Hugging Face checkpoint)"
else:
  config = load_config(CONFIG_FILE, CONFIG_ARG)
  exp, variables, step = experiment.load_for_inference(config, WORKDIR)   # {'params': ..., **model state}
n_params = sum(x.size for x in jax.tree.leaves(variables["params"]))
print(f"{type(exp.module).__name__} with {n_params:,} parameters, step {step}: "
      f"{exp.spec.source_view} -> {exp.spec.target_view}")""",
  ),
  ("markdown", "## A trajectory file"),
  (
    "code",
    r"""import json, tempfile
from alfsum_jax import predict
from alfsum_jax.data import alfred, synthetic

if not TRAJECTORY:   # a SYNTHETIC trajectory that no training set contains
  _, trajectory = synthetic.make_trajectory(index=99_999, seed=7)
  TRAJECTORY = os.path.join(tempfile.mkdtemp(), "traj_data.json")
  with open(TRAJECTORY, "w") as f:
    json.dump(trajectory, f)
with open(TRAJECTORY, "rb") as f:
  episode = alfred.example_from_json_bytes(f.read(), path=TRAJECTORY)
source = predict.source_text(TRAJECTORY, exp.spec.source_view)
print(f"{TRAJECTORY}\n  pddl:    {episode.pddl}\n  actions: {episode.actions_compact}\n"
      f"  a human summary in the file: {episode.summary}")""",
  ),
  ("markdown", "## A typed log"),
  (
    "code",
    r"""EXAMPLE_LOGS = {
    "pddl": "GotoLocation countertop, PickupObject mug, GotoLocation microwave, HeatObject mug, "
            "GotoLocation diningtable, PutObject mug diningtable",
    "actions": "RotateLeft, MoveAhead, MoveAhead, PickupObject mug, RotateRight, MoveAhead, OpenObject microwave, "
               "PutObject mug microwave, CloseObject microwave, OpenObject microwave, PickupObject mug, "
               "CloseObject microwave, MoveAhead, PutObject mug diningtable",
}
typed = TYPED_LOG or EXAMPLE_LOGS.get(exp.spec.source_view, EXAMPLE_LOGS["pddl"])
inputs = [source, predict.source_text(typed, exp.spec.source_view)]
outputs = predict.predict_texts(exp, variables, inputs, exp.decode_settings(beam_size=BEAM_SIZE))
for name, text, output in zip(("trajectory", "typed log"), inputs, outputs):
  print(f"{name}\n  input ({exp.spec.source_view}): {text}\n  {exp.spec.target_view}: {output}\n")""",
  ),
]

NOTEBOOKS = {
  "quickstart.ipynb": QUICKSTART,
  "explore_alfred.ipynb": EXPLORE,
  "summarize.ipynb": SUMMARIZE,
}


def build(name: str) -> nbformat.NotebookNode:
  nb = v4.new_notebook()
  nb.metadata = {
    "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
    "language_info": {"name": "python"},
    "colab": {"provenance": [], "name": name},
  }
  stem = name.split(".")[0]
  for i, (kind, source) in enumerate(NOTEBOOKS[name]):
    if kind == "markdown":
      cell = v4.new_markdown_cell(source)
    else:
      cell = v4.new_code_cell(source)
      if kind == "parameters":
        cell.metadata["tags"] = ["parameters"]
    cell.id = f"{stem}-{i:02d}"
    nb.cells.append(cell)
  nbformat.validate(nb)
  return nb


def main(argv) -> None:
  del argv
  stale = []
  for name in NOTEBOOKS:
    path = os.path.join(HERE, name)
    text = nbformat.writes(build(name)) + "\n"
    if flags.FLAGS.check:
      with open(path) as f:
        if f.read() != text:
          stale.append(name)
    else:
      with open(path, "w") as f:
        f.write(text)
      print(f"wrote {path}")
  if stale:
    sys.exit(f"out of date (run python colabs/build_notebooks.py): {', '.join(stale)}")


if __name__ == "__main__":
  flags.DEFINE_bool("check", False, "Compare the notebooks with this file instead of writing them.")
  app.run(main)
