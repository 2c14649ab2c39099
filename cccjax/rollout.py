"""Jitted rollouts: routes along paths (speaker/creator input) and follower rollouts.

Follower rollouts are fixed-horizon `lax.scan`s with a done mask that skip their steps once every
episode has stopped (`layers.skip_step`; outputs as if they had run), in three modes: `teacher`
(teacher forcing: the teacher's action is taken and scored, for IL and for scoring log P(A|X)),
`sample` and `greedy`. Outputs are time-major. A `Scene` overrides the visual features of some
viewpoints: that is how a counterfactual environment is presented to every rollout, so factual
and counterfactual environments run through the same code (an empty scene is the factual one).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from cccjax import sim
from cccjax.constants import LOW_STOP, NUM_VIEWS
from cccjax.data.r2r import Batch
from cccjax.models.follower import LOW_START, Follower, LowInput
from cccjax.models.layers import (Panoramas, argmax, categorical, remat_skip_step, skip_scan,
                                  step_keys)
from cccjax.models.sampler import PathSampler

MODES = ("teacher", "sample", "greedy")


def scan(active, body, carry, xs, skipped, python_loop: bool = False):
  """`layers.skip_scan`, or the same steps in a Python loop (for checking the two agree)."""
  if not python_loop:
    return skip_scan(active, body, carry, xs, skipped)
  outs = []
  for t in range(len(jax.tree.leaves(xs)[0])):
    x = jax.tree.map(lambda x: x[t], xs)
    carry, out = remat_skip_step(active(carry, x), body, carry, x, skipped)
    outs.append(out)
  return carry, jax.tree.map(lambda *x: jnp.stack(x), *outs)


class Scene(NamedTuple):
  """Visual overrides for the viewpoints of a path: a counterfactual environment."""
  nodes: jax.Array  # (B, P) int32 viewpoints whose features are replaced
  visual: jax.Array  # (B, P, 36, F) float32 their replacement features
  valid: jax.Array  # (B, P) bool


def empty_scene(batch: int, length: int, feat_dim: int) -> Scene:
  return Scene(nodes=jnp.zeros((batch, length), jnp.int32),
               visual=jnp.zeros((batch, length, NUM_VIEWS, feat_dim), jnp.float32),
               valid=jnp.zeros((batch, length), bool))


def scene_visual(world: sim.World, state: sim.SimState, scene: Scene | None):
  """(B, 36, F) features the agent sees at its current viewpoint in `scene`."""
  base = sim.view_features(world, state.scan, state.node)
  if scene is None:
    return base
  match = scene.valid & (scene.nodes == state.node[:, None])
  idx = jnp.argmax(match, axis=-1)
  over = jnp.take_along_axis(scene.visual, idx[:, None, None, None], axis=1)[:, 0]
  return jnp.where(match.any(-1)[:, None, None], over, base)


class Route(NamedTuple):
  """Panoramic observations along a node path, batch-major (what the speaker reads)."""
  pano: Panoramas  # (B, T, 36, D) by reference (`.dense()` for the array)
  act: jax.Array  # (B, T, D) feature of the move taken at each step; zeros at STOP
  act_view: jax.Array  # (B, T) int32 view the move is seen in
  action: jax.Array  # (B, T) int32 candidate slot taken; K at the STOP step
  nodes: jax.Array  # (B, T) int32
  mask: jax.Array  # (B, T) bool steps on the route (moves + the final STOP)


@jax.named_scope("route")  # names the ops in profiles (experiments.bench --profile)
def route_from_nodes(world: sim.World, scan, nodes, length, heading,
                     scene: Scene | None = None) -> Route:
  """Walks `nodes` (B, T) (consecutive entries must be graph neighbours) for `length` (B,) steps,
  starting with the camera at `heading`, recording the panorama and the move at each step: what
  `sim.observe` shows there (its `pano`, and its candidate of the move for `act`)."""
  g = world.graphs
  scan, nodes, length = (jnp.asarray(x, jnp.int32) for x in (scan, nodes, length))
  K, T = g.num_slots, nodes.shape[1]
  last = jnp.take_along_axis(nodes, (length - 1)[:, None], 1)[:, 0]
  state = sim.reset(world, scan, nodes[:, 0], heading, last)

  def body(st, t):  # indices only: the features are read by reference (Panoramas)
    cur = nodes[:, t]
    nxt = nodes[:, jnp.minimum(t + 1, T - 1)]
    st = st.replace(node=cur)
    hit = (g.nbr[scan, cur] == nxt[:, None]) & g.nbr_mask[scan, cur]
    slot = jnp.where((t < length - 1) & hit.any(-1), jnp.argmax(hit, -1), K).astype(jnp.int32)
    move = slot < K
    k = jnp.minimum(slot, K - 1)[:, None]
    ang = jnp.take_along_axis(sim.neighbour_angles(world, st), k[..., None], 1)[:, 0]
    act_view = jnp.where(move, jnp.take_along_axis(g.nbr_view[scan, cur], k, 1)[:, 0], st.view)
    out = (st.view, move, jnp.where(move[:, None], ang, 0.0), act_view, slot, cur, t < length)
    return sim.step(world, st, slot), out

  _, out = jax.lax.scan(body, state, jnp.arange(T))
  view, move, act_ang, act_view, slot, cur, mask = (jnp.moveaxis(x, 0, 1) for x in out)
  pano = route_panoramas(world, scan, cur, view, mask, scene)
  act_vis = jnp.where(move[..., None], pano.view_visual(act_view), 0.0)
  return Route(pano, jnp.concatenate([act_vis, act_ang], -1), act_view, slot, cur, mask)


def route_panoramas(world: sim.World, scan, nodes, view, mask, scene: Scene | None) -> Panoramas:
  """The panoramas (B, T, 36, D) at viewpoints `nodes` (B, T) with the camera at `view` (B, T), in
  `scene` (as `scene_visual`: its features where its path has the viewpoint)."""
  rows = world.graphs.feat_row[scan[:, None], nodes]
  over, visual = jnp.full(nodes.shape, -1, jnp.int32), None
  if scene is not None:
    match = scene.valid[:, None, :] & (scene.nodes[:, None, :] == nodes[..., None])  # (B, T, P)
    first = jnp.arange(nodes.shape[0])[:, None] * scene.nodes.shape[1] + jnp.argmax(match, -1)
    over, visual = jnp.where(match.any(-1), first, -1).astype(jnp.int32), scene.visual
  return Panoramas(world.features, visual, rows, over, sim.pano_angles(view), mask)


def route_of_batch(world: sim.World, batch: Batch, scene: Scene | None = None) -> Route:
  """The route of each episode's ground-truth path."""
  return route_from_nodes(world, batch.scan, batch.path, batch.path_len,
                          batch.heading, scene)


