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

SETUP = r"""# Setup. On Colab: install alfsum_jax from INSTALL_FROM with the jax build of this runtime (TPU, GPU
# or CPU; a minute). Locally (a checkout installed with `pip install -e .`): nothing is installed.
import os, pathlib, shutil, subprocess, sys

IN_COLAB = "google.colab" in sys.modules


def runtime_accelerator():
  if os.environ.get("COLAB_TPU_ADDR") or os.environ.get("TPU_ACCELERATOR_TYPE") or os.path.exists("/dev/accel0"):
    return "tpu"
  return "gpu" if shutil.which("nvidia-smi") else "cpu"


ACCELERATOR = runtime_accelerator()
if IN_COLAB:
  if not INSTALL_FROM:
    raise RuntimeError(
        "Set INSTALL_FROM in the parameters cell to where alfsum_jax comes from: its git repository "
        "(https://.../alfsum_jax.git), a wheel (a path or URL) or a checkout uploaded to /content.")
  source = INSTALL_FROM
  if source.endswith(".git") and not source.startswith("git+"):
    source = "git+" + source
  jax_build = {"tpu": "jax[tpu]", "gpu": "jax[cuda12]", "cpu": "jax"}[ACCELERATOR]
  print(f"installing {source} with {jax_build} ({ACCELERATOR} runtime)")
  subprocess.run([sys.executable, "-m", "pip", "install", "-q", source, jax_build], check=True)

import alfsum_jax
import jax

checkout = pathlib.Path(alfsum_jax.__file__).resolve().parent.parent
REPO = checkout if (checkout / "configs").is_dir() else None   # a checkout (None: an installed wheel)
jax.config.update("jax_compilation_cache_dir", os.path.abspath(CACHE_DIR))   # re-runs skip compiling


from alfsum_jax import config_lib


def load_config(name, arg=""):
  # get_config(arg) of a shipped config (quickstart, t5, frames, ...), as --config name:arg gives it
  return config_lib.load_config_file(f"{name}:{arg}")


print(f"python: {sys.executable}\nalfsum_jax: {alfsum_jax.__file__}\n"
      f"jax {jax.__version__}: {jax.device_count()} {jax.devices()[0].platform} device(s); "
      f"{ACCELERATOR} runtime; Colab: {IN_COLAB}")"""

