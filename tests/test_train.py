"""Rollouts, cycle estimators, gradient routing, learning and the train_step of every preset."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import users_compile

from cccjax import config, losses, parallel, rollout, sim, train
from cccjax.constants import ANGLE_DIM, EOS, PAD
from cccjax.data import r2r

pytestmark = pytest.mark.slow  # train steps compile here: deselect with -m 'not slow'


@pytest.fixture(scope="module")
def setup(tiny_world):
  """The tiny world placed as a run places it (replicated over a one-device mesh), so that the
  session's train steps (`smoke_step`) see the same input types in every file."""
  ds = tiny_world
  world = parallel.replicate(parallel.make_mesh(), sim.make_world(ds.graphs(), ds.features))
  unl = r2r.sample_paths(ds.arrays, ds.index, ds.split_scans("train"), 32, seed=0)
  return ds, world, unl


def _placed(batch):
  return parallel.shard_batch(parallel.make_mesh(), batch)


def _batches(ds, unl, cfg, step):
  tr = ds.splits["train"]
  rng = np.random.default_rng(step)
  return (_placed(tr.take(rng.choice(len(tr), cfg.batch_size, replace=False))),
          _placed(unl.take(rng.choice(len(unl), cfg.s.unlabeled_batch, replace=False))))


def _finite(tree):
  return all(bool(np.isfinite(np.asarray(x)).all()) for x in jax.tree.leaves(tree))


# --- rollouts -----------------------------------------------------------------------------------

def _follower_on_4_episodes(setup, follower):
  """The smoke-scale follower of `follower`, its initial parameters and 4 training episodes."""
  ds, world, _ = setup
  cfg = config.make_config(f"{follower}_base", "smoke")
  fol = train.make_agents(cfg, len(ds.vocab), ds.feature_dim).follower
  return fol, fol.init(jax.random.key(0)), world, ds.splits["train"].take(np.arange(4))


@pytest.mark.parametrize("follower,mode", [("sf", "sample"), ("seq2seq", "teacher")])
def test_scan_rollout_equals_python_loop(setup, follower, mode):
  fol, params, world, b = _follower_on_4_episodes(setup, follower)
  X = b["tokens"]
  run = lambda loop: rollout.follow(fol, params, world, b, X, X != PAD,
                                    jax.random.key(3), mode, 6, python_loop=loop)
  # The loop traced too (unrolled): one compile, not one per eagerly dispatched op.
  scanned, looped = jax.jit(lambda: run(False))(), jax.jit(lambda: run(True))()
  for x, y in zip(jax.tree.leaves(scanned), jax.tree.leaves(looped)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)
  assert scanned.logp.shape == (6, 4) and scanned.nodes.shape == (7, 4)


def _bitwise(a, b):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("follower", ["rcm", "seq2seq"])
def test_rollout_early_exit_changes_nothing(setup, follower):
  """Skipping the steps after every episode has stopped gives the fixed-horizon program's rollout
  and gradients bit for bit (the skip is taken: every episode stops well before the horizon)."""
  fol, params, world, b = _follower_on_4_episodes(setup, follower)
  X = b["tokens"]

  def run(params, early_exit):
    # Horizon 80: an untrained follower picks STOP among a few actions at every step, so every
    # episode stops long before the last 10 steps (at 40 one sampled episode once ran past 30).
    ro = rollout.follow(fol, params, world, b, X, X != PAD, jax.random.key(5),
                        "sample", 80, early_exit=early_exit)
    return losses.a2c_loss(ro)[0] + jnp.sum(ro.logp), ro

  # Compiled as users' programs are: the claim is about the program users run.
  grad = jax.jit(jax.grad(run, has_aux=True), static_argnums=1,
                 compiler_options=users_compile())
  (g_skip, ro_skip), (g_full, ro_full) = grad(params, True), grad(params, False)
  assert not np.asarray(ro_full.mask[-10:]).any()  # the last 10 steps were skipped
  _bitwise(ro_skip, ro_full)
  _bitwise(g_skip, g_full)