def compact_path(nodes, valid):
  """Drops repeated consecutive viewpoints (turns in place): (B, T) nodes and (B,) lengths."""
  T = nodes.shape[1]
  prev = jnp.concatenate([nodes[:, :1] - 1, nodes[:, :-1]], axis=1)
  keep = valid & (nodes != prev)
  pos = jnp.where(keep, jnp.cumsum(keep, axis=1) - 1, T)  # T: dropped by the scatter
  out = jnp.zeros_like(nodes).at[jnp.arange(nodes.shape[0])[:, None], pos].set(
      nodes, mode="drop")
  length = keep.sum(axis=1).astype(jnp.int32)
  last = jnp.take_along_axis(out, (length - 1)[:, None], 1)
  return jnp.where(jnp.arange(T)[None] < length[:, None], out, last), length


class Rollout(NamedTuple):
  """A follower rollout, time-major."""
  action: jax.Array  # (T, B) int32 action taken
  logp: jax.Array  # (T, B) log-probability of the action taken
  entropy: jax.Array  # (T, B) policy entropy
  value: jax.Array  # (T, B) critic value
  reward: jax.Array  # (T, B) REFERENCE B1 reward (panoramic; zeros for low-level)
  mask: jax.Array  # (T, B) bool the episode was still running at this step
  nodes: jax.Array  # (T + 1, B) int32 viewpoint after each step (entry 0: start)
  views: jax.Array  # (T + 1, B) int32 camera view after each step
  valid: jax.Array  # (T + 1, B) bool entry belongs to the trajectory (R2R evaluator rules)
  last_value: jax.Array  # (B,) value at the horizon (bootstrap for unfinished episodes)
  final: sim.SimState


def _entropy(logp, mask):
  """Entropy over the valid actions; masked log-probs (-inf) are replaced before the product so
  that its gradient stays finite."""
  safe = jnp.where(mask, logp, 0.0)
  return -jnp.sum(jnp.where(mask, jnp.exp(safe) * safe, 0.0), axis=-1)


