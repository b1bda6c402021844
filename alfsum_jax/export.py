r"""``--mode=export``: a trained T5 run as a Hugging Face model directory.

``python -m alfsum_jax.main --mode=export --workdir RUN --config.export_dir=D`` writes

- ``model.safetensors`` + ``config.json`` (``models.t5_hf.save_pretrained``, float32);
- ``generation_config.json``: the run's decode settings (beam size, length
  penalty, ``no_repeat_ngram_size``, the longest output) as ``generate()`` reads them;
- the tokenizer, loadable with ``transformers.AutoTokenizer.from_pretrained(D)``:
  a SentencePiece vocabulary as ``spiece.model`` (``T5Tokenizer``, no sentinels);
  a word vocabulary as a ``tokenizers`` WordLevel ``tokenizer.json`` whose
  pre-tokenizer, EOS and detokenizer are the project's own (``words_tokenizer_json``);
  a Hugging Face tokenizer as it was;
- ``README.md``: a model card with the data, the run's last metrics and the
  command that trains it again; ``alfsum_config.json``: the run's config.

``--config.export_push_to_hub=<repo id>`` then uploads the folder (online only).
Only T5 runs export: transformers has no conv + BiGRU model.
"""

from __future__ import annotations

import glob
import json
import os
import re
import shutil

import ml_collections

from alfsum_jax import config_lib, decoding, experiment, metrics
from alfsum_jax.config_checks import ConfigError
from alfsum_jax.contract import DECODER_START_ID, EOS_ID, PAD_ID
from alfsum_jax.data import mixture, pretrain, stepwise, tokenizers
from alfsum_jax.models import t5_hf

_SPECIAL = {"pad_token": "<pad>", "eos_token": "</s>", "unk_token": "<unk>"}


def words_tokenizer_json(tok: tokenizers.WordTokenizer) -> str:
  """A ``tokenizers`` serialisation of a word vocabulary that encodes and decodes as ours.

  Encoding: whitespace split, then the pieces of ``tokenizers.split_words``'
  pattern, unknown words -> ``<unk>``, ``</s>`` appended (as T5's tokenizer
  does). Decoding: a space before every word but the punctuation that
  ``join_words`` glues to the word before (those become ``##``-continuations
  of a WordPiece decoder).
  """
  from tokenizers import Regex, Tokenizer, decoders, models, pre_tokenizers, processors

  backend = Tokenizer(models.WordLevel({w: i for i, w in enumerate(tok.words)}, unk_token="<unk>"))
  backend.pre_tokenizer = pre_tokenizers.Sequence(
    [
      pre_tokenizers.WhitespaceSplit(),
      pre_tokenizers.Split(Regex(tokenizers.WORD_PATTERN), behavior="isolated"),
    ]
  )
  backend.post_processor = processors.TemplateProcessing(
    single="$A </s>", pair="$A </s> $B </s>", special_tokens=[("</s>", EOS_ID)]
  )
  glued = [
    decoders.Replace(Regex("^" + re.escape(c) + "$"), "##" + c) for c in tokenizers.NO_SPACE_BEFORE
  ]
  wordpiece = decoders.WordPiece(prefix="##", cleanup=False)  # keeps a first token's "##"
  backend.decoder = decoders.Sequence([*glued, wordpiece, decoders.Replace(Regex("^##"), "")])
  return backend.to_str()


def _write_json(path: str, data: dict) -> None:
  with open(path, "w") as fh:
    json.dump(data, fh, indent=2, sort_keys=True)
    fh.write("\n")


def write_tokenizer(tok, out_dir: str, max_length: int) -> str:
  """Writes ``tok`` in a form ``AutoTokenizer`` loads; returns the tokenizer class name."""
  if isinstance(tok, tokenizers.HFTokenizer):
    tok._tok.save_pretrained(out_dir)
    return type(tok._tok).__name__
  if isinstance(tok, tokenizers.SentencePieceTokenizer):
    shutil.copyfile(tok.path, os.path.join(out_dir, "spiece.model"))
    cls = "T5Tokenizer"
    extra = {"extra_ids": 0}
  elif isinstance(tok, tokenizers.WordTokenizer):
    with open(os.path.join(out_dir, "tokenizer.json"), "w", encoding="utf-8") as fh:
      fh.write(words_tokenizer_json(tok))
    cls = "PreTrainedTokenizerFast"
    extra = {"clean_up_tokenization_spaces": False}
  else:
    raise TypeError(f"no Hugging Face form for a {type(tok).__name__}")
  _write_json(
    os.path.join(out_dir, "tokenizer_config.json"),
    {"tokenizer_class": cls, "model_max_length": max_length, **_SPECIAL, **extra},
  )
  _write_json(os.path.join(out_dir, "special_tokens_map.json"), dict(_SPECIAL))
  return cls


