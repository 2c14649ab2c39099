"""The loss as named terms: which terms a method has, what each trains, the routing of their
gradients (cccjax.terms)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import batches

from cccjax import config, terms, train


def test_terms_of_lists_each_methods_terms_in_the_order_they_are_summed():
  cfg = config.make_config("sf_ccc", "smoke")
  assert tuple(terms.TERMS) == ("creator", "task", "cycle_x", "cycle_a", "bt", "aps", "aug_file",
                                "cycle_u")
  on = lambda preset, **kw: terms.terms_of(cfg, config.make_config(preset, "smoke", **kw).method)
  assert on("sf_ccc") == ("creator", "task", "cycle_x", "cycle_a", "cycle_u")
  assert on("sf_base") == ("task",) and on("rcm_bt") == ("task", "bt")
  assert on("sf_aps") == ("task", "aps") and on("sf_cf_ref") == ("creator", "task")
  assert on("sf_cyc_a") == ("task", "cycle_a")
  aug = config.make_config("sf_cyc_ax", "smoke", aug_labels=True)
  assert terms.terms_of(aug, aug.method) == ("task", "cycle_x", "cycle_a", "aug_file")
  with pytest.raises(ValueError, match="unknown loss terms.*cycle_b"):
    terms.make_loss(cfg, None, cfg.method, ("task", "cycle_b"))
  # The unlabeled batch is the file's: no method that draws its own paths takes one.
  for preset in ("sf_bt", "sf_aps", "sf_ccc", "sf_cyc_axu"):
    with pytest.raises(config.ConfigError, match="aug_labels.*draws its own unlabeled paths"):
      config.make_config(preset, "smoke", aug_labels=True)


def _metrics_of(placed_world, preset, names=None, **overrides) -> set:
  """The metric names of `preset`'s loss (of the terms `names`), traced, not compiled."""
  ds, world, unl = placed_world
  cfg = config.make_config(preset, "smoke", **overrides)
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  state = train.state_template(cfg, agents)
  lab, u = batches(ds, unl, cfg, 0)
  loss = terms.make_loss(cfg, agents, cfg.method, names)
  out = jax.eval_shape(lambda p: loss(p, world, state.baselines, lab, u, jax.random.key(1)),
                       state.params)
  return set(out[1][0])


@pytest.mark.slow  # traces sf_ccc's loss six times
def test_each_term_brings_its_own_metrics_and_the_loss_is_their_union(placed_world):
  expected = dict(
      creator={"lambda", "creator_l2", "creator_adv", "d_real", "d_cf", "disc"},
      task={"il", "nll", "cf_il", "cf_nll"},
      cycle_x={"cyc_x_speaker", "cyc_x_follower", "cf_cyc_x_speaker", "cf_cyc_x_follower"},
      cycle_a={"cyc_a_follower", "cyc_a_speaker", "cf_cyc_a_follower", "cf_cyc_a_speaker"},
      cycle_u={"cyc_u_follower", "cyc_u_speaker"})
  for name, names in expected.items():
    assert _metrics_of(placed_world, "sf_ccc", (name,)) == names | {"loss"}, name
  assert _metrics_of(placed_world, "sf_ccc") == set().union(*expected.values()) | {"loss"}


def test_an_augmentation_file_adds_il_on_its_instructions_for_every_follower(placed_world):
  # RCM's too (IL only, README), as sf's; BT's paths also get A2C (rl_aug) with RCM.
  for preset in ("rcm_base", "sf_base"):
    m = _metrics_of(placed_world, preset, aug_labels=True)
    assert "il_aug" in m and "rl_aug" not in m, preset
  assert {"il_aug", "rl_aug"} <= _metrics_of(placed_world, "rcm_bt")


def _terms(cfg) -> dict:
  """sf_ccc's loss terms (as `aux` names them) and each one's weight in the total (make_loss)."""
  w, cf = cfg.w_cycle, cfg.w_cf_task
  cycles = ("cyc_x_speaker", "cyc_x_follower", "cyc_a_follower", "cyc_a_speaker")
  return dict(il=cfg.il_weight, nll=1.0, cf_il=cf * cfg.il_weight, cf_nll=cf,
              **{n: w for n in cycles}, **{f"cf_{n}": cf * w for n in cycles},
              cyc_u_follower=w, cyc_u_speaker=w,
              creator_l2=cfg.w_l2, creator_adv=cfg.w_adv, disc=cfg.w_disc)


@pytest.fixture(scope="module")
def term_grads(placed_world):
  """weights -> (agent -> max |gradient|, the weighted sum, the loss): sf_ccc's loss at the smoke
  scale, the terms' weights an input of one compiled program, so that each term's gradient
  alone is one call (a config per routing question would compile one program each)."""
  ds, world, unl = placed_world
  cfg = config.make_config("sf_ccc", "smoke")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  state = train.init_state(cfg, agents)
  lab, u = batches(ds, unl, cfg, 0)
  loss = terms.make_loss(cfg, agents, cfg.method)

  def weighted(params, weights):
    _, (aux, _) = loss(params, world, state.baselines, lab, u, jax.random.key(1))
    return sum(weights[n] * aux[n] for n in weights), aux["loss"]

  def grads(weights):
    (total, full), g = jax.value_and_grad(weighted, has_aux=True)(state.params, weights)
    peak = {a: jnp.max(jnp.stack([jnp.abs(x).max() for x in jax.tree.leaves(g[a]) if x.size]))
            for a in train.agents_of(cfg)}
    return peak, total, full

  names, seen = sorted(_terms(cfg)), {}
  grads = jax.jit(grads)

  def call(weights: dict):
    key = tuple(float(weights.get(n, 0.0)) for n in names)
    if key not in seen:  # the tests below ask for some sums twice
      out = grads(dict(zip(names, map(jnp.float32, key))))
      seen[key] = jax.tree.map(float, jax.device_get(out))
    return seen[key]
  return cfg, call


