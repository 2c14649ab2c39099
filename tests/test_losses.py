"""The per-episode losses: score-function estimators, A2C, the creator's and discriminator's
forms (cccjax.losses)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import follower_on_4_episodes

from cccjax import losses, rollout, sim
from cccjax.constants import PAD


def test_cycle_estimators_match_exact_gradient():
  """Toy: a sampler over 5 'instructions' p_θ, a scorer table log q_φ(orig | x). The expected
  gradients of the cycle term equal the gradients of the exact objective -Σ_x p_θ(x) log q_φ(x)."""
  theta = jnp.array([0.3, -0.2, 0.5, 0.0, -0.7])
  phi = jnp.array([0.1, 1.2, -0.4, 0.8, 0.0])
  exact = lambda th, ph: -jnp.sum(jax.nn.softmax(th) * jax.nn.log_softmax(ph))
  g_exact = jax.grad(exact, argnums=(0, 1))(theta, phi)
  n = 200_000
  xs = jax.random.categorical(jax.random.key(0), theta, shape=(n,))
  b = jnp.sum(jax.nn.softmax(theta) * jax.nn.log_softmax(phi))  # any constant baseline

  def mc(th, ph):
    score = jax.nn.log_softmax(ph)[xs][:, None]  # one "token" each
    sample = jax.nn.log_softmax(th)[xs][:, None]
    ones = jnp.ones((n, 1), bool)
    t = losses.batched_cycle_term(score, ones, sample, ones, b, True)
    return jnp.mean(t.scorer + t.sampler)

  g_mc = jax.grad(mc, argnums=(0, 1))(theta, phi)
  np.testing.assert_allclose(g_mc[0], g_exact[0], atol=0.01)
  np.testing.assert_allclose(g_mc[1], g_exact[1], atol=0.01)
  # The baseline changes the variance, not the mean; without subtracting it the sampler's
  # per-sample gradients are larger in spread.
  assert not np.allclose(g_exact[0], 0)


def test_cycle_sampler_gradient_does_not_favour_short_samples():
  """Every valid token of every sample gets the same weight -(reward)/scale, whatever that
  sample's length: dividing by a sample's own length would push a one-token sample L times
  harder than each token of an L-token one (the speaker then collapses to empty instructions)."""
  lengths = jnp.array([1, 4, 7])
  T = 8
  mask = jnp.arange(T)[None] < lengths[:, None]
  score = jnp.full((3, T), -1.0)
  b = -1.5  # reward +0.5 for every sample
  grad = jax.grad(lambda lp: losses.batched_cycle_term(score, mask, lp, mask, b, True).sampler.sum())(
      jnp.zeros((3, T)))
  scale = float(lengths.mean())
  np.testing.assert_allclose(grad, np.where(mask, -0.5 / scale, 0.0), rtol=1e-6)


def test_a2c_returns_by_hand():
  T, B = 3, 1
  ro = rollout.Rollout(
      action=jnp.zeros((T, B), jnp.int32), logp=jnp.zeros((T, B)), entropy=jnp.zeros((T, B)),
      value=jnp.zeros((T, B)), reward=jnp.array([[1.0], [-1.0], [2.0]]),
      mask=jnp.ones((T, B), bool), nodes=jnp.zeros((T + 1, B), jnp.int32),
      views=jnp.zeros((T + 1, B), jnp.int32), valid=jnp.ones((T + 1, B), bool),
      last_value=jnp.zeros((B,)),
      final=sim.SimState(*(jnp.zeros((B,), jnp.int32),) * 4, stopped=jnp.ones((B,), bool),
                         t=jnp.zeros((B,), jnp.int32)))
  _, m = losses.a2c_loss(ro, gamma=0.9, critic_weight=0.5, entropy_weight=0.0)
  returns = np.array([1 - 0.9 + 0.81 * 2, -1 + 0.9 * 2, 2.0])
  np.testing.assert_allclose(m["rl_critic"], 0.5 * np.mean(returns ** 2), rtol=1e-6)


def test_creator_adv_forms_push_d_up_and_only_the_nonsaturating_one_when_d_has_won():
  logits = jnp.array([-12.0, 0.0, 3.0])  # d(V̄) about 6e-6 (the discriminator has won), 0.5, 0.95
  for form in ("minimax", "nonsaturating"):
    g = jax.grad(lambda l: losses.creator_adv(l, form).sum())(logits)
    assert (g < 0).all(), form  # descent raises d(V̄)
  g_mm = jax.grad(lambda l: losses.creator_adv(l, "minimax").sum())(logits)
  g_ns = jax.grad(lambda l: losses.creator_adv(l, "nonsaturating").sum())(logits)
  assert abs(float(g_mm[0])) < 1e-4 and abs(float(g_ns[0]) + 1.0) < 1e-4
  np.testing.assert_allclose(losses.creator_adv(logits[1:2], "minimax"), [np.log(0.5)], rtol=1e-5)
  with pytest.raises(ValueError, match="unknown L_adv form"):
    losses.creator_adv(logits, "hinge")


def test_creator_l2_rms_pushes_with_lambda_and_mean_pushes_every_view_alike():
  lam = jnp.array([[[0.8, 0.4], [0.2, 0.6]], [[0.5, 0.5], [0.9, 0.9]]])  # (B=2, P=2, views=2)
  mask = jnp.array([[True, True], [True, False]])  # episode 1: its second position is padding
  g_rms = jax.grad(lambda l: losses.creator_l2(l, mask, "rms").sum())(lam)
  g_mean = jax.grad(lambda l: losses.creator_l2(l, mask, "mean").sum())(lam)
  rms0 = float(jnp.sqrt(jnp.mean(lam[0] ** 2)))
  np.testing.assert_allclose(g_rms[0], lam[0] / (4 * rms0), rtol=1e-4)  # ∝ λ_k
  np.testing.assert_allclose(g_mean[0], jnp.full((2, 2), 0.25), rtol=1e-6)  # 1/n everywhere
  np.testing.assert_allclose(g_mean[1], [[0.5, 0.5], [0.0, 0.0]], rtol=1e-6)  # padding: none
  np.testing.assert_allclose(losses.creator_l2(lam, mask, "mean"), [0.5, 0.5], rtol=1e-6)
  with pytest.raises(ValueError, match="unknown L_l2 form"):
    losses.creator_l2(lam, mask, "l1")


def test_discriminator_loss_forms_order_real_above_counterfactual():
  real, cf = jnp.array([2.0, 1.0]), jnp.array([-1.0, 0.5])
  for form in ("bce", "difference"):
    g_real, g_cf = jax.grad(lambda r, c: losses.discriminator_loss(c, r, form), (0, 1))(real, cf)
    assert (g_real < 0).all() and (g_cf > 0).all(), form  # descent raises d(V), lowers d(V̄)
  with pytest.raises(ValueError, match="unknown discriminator loss"):
    losses.discriminator_loss(cf, real, "hinge")


@pytest.mark.slow  # a follower rollout compiles
def test_follower_cycle_gradients_are_on_the_scale_of_il(placed_world):
  """Δ^A's scorer loss -log P(A|X̂) with X̂ = X has the IL gradient (Eq. 8: summed over steps, as
  L_IL), and so has Δ^X's sampler loss on the teacher's route at reward 1: a per-step mean would
  make both about T times weaker than IL."""
  fol, params, world, b = follower_on_4_episodes(placed_world, "sf")
  X = b.tokens
  spk_logp, spk_mask = jnp.zeros(X.shape), X != PAD  # the speaker's log P(X | ·) = 0 per word

  def terms(params):
    ro = rollout.follow(fol, params, world, b, X, X != PAD, jax.random.key(2), "teacher", 7)
    a = losses.batched_cycle_term(ro.logp.T, ro.mask.T, spk_logp, spk_mask, 0.0, True)
    x = losses.batched_cycle_term(spk_logp, spk_mask, ro.logp.T, ro.mask.T, -1.0, False)
    return losses.il_loss(ro), a.scorer.mean(), x.sampler.mean()

  il, scorer, sampler = jax.jit(jax.jacrev(terms))(params)
  assert max(float(np.abs(np.asarray(g)).max()) for g in jax.tree.leaves(il)) > 0
  for g in (scorer, sampler):
    for x, y in zip(jax.tree.leaves(g), jax.tree.leaves(il), strict=True):
      np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-7)
