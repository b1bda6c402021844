"""Shared config defaults, the ``key=value`` argument parser of config files, and loading one.

Config files in ``configs/`` define ``get_config(arg)``; ``arg`` is the text
after ``:`` in ``--config configs/t5.py:input=pddl,target=summary,size=base``.
:func:`load_config_file` gives what ``--config`` gives ``main``, for notebooks,
tests and benchmarks. Checking a config's values is ``experiment.validate_config``.
"""

from __future__ import annotations

import importlib.resources
import importlib.util
import os

import ml_collections
from ml_collections import config_dict

VIEW_ALIASES = {
  "pddl": "pddl",
  "actions": "actions",
  "actions_compact": "actions_compact",
  "summary": "summary",
  "sum": "summary",
  "instructions": "instructions",
  "inst": "instructions",
  "images": None,
  "frames": None,
}


_BOOLEANS = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}
_T5_INT_FIELDS = ("d_model", "d_kv", "d_ff", "num_layers", "num_decoder_layers", "num_heads")


def parse_arg(arg: str | None, **defaults) -> ml_collections.ConfigDict:
  """``"a=1,b=x,smoke"`` -> ConfigDict; keys must exist in ``defaults`` (typo -> error)."""
  out = ml_collections.ConfigDict(defaults)
  for item in filter(None, (arg or "").split(",")):
    key, _, value = item.partition("=")
    if key not in defaults:
      raise KeyError(f"config argument {key!r} unknown; expected one of {sorted(defaults)}")
    default = defaults[key]
    if not value and isinstance(default, bool):
      out[key] = True
    elif isinstance(default, bool):
      if value.lower() not in _BOOLEANS:
        raise ValueError(f"config argument {key}={value!r}: expected one of {sorted(_BOOLEANS)}")
      out[key] = _BOOLEANS[value.lower()]
    elif isinstance(default, int):
      out[key] = int(value)
    elif isinstance(default, float):
      out[key] = float(value)
    else:
      out[key] = value
  return out


def view(name: str) -> str | None:
  if name not in VIEW_ALIASES:
    raise KeyError(f"unknown text view {name!r}; expected one of {sorted(VIEW_ALIASES)}")
  return VIEW_ALIASES[name]


_DECODE = dict(
  beam_size=1,
  length_penalty=0.6,
  max_len=0,
  no_repeat_ngram=0,
  mbr_samples=0,
  epsilon=0.02,
  temperature=1.0,
  mbr_utility="rougeL",
  retrieved=0,
  mbr_references="samples",
  mbr_sample_weight=0.5,
  retrieval="",
  retrieved_sharpness=0.0,
  mbr_likelihood=0.0,
  mbr_likelihood_alpha=0.5,
  seed=0,
)


def decode_overrides() -> ml_collections.ConfigDict:
  """A ``decode`` block with every field unset (None): the ones set replace a saved run's own
  (e.g. ``--config.pipeline.text_decode.beam_size=4``)."""
  return ml_collections.ConfigDict(
    {k: config_dict.placeholder(type(v)) for k, v in _DECODE.items()}
  )