# The tests that read `term_grads` run on one worker: a module fixture is built once per worker.
def SHARES_TERM_GRADS(test):
  return pytest.mark.slow(pytest.mark.xdist_group("term-grads")(test))  # one compile


def _trains(term_grads, *terms) -> set:
  """The agents that the sum of `terms` gives a gradient."""
  g, _, _ = term_grads[1](dict.fromkeys(terms, 1.0))
  return {a for a, v in g.items() if v > 0}


@SHARES_TERM_GRADS
def test_the_loss_is_the_weighted_sum_of_its_terms(term_grads):
  cfg, call = term_grads  # the routing tests below read the terms from this list
  _, total, full = call(_terms(cfg))
  assert total == pytest.approx(full, rel=1e-5)


@SHARES_TERM_GRADS
def test_gradient_routing_creator_and_discriminator(term_grads):
  cfg, _ = term_grads
  # Only the discriminator loss trains d (the creator's L_adv reads a frozen copy), and it trains
  # nothing else (it reads the counterfactual scene through a stop_gradient).
  assert _trains(term_grads, "disc") == {"discriminator"}
  others = [n for n in _terms(cfg) if n != "disc"]
  for n in others:
    assert "discriminator" not in _trains(term_grads, n), n
  assert _trains(term_grads, "creator_adv") == _trains(term_grads, "creator_l2") == {"creator"}
  # Without d's loss the creator still learns, as do follower and speaker.
  assert _trains(term_grads, *others) == {"creator", "follower", "speaker"}


@SHARES_TERM_GRADS
def test_gradient_routing_counterfactual_task_losses_reach_creator(term_grads):
  cfg, _ = term_grads
  # The follower IL and speaker NLL on Ē reach the creator through the scene they read.
  assert _trains(term_grads, "cf_il") == {"creator", "follower"}
  assert _trains(term_grads, "cf_nll") == {"creator", "speaker"}
  # The factual environment's terms never see the creator's scene.
  factual = [n for n in _terms(cfg) if not n.startswith(("cf_", "creator_", "disc"))]
  for n in factual:
    assert "creator" not in _trains(term_grads, n), n
  assert _trains(term_grads, *factual) == {"follower", "speaker"}


@pytest.mark.slow  # the loss compiles
def test_bt_speaker_nll_keeps_training_the_speaker_on_labels_only(placed_world):
  """bt_speaker="nll": BT's speaker still takes its NLL step on the labelled batch, and the paths it
  labels send it no gradient (its gradient is the NLL's alone)."""
  ds, world, unl = placed_world
  cfg = config.make_config("sf_bt", "smoke", bt_speaker="nll")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  state = train.init_state(cfg, agents)
  lab, u = batches(ds, unl, cfg, 0)
  loss = terms.make_loss(cfg, agents, cfg.method)
  nll_only = terms.make_loss(cfg, agents, config.METHODS["base"])
  key = jax.random.key(3, impl=cfg.prng_impl)
  grad = lambda f: jax.grad(f, has_aux=True)(state.params, world, state.baselines, lab, u, key)
  (g_bt, (aux, _)), (g_base, _) = jax.jit(lambda: (grad(loss), grad(nll_only)))()
  assert "nll" in aux and any(np.abs(g).max() > 0 for g in jax.tree.leaves(g_bt["speaker"]))
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
               g_bt["speaker"], g_base["speaker"])


@pytest.mark.slow  # the loss compiles
def test_mismatched_instructions_are_a_negative_that_trains_the_discriminator_only(placed_world):
  ds, world, unl = placed_world
  cfg = config.make_config("sf_ccc", "smoke", w_disc_mismatch=0.5)
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  state = train.init_state(cfg, agents)
  lab, u = batches(ds, unl, cfg, 0)
  loss = terms.make_loss(cfg, agents, cfg.method)
  def term(p):
    aux = loss(p, world, state.baselines, lab, u, jax.random.key(1))[1][0]
    return aux["disc_mismatch"], aux
  g, aux = jax.jit(jax.grad(term, has_aux=True))(state.params)  # one compile for both
  moved = {a for a in g if any(np.abs(x).max() > 0 for x in jax.tree.leaves(g[a]))}
  assert moved == {"discriminator"}
  # softplus(logit) with d = sigmoid(logit) is -log(1 - d): at least -log(1 - mean d) by Jensen
  assert float(aux["disc_mismatch"]) >= -np.log(1 - float(aux["d_mismatch"])) - 1e-6
  assert "disc_mismatch" not in jax.eval_shape(
      lambda p: terms.make_loss(config.make_config("sf_ccc", "smoke"), agents, cfg.method)(
          p, world, state.baselines, lab, u, jax.random.key(1))[1][0], state.params)
