r"""The conv + BiGRU seq2seq train step (Appendix A sizes) vs a PyTorch implementation.

    python bench/bench_rnn.py --out_json bench/results/rnn.json

The PyTorch peer is the same architecture written for this benchmark with the
idiomatic PyTorch pieces: ``nn.Conv2d`` 1x1 convs, ``nn.GRU(bidirectional=True,
num_layers=3)`` over ``pack_padded_sequence``, an attention GRU decoder
stepped in Python (``nn.GRUCell``), Adam. Same sizes, same batch. Ours is
``rnn.FrameSeq2Seq`` with the CPU kernels (``RNNConfig.with_kernels('cpu')``:
the GRU's written-out backward); GFLOP/s are analytic matmul FLOPs
(``registry.train_step_flops``).
"""

from __future__ import annotations

import os
import sys

from absl import app, flags
import jax
import numpy as np
import optax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import common

from alfsum_jax.models import registry, rnn

FAMILY = "rnn_frames"  # alfsum_jax.models.registry: the frames -> text conv + BiGRU seq2seq


def make_batch(batch: int, frames: int, tgt: int, vocab: int, seed: int = 0) -> dict:
  rng = np.random.default_rng(seed)
  lengths = rng.integers(frames // 2, frames + 1, batch)
  lengths[0] = frames
  mask = np.arange(frames)[None] < lengths[:, None]
  feats = (
    np.maximum(rng.normal(size=(batch, frames, 7, 7, 512)), 0).astype(np.float16)
    * mask[..., None, None, None]
  )
  target = rng.integers(3, vocab, (batch, tgt)).astype(np.int32)
  target[:, -1] = 1
  return {
    "encoder_features": feats,
    "encoder_feature_mask": mask,
    "decoder_target_tokens": target,
    "decoder_input_tokens": np.pad(target[:, :-1], ((0, 0), (1, 0))),
    "decoder_loss_weights": np.ones((batch, tgt), np.float32),
  }


def model(vocab: int) -> rnn.FrameSeq2Seq:
  """Appendix A's sizes, no dropout, the CPU kernels."""
  return rnn.FrameSeq2Seq(rnn.RNNConfig(vocab_size=vocab, dropout=0.0).with_kernels("cpu"))


def ours(batch: dict, vocab: int):
  module = model(vocab)
  run, holder = common.jax_train_runner(module, optax.adam(1e-4), batch)
  n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(holder["state"].params))
  return module, run, n_params


def theirs(batch: dict, vocab: int, threads: int):
  import torch
  from torch import nn

  torch.set_num_threads(threads)
  torch.manual_seed(0)

  class Peer(nn.Module):
    def __init__(self):
      super().__init__()
      self.convs = nn.Sequential(
        nn.Conv2d(512, 128, 1), nn.ReLU(), nn.Conv2d(128, 32, 1), nn.ReLU()
      )
      self.encoder = nn.GRU(1568, 512, num_layers=3, bidirectional=True, batch_first=True)
      self.keys = nn.Linear(1024, 512, bias=False)
      self.bridge = nn.Linear(1024, 512)
      self.embed = nn.Embedding(vocab, 512)
      self.fuse = nn.Linear(1536, 512)
      self.cell = nn.GRUCell(512, 512)
      self.out = nn.Linear(1024, vocab)

    def forward(self, feats, mask, tokens):
      b, f = mask.shape
      x = self.convs(feats.reshape(b * f, 7, 7, 512).permute(0, 3, 1, 2)).reshape(b, f, -1)
      lengths = mask.sum(1)
      packed = nn.utils.rnn.pack_padded_sequence(x, lengths, batch_first=True, enforce_sorted=False)
      memory, _ = self.encoder(packed)
      memory, _ = nn.utils.rnn.pad_packed_sequence(memory, batch_first=True, total_length=f)
      keys = self.keys(memory)
      summary = (memory * mask[..., None]).sum(1) / lengths[:, None]
      h = torch.tanh(self.bridge(summary))
      emb = self.embed(tokens)
      logits = []
      for t in range(tokens.shape[1]):
        scores = torch.einsum("bh,bmh->bm", h, keys).masked_fill(~mask, -1e9)
        ctx = torch.einsum("bm,bmc->bc", scores.softmax(-1), memory)
        x_t = torch.tanh(self.fuse(torch.cat([emb[:, t], ctx], -1)))
        h = self.cell(x_t, h)
        logits.append(self.out(torch.cat([h, x_t], -1)))
      return torch.stack(logits, 1)

  model = Peer().train()
  opt = torch.optim.Adam(model.parameters(), lr=1e-4)
  feats = torch.from_numpy(batch["encoder_features"].astype(np.float32))
  mask = torch.from_numpy(batch["encoder_feature_mask"])
  tokens = torch.from_numpy(batch["decoder_input_tokens"]).long()
  targets = torch.from_numpy(batch["decoder_target_tokens"]).long()

  def run():
    logits = model(feats, mask, tokens)
    loss = nn.functional.cross_entropy(logits.reshape(-1, vocab), targets.reshape(-1))
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
    return loss

  n_params = sum(p.numel() for p in model.parameters())
  return run, n_params


def main(argv):
  del argv
  args = common.main_flags()
  batch = make_batch(args.batch, args.frames, args.tgt, args.vocab)
  module, run_ours, n_ours = ours(batch, args.vocab)
  run_theirs, n_theirs = theirs(batch, args.vocab, args.threads)
  times = common.interleaved(
    {"ours": run_ours, "theirs": run_theirs},
    {"ours": jax.block_until_ready, "theirs": lambda _: None},
    warmup=2,
    rounds=args.rounds,
  )
  shapes = {k: v.shape for k, v in batch.items()}
  step_flops = registry.train_step_flops(registry.family(FAMILY), module, shapes)
  rows = [
    {
      "impl": "alfsum_jax" if k == "ours" else "PyTorch nn.GRU peer",
      "params": n,
      "step_s": t["median_s"],
      "examples_per_s": args.batch / t["median_s"],
      "GFLOP/s (analytic)": step_flops / t["median_s"] / 1e9,
    }
    for (k, t), n in zip(times.items(), (n_ours, n_theirs))
  ]
  rows.append(
    {
      "impl": "ratio ours/theirs",
      "examples_per_s": times["theirs"]["median_s"] / times["ours"]["median_s"],
    }
  )
  print(common.table(rows, ["impl", "params", "step_s", "examples_per_s", "GFLOP/s (analytic)"]))
  payload = {"machine": common.machine(), "args": vars(args), "rows": rows}
  print(payload["machine"])
  common.write_json(args.out_json, payload)


def _define_flags() -> None:
  flags.DEFINE_integer("batch", 8, "Examples per batch.")
  flags.DEFINE_integer("frames", 64, "Frames per example (the longest; others 1/2 to all of it).")
  flags.DEFINE_integer("tgt", 24, "Target length.")
  flags.DEFINE_integer("vocab", 1383, "Target vocabulary (1383: the real summary word vocabulary).")
  flags.DEFINE_integer("rounds", 5, "Timed rounds (each implementation once per round).")
  flags.DEFINE_integer("threads", os.cpu_count(), "PyTorch threads.")
  flags.DEFINE_string("out_json", "", "Also write the results here.")


if __name__ == "__main__":
  _define_flags()
  app.run(main)
