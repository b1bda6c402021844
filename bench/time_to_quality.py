r"""Time to quality: alfsum_jax vs transformers + PyTorch, the same T5 recipe on the same batches.

    taskset -c 0,1 python bench/time_to_quality.py --threads 2 --max_steps 4000 \
      --eval_every 250 --eval_examples 0 --target 0.50 --out_json bench/results/ttq.json

PDDL -> summary on the preprocessed ALFRED (``--data_dir``, read only). Both
sides train the same model from the same initial weights on the same batches
in the same order, at the same precision, alternately in one process:

- data: ``configs/t5.py:input=pddl,target=summary,size=cpu_small,tokenizer=words:all``
  with batch 32, source buckets (24, 48, 64), target buckets (16, 24, 40),
  length grouping 16; the batches come from alfsum_jax's train pipeline, are
  drawn once into host memory and fed to both (ours as they are, theirs as
  ``torch.from_numpy``; labels are the targets with -100 on padding);
- model: our T5 (CPU kernels) and ``transformers.T5ForConditionalGeneration``
  of the same architecture (``t5_hf.config_to_hf``), dropout 0.1 in both;
  theirs starts from our initial weights (``t5_hf.save_pretrained`` ->
  ``from_pretrained``), and the logits of the two at init are compared in f32
  (``init_logits_max_abs_diff`` in the JSON);
- optimizer: AdamW (lr ``--lr``, b1 0.9, b2 0.98, eps 1e-9, weight decay 0.01
  on every parameter, as ``optax.adamw`` without a mask decays them), the
  gradients clipped to global norm 1.0 first; the learning rate per step is
  our schedule's value (``optim.make_schedule``: linear warm-up over
  ``--warmup_steps``, then ``--schedule`` cosine to 5% at ``--max_steps`` or
  constant), set on torch's param group before each step;
- loss: mean token cross-entropy over the batch's real target tokens in both
  (``steps.py``; transformers' ``CrossEntropyLoss(ignore_index=-100)``);
- precision (``--dtype``): bfloat16 where the CPU has AMX (``amx_bf16``),
  float32 elsewhere. Ours: bf16 compute with f32 params and optimizer state;
  theirs: ``torch.autocast("cpu", torch.bfloat16)`` over f32 params (the
  loss and the optimizer in f32 too).

Every ``--eval_every`` steps each side trains that many steps (ours first,
then theirs, on the same batches), then both are evaluated on dedup
valid_seen (``--eval_examples``; 0: all 244): ours with
``evaluation.Evaluator`` (greedy), theirs with ``generate()`` (greedy, the
same maximum of new tokens: the largest target bucket), both decoded with the
same target tokenizer and scored by ``metrics.score_protocols``. A side stops
at the first eval whose single-reference ROUGE-L F1 (``paper/rougeL_f1``) is at
least ``--target``, or at ``--max_steps``. Train seconds are the train steps
only (ours: the state blocked on at the end of each stretch; theirs: CPU
torch is synchronous), host-to-device copies included; our compilation (one
program per batch shape, compiled ahead of the stretch that first meets it) is
reported apart and also added in ``train+compile s``; eval seconds apart.
The time to target is therefore only as fine as ``--eval_every``.

Threads: ``--threads`` is torch's (``torch.set_num_threads``). XLA:CPU has no
such switch: it runs on every core the process may use, so give both the same
cores by running the whole script under ``taskset -c ...`` with ``--threads``
the number of those cores (the script warns where they differ).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import tempfile
import time

from absl import app, flags

# A CPU benchmark (torch on the CPU against XLA:CPU): no probing for accelerators or libtpu locks.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common

from alfsum_jax import config_lib, evaluation, experiment, metrics, sharding, train
from alfsum_jax.contract import DECODER_START_ID, EOS_ID, PAD_ID, model_inputs
from alfsum_jax.data import pipeline
from alfsum_jax.models import t5, t5_hf

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SPLIT = "valid_seen"
RL = "paper/rougeL_f1"  # = single/rougeL_f1: ROUGE-L F1 per annotation, its own reference
PAPER = ("paper/rouge1_recall", "paper/rouge2_recall", RL, "paper/bleu", "paper/bleu1_precision")
SHORT = {
  "paper/rouge1_recall": "R-1 rec",
  "paper/rouge2_recall": "R-2 rec",
  RL: "R-L single",
  "paper/bleu": "BLEU",
  "paper/bleu1_precision": "BLEU-1",
}


def default_dtype() -> str:
  return "bfloat16" if common.machine().get("amx_bf16") else "float32"


def make_config(args):
  """The recipe both sides train: the project's T5 config with the bench's overrides."""
  config = config_lib.load_config_file(
    os.path.join(REPO, "configs", "t5.py")
    + f":input=pddl,target=summary,size={args.size},tokenizer={args.tokenizer},"
    f"data_dir={args.data_dir}"
  )
  config.seed = args.seed
  config.data.batch_size = args.batch
  config.data.source_buckets = (24, 48, 64)
  config.data.target_buckets = (16, 24, 40)
  config.data.length_grouping = 16
  config.data.prefetch_batches = 0  # no background thread beside the timed steps
  config.model.t5.dtype = args.dtype
  config.model.t5.param_dtype = "float32"
  config.model.t5.dropout_rate = 0.1
  config.optimizer.update(
    dict(
      name="adamw", learning_rate=args.lr, warmup_steps=args.warmup_steps,
      schedule=args.schedule, b1=0.9, b2=0.98, eps=1e-9, weight_decay=0.01, grad_clip=1.0,
    )
  )  # fmt: skip
  config.num_train_steps = args.max_steps
  config.progress_bar = False
  config.evals.valid_seen.max_examples = args.eval_examples
  return config


def shape_key(batch: dict) -> tuple:
  return tuple(sorted((k, v.shape) for k, v in batch.items()))


class Side:
  """One framework's run: its train seconds, steps and eval curve."""

  name = ""

  def __init__(self):
    self.steps = 0
    self.train_s = 0.0
    self.compile_s = 0.0
    self.eval_s = 0.0
    self.curve: list[dict] = []
    self.losses: list[float] = []
    self.done = False

  def record_eval(self, result: dict, seconds: float, batch: int, target: float) -> dict:
    self.eval_s += seconds
    point = {
      "step": self.steps,
      "examples": self.steps * batch,
      "train_s": self.train_s,
      "compile_s": self.compile_s,
      "train_loss": float(np.mean(self.losses[-50:])) if self.losses else float("nan"),
      "eval_s": seconds,
      **{k: float(result[k]) for k in PAPER},
      "valid_loss": float(result["loss"]) if "loss" in result else None,
      "num_examples": int(result["num_examples"]),
    }
    self.curve.append(point)
    print(
      f"[{self.name}] step {self.steps}: train {self.train_s:.1f} s (+{self.compile_s:.1f} s "
      f"compile), loss {point['train_loss']:.3f}, R-L single {point[RL]:.4f}, "
      f"eval {seconds:.1f} s",
      flush=True,
    )
    if point[RL] >= target:
      self.done = True
    return point