def follow(follower: Follower, params, world: sim.World, batch: Batch, tokens, tok_mask, key,
           mode: str, horizon: int, scene: Scene | None = None, env_mask=None,
           train: bool = True, python_loop: bool = False, early_exit: bool = True,
           encoded=None) -> Rollout:
  """Runs the follower on instructions `tokens` from each episode's start for `horizon` steps;
  with `early_exit` the steps after every episode has stopped do no work (the same outputs as
  with `early_exit=False`, which computes every step, bit for bit). `encoded`: the instructions'
  encoding (`encode_instructions`, rows of one made for several rollouts) in place of `tokens`'."""
  if mode not in MODES:
    raise ValueError(f"unknown rollout mode {mode!r}; expected one of {MODES}")
  with jax.named_scope(f"follow_{mode}"):  # names the ops in profiles
    return _follow(follower, params, world, batch, tokens, tok_mask, key, mode, horizon, scene,
                   env_mask, train, python_loop, early_exit, encoded)


def encode_instructions(follower: Follower, params, tokens, tok_mask, key, train: bool = True):
  """The encoding of `tokens` that `follow` makes with `key`: (ctx, ctx_mask, start state)."""
  return follower.encode(params, tokens, tok_mask, jax.random.split(key)[0], train)


def _follow(follower, params, world, batch, tokens, tok_mask, key, mode, horizon, scene,
            env_mask, train, python_loop, early_exit, encoded) -> Rollout:
  low = follower.low_level
  K = world.graphs.num_slots
  stop = LOW_STOP if low else K
  if encoded is None:
    encoded = encode_instructions(follower, params, tokens, tok_mask, key, train)
  key = jax.random.split(key)[1]  # [0]: the encoding's
  ctx, ctx_mask, fstate = encoded
  params = follower.prepare(params)  # the step's weights once, not once per step
  st0 = sim.reset(world, batch.scan, batch.start, batch.heading, batch.goal)
  B = st0.node.shape[0]

  def body(carry, xs):  # xs: this step's (2,) dropout and sampling keys, and its index
    keys = xs[0]
    st, fs, prev = carry
    visual = scene_visual(world, st, scene)
    if low:
      o = sim.observe_low(world, st, visual)
      obs, mask, teacher = LowInput(o.front, prev), o.action_mask, sim.teacher_action_low(world, st)
    else:
      obs = sim.observe(world, st, visual)
      mask, teacher = obs.cand_mask, sim.teacher_action(world, st)
    fs, logits, value = follower.step(params, fs, obs, ctx, ctx_mask, keys[0], train, env_mask)
    logp_all = jax.nn.log_softmax(jnp.where(mask, logits, -jnp.inf), axis=-1)
    if mode == "teacher":
      action = teacher
    elif mode == "sample":
      action = categorical(keys[1], logp_all)
    else:
      action = argmax(logp_all)
    action = action.astype(jnp.int32)
    running = ~st.stopped
    if low:
      new = sim.step_low(world, st, action)
      reward = jnp.zeros((B,), jnp.float32)
    else:
      fs = follower.record_action(fs, obs.cand, action)
      new = sim.step(world, st, action)
      reward = sim.reward(world, st, new, action)
    logp = jnp.take_along_axis(logp_all, action[:, None], 1)[:, 0]
    # Finished episodes record STOP and zeros, so that a step where all are finished can be
    # skipped (`finished`) without changing any output.
    out = (jnp.where(running, action, stop), jnp.where(running, logp, 0.0),
           jnp.where(running, _entropy(logp_all, mask), 0.0), jnp.where(running, value, 0.0),
           reward, running, new.node, new.view, running & (action != stop))
    return (new, fs, action), out

  def finished(carry, xs):  # what `body` returns once every episode has stopped
    st = carry[0]
    zero, no = jnp.zeros((B,), jnp.float32), jnp.zeros((B,), bool)
    return carry, (jnp.full((B,), stop, jnp.int32), zero, zero, zero, zero, no, st.node, st.view,
                   no)

  def active(carry, xs):
    # early_exit=False: the same program, every step computed (t < horizon is always true, and
    # not a constant XLA could fold), so that the two can be compared bit for bit.
    return jnp.any(~carry[0].stopped) if early_exit else xs[1] < horizon

  # The steps' matmul outputs are kept for the backward pass, the rest recomputed from the
  # carry (a step's panorama and attention intermediates are most of the step's memory).
  prev0 = jnp.full((B,), LOW_START, jnp.int32)
  (final, fs, prev), out = scan(active, body, (st0, fstate, prev0),
                                (step_keys(key, horizon, 2), jnp.arange(horizon)), finished,
                                python_loop)
  action, logp, ent, value, reward, mask, nodes, views, valid = out
  # Bootstrap value for episodes still running at the horizon: one more critic evaluation.
  visual = scene_visual(world, final, scene)
  obs = (LowInput(sim.observe_low(world, final, visual).front, prev) if low
         else sim.observe(world, final, visual))
  _, _, last_value = follower.step(params, fs, obs, ctx, ctx_mask,
                                   jax.random.fold_in(key, horizon), train, env_mask)
  last_value = jnp.where(final.stopped, 0.0, last_value)  # stopped: no bootstrap (nor skipped state)
  cat = lambda first, rest: jnp.concatenate([first[None], rest], axis=0)
  return Rollout(action=action, logp=logp, entropy=ent, value=value, reward=reward, mask=mask,
                 nodes=cat(st0.node, nodes), views=cat(st0.view, views),
                 valid=cat(jnp.ones((B,), bool), valid), last_value=last_value, final=final)


