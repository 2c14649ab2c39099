"""Losses: follower IL and A2C, speaker NLL, the cycle terms (per episode, vmapped), the creator
and the discriminator. Each returns a scalar (or per-episode values) and takes no parameters:
where gradients go is decided by what the inputs depend on, and `stop_gradient` marks rewards.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cccjax.rollout import Rollout

_EPS = 1e-6


def il_loss(ro: Rollout) -> jax.Array:
  """Teacher-forced CE of the teacher's actions, summed over steps, averaged over episodes
  (EnvDrop: CrossEntropy summed, divided by the batch size)."""
  return -jnp.sum(ro.logp * ro.mask) / ro.logp.shape[1]


def il_per_episode(ro: Rollout) -> jax.Array:
  """(B,) each episode's teacher-forced CE summed over its steps (il_loss's terms)."""
  return -jnp.sum(ro.logp * ro.mask, axis=0)


def aps_loss(logp, mask, reward, baseline) -> jax.Array:
  """L_APS's score-function loss (REFERENCE B6): -Σ_t log p(a_t) (R - b), averaged over paths,
  so that minimising it makes paths with a high follower loss R more likely.
  logp, mask: (T, B) the sampler's moves; reward: (B,) without gradient; baseline: ()."""
  advantage = jax.lax.stop_gradient(reward - baseline)
  return -jnp.mean(jnp.sum(logp * mask, axis=0) * advantage)


def a2c_loss(ro: Rollout, gamma: float = 0.9, critic_weight: float = 0.5,
             entropy_weight: float = 0.01) -> tuple[jax.Array, dict]:
  """A2C on a sampled rollout (REFERENCE B1), normalised by the number of valid steps."""
  mask = ro.mask.astype(jnp.float32)
  bootstrap = jnp.where(ro.final.stopped, 0.0, jax.lax.stop_gradient(ro.last_value))

  def back(ret, x):
    r, m = x
    ret = jnp.where(m > 0, gamma * ret + r, ret)
    return ret, ret

  _, returns = jax.lax.scan(back, bootstrap, (ro.reward, mask), reverse=True)
  adv = jax.lax.stop_gradient(returns - ro.value)
  n = jnp.maximum(mask.sum(), 1.0)
  policy = -jnp.sum(ro.logp * adv * mask) / n
  critic = critic_weight * jnp.sum(((returns - ro.value) ** 2) * mask) / n
  entropy = -entropy_weight * jnp.sum(ro.entropy * mask) / n
  return policy + critic + entropy, dict(rl_policy=policy, rl_critic=critic,
                                         rl_entropy=-entropy / max(entropy_weight, _EPS))


def speaker_nll(logp, mask) -> jax.Array:
  """Per-word NLL averaged over all target words of the batch (EnvDrop speaker, EOS included)."""
  return -jnp.sum(logp * mask) / jnp.maximum(mask.sum(), 1)


def mean_logp(logp, mask):
  """Per-episode log-likelihood normalised by length (per word / per step): the cycle reward and
  the scorer's loss. Choice (paper silent, REFERENCE B5): normalised, so that long routes and
  instructions are not penalised."""
  return jnp.sum(logp * mask, axis=-1) / jnp.maximum(mask.sum(axis=-1), 1)


class CycleTerm(NamedTuple):
  scorer: jax.Array  # () loss of the agent that scores the original from the sample: -log P
  sampler: jax.Array  # () score-function loss of the agent that drew the sample
  score: jax.Array  # () the reward log P(original | sample), without gradient


def cycle_term(score_logp, score_mask, sample_logp, sample_mask, baseline,
               sample_scale=1.0, score_scale=None) -> CycleTerm:
  """One episode's cycle-consistency term (supp. §1). For Δ^A_E: the speaker drew X̂ for A
  (sample), the follower scores log P(A|X̂) (score); for Δ^X_E the roles swap.
  Scorer gradient: -∂ log P(orig | sample) / `score_scale` (None: the original's own length,
  per word). Sampler gradient: -(log P(orig|sample) - b) ∂ log P(sample) with log P(sample) the
  sequence's summed log-probability, as in supp. Eq. 11-12, divided by `sample_scale`. Both
  scales are constants that put a term on the scale of its agent's supervised loss.
  """
  score = mean_logp(score_logp, score_mask)
  reward = jax.lax.stop_gradient(score) - baseline
  scorer = (score if score_scale is None
            else jnp.sum(score_logp * score_mask, axis=-1) / score_scale)
  # Not the per-sample mean: dividing by the sample's own length favours short samples (a
  # one-token EOS instruction gets the whole push), and the speaker collapsed to empty ones.
  logp_of_sample = jnp.sum(sample_logp * sample_mask, axis=-1) / sample_scale
  return CycleTerm(scorer=-scorer, sampler=-reward * logp_of_sample,
                   score=jax.lax.stop_gradient(score))