def base_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.init_from = ""  # Hugging Face T5 dir / hub id, or another run's workdir (params only)
  c.resume = ""  # another run's workdir: continue its state and data iterator

  c.model = ml_collections.ConfigDict()
  c.model.name = "t5"
  c.model.kernels = "auto"  # 'cpu' / 'xla' kernels; auto: by the platform (alfsum_jax.backends)
  # T5: a named size (models.t5.SIZES) or 'pretrained' (init_from's); a shape field set here
  # overrides the size's (and must match a pretrained checkpoint).
  c.model.t5 = ml_collections.ConfigDict(
    dict(
      size="small",
      **{k: config_dict.placeholder(int) for k in _T5_INT_FIELDS},
      feed_forward_proj=config_dict.placeholder(str),
      tie_word_embeddings=config_dict.placeholder(bool),
      scale_decoder_outputs=config_dict.placeholder(bool),
      dropout_rate=0.1,
      dtype="float32",
      param_dtype="float32",
      scan_layers=False,
      remat=False,
    )
  )
  c.model.rnn = ml_collections.ConfigDict(
    dict(
      conv_channels=(128, 32),
      hidden=512,
      num_layers=3,
      embed_dim=512,
      decoder_input_dim=512,
      dropout=0.1,
      batch_norm=False,
      attention="image",
      dtype="float32",
    )
  )

  c.data = ml_collections.ConfigDict(
    dict(
      data_dir="data/alfred",
      source_view="pddl",
      target_view="summary",
      source_tokenizer="spm",
      target_tokenizer="spm",
      source_buckets=(32, 64, 128),
      target_buckets=(16, 32, 64),
      frame_buckets=(64, 128, 256),
      feature_channels=512,
      batch_size=32,
      dedup_eval=True,
      # how a trajectory's nearest train trajectories are found (the retrieved context of
      # data.mixture_context, MBR's retrieved references): data.views.RETRIEVALS
      retrieval="words",
      length_grouping=0,  # > 0: length-grouped train batches, sorted in windows of this many batches
      read_threads=1,
      prefetch_batches=4,
      # False: let init_from's model have another vocabulary than a spm / words tokenizer (a
      # random-weight stand-in such as bench/t5_base_e2e.py's; ids it lacks decode as <unk>)
      check_vocab=True,
    )
  )  # train batches made ahead in a background thread

  c.optimizer = ml_collections.ConfigDict(
    dict(
      name="adamw",
      learning_rate=1e-3,
      warmup_steps=200,
      schedule="cosine",
      final_lr_fraction=0.05,
      b1=0.9,
      b2=0.98,
      eps=1e-9,
      weight_decay=0.01,
      grad_clip=1.0,
    )
  )
  c.loss = ml_collections.ConfigDict(dict(label_smoothing=0.0, z_loss=0.0, normalizing_factor=0.0))
  c.accum_steps = 1

  c.num_train_steps = 2000
  c.max_train_seconds = 0.0  # > 0: stop (checkpoint + final eval) once this wall time is spent
  c.log_every = 50
  c.eval_every = 500
  c.checkpoint_every = 500
  c.keep_checkpoints = 3
  # eval / predict / export: the mean params of the newest N kept checkpoints (0 or 1: the newest)
  c.average_checkpoints = 0
  # eval / predict: other runs of the same model and data (comma-separated workdirs) decoded with
  # this one as an ensemble (the mean of the members' next-token probabilities)
  c.ensemble = ""
  c.async_checkpoints = True
  c.progress_bar = True
  c.num_samples_logged = 8

  # no_repeat_ngram > 0: never repeat an n-gram of the output (transformers' no_repeat_ngram_size);
  # mbr_samples > 0: minimum-Bayes-risk decoding over the usual output and that many samples
  # (epsilon sampling at this temperature), keeping the highest expected mbr_utility;
  # retrieved = K > 0: the annotations of the K train trajectories with the most similar input
  # join the candidates (alfsum_jax.retrieval); mbr_references: what the expected utility is
  # taken over ('samples', the 'retrieved' annotations, or 'both': mbr_sample_weight of it over
  # the samples, the rest over the annotations); retrieval: how those trajectories are found
  # ('' = data.retrieval); retrieved_sharpness p > 0: each annotation weighs its trajectory's
  # overlap to the power p in the expectation; mbr_likelihood lam > 0: each candidate's expected
  # utility gains lam * log p(candidate | input) / length ** mbr_likelihood_alpha (the model judges
  # its own and the retrieved candidates alike)
  c.decode = ml_collections.ConfigDict(dict(_DECODE))
  c.evals = ml_collections.ConfigDict()
  c.evals.valid_seen = ml_collections.ConfigDict(
    dict(split="valid_seen", dedup=True, max_examples=0)
  )

  c.mesh = ml_collections.ConfigDict(dict(data=-1, fsdp=1))
  c.peak_flops_per_device = 0.0  # e.g. 197e12 (v5e bf16), 989e12 (H100 bf16); 0: no MFU

  # main --mode=compile (alfsum_jax.aot): a TPU topology such as v5e:2x4 ('' = this job's devices);
  # vocabulary sizes where the tokenizers are not on this machine (0: the checkpoint's or 32128)
  c.compile = ml_collections.ConfigDict(
    dict(
      topology="",
      programs=("train", "eval", "decode"),
      find_max_batch=False,
      max_batch_limit=4096,
      vocab_size=0,
      source_vocab_size=0,
    )
  )

  # main --mode=eval / predict
  c.eval_split = "valid_seen"
  c.eval_dedup = True
  c.eval_task = ""  # a QA / joint run (configs/qa.py): 'qa' or 'summarize' ('' = its own task)
  c.eval_row = ""  # a multi-task run (configs/multitask.py): the row --mode=eval scores
  # MBR decoding: also write eval/pools_*.json, every candidate MBR chose from with the model's
  # log-probability of it, for python -m alfsum_jax.mbr_tune to choose again under other settings
  c.eval_save_pools = False
  c.predict_input = ""
  c.predict_output = ""  # several inputs: the JSONL to write ('' = workdir/predict/...)
  c.question = ""  # a QA / joint run (configs/qa.py): the question asked of predict_input
  # main --mode=export: the Hugging Face folder to write, and a hub repo id to push it to
  c.export_dir = ""
  c.export_push_to_hub = ""
  return c