class SampledPaths(NamedTuple):
  """Paths drawn by the path sampler π_APS, batch-major nodes and time-major moves."""
  nodes: jax.Array  # (B, T + 1) int32 viewpoints, padded with the last one
  length: jax.Array  # (B,) int32 viewpoints on the path (moves + 1)
  logp: jax.Array  # (T, B) log-probability of each move taken
  mask: jax.Array  # (T, B) bool a move was taken at this step


def teacher_extensions(graphs, scan, prefix, t, cand):
  """(B, K) bool: candidate viewpoints `cand` (B, K) whose addition to the path `prefix[:, :t+1]`
  (B, T+1) leaves a path that the simulator's teacher (`sim.teacher_action`, next hops towards
  the path's end) walks exactly from its start: every w_i on it must have w_{i+1} as its next hop
  towards the candidate. Such a path is a shortest path; a visited viewpoint never qualifies."""
  K = graphs.num_slots
  s = scan[:, None, None]
  hop = graphs.next_hop[s, prefix[:, None, :], cand[:, :, None]]  # (B, K, T+1) slots
  to = graphs.nbr[s, prefix[:, None, :], jnp.minimum(hop, K - 1)]
  i = jnp.arange(prefix.shape[1])
  succ = jnp.where(i[None, None] == t, cand[:, :, None], jnp.roll(prefix, -1, axis=1)[:, None, :])
  ok = (hop < K) & (to == succ)
  return jnp.all(ok | (i > t)[None, None], axis=-1)


def moves_left(graphs, scan, start, steps: int, tol: float = 1e-3):
  """(B, N) int32: the most moves a shortest path from `start` can still make from each
  viewpoint, capped at `steps`: `steps` rounds of relaxation over the shortest-path DAG of each
  start (an edge u -> v lies on a shortest path from s when d(s, u) + d(u, v) = d(s, v))."""
  B, N = scan.shape[0], graphs.nbr.shape[1]
  nbr = graphs.nbr[scan]  # (B, N, K)
  at_nbr = lambda x: jnp.take_along_axis(x, nbr.reshape(B, -1), 1).reshape(nbr.shape)  # (B, N)
  d_start = graphs.dist[scan, start]  # (B, N)
  d_edge = graphs.dist[scan[:, None, None], jnp.arange(N)[None, :, None], nbr]  # (B, N, K)
  dag = graphs.nbr_mask[scan] & (jnp.abs(d_start[:, :, None] + d_edge - at_nbr(d_start)) <= tol)

  def relax(_, left):
    return jnp.max(jnp.where(dag, at_nbr(left) + 1, 0), axis=-1)

  # A loop, not unrolled: XLA fused unrolled rounds into one gather chain, K^steps work.
  return jax.lax.fori_loop(0, steps, relax, jnp.zeros((B, N), jnp.int32))


