"""The simulator against an independent plain-Python reading of the reference rules."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cccjax import sim, walkers

HALF_FOV = math.radians(40)
STEP = math.radians(30)


def _wrap(a):
  return (a + math.pi) % (2 * math.pi) - math.pi


def reference_candidates(conn_file, vp, base_view):
  """REFERENCE C6-C7 literally: 36 simulated views, navigable locations per view, nearest view per
  neighbour (strict <), insertion order. Returns [(viewpoint, pointId, heading, elevation)]."""
  recs = json.load(open(conn_file))
  by_id = {r["image_id"]: r for r in recs}
  me = by_id[vp]
  x0, y0, z0 = me["pose"][3], me["pose"][7], me["pose"][11]
  base_heading = (base_view % 12) * STEP
  found = {}
  for ix in range(36):
    view_h, view_e = (ix % 12) * STEP, (ix // 12 - 1) * STEP
    locs = []
    for j, ok in enumerate(me["unobstructed"]):
      other = recs[j]
      if not ok or not other["included"]:
        continue
      dx, dy, dz = other["pose"][3] - x0, other["pose"][7] - y0, other["pose"][11] - z0
      rel_h = _wrap(math.atan2(dx, dy) - view_h)
      rel_e = math.atan2(dz, math.hypot(dx, dy)) - view_e
      if math.cos(rel_h) >= math.cos(HALF_FOV) - 1e-12:
        locs.append((math.sqrt(rel_h ** 2 + rel_e ** 2), other["image_id"], rel_h, rel_e))
    locs.sort(key=lambda l: l[0])
    for ang, vid, rel_h, rel_e in locs:
      if vid not in found or ang < found[vid][0]:
        found[vid] = (ang, ix, view_h + rel_h - base_heading, view_e + rel_e)
  return [(vid, ix, h, e) for vid, (_, ix, h, e) in found.items()]


def test_world_reads_a_stored_feature_table_in_place(tiny_world):
  """One copy of the features in memory: on CPU the world uses a memory-mapped store (read-only,
  64-byte aligned) in place, where a copy would double R2R's 1.5 GB store."""
  if jax.default_backend() != "cpu":
    pytest.skip("in-place use of host memory is XLA:CPU's")
  feats = tiny_world.features
  assert isinstance(feats, np.memmap) and not feats.flags.writeable
  world = sim.make_world(tiny_world.graphs(), feats)
  assert world.features.unsafe_buffer_pointer() == feats.ctypes.data
  np.testing.assert_array_equal(np.asarray(world.features), feats)


def test_angle_feature_order():
  f = np.asarray(sim.angle_feature(0.3, -0.5))
  assert f.shape == (4,)  # EnvDrop's 32 copies are folded into the weights (models/layers.py)
  np.testing.assert_allclose(f, [math.sin(0.3), math.cos(0.3), math.sin(-0.5), math.cos(-0.5)],
                             rtol=1e-6)


def test_candidates_match_plain_python_reading(r2r_dir, r2r_graphs, r2r_world):
  _, index = r2r_graphs
  rng = np.random.default_rng(0)
  obs_fn = jax.jit(sim.observe)
  cases = []
  for s in rng.choice(len(index.scans), size=12, replace=False):
    for n in rng.choice(len(index.viewpoints[s]), size=6, replace=False):
      cases.append((int(s), int(n), int(rng.integers(36))))
  scan, node, view = (jnp.array(c) for c in zip(*cases))
  state = sim.SimState(scan=scan, node=node, view=view, goal=node,
                       stopped=jnp.zeros(len(cases), bool), t=jnp.zeros(len(cases), jnp.int32))
  visual = jax.random.normal(jax.random.key(0), (len(cases), 36, 5))  # a scene's visual features
  obs = jax.device_get(obs_fn(r2r_world, state, visual))
  K = r2r_world.graphs.num_slots
  checked = 0
  for b, (s, n, v) in enumerate(cases):
    scan_id = index.scans[s]
    ref = reference_candidates(os.path.join(r2r_dir, "connectivity", f"{scan_id}_connectivity.json"),
                               index.viewpoints[s][n], v)
    k = len(ref)
    assert obs.cand_mask[b].sum() == k + 1 and obs.cand_mask[b, K]
    nbr = np.asarray(r2r_world.graphs.nbr[s, n])
    for slot, (vid, point, h, e) in enumerate(ref):
      assert index.viewpoints[s][nbr[slot]] == vid
      assert obs.cand_view[b, slot] == point
      np.testing.assert_allclose(obs.cand[b, slot, -4:],
                                 [math.sin(h), math.cos(h), math.sin(e), math.cos(e)], atol=1e-5)
      np.testing.assert_array_equal(obs.cand[b, slot, :5], visual[b, point])
      checked += 1
    assert (obs.cand[b, k:] == 0).all()  # padded slots and STOP
  assert checked > 150


def test_pano_angles_are_relative_to_camera(r2r_world):
  state = sim.reset(r2r_world, jnp.array([0]), jnp.array([0]), jnp.array([math.radians(90)]),
                    jnp.array([0]))
  obs = sim.observe(r2r_world, state)
  assert int(state.view[0]) == 12 + 3
  # View 15 is the camera's own view: relative heading 0, elevation 0.
  np.testing.assert_allclose(obs.pano[0, 15, :4], [0, 1, 0, 1], atol=1e-6)
  np.testing.assert_allclose(obs.pano[0, 3, :4], [0, 1, -0.5, math.cos(STEP)], atol=1e-6)


