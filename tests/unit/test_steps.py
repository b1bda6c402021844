"""The shared train/eval steps, the optimizers and schedules, and the FLOP count.

Hand computations (numpy loops over tiny logits, closed-form schedules) and
XLA's own FLOP count are the references, never the code under test. One device
against eight (data parallel and FSDP) is tests/integration/test_sharding.py.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import support

from alfsum_jax import optim, steps
from alfsum_jax.models import registry, rnn, t5

GLOBAL_BATCH = 16
VOCAB = 512
TOL = 1e-5


def tiny_t5_config(dropout_rate: float = 0.1, vocab_size: int = VOCAB):
  """``configs/t5.py:smoke``'s T5 (the 'tiny' size)."""
  return t5.T5Config.from_size("tiny", vocab_size=vocab_size, dropout_rate=dropout_rate)


make_batches = support.make_batches
base_optimizer_config = support.optimizer_config


# ---- loss: a numpy hand computation over tiny logits

B, T, V = 2, 3, 5
LOGITS = np.random.default_rng(3).normal(size=(B, T, V)).astype(np.float32) * 2.0
TARGETS = np.array([[2, 4, 1], [0, 3, 0]], np.int32)
WEIGHTS = np.array([[1, 1, 1], [1, 1, 0]], np.float32)  # the last token is padding


def hand_token_loss(logits_v, target, eps, z_coef):
  """Cross-entropy against the smoothed target distribution, plus z_coef * log(Z)^2, in float64."""
  logits_v = [float(x) for x in logits_v]
  log_z = math.log(sum(math.exp(x) for x in logits_v))
  q = [(1.0 - eps) * (v == target) + eps / len(logits_v) for v in range(len(logits_v))]
  ce = -sum(q_v * (x - log_z) for q_v, x in zip(q, logits_v))
  return ce + z_coef * log_z**2, z_coef * log_z**2


def hand_loss(logits, targets, weights, eps=0.0, z_coef=0.0, normalizer=None):
  total = z_total = weight = correct = 0.0
  for b in range(logits.shape[0]):
    for t in range(logits.shape[1]):
      loss, z = hand_token_loss(logits[b, t], targets[b, t], eps, z_coef)
      total += weights[b, t] * loss
      z_total += weights[b, t] * z
      weight += weights[b, t]
      correct += weights[b, t] * (int(np.argmax(logits[b, t])) == targets[b, t])
  return {
    "loss": total / (normalizer or weight),
    "token_loss": total / weight,
    "z_loss": z_total / weight,
    "accuracy": correct / weight,
  }


def hand_grad(logits, targets, weights, eps=0.0, z_coef=0.0):
  """d loss / d logits of the token-mean loss: (softmax - q + 2 z log Z softmax) * w / N."""
  grad = np.zeros(logits.shape, np.float64)
  n = weights.sum()
  for b in range(logits.shape[0]):
    for t in range(logits.shape[1]):
      x = logits[b, t].astype(np.float64)
      p = np.exp(x - x.max())
      p /= p.sum()
      log_z = math.log(np.exp(x).sum())
      q = (1 - eps) * np.eye(x.size)[targets[b, t]] + eps / x.size
      grad[b, t] = (p - q + 2 * z_coef * log_z * p) * weights[b, t] / n
  return grad


class FixedLogits(nn.Module):
  """A 'model' whose logits are its only parameter: the train step's gradient is d loss / d logits."""

  @nn.compact
  def __call__(self, batch, *, deterministic):
    del deterministic
    return (
      self.param("logits", lambda rng: jnp.asarray(LOGITS))
      + 0.0 * batch["decoder_input_tokens"][..., None]
    )


def _tiny_batch():
  return {
    "decoder_input_tokens": np.zeros((B, T), np.int32),
    "decoder_target_tokens": TARGETS,
    "decoder_loss_weights": WEIGHTS,
  }