def sample_paths(sampler: PathSampler, params, world: sim.World, batch: Batch, key,
                 train: bool = True, python_loop: bool = False,
                 early_exit: bool = True) -> SampledPaths:
  """π_APS's paths from each episode's start and heading, of `batch.path_len - 1` moves (the
  unlabeled sampler's lengths, REFERENCE B6): at each step the sampler picks among the
  neighbours that keep the path one the teacher walks (`teacher_extensions`), so a follower
  taught on the path is taught this very path, and from which a shortest path can still reach
  the length (`moves_left`). Where shortest paths tie (a grid-like synthetic house) the two rules
  can disagree and a path end early (on the R2R graphs, 1 path in 512 measured did)."""
  with jax.named_scope("sample_paths"):
    g = world.graphs
    K = g.num_slots
    target = jnp.asarray(batch.path_len, jnp.int32) - 1
    T = batch.path.shape[1] - 1
    st0 = sim.reset(world, batch.scan, batch.start, batch.heading, batch.start)
    params = sampler.prepare(params)  # the step's weights once, not once per move
    B = st0.node.shape[0]
    prefix0 = jnp.broadcast_to(st0.node[:, None], (B, T + 1))
    left = moves_left(g, st0.scan, st0.node, T)

    def body(carry, xs):
      (st, ss, prefix), (keys, t) = carry, xs
      obs = sim.observe(world, st)
      cand = g.nbr[st.scan, st.node]
      allowed = (obs.cand_mask[:, :K] & teacher_extensions(g, st.scan, prefix, t, cand)
                 & (jnp.take_along_axis(left, cand, 1) >= target[:, None] - t - 1))
      some = allowed.any(-1)
      running = ~st.stopped & (t < target) & some
      mask = jnp.concatenate([allowed, ~some[:, None]], -1)  # STOP only where no move is left
      ss, logits = sampler.step(params, ss, obs._replace(cand_mask=mask), keys[0], train)
      logp_all = jax.nn.log_softmax(jnp.where(mask, logits, -jnp.inf), axis=-1)
      action = jnp.where(running, categorical(keys[1], logp_all), K).astype(jnp.int32)
      logp = jnp.where(running, jnp.take_along_axis(logp_all, action[:, None], 1)[:, 0], 0.0)
      new = sim.step(world, st, action)
      prefix = jax.lax.dynamic_update_slice(prefix, new.node[:, None], (0, t + 1))
      return (new, sampler.record_action(ss, obs.cand, action), prefix), (logp, running)

    def finished(carry, xs):
      return carry, (jnp.zeros((B,), jnp.float32), jnp.zeros((B,), bool))

    def active(carry, xs):
      return jnp.any(~carry[0].stopped) if early_exit else xs[1] < T

    (_, _, prefix), (logp, mask) = scan(active, body, (st0, sampler.start(B), prefix0),
                                        (step_keys(key, T, 2), jnp.arange(T)), finished,
                                        python_loop)  # matmuls kept, rest recomputed
    length = 1 + mask.sum(0).astype(jnp.int32)
    last = jnp.take_along_axis(prefix, (length - 1)[:, None], 1)
    nodes = jnp.where(jnp.arange(T + 1)[None] < length[:, None], prefix, last)
    return SampledPaths(nodes=nodes, length=length, logp=logp, mask=mask)


def path_episodes(batch: Batch, paths: SampledPaths) -> Batch:
  """`batch`'s episodes with the sampled paths as their ground truth (goal: the path's end)."""
  return batch._replace(path=paths.nodes, path_len=paths.length, goal=paths.nodes[
      jnp.arange(paths.nodes.shape[0]), paths.length - 1])


def rollout_route(world: sim.World, batch: Batch, ro: Rollout, max_len: int,
                  scene: Scene | None = None) -> Route:
  """The route a follower took, for the speaker (duplicates from turns removed, cut at max_len)."""
  nodes, length = compact_path(ro.nodes.T, ro.valid.T)
  return route_from_nodes(world, batch.scan, nodes[:, :max_len],
                          jnp.minimum(length, max_len), batch.heading, scene)


def pad_route(route: Route, length: int) -> Route:
  """Pads a route to `length` steps (masked), so routes of different lengths batch together."""
  extra = length - route.mask.shape[1]
  if extra <= 0:
    return route
  pad = lambda x: jnp.pad(x, [(0, 0), (0, extra)] + [(0, 0)] * (x.ndim - 2))
  return Route(route.pano.pad(length), *(pad(x) for x in route[1:]))


def cat_routes(routes: list[Route]) -> Route:
  """Routes of one length joined along the batch axis (their panoramas by reference)."""
  cat = lambda *xs: jnp.concatenate(xs, axis=0)
  return Route(Panoramas.concat([r.pano for r in routes]),
               *(cat(*xs) for xs in zip(*(r[1:] for r in routes))))


def _map_batch(ro: Rollout, time_major, batch_major) -> Rollout:
  """Applies `time_major` to the (T, B, ...) fields and `batch_major` to the (B, ...) ones."""
  fields = {f: (batch_major if f == "last_value" else time_major)(getattr(ro, f))
            for f in Rollout._fields if f != "final"}
  return Rollout(final=jax.tree.map(batch_major, ro.final), **fields)


def split_envs(ro: Rollout, E: int) -> Rollout:
  """A rollout of E folded environments (batch E * B) as E rollouts: (E, T, B) and (E, B) fields."""
  return _map_batch(ro, lambda x: jnp.moveaxis(x.reshape((x.shape[0], E, -1) + x.shape[2:]), 1, 0),
                    lambda x: x.reshape((E, -1) + x.shape[1:]))


def batch_slice(ro: Rollout, start: int, stop: int) -> Rollout:
  """Episodes start:stop of a (time-major) rollout."""
  return _map_batch(ro, lambda x: x[:, start:stop], lambda x: x[start:stop])
