"""Tokenizers: a Hugging Face tokenizer, the dataset's SentencePiece model, word vocabularies.

All three share one small interface (``encode(text) -> list[int]`` without EOS,
``decode(ids) -> str`` stopping at EOS, ``vocab_size``) and the id
conventions of :mod:`alfsum_jax.contract`: PAD = 0, EOS = 1, UNK = 2.

Specs accepted by :func:`load_tokenizer`:

``spm``            the SentencePiece unigram model trained on the train split by
                   the preprocessing (``<data_dir>/tokenizers/spm.model``)
``words:<view>``   the word vocabulary of one text view (``summary``,
                   ``instructions``, ``pddl``, ``actions``, ...), the RNN models'
                   "task-dependent word vocabulary"; ``words:all`` is the union
                   of every view's words (a shared vocabulary for T5 from scratch)
``hf:<dir|hub id>`` a Hugging Face tokenizer (e.g. the ``t5-base`` one, or the
                   directory of a checkpoint); offline, a hub id fails clearly
a path             a ``.model`` SentencePiece file or a words ``.json`` file
"""

from __future__ import annotations

import collections
from collections.abc import Iterable
import hashlib
import json
import os
import re
import shutil

import sentencepiece as spm

from alfsum_jax import config_lib
from alfsum_jax.contract import EOS_ID, PAD_ID, UNK_ID

_SPECIALS = ("<pad>", "</s>", "<unk>")
MIN_PLAUSIBLE_VOCAB = 1000
WORD_PATTERN = r"[A-Za-z0-9]+(?:'[A-Za-z]+)?|[^\sA-Za-z0-9]"  # split_words' tokens
NO_SPACE_BEFORE = ".,;:!?)'"  # join_words glues these to the word before
_WORD_RE = re.compile(WORD_PATTERN)


class TokenizerError(ValueError):
  pass


def _cut_at_eos(ids: Iterable[int]) -> list[int]:
  out = []
  for i in ids:
    i = int(i)
    if i == EOS_ID:
      break
    if i != PAD_ID:
      out.append(i)
  return out


class SentencePieceTokenizer:
  """A SentencePiece model used directly (fast; no transformers wrapper)."""

  def __init__(self, model_path: str):
    if not os.path.isfile(model_path):
      raise TokenizerError(f"{model_path}: SentencePiece model not found")
    self.path = model_path
    self._sp = spm.SentencePieceProcessor(model_file=model_path)
    if (self._sp.pad_id(), self._sp.eos_id(), self._sp.unk_id()) != (PAD_ID, EOS_ID, UNK_ID):
      raise TokenizerError(
        f"{model_path}: expected pad/eos/unk ids 0/1/2 (T5 convention), got "
        f"{self._sp.pad_id()}/{self._sp.eos_id()}/{self._sp.unk_id()}"
      )
    self.vocab_size = self._sp.get_piece_size()

  def encode(self, text: str) -> list[int]:
    return self._sp.encode(text)

  def encode_batch(self, texts: list[str]) -> list[list[int]]:
    return self._sp.encode(texts)

  def decode(self, ids: Iterable[int]) -> str:
    size = self.vocab_size  # a model of a larger vocabulary (data.check_vocab=False): <unk>
    return self._sp.decode([i if i < size else UNK_ID for i in _cut_at_eos(ids)])


def train_sentencepiece(texts: Iterable[str], out_path: str, vocab_size: int = 4000) -> str:
  """Trains a unigram model on ``texts`` (T5 ids: pad 0, eos 1, unk 2, no bos)."""
  os.makedirs(os.path.dirname(out_path) or ".", exist_ok=True)
  prefix = out_path[: -len(".model")] if out_path.endswith(".model") else out_path
  spm.SentencePieceTrainer.train(
    sentence_iterator=iter(texts),
    model_prefix=prefix,
    vocab_size=vocab_size,
    model_type="unigram",
    character_coverage=1.0,
    pad_id=PAD_ID,
    eos_id=EOS_ID,
    unk_id=UNK_ID,
    bos_id=-1,
    hard_vocab_limit=False,
    num_threads=os.cpu_count() or 1,
    minloglevel=2,
    split_digits=True,
  )
  return prefix + ".model"


def split_words(text: str) -> list[str]:
  """Words and single punctuation marks; case kept."""
  return _WORD_RE.findall(text)


def count_words(texts: Iterable[str]) -> collections.Counter:
  """``split_words`` counts over all ``texts`` (one regex pass over them joined by newlines:
  no word spans a line break, so the counts are those of splitting text by text)."""
  return collections.Counter(_WORD_RE.findall("\n".join(texts)))


def join_words(words: Iterable[str]) -> str:
  out = ""
  for word in words:
    if out and not (word[0] in NO_SPACE_BEFORE or word.startswith("'")):
      out += " "
    out += word
  return out