def apply_smoke(c: ml_collections.ConfigDict) -> None:
  """Shrinks a config so that it runs in seconds on one CPU."""
  c.model.t5.size = "tiny"
  c.model.rnn.update(
    dict(conv_channels=(8, 4), hidden=32, num_layers=1, embed_dim=32, decoder_input_dim=32)
  )
  c.data.batch_size = 8
  c.data.source_buckets = (64, 256)
  c.data.target_buckets = (32, 128)
  c.data.frame_buckets = (32, 128)
  c.data.length_grouping = 0
  c.num_train_steps = 6
  c.log_every = 2
  c.eval_every = 0
  c.checkpoint_every = 3
  c.optimizer.warmup_steps = 2
  c.evals.valid_seen.max_examples = 16
  c.decode.max_len = 24


QA_TASKS = ("qa", "joint")  # data.task of a run that answers questions (data.qa_shards)


def qa_words(qa_dir: str) -> str:
  """The tokenizer spec of the QA word vocabulary (``words:qa``) that ``qa_shards`` wrote in
  ``qa_dir`` (''/the data_dir: ``words:qa`` itself)."""
  return os.path.join(qa_dir, "tokenizers", "words_qa.json") if qa_dir else "words:qa"


def qa_source_buckets(view: str) -> tuple[int, ...]:
  """Source lengths of a QA / joint prompt: the question (about 10-30 tokens) before the context
  view (``none``: no context)."""
  if view == "none":
    return (32, 64)
  return (192, 320, 576, 832) if view in ("actions", "actions_compact") else (64, 128, 192)


def set_qa_task(
  c: ml_collections.ConfigDict, task: str, qa_dir: str, summary_repeat: int, where: str
) -> None:
  """Makes ``c`` train a QA / joint task (``data.qa_shards``): its data fields and targets.

  ``where`` names the config file in the error of an unknown task.
  """
  if task not in QA_TASKS:
    raise ValueError(f"{where}: task={task!r}, expected 'qa' or 'joint'")
  c.data.task = task
  c.data.qa_dir = qa_dir
  c.data.summary_repeat = summary_repeat
  c.data.target_view = "answer"
  c.data.target_buckets = (8, 16, 32) if task == "qa" else (16, 32, 48)