@pytest.mark.parametrize("eps,z_coef", [(0.0, 0.0), (0.1, 0.0), (0.0, 1e-2), (0.2, 1e-1)])
def test_token_mean_cross_entropy_matches_hand_computation(eps, z_coef):
  cfg = steps.LossConfig(label_smoothing=eps, z_loss=z_coef)
  batch = {k: jnp.asarray(v) for k, v in _tiny_batch().items()}
  loss, stats = steps.loss_and_stats(jnp.asarray(LOGITS), batch, cfg, steps._normalizer(batch, cfg))
  want = hand_loss(LOGITS, TARGETS, WEIGHTS, eps, z_coef)
  np.testing.assert_allclose(float(loss), want["loss"], rtol=1e-6)
  np.testing.assert_allclose(float(stats["weight_sum"]), 5.0)
  np.testing.assert_allclose(float(stats["z_loss_sum"]) / 5.0, want["z_loss"], rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize(
  "eps,z_coef,factor", [(0.0, 0.0, None), (0.1, 1e-2, None), (0.0, 0.0, 7.0)]
)
def test_train_step_loss_metrics_and_gradient_match_hand_computation(eps, z_coef, factor):
  cfg = steps.LossConfig(label_smoothing=eps, z_loss=z_coef, loss_normalizing_factor=factor)
  module = FixedLogits()
  tx = optax.sgd(1.0)  # update = -grad
  batch = _tiny_batch()
  state = steps.init_state(module, tx, batch, jax.random.PRNGKey(0))
  new_state, metrics = jax.jit(steps.make_train_step(module, tx, loss_cfg=cfg))(
    state, batch, jax.random.PRNGKey(0)
  )
  want = hand_loss(LOGITS, TARGETS, WEIGHTS, eps, z_coef, normalizer=factor)
  for key in ("loss", "token_loss", "z_loss", "accuracy"):
    np.testing.assert_allclose(float(metrics[key]), want[key], rtol=1e-5, atol=1e-8, err_msg=key)
  assert float(metrics["target_tokens"]) == 5.0
  grad = hand_grad(LOGITS, TARGETS, WEIGHTS, eps, z_coef) * (
    WEIGHTS.sum() / factor if factor else 1.0
  )
  update = np.asarray(new_state.params["logits"]) - LOGITS
  np.testing.assert_allclose(update, -grad, atol=1e-6)
  assert not update[1, 2].any(), "a padding token (weight 0) must get no gradient"
  np.testing.assert_allclose(float(metrics["grad_norm"]), np.sqrt((grad**2).sum()), rtol=1e-5)
  assert int(new_state.step) == 1


def test_padding_tokens_do_not_change_the_loss():
  batch = {k: jnp.asarray(v) for k, v in _tiny_batch().items()}
  cfg = steps.LossConfig()
  other = LOGITS.copy()
  other[1, 2] = [50.0, -50.0, 3.0, 0.0, 9.0]  # the padding position
  a, _ = steps.loss_and_stats(jnp.asarray(LOGITS), batch, cfg, steps._normalizer(batch, cfg))
  b, _ = steps.loss_and_stats(jnp.asarray(other), batch, cfg, steps._normalizer(batch, cfg))
  assert float(a) == float(b)


def test_eval_step_sums_and_counts_only_valid_rows():
  batch = dict(_tiny_batch(), example_valid=np.array([True, False]))
  batch["decoder_loss_weights"] = WEIGHTS * batch["example_valid"][:, None]
  stats = jax.jit(steps.make_eval_step(FixedLogits()))(
    {"params": {"logits": jnp.asarray(LOGITS)}}, batch
  )
  want = hand_loss(LOGITS[:1], TARGETS[:1], WEIGHTS[:1])
  np.testing.assert_allclose(float(stats["loss_sum"]), want["loss"] * 3, rtol=1e-5)
  assert float(stats["weight_sum"]) == 3.0 and float(stats["examples"]) == 1.0


# ---- gradient accumulation


@pytest.fixture(scope="module")
def tiny_t5_no_dropout():
  return t5.T5(tiny_t5_config(dropout_rate=0.0))  # dropout masks depend on the micro-batch split


def test_gradient_accumulation_gives_the_same_update(tiny_t5_no_dropout):
  module = tiny_t5_no_dropout
  tx, _ = optim.make_optimizer(
    base_optimizer_config(
      name="sgd", b1=0.9, learning_rate=0.5, warmup_steps=0, schedule="constant", grad_clip=0.0
    ),
    10,
  )
  [batch] = make_batches(1, rows=8, padding_rows=1)
  # Uneven micro-batches: the first half has ~3x the target tokens of the second, so a
  # per-micro-batch mean (instead of one normalizer for the whole batch) would be caught.
  batch["decoder_loss_weights"][4:, 3:] = 0.0
  state = steps.init_state(module, tx, batch, jax.random.PRNGKey(0))
  results = {}
  for accum in (1, 2):
    fn = jax.jit(steps.make_train_step(module, tx, accum_steps=accum))
    new_state, metrics = fn(jax.tree.map(jnp.copy, state), batch, jax.random.PRNGKey(5))
    results[accum] = (jax.device_get(new_state), jax.device_get(metrics))
  (s1, m1), (s2, m2) = results[1], results[2]
  for key in ("loss", "token_loss", "accuracy", "grad_norm", "update_norm", "target_tokens"):
    np.testing.assert_allclose(m2[key], m1[key], rtol=TOL, atol=TOL, err_msg=key)
  update1 = jax.tree.map(lambda new, old: new - old, s1.params, state.params)
  update2 = jax.tree.map(lambda new, old: new - old, s2.params, state.params)
  max_diff = max(
    jax.tree.leaves(jax.tree.map(lambda a, b: float(np.max(np.abs(a - b))), update1, update2))
  )
  assert max_diff < TOL, f"accum_steps=2 update differs from accum_steps=1 by {max_diff}"
  assert float(m1["update_norm"]) > 1e-3  # the step really moved the parameters


def test_accumulation_rejects_an_indivisible_batch(tiny_t5_no_dropout):
  tx = optax.sgd(0.1)
  [batch] = make_batches(1, rows=6)
  state = steps.init_state(tiny_t5_no_dropout, tx, batch, jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match="not divisible by accum_steps=4"):
    steps.make_train_step(tiny_t5_no_dropout, tx, accum_steps=4)(
      state, batch, jax.random.PRNGKey(0)
    )


# ---- optimizers and schedules


def test_warmup_then_cosine_schedule_values():
  peak, warmup, total, final = 1e-3, 10, 110, 0.05
  lr = optim.make_schedule(
    base_optimizer_config(
      learning_rate=peak, warmup_steps=warmup, schedule="cosine", final_lr_fraction=final
    ),
    total,
  )

  def cosine(
    step,
  ):  # closed form: linear warmup, then cosine from peak to final * peak over 100 steps
    t = (step - warmup) / (total - warmup)
    return peak * (final + (1 - final) * 0.5 * (1 + math.cos(math.pi * t)))

  expected = {
    0: 0.0,
    1: peak / 10,
    5: peak / 2,
    10: peak,
    35: cosine(35),
    60: cosine(60),
    85: cosine(85),
    110: peak * final,
    500: peak * final,
  }
  for step, want in expected.items():
    np.testing.assert_allclose(float(lr(step)), want, rtol=1e-5, atol=1e-12, err_msg=f"step {step}")
  np.testing.assert_allclose(cosine(60), peak * (final + (1 - final) / 2))


@pytest.mark.parametrize(
  "schedule,checks",
  [
    ("constant", {0: 0.0, 2: 0.5, 4: 1.0, 50: 1.0, 100: 1.0}),
    ("linear", {4: 1.0, 52: 1.0 - 0.5 * 0.9, 100: 0.1, 200: 0.1}),
    ("rsqrt", {4: 1.0, 16: 0.5, 64: 0.25}),  # peak * sqrt(warmup / step) after warmup
  ],
)
def test_other_schedules(schedule, checks):
  lr = optim.make_schedule(
    base_optimizer_config(
      learning_rate=1.0, warmup_steps=4, schedule=schedule, final_lr_fraction=0.1
    ),
    100,
  )
  for step, want in checks.items():
    np.testing.assert_allclose(float(lr(step)), want, rtol=1e-5, err_msg=f"{schedule} step {step}")


def test_no_warmup_starts_at_peak():
  lr = optim.make_schedule(
    base_optimizer_config(learning_rate=2.0, warmup_steps=0, schedule="cosine"), 10
  )
  np.testing.assert_allclose(float(lr(0)), 2.0)


@pytest.mark.parametrize("name", optim.OPTIMIZERS)
def test_every_optimizer_builds_and_updates(name):
  tx, lr = optim.make_optimizer(
    base_optimizer_config(name=name, warmup_steps=0, schedule="constant", learning_rate=0.1), 10
  )
  params = {"w": jnp.ones((4, 3)), "b": jnp.zeros((3,))}
  grads = {"w": jnp.full((4, 3), 0.5), "b": jnp.full((3,), -0.5)}
  updates, _ = jax.jit(tx.update)(grads, tx.init(params), params)
  assert all(np.isfinite(np.asarray(u)).all() for u in jax.tree.leaves(updates))
  assert float(updates["b"][0]) > 0 and float(updates["w"][0, 0]) < 0, (
    "a step goes against the gradient"
  )
  assert float(lr(3)) == pytest.approx(0.1)


def test_grad_clip_bounds_the_update():
  tx, _ = optim.make_optimizer(
    base_optimizer_config(
      name="sgd", b1=0.0, learning_rate=1.0, warmup_steps=0, schedule="constant", grad_clip=1.0
    ),
    10,
  )
  params = {"w": jnp.zeros((10,))}
  updates, _ = tx.update({"w": jnp.full((10,), 100.0)}, tx.init(params), params)
  np.testing.assert_allclose(float(optax.tree.norm(updates)), 1.0, rtol=1e-5)


def test_unknown_optimizer_and_schedule_raise():
  with pytest.raises(ValueError, match=r"optimizer.name.*'adamm'"):
    optim.make_optimizer(base_optimizer_config(name="adamm"), 10)
  with pytest.raises(ValueError, match=r"optimizer.schedule.*'cosinus'"):
    optim.make_optimizer(base_optimizer_config(schedule="cosinus"), 10)


# ---- FLOPs: the analytic count vs XLA's cost analysis


def _xla_flops(fn, *args) -> float:
  analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
  if isinstance(analysis, list | tuple):
    analysis = analysis[0] if analysis else None
  if not analysis or "flops" not in analysis:
    pytest.skip("XLA's cost_analysis() gives no 'flops' on this backend")
  return float(analysis["flops"])


FLOP_CASES = {
  # matmul-dominated (d_kv 64, d_ff 1024): element-wise work is < 1% of XLA's count
  "matmul_heavy": (
    dict(d_model=256, d_kv=64, num_heads=4, d_ff=1024, num_layers=2, vocab_size=2048),
    0.02,
  ),
  "smoke_tiny": (
    dict(d_model=64, d_kv=16, num_heads=4, d_ff=128, num_layers=2, vocab_size=300),
    0.10,
  ),
  "gated_untied_1enc_2dec": (
    dict(
      d_model=128,
      d_kv=32,
      num_heads=4,
      d_ff=512,
      num_layers=1,
      num_decoder_layers=2,
      vocab_size=1000,
      feed_forward_proj="gated-gelu",
      tie_word_embeddings=False,
    ),
    0.10,
  ),
}


@pytest.mark.parametrize("case", list(FLOP_CASES))
def test_t5_flops_match_xla_cost_analysis(case):
  sizes, tol = FLOP_CASES[case]
  cfg = t5.T5Config(dropout_rate=0.0, **sizes)
  module = t5.T5(cfg)
  batch_size, src, tgt = 2, 64, 32  # src != tgt: a swapped length would show
  batch = {
    "encoder_input_tokens": jnp.ones((batch_size, src), jnp.int32),
    "decoder_input_tokens": jnp.ones((batch_size, tgt), jnp.int32),
    "decoder_target_tokens": jnp.ones((batch_size, tgt), jnp.int32),
    "decoder_loss_weights": jnp.ones((batch_size, tgt), jnp.float32),
  }
  params = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), batch, deterministic=True))[
    "params"
  ]
  xla = _xla_flops(lambda p, b: module.apply({"params": p}, b, deterministic=True), params, batch)
  ours = t5.forward_flops(cfg, batch_size, src, tgt)
  # The analytic count has only the matmuls; XLA also counts the element-wise work.
  assert (1 - tol) * xla <= ours <= 1.001 * xla, f"{case}: analytic {ours:.4g} vs XLA {xla:.4g}"
  step_flops = registry.train_step_flops(
    registry.family("t5"), module, {k: v.shape for k, v in batch.items()}
  )
  assert step_flops == 3 * ours
  if case == "matmul_heavy":
    tx = optax.sgd(0.1)
    state = jax.eval_shape(lambda: steps.init_state(module, tx, batch, jax.random.PRNGKey(0)))
    xla_step = _xla_flops(steps.make_train_step(module, tx), state, batch, jax.random.PRNGKey(0))
    assert 0.9 * xla_step <= step_flops <= 1.001 * xla_step, (
      f"train step: {step_flops:.4g} vs XLA {xla_step:.4g}"
    )


