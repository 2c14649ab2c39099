"""Beam search and pragmatic rescoring (cccjax.beam): W = 1 is greedy decoding bit for bit, every
candidate is a walk on the graph whose score is the follower's own log-probability of it, the
speaker's score is its NLL, and the physical traversal is a connected walk to the chosen end."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cccjax import beam, config, evaluate, losses, rollout, sim, train
from cccjax.constants import PAD

H = 6  # the smoke horizon


@pytest.fixture(scope="module")
def setup(tiny_world):
  world = sim.make_world(tiny_world.graphs(), tiny_world.features)
  eps = tiny_world.splits["val_unseen"]
  return tiny_world, world, eps.take(np.arange(min(12, len(eps))))


def agents_for(ds, preset):
  cfg = config.make_config(preset, "smoke")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  # Sharper than an init's near-uniform policy, so that beams differ from one another.
  scale = lambda p: jax.tree.map(lambda x: 4.0 * x, p)
  return agents, scale(agents.follower.init(jax.random.key(1))), agents.speaker.init(
      jax.random.key(2))


@pytest.mark.parametrize("preset", ["sf_base", "seq2seq_base"])
def test_width_one_is_greedy_decoding_exactly(setup, preset):
  ds, world, b = setup
  agents, fp, sp = agents_for(ds, preset)
  per_g, nodes_g, views_g, valid_g = jax.device_get(
      evaluate.make_follower_eval(agents.follower, H)(fp, world, b))
  c, per, f, s = jax.device_get(beam.make_beam_eval(agents.follower, agents.speaker, 1, H)(
      fp, None, world, b))
  assert (c.ok.sum(1) == 1).all()  # one route: finished, or at the horizon
  pick = beam.choose(f, s, c.ok, 0.0)
  r = np.arange(len(pick))
  np.testing.assert_array_equal(c.nodes[r, pick], nodes_g)
  np.testing.assert_array_equal(c.views[r, pick], views_g)
  np.testing.assert_array_equal(c.valid[r, pick], valid_g)
  for k in per_g:
    np.testing.assert_array_equal(per[k][r, pick], per_g[k])


def test_candidates_are_walks_scored_by_the_follower(setup):
  ds, world, b = setup
  agents, fp, sp = agents_for(ds, "sf_base")
  W = 4
  c = jax.device_get(beam.search(agents.follower, fp, world, b, b.tokens, b.tokens != PAD,
                                 W, H))
  g = jax.device_get(world.graphs)
  K = g.nbr.shape[-1]
  assert c.ok.any(1).all()  # a route for every episode: finished, or at the horizon
  assert c.nodes.shape[1] == W and (c.ok[:, :-1] >= c.ok[:, 1:]).all()  # filled slots first
  moves = np.where(c.finished, c.steps - 1, c.steps)
  # Replay every candidate's actions through the follower one step at a time (batch of all
  # candidates): its summed log-probability is the search's score.
  B, C, T1 = c.nodes.shape
  rows = [(e, j) for e in range(B) for j in range(C) if c.ok[e, j]]
  slots = np.full((len(rows), H + 1), K, np.int32)
  for i, (e, j) in enumerate(rows):
    s, path = int(b.scan[e]), c.nodes[e, j]
    assert path[0] == b.start[e] and c.valid[e, j].sum() == moves[e, j] + 1
    for t in range(moves[e, j]):
      hit = np.flatnonzero((g.nbr[s, path[t]] == path[t + 1]) & g.nbr_mask[s, path[t]])
      assert hit.size == 1, "consecutive viewpoints of a candidate are graph neighbours"
      slots[i, t] = hit[0]
  pick = lambda x: jnp.asarray(np.stack([x[e] for e, _ in rows]))
  sub = jax.tree.map(pick, b)
  f = agents.follower
  ctx, cm, fs = f.encode(fp, sub.tokens, sub.tokens != PAD)
  st = sim.reset(world, sub.scan, sub.start, sub.heading, sub.goal)
  total = np.zeros(len(rows))
  length = np.array([c.steps[e, j] for e, j in rows])
  for t in range(H):
    obs = sim.observe(world, st)
    fs, logits, _ = f.step(fp, fs, obs, ctx, cm)
    lp = np.asarray(jax.nn.log_softmax(jnp.where(obs.cand_mask, logits, -jnp.inf), -1))
    a = slots[:, t]
    total += np.where(t < length, lp[np.arange(len(rows)), a], 0.0)
    fs = f.record_action(fs, obs.cand, jnp.asarray(a))
    st = sim.step(world, st, jnp.asarray(a))
  # Eager steps on another batch against the jitted search: float32 rounding of the sharpened
  # logits (up to 4e-4 seen); a wrong parent's state would be off by whole units.
  np.testing.assert_allclose(total, [c.logp[e, j] for e, j in rows], rtol=0, atol=2e-3)
  # Candidates differ: a beam never keeps two copies of one route.
  for e in range(B):
    keys = [tuple(c.nodes[e, j][c.valid[e, j]]) + (c.finished[e, j],) for j in range(C)
            if c.ok[e, j]]
    assert len(keys) == len(set(keys))


def test_speaker_score_is_its_per_word_log_likelihood(setup):
  ds, world, b = setup
  agents, _, sp = agents_for(ds, "sf_base")
  spk = agents.speaker
  B, P = b.path.shape
  T1 = P + 2  # routes padded past their end, as candidates are
  nodes = np.concatenate([b.path, np.repeat(b.path[:, -1:], T1 - P, 1)], 1)
  valid = np.arange(T1)[None] < b.path_len[:, None]
  ok = np.ones((B, 1), bool)
  c = beam.Candidates(nodes=jnp.asarray(nodes[:, None]), views=jnp.zeros((B, 1, T1), jnp.int32),
                      valid=jnp.asarray(valid[:, None]), logp=jnp.zeros((B, 1)),
                      steps=jnp.zeros((B, 1), jnp.int32), finished=jnp.asarray(ok),
                      ok=jnp.asarray(ok), visited=None, visited_ok=None)
  got = beam.speaker_logp(spk, sp, world, b, c, T1)[:, 0]
  route = rollout.route_of_batch(world, b)
  mem, mm = spk.encode(sp, route.pano, route.act, route.mask)
  lp, lm = spk.teacher_force(sp, mem, mm, b.tokens, b.tokens != PAD)
  np.testing.assert_allclose(got, losses.mean_logp(lp, lm), rtol=1e-5, atol=1e-6)


def test_choose_weighs_the_two_scores():
  f = np.array([[-1.0, -2.0, -np.inf]])
  s = np.array([[-3.0, -1.0, 0.0]])
  ok = np.array([[True, True, False]])
  assert beam.choose(f, s, ok, 0.0)[0] == 0
  assert beam.choose(f, s, ok, 1.0)[0] == 1  # never the empty slot, however good its score
  assert beam.choose(f, s, ok, 0.5)[0] == 1  # -2 vs -1.5


def test_traversal_is_a_walk_through_every_visit_to_the_end(setup):
  ds, world, b = setup
  a = ds.arrays
  agents, fp, _ = agents_for(ds, "sf_base")
  W = 3
  c = jax.device_get(beam.search(agents.follower, fp, world, b, b.tokens, b.tokens != PAD,
                                 W, H))
  for e in range(len(b.scan)):
    s = int(b.scan[e])
    j = int(np.argmax(c.ok[e]))  # the first candidate
    end = int(c.nodes[e, j][c.valid[e, j]][-1])
    path, length = beam.traversal(a["dist"][s], a["next_hop"][s], a["nbr"][s], b.start[e],
                                  c.visited[e], c.visited_ok[e], end)
    assert path[0] == b.start[e] and path[-1] == end
    steps = list(zip(path[:-1], path[1:]))
    assert all(v in a["nbr"][s, u][a["nbr_mask"][s, u]] for u, v in steps)
    np.testing.assert_allclose(length, sum(a["dist"][s, u, v] for u, v in steps), rtol=1e-5)
    visits = [int(v) for v in c.visited[e][c.visited_ok[e]]]
    visits = [v for i, v in enumerate(visits) if i == 0 or v != visits[i - 1]]  # one stay, one visit
    seen = iter(path)  # the visits, in their order, are a subsequence of the walk
    assert all(any(n == v for n in seen) for v in visits)
