"""Rollouts: scanned and looped, early exit, the teacher, routes (cccjax.rollout)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import bitwise, follower_on_4_episodes, users_compile

from cccjax import config, losses, rollout, train
from cccjax.constants import PAD

pytestmark = pytest.mark.slow  # rollouts compile here: deselect with -m 'not slow'


@pytest.mark.parametrize("follower,mode", [("sf", "sample"), ("seq2seq", "teacher")])
def test_scan_rollout_equals_python_loop(placed_world, follower, mode):
  fol, params, world, b = follower_on_4_episodes(placed_world, follower)
  X = b.tokens
  run = lambda loop: rollout.follow(fol, params, world, b, X, X != PAD,
                                    jax.random.key(3), mode, 6, python_loop=loop)
  # The loop traced too (unrolled): one compile, not one per eagerly dispatched op.
  scanned, looped = jax.jit(lambda: run(False))(), jax.jit(lambda: run(True))()
  for x, y in zip(jax.tree.leaves(scanned), jax.tree.leaves(looped)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)
  assert scanned.logp.shape == (6, 4) and scanned.nodes.shape == (7, 4)


@pytest.mark.parametrize("follower", ["rcm", "seq2seq"])
def test_rollout_early_exit_changes_nothing(placed_world, follower):
  """Skipping the steps after every episode has stopped gives the fixed-horizon program's rollout
  and gradients bit for bit (the skip is taken: every episode stops well before the horizon)."""
  fol, params, world, b = follower_on_4_episodes(placed_world, follower)
  X = b.tokens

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
  bitwise(ro_skip, ro_full)
  bitwise(g_skip, g_full)



def test_rollouts_share_one_encoding_of_their_instructions(placed_world):
  """`encoded` (terms.env_pass: the sampled rollout reads the rows of X in the teacher forcing's
  encoding of X, X̂ and the unlabeled samples) gives the rollout of `tokens` with that key, and
  rows of a larger batch's encoding give the rollout of those rows' instructions."""
  fol, params, world, b = follower_on_4_episodes(placed_world, "sf")
  X, key = b.tokens, jax.random.key(3)
  more = jnp.concatenate([X, X[::-1]])  # the same width, twice the rows

  def run():
    plain = rollout.follow(fol, params, world, b, X, X != PAD, key, "sample", 6)
    own = rollout.follow(fol, params, world, b, None, None, key, "sample", 6,
                         encoded=rollout.encode_instructions(fol, params, X, X != PAD, key))
    enc = rollout.encode_instructions(fol, params, more, more != PAD, key)
    rows = rollout.follow(fol, params, world, b, None, None, key, "sample", 6,
                          encoded=jax.tree.map(lambda x: x[:4], enc))
    return plain, own, rows

  plain, own, rows = jax.jit(run)()
  bitwise(plain, own)
  for x, y in zip(jax.tree.leaves(plain), jax.tree.leaves(rows)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-5)

def test_teacher_rollout_follows_the_path(placed_world):
  ds, world, _ = placed_world
  cfg = config.make_config("sf_base", "smoke")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  params = agents.follower.init(jax.random.key(0))
  b = ds.splits["train"].take(np.arange(6))
  ro = jax.jit(lambda: rollout.follow(agents.follower, params, world, b, b.tokens,
                                      b.tokens != PAD, jax.random.key(0), "teacher", 7))()
  nodes = np.asarray(ro.nodes.T)
  for i in range(6):
    L = b.path_len[i]
    np.testing.assert_array_equal(nodes[i, :L], b.path[i, :L])
    assert np.asarray(ro.mask.T)[i].sum() == L  # L - 1 moves and the STOP


def test_compact_path_drops_turns():
  nodes = jnp.array([[3, 3, 5, 5, 5, 2, 2], [1, 1, 1, 1, 1, 1, 1]])
  valid = jnp.array([[1, 1, 1, 1, 1, 1, 0], [1, 1, 0, 0, 0, 0, 0]], bool)
  out, length = rollout.compact_path(nodes, valid)
  assert list(length) == [3, 1]
  assert list(out[0, :3]) == [3, 5, 2] and list(out[1, :1]) == [1]


def test_routes_batch_mixed_lengths(placed_world):
  ds, world, _ = placed_world
  b = ds.splits["train"].take(np.arange(5))
  route = jax.jit(rollout.route_of_batch)(world, b)
  K = world.graphs.num_slots
  for i in range(5):
    L = b.path_len[i]
    assert route.mask[i].sum() == L and route.action[i, L - 1] == K
    assert (route.action[i, :L - 1] < K).all()
    assert float(jnp.abs(route.act[i, L - 1]).sum()) == 0.0  # STOP feature is zero


def test_route_shows_what_observe_shows(placed_world):
  """A route's panoramas (by reference) and moves are sim.observe's panorama and candidate at
  every step, in a scene that replaces some of its viewpoints (the creator's input) and where
  it replaces none."""
  from cccjax import sim
  ds, world, _ = placed_world
  b = ds.splits["train"].take(np.arange(5))
  P, F = b.path.shape[1], world.feature_dim
  rng = np.random.default_rng(0)
  # Each episode's scene replaces its path's viewpoints 0 and 2, and a viewpoint off it.
  nodes = np.asarray(b.path).copy()
  nodes[:, 1] = (nodes[:, 1] + 1) % world.graphs.nbr.shape[1]
  valid = np.zeros(nodes.shape, bool)
  valid[:, [0, 1, 2]] = True
  scene = rollout.Scene(jnp.asarray(nodes, jnp.int32),
                        jnp.asarray(rng.standard_normal((5, P, 36, F)).astype(np.float32)),
                        jnp.asarray(valid))

  def walked(scene, action):  # the route's actions (test_routes_batch_mixed_lengths)
    st = sim.reset(world, b.scan, b.path[:, 0], b.heading, b.path[:, 0])
    panos, acts = [], []
    for t in range(P):
      st = st.replace(node=jnp.asarray(b.path[:, t], jnp.int32))
      obs = sim.observe(world, st, rollout.scene_visual(world, st, scene))
      panos.append(obs.pano)
      acts.append(jnp.take_along_axis(obs.cand, action[:, t, None, None], 1)[:, 0])
      st = sim.step(world, st, action[:, t])
    return jnp.stack(panos, 1), jnp.stack(acts, 1)

  for sc in (scene, None):
    route = jax.jit(rollout.route_of_batch)(world, b, sc)
    assert (np.asarray(route.pano.over) >= 0).sum() == (10 if sc else 0)
    pano, act = jax.jit(walked)(sc, route.action)
    m = np.asarray(route.mask)[..., None, None]
    bitwise(np.where(m, route.pano.dense(), 0), np.where(m, pano, 0))
    bitwise(np.where(m[..., 0], route.act, 0), np.where(m[..., 0], act, 0))