# ---- model state (batch norm statistics) through the shared step


def test_batch_norm_statistics_are_carried_by_the_shared_step():
  batch = support.make_learnable_batch(8, channels=16, height=2, width=2, seed=0)
  cfg = rnn.RNNConfig(
    vocab_size=16,
    conv_channels=(8, 4),
    hidden=16,
    num_layers=1,
    embed_dim=16,
    decoder_input_dim=16,
    dropout=0.0,
    batch_norm=True,
  )
  module = rnn.FrameSeq2Seq(cfg)
  tx = optax.adam(1e-2)
  state = steps.init_state(module, tx, batch, jax.random.PRNGKey(0))
  assert "batch_stats" in state.model_state
  before = jax.tree.map(np.asarray, state.model_state)
  step = jax.jit(steps.make_train_step(module, tx))
  losses = []
  for _ in range(5):
    state, metrics = step(state, batch, jax.random.PRNGKey(1))
    losses.append(float(metrics["loss"]))
  changed = jax.tree.map(lambda a, b: not np.allclose(a, np.asarray(b)), before, state.model_state)
  assert any(jax.tree.leaves(changed)), "running statistics never updated"
  assert losses[-1] < losses[0]
  stats = jax.jit(steps.make_eval_step(module))(state.variables, batch)
  assert np.isfinite(float(stats["loss_sum"]))
  # accumulation carries the statistics through the micro-batches too
  acc = jax.jit(steps.make_train_step(module, tx, accum_steps=2))
  state2, _ = acc(
    steps.init_state(module, tx, batch, jax.random.PRNGKey(0)), batch, jax.random.PRNGKey(1)
  )
  assert jax.tree.structure(state2.model_state) == jax.tree.structure(state.model_state)


def test_eval_step_of_an_ensemble_scores_its_members_mean_probability():
  """The loss of a tuple of variables is the cross-entropy of the mean of the members'
  softmaxes (so never above the mean of their own losses)."""
  batch = _tiny_batch()
  other = np.random.default_rng(5).normal(size=LOGITS.shape).astype(np.float32) * 3
  eval_step = jax.jit(steps.make_eval_step(FixedLogits()))
  members = tuple({"params": {"logits": jnp.asarray(x)}} for x in (LOGITS, other))
  stats = eval_step(members, batch)
  softmax = [np.exp(x - x.max(-1, keepdims=True)) for x in (LOGITS, other)]
  mean_p = sum(p / p.sum(-1, keepdims=True) for p in softmax) / 2
  want = hand_loss(np.log(mean_p), TARGETS, WEIGHTS)["loss"] * float(WEIGHTS.sum())
  np.testing.assert_allclose(float(stats["loss_sum"]), want, rtol=1e-5)
  alone = [float(eval_step(m, batch)["loss_sum"]) for m in members]
  assert float(stats["loss_sum"]) <= sum(alone) / 2
  assert float(stats["weight_sum"]) == float(WEIGHTS.sum())