class Ours(Side):
  name = "alfsum_jax"

  def __init__(self, exp: experiment.Experiment):
    super().__init__()
    self.exp = exp
    config = exp.config
    tx, lr_fn = exp.optimizer()
    self.lr_fn = lr_fn
    init_rng, self.train_rng = jax.random.split(jax.random.PRNGKey(config.seed))
    init_fn, _, shardings = exp.state_setup(tx, init_rng)
    self.state = jax.jit(init_fn, out_shardings=shardings)(init_rng)
    self.step_fn = train.make_train_step(exp, tx, lr_fn, shardings)  # the train loop's own
    self.compiled: dict[tuple, object] = {}
    self.evaluator = evaluation.Evaluator(exp)

  def _device(self, batch: dict) -> dict:
    return sharding.global_batch(batch, self.exp.mesh)

  def train(self, batches: list[dict]) -> None:
    for batch in batches:  # compile the new shapes first, outside the timed steps
      key = shape_key(batch)
      if key not in self.compiled:
        start = time.perf_counter()
        lowered = self.step_fn.lower(self.state, self._device(batch), self.train_rng)
        self.compiled[key] = lowered.compile()
        self.compile_s += time.perf_counter() - start
    pending = []
    start = time.perf_counter()
    for batch in batches:
      self.state, m = self.compiled[shape_key(batch)](
        self.state, self._device(batch), self.train_rng
      )
      pending.append(m["loss"])
    jax.block_until_ready(self.state)
    self.train_s += time.perf_counter() - start
    self.steps += len(batches)
    self.losses += [float(x) for x in jax.device_get(pending)]

  def evaluate(self, max_examples: int) -> tuple[dict, float]:
    start = time.perf_counter()
    result, _ = self.evaluator.evaluate(
      self.state.variables, SPLIT, dedup=True, max_examples=max_examples
    )
    return result, time.perf_counter() - start