def test_decode_early_exit_changes_nothing(setup):
  ds, _, _ = setup
  cfg = config.make_config("sf_base", "smoke")
  spk = train.make_agents(cfg, len(ds.vocab), ds.feature_dim).speaker
  params = spk.init(jax.random.key(0))
  # EOS made likely, so that every row ends well before the limit and the skip is taken.
  bias = params["params"]["proj"]["bias"]
  params["params"]["proj"]["bias"] = bias.at[EOS].add(4.0)
  D = ds.feature_dim + ANGLE_DIM
  pano = jax.random.normal(jax.random.key(1), (3, 4, 36, D))
  act = jax.random.normal(jax.random.key(2), (3, 4, D))
  mask = jnp.arange(4)[None] < jnp.array([[4], [2], [3]])

  def run(params, early_exit):
    mem, mm = spk.encode(params, pano, act, mask, jax.random.key(3), True)
    dec = spk.decode(params, mem, mm, jax.random.key(4), 60, greedy=False, train=True,
                     early_exit=early_exit)
    return jnp.sum(dec.logp), dec

  grad = jax.jit(jax.grad(run, has_aux=True), static_argnums=1,
                 compiler_options=users_compile())
  (g_skip, d_skip), (g_full, d_full) = grad(params, True), grad(params, False)
  assert not np.asarray(d_full.mask[:, -10:]).any()  # every row ended 10 steps before the limit
  _bitwise(d_skip, d_full)
  _bitwise(g_skip, g_full)


def test_a_sampled_instruction_can_be_as_long_as_the_longest_training_one(setup):
  """The decoding limit is the instruction arrays' width: every training instruction of the
  world fits (R2R's: test_data), and a speaker that never emits EOS fills it."""
  ds, _, _ = setup
  tokens = ds.splits["train"].tokens
  limit = train.decode_limit(tokens)
  assert limit >= int((tokens != PAD).sum(1).max())
  cfg = config.make_config("sf_ccc", "smoke")
  spk = train.make_agents(cfg, len(ds.vocab), ds.feature_dim).speaker
  params = spk.init(jax.random.key(0))
  bias = params["params"]["proj"]["bias"]
  params["params"]["proj"]["bias"] = bias.at[EOS].add(-1e4)  # EOS never sampled
  D = ds.feature_dim + ANGLE_DIM
  pano = jax.random.normal(jax.random.key(1), (2, 4, 36, D))
  act = jax.random.normal(jax.random.key(2), (2, 4, D))
  mask = jnp.ones((2, 4), bool)
  dec = jax.jit(lambda p: spk.sample(p, *spk.encode(p, pano, act, mask, jax.random.key(3), True),
                                     jax.random.key(4), limit, train=True))(params)
  np.testing.assert_array_equal(np.asarray(dec.tok_mask.sum(1)), [limit, limit])


def test_teacher_rollout_follows_the_path(setup):
  ds, world, _ = setup
  cfg = config.make_config("sf_base", "smoke")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  params = agents.follower.init(jax.random.key(0))
  b = ds.splits["train"].take(np.arange(6))
  ro = jax.jit(lambda: rollout.follow(agents.follower, params, world, b, b["tokens"],
                                      b["tokens"] != PAD, jax.random.key(0), "teacher", 7))()
  nodes = np.asarray(ro.nodes.T)
  for i in range(6):
    L = b["path_len"][i]
    np.testing.assert_array_equal(nodes[i, :L], b["path"][i, :L])
    assert np.asarray(ro.mask.T)[i].sum() == L  # L - 1 moves and the STOP


def test_follower_cycle_gradients_are_on_the_scale_of_il(setup):
  """Δ^A's scorer loss -log P(A|X̂) with X̂ = X has the IL gradient (Eq. 8: summed over steps, as
  L_IL), and so has Δ^X's sampler loss on the teacher's route at reward 1: a per-step mean would
  make both about T times weaker than IL."""
  fol, params, world, b = _follower_on_4_episodes(setup, "sf")
  X = b["tokens"]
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


def test_compact_path_drops_turns():
  nodes = jnp.array([[3, 3, 5, 5, 5, 2, 2], [1, 1, 1, 1, 1, 1, 1]])
  valid = jnp.array([[1, 1, 1, 1, 1, 1, 0], [1, 1, 0, 0, 0, 0, 0]], bool)
  out, length = rollout.compact_path(nodes, valid)
  assert list(length) == [3, 1]
  assert list(out[0, :3]) == [3, 5, 2] and list(out[1, :1]) == [1]


def test_routes_batch_mixed_lengths(setup):
  ds, world, _ = setup
  b = ds.splits["train"].take(np.arange(5))
  route = jax.jit(rollout.route_of_batch)(world, b)
  K = world.graphs.num_slots
  for i in range(5):
    L = b["path_len"][i]
    assert route.mask[i].sum() == L and route.action[i, L - 1] == K
    assert (route.action[i, :L - 1] < K).all()
    assert float(jnp.abs(route.act[i, L - 1]).sum()) == 0.0  # STOP feature is zero


