"""The adversarial path sampler (APS): its paths, its estimator and its gradient routing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cccjax import config, evaluate, losses, rollout, sim, terms, train
from cccjax.data import r2r


def _sampler(feat_dim: int):
  cfg = config.make_config("sf_aps", "smoke")
  return train.make_agents(cfg, 8, feat_dim).sampler


def _teacher_walk(arrays, scan, start, goal):
  """The viewpoints `sim.teacher_action` walks from start to goal (host-side)."""
  walk = [start]
  while walk[-1] != goal:
    slot = arrays["next_hop"][scan, walk[-1], goal]
    walk.append(int(arrays["nbr"][scan, walk[-1], slot]))
  return walk


def _draw(world, unl, n: int, seed: int = 1, **kw):
  smp = _sampler(world.feature_dim)
  b = unl.take(np.arange(n))
  run = jax.jit(lambda p, w, b, k: rollout.sample_paths(smp, p, w, b, k, False, **kw))
  return b, jax.device_get(run(smp.init(jax.random.key(0)), world, b, jax.random.key(seed)))


def _check_paths(arrays, b, out) -> float:
  """Every sampled path is the teacher's walk to its end, from the episode's start, no longer
  than the episode's path; returns the fraction that reach its length."""
  target = b.path_len - 1
  moves = out.length - 1
  assert (moves <= target).all() and (out.nodes[:, 0] == b.start).all()
  for i in range(len(moves)):
    nodes = [int(v) for v in out.nodes[i, :out.length[i]]]
    assert nodes == _teacher_walk(arrays, int(b.scan[i]), nodes[0], nodes[-1]), i
    assert (out.nodes[i, out.length[i]:] == nodes[-1]).all()  # padded with the last viewpoint
  np.testing.assert_array_equal(out.mask.sum(0), moves)
  assert (out.logp[~out.mask] == 0).all() and (out.logp[out.mask] <= 0).all()
  return float((moves == target).mean())


def test_sampled_paths_are_the_teachers_and_reach_their_length(tiny_world):
  ds = tiny_world
  world = sim.make_world(ds.graphs(), ds.features)
  unl = r2r.sample_paths(ds.arrays, ds.index, ds.split_scans("train"), 64, seed=0)
  b, out = _draw(world, unl, 64)
  assert _check_paths(ds.arrays, b, out) == 1.0
  # The early exit changes nothing, bit for bit; another draw gives other paths.
  _, full = _draw(world, unl, 64, early_exit=False)
  jax.tree.map(np.testing.assert_array_equal, out, full)
  _, other = _draw(world, unl, 64, seed=2)
  assert (other.nodes != out.nodes).any()


def test_sampled_paths_on_the_r2r_graphs(r2r_graphs, r2r_world):
  arrays, index = r2r_graphs
  unl = r2r.sample_paths(arrays, index, index.scans, 256, seed=0)
  b, out = _draw(r2r_world, unl, 256)
  assert _check_paths(arrays, b, out) >= 0.98  # shortest paths rarely tie on the real graphs


def test_moves_left_counts_the_longest_shortest_path_onwards(tiny_world):
  ds = tiny_world
  g = ds.graphs()
  a = ds.arrays
  hops = r2r.hop_counts(a, 0)
  start = int(np.argmax(hops.max(1)))  # the start with the deepest shortest-path tree
  left = np.asarray(rollout.moves_left(g, jnp.zeros(1, jnp.int32), jnp.array([start]), 50))[0]
  assert left[start] >= hops[start].max()  # at least the teacher's longest path from it
  for v in np.flatnonzero(a["node_mask"][0]):  # a leaf of the tree can go no further
    onward = [u for k, u in enumerate(a["nbr"][0, v]) if a["nbr_mask"][0, v, k]
              and abs(a["dist"][0, start, v] + a["dist"][0, v, u] - a["dist"][0, start, u]) < 1e-3]
    assert (left[v] == 0) == (not onward), v


def test_aps_loss_pushes_up_the_paths_the_follower_finds_hard():
  logp = jnp.log(jnp.array([[0.5, 0.5], [0.25, 0.5]]))  # (T=2, B=2)
  mask = jnp.array([[True, True], [True, False]])
  reward = jnp.array([3.0, 1.0])
  g = jax.grad(losses.aps_loss)(logp, mask, reward, 2.0)
  # -(R - b) / B on each move taken: the hard path (R > b) is made likelier, the easy one less.
  np.testing.assert_allclose(g, [[-0.5, 0.5], [-0.5, 0.0]])


@pytest.fixture(scope="module")
def aps_setup(tiny_world):
  """sf_aps's agents at the smoke scale, their initial state, the tiny world and 16 of its
  unlabeled paths."""
  ds = tiny_world
  cfg = config.make_config("sf_aps", "smoke")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  unl = r2r.sample_paths(ds.arrays, ds.index, ds.split_scans("train"), 16, seed=0)
  return (ds, sim.make_world(ds.graphs(), ds.features), cfg, agents,
          train.init_state(cfg, agents), unl)


@pytest.mark.slow
def test_aps_gradient_routing(aps_setup):
  """The sampler learns from L_APS alone, the follower from its IL on the sampled paths and
  not from L_APS, and the frozen speaker from nothing: exactly zero."""
  ds, world, cfg, agents, state, unl = aps_setup
  lab = ds.splits["train"].take(np.arange(cfg.batch))
  u = unl.take(np.arange(cfg.unlabeled_batch))
  loss = terms.make_loss(cfg, agents, cfg.method)

  def peaks(name):
    g = jax.grad(lambda p: loss(p, world, state.baselines, lab, u, jax.random.key(1))[1][0][name])(
        state.params)
    return {a: jnp.max(jnp.stack([jnp.abs(x).max() for x in jax.tree.leaves(g[a])]))
            for a in train.agents_of(cfg)}

  g = jax.device_get(jax.jit(lambda: {n: peaks(n) for n in ("aps", "il_aug", "loss")})())
  trained = {n: {a for a, v in p.items() if v > 0} for n, p in g.items()}
  assert trained["aps"] == {"sampler"}
  assert trained["il_aug"] == {"follower"}
  assert trained["loss"] == {"follower", "sampler"}  # the frozen speaker has no NLL either
  assert g["loss"]["sampler"] == pytest.approx(g["aps"]["sampler"], rel=1e-6)


@pytest.mark.slow
def test_aps_check_scores_sampled_and_shortest_paths(aps_setup):
  _, world, cfg, agents, state, unl = aps_setup
  b = unl.take(np.arange(16))
  check = evaluate.make_aps_check(agents, cfg.low_teacher_horizon)
  out = jax.device_get(check(state.params, world, b, jax.random.key(0)))
  assert all(np.isfinite(v).all() for v in out.values())
  assert (out["sampled"] > 0).all() and (out["shortest"] > 0).all()
  np.testing.assert_array_equal(out["target"], b.path_len - 1)
  s = evaluate.aps_summary(out)
  assert s["full_length"] == 1.0 and s["gap"] == pytest.approx(
      float((out["sampled"] - out["shortest"]).mean()), rel=1e-5)