class WordTokenizer:
  """A word-level vocabulary (``split_words`` tokens) with PAD/EOS/UNK first."""

  def __init__(self, words: list[str], path: str = "<memory>"):
    if tuple(words[:3]) != _SPECIALS:
      raise TokenizerError(f"{path}: a word vocabulary must start with {_SPECIALS}")
    self.path = path
    self.words = list(words)
    self._ids = {w: i for i, w in enumerate(self.words)}
    self.vocab_size = len(self.words)

  @classmethod
  def build(
    cls, texts: Iterable[str], min_count: int = 1, max_size: int | None = None
  ) -> WordTokenizer:
    return cls.from_counts(count_words(texts), min_count, max_size)

  @classmethod
  def from_counts(
    cls, counts: collections.Counter, min_count: int = 1, max_size: int | None = None
  ) -> WordTokenizer:
    """The vocabulary of ``count_words`` counts: by count, then alphabetically; rare words cut."""
    ranked = sorted((w for w, c in counts.items() if c >= min_count), key=lambda w: (-counts[w], w))
    if max_size is not None:
      ranked = ranked[: max_size - len(_SPECIALS)]
    return cls(list(_SPECIALS) + ranked)

  @classmethod
  def load(cls, path: str) -> WordTokenizer:
    try:
      with open(path, encoding="utf-8") as f:
        data = json.load(f)
    except FileNotFoundError:
      raise TokenizerError(f"{path}: word vocabulary not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
      raise TokenizerError(f"{path}: not a JSON word vocabulary ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("words"), list):
      raise TokenizerError(f"{path}: field 'words': expected a list of strings")
    return cls(data["words"], path)

  def save(self, path: str) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
      json.dump({"words": self.words}, f, ensure_ascii=False)

  def encode(self, text: str) -> list[int]:
    return [self._ids.get(w, UNK_ID) for w in split_words(text)]

  def encode_batch(self, texts: list[str]) -> list[list[int]]:
    return [self.encode(t) for t in texts]

  def decode(self, ids: Iterable[int]) -> str:
    size = self.vocab_size
    return join_words(self.words[i if i < size else UNK_ID] for i in _cut_at_eos(ids))


class HFTokenizer:
  """A transformers tokenizer (fast where available) from a directory or hub id."""

  def __init__(self, name_or_path: str, expected_vocab: int | None = None):
    from transformers import AutoTokenizer

    local = os.path.isdir(name_or_path)
    try:
      tok = AutoTokenizer.from_pretrained(
        name_or_path, local_files_only=local or config_lib.hub_offline()
      )
    except (OSError, ValueError) as e:
      raise TokenizerError(
        f"{name_or_path}: cannot load a tokenizer ({e}). Offline, pass a local directory "
        "holding spiece.model or tokenizer.json (e.g. a saved t5-base checkpoint)."
      ) from None
    check_tokenizer(tok, name_or_path, expected_vocab)
    self.path = name_or_path
    self._tok = tok
    self.vocab_size = len(tok)

  def encode(self, text: str) -> list[int]:
    return self._tok(text, add_special_tokens=False)["input_ids"]

  def encode_batch(self, texts: list[str]) -> list[list[int]]:
    return self._tok(texts, add_special_tokens=False)["input_ids"]

  def decode(self, ids: Iterable[int]) -> str:
    return self._tok.decode(_cut_at_eos(ids), skip_special_tokens=True)


def check_tokenizer(
  tokenizer, path, expected_vocab: int | None = None, *, min_vocab: int = MIN_PLAUSIBLE_VOCAB
):
  """Refuses the offline placeholder and vocabularies that do not fit the model; returns it.

  ``T5Tokenizer.from_pretrained('t5-small')`` without a hub can hand back a
  ~100-token placeholder vocabulary without any error; training on it would
  "work" and silently produce garbage. A T5 tokenizer (``len`` with
  sentinels, e.g. 32100) must also fit the model's padded vocabulary (e.g.
  32128) and not be far smaller than it.
  """
  size = len(tokenizer)
  if size < min_vocab:
    raise TokenizerError(
      f"Tokenizer from {path} has only {size} tokens (< {min_vocab}): this looks like the offline "
      "placeholder, not the real vocabulary. Pass a local directory that holds the checkpoint's spiece.model "
      "or tokenizer.json."
    )
  if expected_vocab is not None and not 0.9 * expected_vocab <= size <= expected_vocab:
    raise TokenizerError(
      f"Tokenizer from {path} has {size} tokens but the model expects {expected_vocab} "
      f"(its vocab_size is {expected_vocab}): they do not belong together (ids would be out of "
      "range or the model unused)."
    )
  ids = (tokenizer.pad_token_id, tokenizer.eos_token_id)
  if ids != (PAD_ID, EOS_ID):
    raise TokenizerError(f"{path}: expected pad/eos ids 0/1 (T5 convention), got {ids[0]}/{ids[1]}")
  return tokenizer


def tokenizer_dir(data_dir: str) -> str:
  return os.path.join(data_dir, "tokenizers")


def load_tokenizer(spec: str, data_dir: str | None = None):
  """A tokenizer from a spec (see the module docstring)."""
  if spec == "spm" or spec.startswith("words:"):
    if data_dir is None:
      raise TokenizerError(f"tokenizer {spec!r} lives with a preprocessed dataset: pass data_dir")
    path = spec_file(spec, data_dir)
    return SentencePieceTokenizer(path) if spec == "spm" else WordTokenizer.load(path)
  if spec.startswith("hf:"):
    return HFTokenizer(spec[3:])
  if spec.endswith(".model"):
    return SentencePieceTokenizer(spec)
  if spec.endswith(".json"):
    return WordTokenizer.load(spec)
  raise TokenizerError(
    f"unknown tokenizer spec {spec!r} (expected spm, words:<view>, hf:<path>, or a file)"
  )


# -- a run's own copies ---------------------------------------------------------------------

RUN_TOKENIZERS = "tokenizers"
MANIFEST = "manifest.json"


def spec_file(spec: str, data_dir: str | None = None) -> str | None:
  """The one file a spec loads from, or None for ``hf:`` specs (resolved as transformers does)."""
  if spec == "spm":
    return os.path.join(tokenizer_dir(data_dir or ""), "spm.model")
  if spec.startswith("words:"):
    return os.path.join(tokenizer_dir(data_dir or ""), f"words_{spec[6:]}.json")
  if spec.endswith((".model", ".json")) and not spec.startswith("hf:"):
    return spec
  return None


def _sha256(path: str) -> str:
  digest = hashlib.sha256()
  with open(path, "rb") as fh:
    for chunk in iter(lambda: fh.read(1 << 20), b""):
      digest.update(chunk)
  return digest.hexdigest()


def snapshot(specs: Iterable[str], data_dir: str, run_dir: str) -> dict:
  """Copies each spec's file into ``run_dir/tokenizers`` with its sha256 in ``manifest.json``.

  A trained run then carries the vocabularies it was trained with: eval and
  predict need neither the dataset folder nor the working directory it ran in.
  Returns the manifest (``spec -> {file, sha256}``; ``hf:`` specs are recorded
  without a file).
  """
  folder = os.path.join(run_dir, RUN_TOKENIZERS)
  os.makedirs(folder, exist_ok=True)
  manifest = {}
  for spec in dict.fromkeys(specs):
    path = spec_file(spec, data_dir)
    if path is None:
      manifest[spec] = {"file": None, "sha256": None}
      continue
    name = os.path.basename(path)
    shutil.copyfile(path, os.path.join(folder, name))
    manifest[spec] = {"file": name, "sha256": _sha256(path)}
  tmp = os.path.join(folder, MANIFEST + ".tmp")
  with open(tmp, "w") as fh:
    json.dump(manifest, fh, indent=1)
  os.replace(tmp, os.path.join(folder, MANIFEST))
  return manifest


def run_specs(run_dir: str) -> dict[str, str] | None:
  """``spec -> path of the run's verified copy``, or None if the run has no copies.

  Every copied file is checked against its manifest hash: a changed or
  truncated vocabulary would silently map ids to other words.
  """
  verified = _verified_copies(run_dir)
  return None if verified is None else verified[0]


def _verified_copies(run_dir: str) -> tuple[dict[str, str], dict[str, str | None]] | None:
  """``(spec -> verified copy, spec -> sha256)`` of a run's tokenizer copies, from one read of
  its manifest (:func:`run_specs`, :func:`run_hashes`); None if the run has none."""
  folder = os.path.join(run_dir, RUN_TOKENIZERS)
  path = os.path.join(folder, MANIFEST)
  if not os.path.isfile(path):
    return None
  try:
    with open(path) as fh:
      manifest = json.load(fh)
  except (OSError, ValueError) as e:
    raise TokenizerError(f"{path}: not a readable tokenizer manifest ({e})") from None
  if not isinstance(manifest, dict):
    raise TokenizerError(f"{path}: expected an object of spec -> {{file, sha256}}")
  mapped, hashes = {}, {}
  for spec, entry in manifest.items():
    if not isinstance(entry, dict) or "file" not in entry or "sha256" not in entry:
      raise TokenizerError(f"{path}: entry {spec!r}: expected {{'file': ..., 'sha256': ...}}")
    hashes[spec] = entry["sha256"]
    if entry["file"] is None:
      mapped[spec] = spec
      continue
    copy = os.path.join(folder, os.path.basename(str(entry["file"])))
    if not os.path.isfile(copy):
      raise TokenizerError(f"{copy}: missing (listed in {path} for tokenizer {spec!r})")
    digest = _sha256(copy)
    if digest != entry["sha256"]:
      raise TokenizerError(
        f"{copy}: sha256 {digest[:12]}... but {path} says {str(entry['sha256'])[:12]}...: "
        "the run's vocabulary was changed or corrupted"
      )
    mapped[spec] = copy
  return mapped, hashes


def run_hashes(run_dir: str) -> dict[str, str | None] | None:
  """``spec -> sha256`` of a run's verified tokenizer copies (None: ``hf:``), or None if it has none.

  Two runs with equal hashes map every id to the same piece: what an ensemble of them needs.
  The hashes are those of the manifest the copies were verified against (one read of it).
  """
  verified = _verified_copies(run_dir)
  return None if verified is None else verified[1]