# --- score-function estimators ------------------------------------------------------------------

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


# --- the train step -----------------------------------------------------------------------------

# sf_ccc's smoke step is built once per worker (`smoke_step`): its users share one worker.
SHARES_SF_CCC_STEP = pytest.mark.xdist_group("sf-ccc-smoke")


@SHARES_SF_CCC_STEP
def test_train_step_traces_once_and_updates_everything(setup, smoke_step):
  ds, world, unl = setup
  cfg, agents, step = smoke_step("sf_ccc")
  state = train.init_state(cfg, agents)
  before = jax.tree.map(np.asarray, state.params)
  for i in range(3):
    lab, u = _batches(ds, unl, cfg, i)
    state, m = step(world, state, lab, u)
    if i == 0:
      entries = step._cache_size()  # other files may have called it with other input types
  assert step._cache_size() == entries  # new batches, no new trace
  m = jax.device_get(m)
  assert _finite(m) and int(state.step) == 3
  assert set(state.params) == set(train.agents_of(cfg)) == set(train.AGENTS[:4])  # no π_APS
  for a in train.agents_of(cfg):
    assert m[f"gnorm_{a}"] > 0, a
    moved = jax.tree.leaves(jax.tree.map(lambda x, y: np.abs(x - np.asarray(y)).max(), before[a],
                                         state.params[a]))
    assert max(moved) > 0, a
  assert float(state.baselines["nf"][0]) == 3 and float(state.baselines["ns"][1]) == 3


def _terms(cfg) -> dict:
  """sf_ccc's loss terms (as `aux` names them) and each one's weight in the total (make_loss)."""
  w, cf = cfg.w_cycle, cfg.w_cf_task
  cycles = ("cyc_x_speaker", "cyc_x_follower", "cyc_a_follower", "cyc_a_speaker")
  return dict(il=cfg.il_weight, nll=1.0, cf_il=cf * cfg.il_weight, cf_nll=cf,
              **{n: w for n in cycles}, **{f"cf_{n}": cf * w for n in cycles},
              cyc_u_follower=w, cyc_u_speaker=w,
              creator_l2=cfg.w_l2, creator_adv=cfg.w_adv, disc=cfg.w_disc)


@pytest.fixture(scope="module")
def term_grads(setup):
  """weights -> (agent -> max |gradient|, the weighted sum, the loss): sf_ccc's loss at the smoke
  scale, the terms' weights an input of one compiled program, so that each term's gradient
  alone is one call (a config per routing question would compile one program each)."""
  ds, world, unl = setup
  cfg = config.make_config("sf_ccc", "smoke")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  state = train.init_state(cfg, agents)
  lab, u = _batches(ds, unl, cfg, 0)
  loss = train.make_loss(cfg, agents, cfg.method)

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
SHARES_TERM_GRADS = pytest.mark.xdist_group("term-grads")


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


# --- learning -----------------------------------------------------------------------------------

def test_follower_and_speaker_learn_a_handful_of_episodes(setup, smoke_step):
  ds, world, unl = setup
  cfg, agents, step = smoke_step("sf_base")
  state = train.init_state(cfg, agents)
  tr = ds.splits["train"]
  lab = _placed(tr.take(np.arange(8)))
  u = _placed(unl.take(np.arange(cfg.s.unlabeled_batch)))
  # Up to 600 steps: compiled as users' programs are, which run them ~4x faster than -O0.
  step = step.lower(world, state, lab, u).compile(users_compile())
  from cccjax import evaluate
  run = evaluate.make_follower_eval(agents.follower, 8)
  sub = r2r.Episodes(**{f.name: (getattr(tr, f.name)[:8] if f.name not in ("has_goal",
                                                                          "num_truncated")
                                 else getattr(tr, f.name)) for f in dataclasses.fields(tr)})
  first = None
  for i in range(600):
    state, m = step(world, state, lab, u)
    if i == 0:
      first = float(m["nll"])
    if i % 50 == 49:
      summary, _, _ = evaluate.evaluate_follower(run, state.params["follower"], world, sub, 8)
      if summary["sr"] == 1.0 and float(m["nll"]) < 0.5 * first:
        break
  assert summary["sr"] == 1.0, summary
  # Training-mode NLL (speaker dropout 0.6) from chance level (log |V| ~ 4.9) to under half of it.
  assert float(m["nll"]) < 0.5 * first, (first, float(m["nll"]))


# --- every preset ---------------------------------------------------------------------------------

