"""Optimizers and learning-rate schedules from a config (optax)."""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
import ml_collections
import optax

OPTIMIZERS = ("adam", "adamw", "adafactor", "sgd")
SCHEDULES = ("constant", "linear", "cosine", "rsqrt")


def make_schedule(cfg: ml_collections.ConfigDict, num_train_steps: int) -> Callable:
  """Linear warmup from 0 to ``learning_rate``, then the chosen decay."""
  peak, warmup = cfg.learning_rate, cfg.warmup_steps
  decay_steps = max(num_train_steps - warmup, 1)
  if cfg.schedule == "constant":
    decay = optax.constant_schedule(peak)
  elif cfg.schedule == "linear":
    decay = optax.linear_schedule(peak, peak * cfg.final_lr_fraction, decay_steps)
  elif cfg.schedule == "cosine":
    decay = optax.cosine_decay_schedule(peak, decay_steps, alpha=cfg.final_lr_fraction)
  elif cfg.schedule == "rsqrt":
    offset = max(warmup, 1)
    decay = lambda step: peak * jnp.sqrt(offset / (step + offset))
  else:
    raise ValueError(f"optimizer.schedule: expected one of {SCHEDULES}, got {cfg.schedule!r}")
  if not warmup:
    return decay
  return optax.join_schedules([optax.linear_schedule(0.0, peak, warmup), decay], [warmup])


def make_optimizer(
  cfg: ml_collections.ConfigDict, num_train_steps: int
) -> tuple[optax.GradientTransformation, Callable]:
  lr = make_schedule(cfg, num_train_steps)
  if cfg.name == "adam":
    opt = optax.adam(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps)
  elif cfg.name == "adamw":
    opt = optax.adamw(lr, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay)
  elif cfg.name == "adafactor":
    opt = optax.adafactor(lr, weight_decay_rate=cfg.weight_decay or None)
  elif cfg.name == "sgd":
    opt = optax.sgd(lr, momentum=cfg.b1 or None)
  else:
    raise ValueError(f"optimizer.name: expected one of {OPTIMIZERS}, got {cfg.name!r}")
  chain = [optax.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip else []
  return optax.chain(*chain, opt), lr