class Theirs(Side):
  name = "transformers+torch"

  def __init__(self, exp: experiment.Experiment, params, lrs: np.ndarray, args):
    super().__init__()
    import torch
    import transformers

    self.torch, self.exp, self.lrs = torch, exp, lrs
    torch.manual_seed(args.seed)
    cfg = exp.module.config
    with tempfile.TemporaryDirectory() as tmp:  # our initial weights, as transformers loads them
      t5_hf.save_pretrained(cfg, params, tmp)
      self.model = transformers.T5ForConditionalGeneration.from_pretrained(tmp).train()
    assert self.model.config.dropout_rate == cfg.dropout_rate
    o = exp.config.optimizer
    kwargs = dict(lr=float(lrs[0]), betas=(o.b1, o.b2), eps=o.eps, weight_decay=o.weight_decay)
    try:  # the fused CPU kernel (torch >= 2.4): torch's fastest AdamW here
      self.opt = torch.optim.AdamW(self.model.parameters(), fused=True, **kwargs)
      self.fused = True
    except (RuntimeError, TypeError):
      self.opt = torch.optim.AdamW(self.model.parameters(), **kwargs)
      self.fused = False
    self.grad_clip = o.grad_clip
    self.bf16 = jnp.dtype(cfg.dtype) == jnp.bfloat16
    self.max_len = exp.decode.max_len
    self.generation = transformers.GenerationConfig(
      max_new_tokens=self.max_len, num_beams=1, do_sample=False,
      decoder_start_token_id=DECODER_START_ID, eos_token_id=EOS_ID, pad_token_id=PAD_ID,
    )  # fmt: skip

  def autocast(self):
    return self.torch.autocast("cpu", dtype=self.torch.bfloat16, enabled=self.bf16)

  def inputs(self, batch: dict) -> dict:
    torch = self.torch
    src = torch.from_numpy(batch["encoder_input_tokens"]).long()
    return {"input_ids": src, "attention_mask": (src != PAD_ID).long()}

  def train(self, batches: list[dict]) -> None:
    torch = self.torch
    params = [p for group in self.opt.param_groups for p in group["params"]]
    pending = []
    start = time.perf_counter()
    for batch in batches:
      target = torch.from_numpy(batch["decoder_target_tokens"]).long()
      weights = torch.from_numpy(batch["decoder_loss_weights"])
      labels = target.masked_fill(weights == 0, -100)
      decoder_input_ids = torch.from_numpy(batch["decoder_input_tokens"]).long()
      with self.autocast():
        out = self.model(**self.inputs(batch), decoder_input_ids=decoder_input_ids, labels=labels)
      out.loss.backward()
      torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
      for group in self.opt.param_groups:
        group["lr"] = float(self.lrs[self.steps + len(pending)])
      self.opt.step()
      self.opt.zero_grad(set_to_none=True)
      pending.append(out.loss.detach())
    self.train_s += time.perf_counter() - start
    self.steps += len(batches)
    self.losses += [float(x) for x in pending]

  def evaluate(self, max_examples: int) -> tuple[dict, float]:
    """As ``Evaluator.evaluate``, with ``generate()`` decoding (no teacher-forced loss)."""
    exp = self.exp
    data_dir = exp.config.data.data_dir
    start = time.perf_counter()
    ds = pipeline.eval_dataset(
      data_dir, exp.spec, exp.source_tok, exp.target_tok, split=SPLIT, dedup=True,
      max_examples=max_examples,
    )  # fmt: skip
    indices, records = pipeline.eval_records(data_dir, SPLIT, True)
    position = {index: i for i, index in enumerate(indices)}
    chosen = indices[: max_examples or len(indices)]
    predicted = {}
    self.model.eval()
    with self.torch.inference_mode(), self.autocast():
      for local in ds:
        out = self.model.generate(**self.inputs(local), generation_config=self.generation)
        for row, index in zip(out[:, 1:].numpy(), local["example_index"]):  # drop the start
          if index >= 0:
            predicted[int(index)] = row
    self.model.train()
    rows = []
    for index in chosen:
      record = records[position[index]]
      rows.append(
        {
          "task": evaluation.text(record["task"]),
          "reference": evaluation.text(record[exp.spec.target_view]),
          "prediction": exp.target_tok.decode(predicted[index]),
        }
      )
    refs = evaluation.references_by_trajectory(records, exp.spec.target_view)
    result = metrics.score_protocols(rows, refs)
    return result, time.perf_counter() - start