def generation_config(settings: decoding.DecodeSettings) -> dict:
  """The decode settings as transformers' ``GenerationConfig`` fields.

  ``max_length`` counts the decoder start token, as ``generate()`` does for
  encoder-decoder models: ``settings.max_len`` generated tokens at most.
  """
  config = {
    "decoder_start_token_id": DECODER_START_ID,
    "eos_token_id": EOS_ID,
    "pad_token_id": PAD_ID,
    "max_length": settings.max_len + 1,
    "num_beams": settings.beam_size,
    "do_sample": False,
  }
  if settings.beam_size > 1:
    config.update(length_penalty=settings.length_penalty, early_stopping=True)
  if settings.no_repeat_ngram:
    config["no_repeat_ngram_size"] = settings.no_repeat_ngram
  return config


def _last_metrics(workdir: str) -> tuple[str, dict] | None:
  """The newest eval metrics JSON of a run (``eval/metrics_*.json``), or None."""
  paths = sorted(glob.glob(os.path.join(workdir, "eval", "metrics_*.json")), key=os.path.getmtime)
  if not paths:
    return None
  with open(paths[-1]) as fh:
    return os.path.basename(paths[-1])[len("metrics_") : -len(".json")], json.load(fh)


def model_card(config: ml_collections.ConfigDict, workdir: str, step: int, tok_class: str) -> str:
  data = config.data
  task = data.get("task", "summary")
  if task == pretrain.SPAN_CORRUPTION:
    what = (
      "A T5 pretrained with alfsum_jax by span corruption on the distinct texts of ALFRED's "
      f"train split ({', '.join(data.pretrain_views)}): it fills dropped spans, each marked by "
      "the unknown-word id. Fine-tune it with `--config.init_from=<this folder>` "
      "(configs/pretrain.py)."
    )
  elif task == mixture.MIXTURE:
    prefixes = ", ".join(f"`{p}` for {t}" for t, p in mixture.PREFIXES.items())
    what = (
      "A T5 trained with alfsum_jax on several rows at once "
      f"({', '.join(data.mixture_rows)}) of the ALFRED dataset: the input is the row's view "
      f"after a prefix naming the target ({prefixes})."
    )
    if data.get("mixture_context", 0):
      what += (
        f" The prefixed input is followed by `{mixture.CONTEXT_MARK}` and the annotations of the "
        f"{data.mixture_context} ALFRED train trajectories whose input words (navigation steps "
        "left out) overlap it most, nearest first (`--mode=predict` in alfsum_jax builds it)."
      )
      if data.get("retrieval", "words") == "steps_idf":
        what += (
          " The overlap counts whole steps as well as words, each weighted by its inverse "
          "document frequency over the train trajectories."
        )
  elif task == stepwise.STEPWISE:
    mark = stepwise.MARK
    if data.get("step_context", "local") == "plan":
      given = (f"the whole high-level PDDL plan with `{mark}` before the step to describe "
               f"(`GotoLocation dresser, {mark} PickupObject alarmclock, ...`)")  # fmt: skip
    else:
      given = (f"one high-level PDDL step, then `{mark}` and the previous step's arguments "
               f"(`PickupObject alarmclock {mark} dresser`)")  # fmt: skip
    what = (
      "A T5 trained with alfsum_jax to write a robot's step instructions one plan step at a "
      f"time, on the ALFRED dataset: the input is {given}, the output that step's "
      "instruction; a trajectory's instructions are its steps' outputs joined with a space."
    )
  else:
    what = (
      f"A T5 trained with alfsum_jax to turn a robot's `{data.source_view}` record into its "
      f"`{data.target_view}`, on the ALFRED dataset (train split; the paper: *Summarizing a "
      "virtual robot's past actions in natural language*)."
    )
  lines = [
    "---",
    "library_name: transformers",
    "pipeline_tag: text2text-generation",
    "tags: [t5, alfred, robotics, summarization, alfsum_jax]",
    "---",
    "",
    f"# {os.path.basename(os.path.abspath(workdir))}",
    "",
    what,
    "",
    f"- checkpoint step {step}; tokenizer `{tok_class}` from `{data.source_tokenizer}`",
    "- inputs as the project's views write them"
    + (" (no task prefix)" if task == "summary" else "")
    + "; outputs generated with "
    "`generation_config.json` (the run's decode settings)",
    "",
    "```python",
    "from transformers import AutoTokenizer, T5ForConditionalGeneration",
    'tok = AutoTokenizer.from_pretrained("<this folder>")',
    'model = T5ForConditionalGeneration.from_pretrained("<this folder>")',
    'ids = tok("GotoLocation countertop, PickupObject apple, ...", return_tensors="pt").input_ids',
    "print(tok.decode(model.generate(ids)[0], skip_special_tokens=True))",
    "```",
    "",
  ]
  last = _last_metrics(workdir)
  if last is None:
    lines += ["No evaluation was found in the run (`--mode=eval` writes one).", ""]
  else:
    name, values = last
    lines += [
      f"## Metrics: {name}, checkpoint step {values.get('checkpoint_step', '?')} "
      f"({values.get('num_examples', '?')} examples)",
      "",
      "The paper's columns (ROUGE recall / F1 and BLEU, 0-1 scale) in both protocols: one "
      "annotation as the reference, and all of a trajectory's annotations.",
      "",
      metrics.protocol_table(values, name=name),
      "",
    ]
  lines += [
    "## Training",
    "",
    "The run's config is `alfsum_config.json`. To train it again:",
    "",
    "```bash",
    f"python -m alfsum_jax.main --config run:{os.path.abspath(workdir)} --workdir <new run>",
    "```",
    "",
  ]
  return "\n".join(lines)