def set_qa_evals(c: ml_collections.ConfigDict, smoke: bool) -> None:
  """The evals of a QA / joint run (after :func:`apply_smoke`): ``qa``: valid_seen scored per
  question type (``qa/*``); ``joint``: that as ``valid_seen_qa`` and the summarize prompt's
  summaries as ``valid_seen_summary``."""
  eval_qa = dict(split="valid_seen", dedup=True, max_examples=16 if smoke else 0, task="qa")
  if c.data.task == "qa":
    c.evals.valid_seen = eval_qa
  else:
    del c.evals["valid_seen"]
    c.evals.valid_seen_qa = eval_qa
    c.evals.valid_seen_summary = dict(eval_qa, task="summarize")


def hub_offline() -> bool:
  """Whether ``HF_HUB_OFFLINE`` is set, read now and with huggingface_hub's true words."""
  return os.environ.get("HF_HUB_OFFLINE", "0").lower() in ("1", "true", "yes", "on")


def flatten(tree, prefix: str = "") -> dict:
  """``{'a': {'b': 1}}`` (a config's ``to_dict()``) -> ``{'a.b': 1}``."""
  out = {}
  for key, value in tree.items():
    if isinstance(value, dict):
      out.update(flatten(value, f"{prefix}{key}."))
    else:
      out[f"{prefix}{key}"] = value
  return out


def shipped_configs() -> dict[str, str]:
  """The config files that ship with the package: name -> path (``t5`` -> ``.../configs/t5.py``)."""
  folder = importlib.resources.files("alfsum_jax.configs")
  return {
    entry.name[:-3]: str(entry)
    for entry in folder.iterdir()
    if entry.name.endswith(".py") and not entry.name.startswith("_")
  }


def resolve_config_path(path_and_arg: str) -> str:
  """``path[:arg]`` with ``path`` made a file that exists, from any working directory.

  An existing file is used as given. Otherwise a shipped config is looked up by
  name: ``t5``, ``t5.py`` and ``configs/t5.py`` all name the package's
  ``configs/t5.py`` (so ``--config configs/t5.py:smoke`` works outside the
  checkout too).
  """
  path, sep, arg = path_and_arg.partition(":")
  if os.path.isfile(path):
    return path_and_arg
  name = os.path.basename(path)
  name = name[:-3] if name.endswith(".py") else name
  shipped = shipped_configs()
  parent = os.path.dirname(path)
  if name in shipped and parent in ("", "configs"):
    return shipped[name] + sep + arg
  raise FileNotFoundError(
    f"config file {path!r} not found (from {os.getcwd()}), and it is not one of the "
    f"shipped configs: {', '.join(sorted(shipped))} (e.g. --config t5:input=pddl)"
  )


# The arguments that configs built on configs/t5.py for this CPU take (multitask, stepwise), with
# their defaults: the 6.2M T5 and the word vocabulary shared by every view.
CPU_T5_ARGS = dict(
  size="cpu_small", smoke=False, init_from="", tokenizer="words:all", data_dir="data/alfred"
)


def t5_config(a: ml_collections.ConfigDict, source: str, target: str) -> ml_collections.ConfigDict:
  """``configs/t5.py``'s config for a config built on it (qa, multitask, pretrain, stepwise):
  views ``source`` -> ``target``, ``a.data_dir``, and ``a``'s ``size``, ``init_from`` and
  ``tokenizer`` where it has them set."""
  arg = f"input={source},target={target},data_dir={a.data_dir}"
  for key in ("size", "init_from", "tokenizer"):
    if a.get(key):
      arg += f",{key}={a[key]}"
  return load_config_file("t5:" + arg)


def load_config_file(path_and_arg: str) -> ml_collections.ConfigDict:
  """``get_config(arg)`` of ``path[:arg]``, as ``--config path:arg`` gives it to main.

  ``path``: a config file, or a shipped config's name (:func:`resolve_config_path`).
  """
  path, _, arg = resolve_config_path(path_and_arg).partition(":")
  spec = importlib.util.spec_from_file_location(f"config_{os.path.basename(path)[:-3]}", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(arg or None)