def init_logits_diff(exp, params, model, batch: dict, rows: int = 4) -> float:
  """Max |logits ours - theirs| at init, f32, no dropout, on the first rows of a batch."""
  import torch

  small = {k: v[:rows] for k, v in batch.items()}
  module = t5.T5(dataclasses.replace(exp.module.config, dtype=jnp.float32))
  ours = np.asarray(
    jax.jit(lambda p, b: module.apply({"params": p}, b, deterministic=True))(params, small)
  )
  src = torch.from_numpy(small["encoder_input_tokens"]).long()
  model.eval()
  with torch.inference_mode():
    theirs = model(
      input_ids=src,
      attention_mask=(src != PAD_ID).long(),
      decoder_input_ids=torch.from_numpy(small["decoder_input_tokens"]).long(),
    ).logits.float()
  model.train()
  return float(np.max(np.abs(ours - theirs.numpy())))


def summary_row(side: Side, target: float, batch: int) -> dict:
  hit = next((p for p in side.curve if p[RL] >= target), None)
  best = max(side.curve, key=lambda p: p[RL]) if side.curve else None
  point = hit or best or {}
  steps = point.get("step", 0)
  return {
    "side": side.name,
    "reached": hit is not None,
    "steps to target": steps if hit else f"not reached by {side.steps}",
    "examples": steps * batch,
    "train s to target" if hit else "train s (best)": point.get("train_s", float("nan")),
    "compile s": point.get("compile_s", 0.0),
    "train+compile s": point.get("train_s", math.nan) + point.get("compile_s", 0.0),
    "s/step": side.train_s / max(side.steps, 1),
    "R-L single": point.get(RL, float("nan")),
    "at step": steps,
    "eval s total": side.eval_s,
  }