COMMON_PARAMETERS = r"""INSTALL_FROM = os.environ.get("ALFSUM_INSTALL_FROM", "")   # Colab: git URL, wheel or folder of alfsum_jax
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

config = load_config("quickstart", f"data_dir={DATA_DIR},steps={STEPS}")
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
`json_2.1.0` folder / `.tar.*` archive given as `ALFRED_ROOT`; on Colab (or with `DATA = "download"`) it
downloads ALFRED's json archive and split file from their official locations; otherwise, or offline,
it makes **synthetic** data.""",
  ),
  (
    "parameters",
    _parameters(r"""
DATA = os.environ.get("ALFSUM_EXPLORE_DATA", "auto")           # auto | real | download | synthetic
ALFRED_ROOT = os.environ.get("ALFSUM_ALFRED_ROOT", "")          # json_2.1.0 folder or .tar.* archive
DOWNLOAD_DIR = os.environ.get("ALFSUM_DOWNLOAD_DIR", "alfred_download")  # download: where the data goes
SPLIT_FILE = os.environ.get("ALFSUM_SPLIT_FILE", "")            # oct21.json
NUM_SYNTHETIC = int(os.environ.get("ALFSUM_NUM_TRAIN", 300))    # synthetic train trajectories
SPM_VOCAB = int(os.environ.get("ALFSUM_SPM_VOCAB", 4000))       # as the preprocessing's default
"""),
  ),
  ("code", SETUP),
  (
    "code",
    r"""import time, urllib.request
from alfsum_jax.data import alfred, synthetic

# ALFRED's official locations: the json archive of its download script and the split file of its repository
ALFRED_JSON_URL = "https://ai2-vision-alfred.s3-us-west-2.amazonaws.com/json_2.1.0.7z"
SPLIT_URL = "https://raw.githubusercontent.com/askforalfred/alfred/master/data/splits/oct21.json"


def download_alfred(folder):
  # ALFRED's json_2.1.0 (unpacked here) and oct21.json, or None when they cannot be reached (offline)
  os.makedirs(folder, exist_ok=True)
  try:
    for url in (SPLIT_URL, ALFRED_JSON_URL):
      path = os.path.join(folder, url.rsplit("/", 1)[-1])
      if not os.path.exists(path):
        print(f"downloading {url}")
        with urllib.request.urlopen(url, timeout=60) as response, open(path + ".part", "wb") as f:
          shutil.copyfileobj(response, f, 1 << 22)
        os.replace(path + ".part", path)
  except OSError as e:
    print(f"skipped the ALFRED download ({e}): offline? The synthetic data is used instead.")
    return None
  if not os.path.isdir(os.path.join(folder, "json_2.1.0")):
    archive = os.path.join(folder, "json_2.1.0.7z")
    if shutil.which("7z"):
      subprocess.run(["7z", "x", "-y", f"-o{folder}", archive], check=True, stdout=subprocess.DEVNULL)
    else:
      subprocess.run([sys.executable, "-m", "pip", "install", "-q", "py7zr"], check=True)
      import py7zr
      with py7zr.SevenZipFile(archive) as z:
        z.extractall(folder)
  return os.path.join(folder, "json_2.1.0"), os.path.join(folder, "oct21.json")


shared = REPO.parent / "shared" / "alfred" if REPO else None
found = None
if ALFRED_ROOT:
  found = ALFRED_ROOT, SPLIT_FILE
elif DATA in ("real", "auto") and shared and shared.is_dir():
  found = str(shared / "json_2.1.0-train-valid_seen.tar.xz"), str(shared / "oct21.json")
elif DATA == "download" or (DATA == "auto" and IN_COLAB):
  found = download_alfred(DOWNLOAD_DIR)
if found:
  root, split_file = found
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
    r"""## Questions about the episode, and their answers

The question-answering data of `alfsum_jax.data.qa` (built for every split by `python -m
alfsum_jax.data.qa_shards`): questions generated from the high-level plan, each with its type and the
answer the plan gives. Negatives ("no" answers, the wrong half of an "A or B") are drawn from the
split's step frequencies, so the split's statistics come first.""",
  ),
  (
    "code",
    r"""from alfsum_jax.data import qa

episodes = [qa.episode_from_example(e, i) for i, e in enumerate(train_examples)]
stats = qa.SplitStats.build(episodes)
asked = qa.generate(episodes[0], stats, seed=0)
print(f"{len(asked)} questions about {episodes[0].example_id}:")
for q in asked:
  print(f"  [{q.type}] {q.question} -> {q.answer}")""",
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
    "summary": load_config("t5", "target=summary").data.target_buckets[-1],
    "instructions": load_config("t5", "target=instructions").data.target_buckets[-1],
    "pddl": load_config("t5", "input=pddl").data.source_buckets[-1],
    "actions": load_config("t5", "input=actions").data.source_buckets[-1],
    "actions_compact": load_config("t5", "input=actions").data.source_buckets[-1],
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
  with the run's own config and tokenizers (`quickstart.ipynb` writes one to `runs/colab_quickstart`;
  without one, this notebook first trains the quickstart's tiny model itself);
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
WORKDIR = os.environ.get("ALFSUM_SUMMARIZE_WORKDIR", "runs/colab_quickstart")  # a trained run (none: train one)
STEPS = int(os.environ.get("ALFSUM_STEPS", 300))         # without a run: steps of the tiny model trained here
HF_T5_DIR = os.environ.get("ALFSUM_HF_T5_DIR", "")       # instead of WORKDIR: a Hugging Face T5 directory
TRAJECTORY = os.environ.get("ALFSUM_TRAJECTORY", "")     # a traj_data.json; empty: a new synthetic one
TYPED_LOG = os.environ.get("ALFSUM_TYPED_LOG", "")       # empty: an example in the model's input view
BEAM_SIZE = int(os.environ.get("ALFSUM_BEAM_SIZE", 1))
"""),
  ),
  ("code", SETUP),
  (
    "code",
    r"""import tensorflow_datasets as tfds
from alfsum_jax import checkpointing, experiment, train
from alfsum_jax.data import preprocess, synthetic

tfds.disable_progress_bar()
if HF_T5_DIR:   # a pretrained / fine-tuned Hugging Face T5 and its tokenizer, through t5_hf.from_pretrained
  config = load_config("t5", f"input=pddl,target=summary,init_from={HF_T5_DIR}")
  exp = experiment.build(config)   # reads the checkpoint with t5_hf.from_pretrained
  variables, step = {"params": exp.pretrained_params}, "(Hugging Face checkpoint)"
else:
  if checkpointing.latest_step(WORKDIR) is None:   # standalone: the quickstart's tiny model, trained here
    print(f"no trained run in {WORKDIR}: training the quickstart's tiny model for {STEPS} steps first")
    data_dir = os.path.join("colab_data", "summarize")
    alfred_root, split_file = synthetic.write_synthetic_alfred(
        os.path.join("colab_data", "summarize_raw"), num_train=120, num_valid_seen=12, num_valid_unseen=12)
    preprocess.preprocess(alfred_root, split_file, data_dir, spm_vocab_size=300, show_progress=False)
    tiny = load_config("quickstart", f"data_dir={data_dir},steps={STEPS}")
    tiny.evals.valid_seen.max_examples, tiny.progress_bar = 8, False
    train.train_and_evaluate(tiny, WORKDIR)
  config = experiment.load_run_config(WORKDIR)   # the run's own config and tokenizers: nothing else needed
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