def push_to_hub(out_dir: str, repo_id: str) -> None:
  if config_lib.hub_offline():
    raise ConnectionError(
      f"export_push_to_hub={repo_id!r}: HF_HUB_OFFLINE is set, so nothing can be pushed; "
      f"the export is in {out_dir} (upload it later with `hf upload {repo_id} {out_dir}`)"
    )
  from huggingface_hub import HfApi

  api = HfApi()
  api.create_repo(repo_id, exist_ok=True)
  api.upload_folder(folder_path=out_dir, repo_id=repo_id)


def run(config: ml_collections.ConfigDict, workdir: str) -> dict:
  out_dir = config.get("export_dir", "")
  if not out_dir:
    raise ConfigError("--mode=export: set --config.export_dir to the folder to write")
  if config.model.name != "t5":
    raise ConfigError(
      f"--mode=export: config.model.name={config.model.name!r}: only T5 runs export to "
      "Hugging Face (transformers has no conv + BiGRU model)"
    )
  exp, variables, step = experiment.load_for_inference(config, workdir)
  os.makedirs(out_dir, exist_ok=True)
  t5_hf.save_pretrained(exp.module.config, variables["params"], out_dir)
  _write_json(os.path.join(out_dir, "generation_config.json"), generation_config(exp.decode))
  tok_class = write_tokenizer(exp.target_tok, out_dir, exp.spec.source_buckets[-1])
  run_config = os.path.join(workdir, experiment.RUN_CONFIG)
  if os.path.isfile(run_config):
    shutil.copyfile(run_config, os.path.join(out_dir, "alfsum_config.json"))
  with open(os.path.join(out_dir, "README.md"), "w") as fh:
    fh.write(model_card(config, workdir, step, tok_class))
  print(f"exported step {step} of {workdir} to {out_dir} ({tok_class})")
  if config.get("export_push_to_hub", ""):
    push_to_hub(out_dir, config.export_push_to_hub)
  return {"export_dir": out_dir, "step": step, "tokenizer_class": tok_class}