def main(argv):
  del argv
  args = common.main_flags()
  args.dtype = args.dtype or default_dtype()
  sides_wanted = [s for s in args.sides.split(",") if s]
  affinity = len(os.sched_getaffinity(0))
  threads = args.threads or affinity
  if threads != affinity:
    print(
      f"warning: --threads {threads} for torch, but XLA uses the {affinity} core(s) this process "
      "may run on: run under taskset -c with as many cores as --threads",
      flush=True,
    )
  import torch
  import transformers

  torch.set_num_threads(threads)

  config = make_config(args)
  exp = experiment.build(config)
  cfg = exp.module.config
  print(
    f"T5 {args.size}: vocab {cfg.vocab_size}, dtype {cfg.dtype}, kernels {exp.kernels}; "
    f"{threads} torch thread(s), {affinity} core(s) for XLA",
    flush=True,
  )
  train_iter = iter(
    pipeline.train_dataset(
      config.data.data_dir, exp.spec, exp.source_tok, exp.target_tok, seed=config.seed
    )
  )
  batches: list[dict] = []  # drawn once, numpy, fed to both sides in this order

  def draw(n: int) -> None:
    while len(batches) < n:
      batches.append({k: np.asarray(v) for k, v in model_inputs(next(train_iter)).items()})

  ours = Ours(exp)
  params0 = jax.device_get(ours.state.params)  # before a step donates the state
  lrs = np.broadcast_to(np.asarray(ours.lr_fn(jnp.arange(args.max_steps))), (args.max_steps,))
  theirs = Theirs(exp, params0, lrs, args)
  draw(1)
  parity = init_logits_diff(exp, params0, theirs.model, batches[0])
  print(f"init logits, ours vs theirs (f32): max abs diff {parity:.2e}", flush=True)
  del params0
  sides = [s for s in (ours, theirs) if _key(s) in sides_wanted]

  step = 0
  while step < args.max_steps and not all(s.done for s in sides):
    end = min(step + args.eval_every, args.max_steps)
    draw(end)
    active = [s for s in sides if not s.done]
    for side in active:
      side.train(batches[step:end])
    for side in active:
      result, seconds = side.evaluate(args.eval_examples)
      side.record_eval(result, seconds, args.batch, args.target)
    step = end

  rows = [summary_row(s, args.target, args.batch) for s in sides]
  by_name = {r["side"]: r for r in rows}
  ratio = {}
  if len(sides) == 2:
    a, b = by_name[ours.name], by_name[theirs.name]
    both = a["reached"] and b["reached"]
    key = "train s to target" if both else None
    ratio = {
      "both reached": both,
      "torch/ours train s to target": b[key] / a[key] if both else None,
      "torch/ours train+compile s to target": (
        b["train+compile s"] / a["train+compile s"] if both else None
      ),
      "torch/ours s/step": b["s/step"] / a["s/step"],
    }
  cols = [
    "side", "steps to target", "examples", "train s to target", "train s (best)", "compile s",
    "train+compile s", "s/step", "R-L single", "at step", "eval s total",
  ]  # fmt: skip
  print(f"\n## Time to R-L single >= {args.target} ({SPLIT} dedup, {args.dtype})\n")
  print(common.table(rows, cols))
  if ratio:
    print()
    if ratio["both reached"]:
      print(
        f"ratio torch/ours, train seconds to target: {ratio['torch/ours train s to target']:.2f} "
        f"(with our compile: {ratio['torch/ours train+compile s to target']:.2f}); "
        f"seconds per step: {ratio['torch/ours s/step']:.2f}"
      )
    else:
      missed = [r["side"] for r in rows if not r["reached"]]
      print(
        f"no time-to-target ratio: {', '.join(missed)} did not reach {args.target} in "
        f"{args.max_steps} steps (their best R-L and its time are above); "
        f"seconds per step torch/ours: {ratio['torch/ours s/step']:.2f}"
      )
  curve_cols = ["side", "step", "examples", "train_s", "compile_s", "train_loss"]
  curve_cols += [*PAPER, "eval_s"]
  curve_rows = [
    {"side": s.name, **{(SHORT.get(k, k)): v for k, v in p.items()}} for s in sides for p in s.curve
  ]
  print("\n## Eval curves (paper protocol columns; R-L single is the stopping criterion)\n")
  print(common.table(curve_rows, [SHORT.get(c, c) for c in curve_cols]))
  machine = common.machine()
  print("\n", machine)
  payload = {
    "machine": machine,
    "args": vars(args),
    "versions": {
      "jax": jax.__version__,
      "torch": torch.__version__,
      "transformers": transformers.__version__,
    },  # fmt: skip
    "threads": {"torch": threads, "xla_cores": affinity, "XLA_FLAGS": os.environ.get("XLA_FLAGS")},
    "model": {
      "size": args.size,
      "params": int(sum(x.size for x in jax.tree.leaves(ours.state.params))),
      "t5_config": {k: str(v) for k, v in dataclasses.asdict(cfg).items()},
    },  # fmt: skip
    "torch_fused_adamw": theirs.fused,
    "init_logits_max_abs_diff": parity,
    "batches_drawn": len(batches),
    "summary": rows,
    "ratio": ratio,
    "curves": {s.name: s.curve for s in sides},
  }
  common.write_json(args.out_json, payload)


def _key(side: Side) -> str:
  return "ours" if isinstance(side, Ours) else "torch"


def _define_flags() -> None:
  flags.DEFINE_string("data_dir", "data/alfred", "Preprocessed ALFRED (read only).")
  flags.DEFINE_string("size", "cpu_small", "T5 size (alfsum_jax.models.t5.SIZES).")
  flags.DEFINE_string("tokenizer", "words:all", "Source and target tokenizer (configs/t5.py).")
  flags.DEFINE_integer("batch", 32, "Global batch.")
  flags.DEFINE_integer("max_steps", 40, "Steps at most per side (also the cosine's length).")
  flags.DEFINE_integer("eval_every", 20, "Train steps per side between evals.")
  flags.DEFINE_float("target", 0.50, "Single-reference ROUGE-L F1 on dedup valid_seen to reach.")
  flags.DEFINE_integer("eval_examples", 32, "Dedup valid_seen annotations per eval (0: all 244).")
  flags.DEFINE_string("dtype", "", "bfloat16 or float32 ('': bfloat16 where amx_bf16).")
  flags.DEFINE_integer("threads", 0, "torch threads (0: the cores this process may use).")
  flags.DEFINE_float("lr", 1e-3, "Peak learning rate.")
  flags.DEFINE_integer("warmup_steps", 200, "Linear warm-up steps.")
  flags.DEFINE_enum("schedule", "cosine", ["cosine", "constant"], "After warm-up.")
  flags.DEFINE_integer("seed", 0, "Init, data order and dropout seed.")
  flags.DEFINE_string("sides", "ours,torch", "Which sides to run (smoke tests: one).")
  flags.DEFINE_string("out_json", "", "Also write the results here.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
