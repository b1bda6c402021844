"""The pure train and eval steps every model shares, and the train state.

``train_step(state, batch, rng) -> (state, metrics)`` knows a model only
through ``module.apply(variables, batch, deterministic=...)`` returning logits
(:mod:`alfsum_jax.models.interface`). The loss is the token cross-entropy
averaged over the real target tokens of the global batch (the paper's
``CrossEntropyLoss`` over non-pad tokens), with optional label smoothing,
z-loss and a constant ``loss_normalizing_factor`` (t5x's).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
import dataclasses
from typing import Any

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from alfsum_jax.contract import model_inputs
from alfsum_jax.models import interface

Array = jax.Array


class TrainState(flax.struct.PyTreeNode):
  step: Array
  params: Any
  opt_state: Any
  model_state: Any = flax.struct.field(default_factory=dict)  # e.g. {'batch_stats': ...}

  @property
  def variables(self) -> dict:
    """What ``module.apply`` takes for inference: params plus any model state."""
    return {"params": self.params, **self.model_state}


@dataclasses.dataclass(frozen=True)
class LossConfig:
  label_smoothing: float = 0.0
  z_loss: float = 0.0
  loss_normalizing_factor: float | None = None  # None: number of real target tokens


def token_losses(
  logits_BxTxV: Array, targets_BxT: Array, loss_cfg: LossConfig
) -> tuple[Array, Array]:
  """Per-token cross-entropy (with smoothing and z-loss) and the z-loss part, float32."""
  logits_BxTxV = logits_BxTxV.astype(jnp.float32)
  log_z_BxT = jax.nn.logsumexp(logits_BxTxV, axis=-1)
  log_probs = logits_BxTxV - log_z_BxT[..., None]
  target_lp_BxT = jnp.take_along_axis(log_probs, targets_BxT[..., None], axis=-1)[..., 0]
  if loss_cfg.label_smoothing:
    eps = loss_cfg.label_smoothing
    nll_BxT = -(1.0 - eps) * target_lp_BxT - eps * jnp.mean(log_probs, axis=-1)
  else:
    nll_BxT = -target_lp_BxT
  z_BxT = loss_cfg.z_loss * jnp.square(log_z_BxT)
  return nll_BxT + z_BxT, z_BxT


def loss_and_stats(
  logits_BxTxV: Array, batch: Mapping[str, Array], loss_cfg: LossConfig, normalizer: Array
) -> tuple[Array, dict[str, Array]]:
  targets_BxT = batch["decoder_target_tokens"]
  weights_BxT = batch["decoder_loss_weights"].astype(jnp.float32)
  losses_BxT, z_BxT = token_losses(logits_BxTxV, targets_BxT, loss_cfg)
  correct_BxT = (jnp.argmax(logits_BxTxV, axis=-1) == targets_BxT).astype(jnp.float32)
  stats = {
    "loss_sum": jnp.sum(losses_BxT * weights_BxT),
    "z_loss_sum": jnp.sum(z_BxT * weights_BxT),
    "correct_sum": jnp.sum(correct_BxT * weights_BxT),
    "weight_sum": jnp.sum(weights_BxT),
  }
  return stats["loss_sum"] / normalizer, stats


def _normalizer(batch: Mapping[str, Array], loss_cfg: LossConfig) -> Array:
  if loss_cfg.loss_normalizing_factor is not None:
    return jnp.float32(loss_cfg.loss_normalizing_factor)
  return jnp.maximum(jnp.sum(batch["decoder_loss_weights"].astype(jnp.float32)), 1.0)


def _split_micro(batch: Mapping[str, Array], accum_steps: int) -> dict[str, Array]:
  def split(x):
    if x.shape[0] % accum_steps:
      raise ValueError(f"batch of {x.shape[0]} rows is not divisible by accum_steps={accum_steps}")
    return x.reshape((accum_steps, x.shape[0] // accum_steps) + x.shape[1:])

  return jax.tree.map(split, dict(batch))


def make_train_step(
  module: nn.Module,
  tx: optax.GradientTransformation,
  *,
  loss_cfg: LossConfig = LossConfig(),
  accum_steps: int = 1,
  learning_rate_fn: Callable[[Array], Array] | None = None,
):
  """Builds the pure ``train_step(state, batch, rng) -> (state, metrics)``."""

  def micro_loss(params, model_state, micro, rng, normalizer):
    """Loss of one micro-batch; mutable collections (batch norm statistics) are updated."""
    variables = {"params": params, **model_state}
    if model_state:
      logits, new_state = module.apply(
        variables, micro, deterministic=False, rngs={"dropout": rng}, mutable=list(model_state)
      )
    else:
      logits, new_state = (
        module.apply(variables, micro, deterministic=False, rngs={"dropout": rng}),
        {},
      )
    loss, stats = loss_and_stats(logits, micro, loss_cfg, normalizer)
    return loss, (stats, dict(new_state))

  grad_fn = jax.value_and_grad(micro_loss, has_aux=True)

  def train_step(state: TrainState, batch: Mapping[str, Array], rng: Array):
    batch = model_inputs(batch)
    rng = jax.random.fold_in(rng, state.step)
    normalizer = _normalizer(batch, loss_cfg)
    if accum_steps == 1:
      (_, (stats, model_state)), grads = grad_fn(
        state.params, state.model_state, batch, rng, normalizer
      )
    else:
      micros = _split_micro(batch, accum_steps)
      zeros = jax.tree.map(jnp.zeros_like, state.params)

      def body(carry, xs):
        grads_acc, stats_acc, model_state = carry
        micro, i = xs
        (_, (stats, model_state)), grads = grad_fn(
          state.params, model_state, micro, jax.random.fold_in(rng, i), normalizer
        )
        return (
          jax.tree.map(jnp.add, grads_acc, grads),
          jax.tree.map(jnp.add, stats_acc, stats),
          model_state,
        ), None

      stats0 = {k: jnp.float32(0) for k in ("loss_sum", "z_loss_sum", "correct_sum", "weight_sum")}
      (grads, stats, model_state), _ = jax.lax.scan(
        body, (zeros, stats0, state.model_state), (micros, jnp.arange(accum_steps))
      )
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    weight = jnp.maximum(stats["weight_sum"], 1.0)
    metrics = {
      "loss": stats["loss_sum"] / normalizer,
      "token_loss": stats["loss_sum"] / weight,
      "z_loss": stats["z_loss_sum"] / weight,
      "accuracy": stats["correct_sum"] / weight,
      "grad_norm": optax.tree.norm(grads),
      "param_norm": optax.tree.norm(params),
      "update_norm": optax.tree.norm(updates),
      "target_tokens": stats["weight_sum"],
    }
    if learning_rate_fn is not None:
      metrics["learning_rate"] = learning_rate_fn(state.step)
    new_state = state.replace(
      step=state.step + 1, params=params, opt_state=opt_state, model_state=model_state
    )
    return new_state, metrics

  return train_step


def make_eval_step(module: nn.Module, loss_cfg: LossConfig = LossConfig()):
  """``eval_step(variables, batch) -> sums`` of loss, correct tokens and weights (padding rows weigh 0).

  ``variables`` is what ``module.apply`` takes: ``{'params': ..., **model_state}``, or an
  ensemble's tuple of them (scored on the mean of its members' probabilities).
  """

  def eval_step(variables, batch):
    batch = model_inputs(batch)
    logits = interface.mix_log_probs(
      [module.apply(v, batch, deterministic=True) for v in interface.members(variables)]
    )
    _, stats = loss_and_stats(logits, batch, loss_cfg, jnp.float32(1.0))
    stats["examples"] = (
      jnp.sum(batch["example_valid"].astype(jnp.float32))
      if "example_valid" in batch
      else jnp.float32(batch["decoder_target_tokens"].shape[0])
    )
    return stats

  return eval_step


def init_state(
  module: nn.Module,
  tx: optax.GradientTransformation,
  batch: Mapping[str, Array],
  rng: Array,
  params: Any | None = None,
) -> TrainState:
  """A fresh state; optimizer state new.

  ``params`` (e.g. pretrained weights) replace the initialised ones: the whole
  tree, or its ``'t5'`` subtree for a model that wraps a T5 (the multimodal
  T5, whose frame projector stays freshly initialised).
  """
  variables = dict(
    module.init({"params": rng, "dropout": rng}, model_inputs(batch), deterministic=True)
  )
  init_params = variables.pop("params")
  if params is not None:
    if jax.tree.structure(params) == jax.tree.structure(init_params):
      init_params = params
    elif isinstance(init_params, Mapping) and "t5" in init_params:
      init_params = {**init_params, "t5": params}
    else:
      raise ValueError("given params do not match the model's parameter tree")
  return TrainState(
    step=jnp.zeros((), jnp.int32),
    params=init_params,
    opt_state=tx.init(init_params),
    model_state=variables,
  )