_vmapped_cycle_term = jax.vmap(cycle_term, in_axes=(0, 0, 0, 0, None, None, None))


def batched_cycle_term(score_logp, score_mask, sample_logp, sample_mask, baseline,
                       follower_scores: bool) -> CycleTerm:
  """`cycle_term` vmapped over the batch (callers vmap again over environments), each agent's
  gradient on the scale of its supervised loss. The follower's (the scorer of Δ^A, the sampler
  of Δ^X) sums over steps, as L_IL does and as Eq. 8 writes -∂ log P(A|X̂); the speaker's is
  per word, as its NLL: per word of the original as scorer, and as sampler over the batch's
  mean sample length (one constant for every episode of the batch)."""
  if follower_scores:  # Δ^A: the follower scores A, the speaker sampled X̂
    scale = jnp.maximum(jnp.mean(jnp.sum(sample_mask, axis=-1, dtype=jnp.float32)), 1.0)
    return _vmapped_cycle_term(score_logp, score_mask, sample_logp, sample_mask, baseline,
                               jax.lax.stop_gradient(scale), 1.0)
  # Δ^X: the speaker scores X, the follower sampled Â.
  return _vmapped_cycle_term(score_logp, score_mask, sample_logp, sample_mask, baseline, 1.0,
                             None)


def update_baseline(baseline, count, scores, momentum: float = 0.9):
  """Running mean of previous scores. Choice (paper: 'mean of previous log P'): an exponential
  moving average, initialised with the first batch mean."""
  mean = jnp.mean(scores)
  new = jnp.where(count == 0, mean, momentum * baseline + (1 - momentum) * mean)
  return jax.lax.stop_gradient(new), count + 1


def creator_l2(lam, lam_mask, form: str = "rms"):
  """L_ℓ2 over the route's views, per episode. "rms": ||λ||₂ normalised by the number of views
  (choice: root-mean-square, so the weight does not scale with route length); its push on λ_k is
  λ_k / (n·RMS), larger on the views kept more. "mean": mean λ (λ ≥ 0, so ||λ||₁ / n), the same
  push 1/n on every view."""
  n = jnp.maximum(lam_mask.sum(-1) * lam.shape[-1], 1)
  if form == "rms":
    sq = jnp.sum(lam ** 2 * lam_mask[..., None], axis=(-1, -2))
    return jnp.sqrt(sq / n + _EPS)
  if form == "mean":
    return jnp.sum(lam * lam_mask[..., None], axis=(-1, -2)) / n
  raise ValueError(f"unknown L_l2 form {form!r}; expected 'rms' or 'mean'")


def creator_adv(logit_cf, form: str = "minimax"):
  """L_adv from the discriminator's logit on (V̄, X, A); minimising it makes V̄ look compatible
  with (X, A). "minimax": log(1 - d), as Eq. 12 (its gradient vanishes once d(V̄) -> 0, when the
  discriminator wins); "nonsaturating": -log d, the same fixed point with its largest gradient
  there (Goodfellow et al.'s GAN generator loss)."""
  if form == "minimax":
    return jnp.log(1.0 - jax.nn.sigmoid(logit_cf) + _EPS)
  if form == "nonsaturating":
    return jax.nn.softplus(-logit_cf)
  raise ValueError(f"unknown L_adv form {form!r}; expected 'minimax' or 'nonsaturating'")


def _fake_term(logit, form: str):
  """d's loss, per element, on something it should call fake (minimising it lowers d there)."""
  if form == "difference":
    return jax.nn.sigmoid(logit)
  if form == "bce":
    return jax.nn.softplus(logit)
  raise ValueError(f"unknown discriminator loss {form!r}; expected 'bce' or 'difference'")


def discriminator_negative(logit, form: str = "bce"):
  """d's loss on one more kind of negative (a real route with another episode's instruction), in
  the form of `discriminator_loss`."""
  return jnp.mean(_fake_term(logit, form))


def discriminator_loss(logit_cf, logit_real, form: str = "bce"):
  """The discriminator learns d(V, X, A) > d(V̄, X, A). form "difference" is the paper's
  d(V̄) - d(V) as written; "bce" (default) is its logistic form, real -> 1, counterfactual -> 0.
  Choice: "bce", because the raw difference of sigmoids saturated at the cpu scale (d -> 0 for
  both within a few hundred steps)."""
  fake = _fake_term(logit_cf, form)
  if form == "difference":
    return jnp.mean(fake - jax.nn.sigmoid(logit_real))
  return jnp.mean(fake + jax.nn.softplus(-logit_real))