# By default, steps whose programs together hold every computation of Table 1's twelve: each
# follower's ccc step (counterfactual scene, cycles; its labeled terms are its base step's: IL, and
# A2C where the follower has it), sf_aps's step (π_APS, its reward, and BT's terms: a frozen
# speaker's labels and the follower's IL on them, `augmentation`), plus sf_base for the speaker's
# NLL on factual routes, which no aps step trains. The other aps steps join sf_aps's terms to a
# follower whose terms a ccc step already holds (the sampler and the augmentation are one function
# for every follower, `train.make_loss`); they, the base and the bt steps run with --all-presets.
COVERING = {f"{f}_ccc" for f in ("seq2seq", "sf", "rcm")} | {"sf_aps", "sf_base"}


@pytest.mark.parametrize("preset", [pytest.param(p, marks=SHARES_SF_CCC_STEP) if p == "sf_ccc"
                                    else p for p in sorted(config.PRESETS)])
def test_one_train_step_of_every_preset(setup, preset, request, smoke_step):
  if preset not in COVERING and not request.config.getoption("--all-presets"):
    pytest.skip("compiles for about a minute and adds no computation to the default presets'"
                " steps: run with --all-presets")
  ds, world, unl = setup
  cfg, agents, step = smoke_step(preset)
  state = train.init_state(cfg, agents)
  lab, u = _batches(ds, unl, cfg, 0)
  state, m = step(world, state, lab, u)
  m = jax.device_get(m)
  assert _finite(m) and _finite(state.params)
  # Gradient routing: which agents each method trains (BT's speaker is frozen).
  uses_creator = cfg.method.counterfactual
  assert m["gnorm_follower"] > 0
  assert (m["gnorm_creator"] > 0) == uses_creator
  assert (m["gnorm_discriminator"] > 0) == (uses_creator and cfg.method.creator_adv)
  assert (m["gnorm_speaker"] > 0) == (not (cfg.method.bt or cfg.method.aps))
  assert ("gnorm_sampler" in m) == cfg.method.aps and m.get("gnorm_sampler", 1.0) > 0


def test_bt_speaker_nll_keeps_training_the_speaker_on_labels_only(setup):
  """bt_speaker="nll": BT's speaker still takes its NLL step on the labelled batch, and the paths it
  labels send it no gradient (its gradient is the NLL's alone)."""
  ds, world, unl = setup
  cfg = config.make_config("sf_bt", "smoke", bt_speaker="nll")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  state = train.init_state(cfg, agents)
  lab, u = _batches(ds, unl, cfg, 0)
  loss = train.make_loss(cfg, agents, cfg.method)
  nll_only = train.make_loss(cfg, agents, config.METHODS["base"])
  key = jax.random.key(3, impl=cfg.prng_impl)
  grad = lambda f: jax.grad(f, has_aux=True)(state.params, world, state.baselines, lab, u, key)
  (g_bt, (aux, _)), (g_base, _) = jax.jit(lambda: (grad(loss), grad(nll_only)))()
  assert "nll" in aux and any(np.abs(g).max() > 0 for g in jax.tree.leaves(g_bt["speaker"]))
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
               g_bt["speaker"], g_base["speaker"])


def test_mismatched_instructions_are_a_negative_that_trains_the_discriminator_only(setup):
  ds, world, unl = setup
  cfg = config.make_config("sf_ccc", "smoke", w_disc_mismatch=0.5)
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  state = train.init_state(cfg, agents)
  lab, u = _batches(ds, unl, cfg, 0)
  loss = train.make_loss(cfg, agents, cfg.method)
  def term(p):
    aux = loss(p, world, state.baselines, lab, u, jax.random.key(1))[1][0]
    return aux["disc_mismatch"], aux
  g, aux = jax.jit(jax.grad(term, has_aux=True))(state.params)  # one compile for both
  moved = {a for a in g if any(np.abs(x).max() > 0 for x in jax.tree.leaves(g[a]))}
  assert moved == {"discriminator"}
  # softplus(logit) with d = sigmoid(logit) is -log(1 - d): at least -log(1 - mean d) by Jensen
  assert float(aux["disc_mismatch"]) >= -np.log(1 - float(aux["d_mismatch"])) - 1e-6
  assert "disc_mismatch" not in jax.eval_shape(
      lambda p: train.make_loss(config.make_config("sf_ccc", "smoke"), agents, cfg.method)(
          p, world, state.baselines, lab, u, jax.random.key(1))[1][0], state.params)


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