def test_step_and_reward_semantics(r2r_world, r2r_episodes):
  e = r2r_episodes("val_seen")
  b = e.take(np.arange(8))
  world = r2r_world
  K = world.graphs.num_slots
  st = sim.reset(world, b.scan, b.start, b.heading, b.goal)
  teach = sim.teacher_action(world, st)
  nxt = sim.step(world, st, teach)
  assert (np.asarray(nxt.node) == b.path[:, 1]).all()  # val_seen paths are shortest paths
  np.testing.assert_array_equal(sim.reward(world, st, nxt, teach), 1.0)
  # A padded (invalid) slot does not move; STOP ends; a stopped agent never moves again.
  bad = jnp.full((8,), K - 1)
  assert (np.asarray(sim.step(world, st, bad).node)[~np.asarray(world.graphs.nbr_mask[st.scan, st.node, K - 1])]
          == b.start[~np.asarray(world.graphs.nbr_mask[st.scan, st.node, K - 1])]).all()
  stopped = sim.step(world, st, jnp.full((8,), K))
  r = sim.reward(world, st, stopped, jnp.full((8,), K))
  np.testing.assert_array_equal(r, -2.0)  # start is > 3 m from the goal on these paths
  again = sim.step(world, stopped, teach)
  assert (again.node == stopped.node).all() and (again.t == stopped.t).all()
  np.testing.assert_array_equal(sim.reward(world, stopped, again, teach), 0.0)


def test_trace_once_for_mixed_scan_batches(r2r_world, r2r_episodes):
  e = r2r_episodes("val_unseen")
  traces = []

  @jax.jit
  def run(world, batch):
    traces.append(1)
    st = sim.reset(world, batch.scan, batch.start, batch.heading, batch.goal)
    def body(st, _):
      a = sim.teacher_action(world, st)
      obs = sim.observe(world, st)
      return sim.step(world, st, a), obs.cand.sum()
    return jax.lax.scan(body, st, None, length=8)

  rng = np.random.default_rng(0)
  for _ in range(4):
    batch = e.take(rng.choice(len(e), 64, replace=False))
    assert len(set(batch.scan.tolist())) > 3
    final, _ = run(r2r_world, batch)
    assert (np.asarray(final.node) == batch.goal).all()
  assert len(traces) == 1


@pytest.mark.parametrize("split", ["val_seen", "val_unseen"])
def test_shortest_agent_is_perfect(r2r_world, r2r_episodes, split):
  e = r2r_episodes(split)
  b = e.take(np.arange(len(e)))
  w = jax.device_get(walkers.run_baseline_jit(r2r_world, b, "shortest", jax.random.key(0)))
  dist = np.asarray(r2r_world.graphs.dist)
  ne = dist[b.scan, w.final.node, b.goal]
  assert (ne == 0).all() and w.final.stopped.all()
  tl = np.zeros(len(e))
  for k in range(w.nodes.shape[1] - 1):
    tl += dist[b.scan, w.nodes[:, k], w.nodes[:, k + 1]] * w.valid[:, k + 1]
  np.testing.assert_allclose(tl, dist[b.scan, b.start, b.goal], rtol=1e-5)


def test_low_level_teacher_reaches_goals(r2r_world, r2r_episodes):
  """The teacher reaches the goal except where `forward` (navigableLocations[1], the neighbour
  nearest the camera centre) is not the next hop even when facing it (REFERENCE A5, M3DSim #25)."""
  world = r2r_world
  e = r2r_episodes("val_unseen")
  b = e.take(np.arange(len(e)))
  policy = lambda c, st, k: (c, sim.teacher_action_low(world, st))
  w = jax.device_get(jax.jit(lambda st: walkers.walk(
      world, st, policy, (), jax.random.key(0), 80, True))(
          sim.reset(world, b.scan, b.start, b.heading, b.goal)))
  dist = np.asarray(world.graphs.dist)
  reached = dist[b.scan, w.final.node, b.goal] == 0
  assert reached.mean() > 0.98
  assert (reached == w.final.stopped).all()  # it stops only at the goal
  # Every failure: at some step the teacher said forward and the agent left the shortest path.
  for i in np.flatnonzero(~reached):
    off_path = [dist[b.scan[i], u, b.goal[i]] >= dist[b.scan[i], v, b.goal[i]]
                for u, v in zip(w.nodes[i, 1:], w.nodes[i, :-1]) if u != v]
    assert any(off_path), e.instr_ids[i]
  print(f"low-level teacher: {int((~reached).sum())} of {len(e)} val_unseen episodes unreachable")


def test_per_episode_vmap_equals_batched(r2r_world, r2r_episodes):
  e = r2r_episodes("val_seen")
  b = e.take(np.arange(0, 400, 50))
  st = sim.reset(r2r_world, b.scan, b.start, b.heading, b.goal)
  for fn in (sim.observe, sim.observe_low, sim.teacher_action, sim.teacher_action_low):
    batched = fn(r2r_world, st)
    mapped = jax.vmap(fn, in_axes=(None, 0))(r2r_world, st)
    for x, y in zip(jax.tree.leaves(batched), jax.tree.leaves(mapped)):
      np.testing.assert_array_equal(x, y)
  a = sim.teacher_action(r2r_world, st)
  np.testing.assert_array_equal(jax.vmap(sim.step, in_axes=(None, 0, 0))(r2r_world, st, a).node,
                                sim.step(r2r_world, st, a).node)
