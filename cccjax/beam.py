"""Batched beam search of a follower and speaker-rescored (pragmatic) route choice.

Speaker-Follower's pragmatic inference (REFERENCE A4, D3): the follower proposes routes by beam
search; each finished route is rescored as (1 - α) log P_f(route | X) + α log P_s(X | route), both
normalised (per step, per word), and the best is taken. Shapes are fixed: B episodes x W beams
run as one (B * W) batch of the simulator, and the search is one `lax.scan` over the horizon whose
steps do no work once every episode is done (`layers.skip_step`).

At each step the W live beams' W * A successors are ranked by summed log-probability and the best
W kept (SF's beam); those that chose STOP leave the beam for a pool of finished routes, the rest
stay live. An episode's search ends once W routes have finished (or no beam is live). Its W
candidates are the pool's routes and, where the horizon ended the search first, the best live ones
in the slots left (as a greedy rollout that reaches the horizon ends there). W = 1 is greedy
decoding exactly.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cccjax import losses, metrics, rollout, sim, xla
from cccjax.constants import LOW_STOP, PAD
from cccjax.data.r2r import Batch
from cccjax.models.follower import LOW_START, LowInput
from cccjax.models.layers import skip_step


class Candidates(NamedTuple):
  """An episode's C = W candidate routes: finished ones first (best first), then routes the
  horizon cut (best first), then empty slots."""
  nodes: jax.Array  # (B, C, T+1) int32 viewpoint after each action, constant after the route
  views: jax.Array  # (B, C, T+1) int32 camera view after each action
  valid: jax.Array  # (B, C, T+1) bool entries on the route (the R2R evaluator's rule)
  logp: jax.Array  # (B, C) summed follower log-probability of the route's actions (STOP included)
  steps: jax.Array  # (B, C) int32 actions taken
  finished: jax.Array  # (B, C) bool the route ended with STOP
  ok: jax.Array  # (B, C) bool the slot holds a candidate
  visited: jax.Array  # (B, T, W) int32 viewpoint of each live beam after each step
  visited_ok: jax.Array  # (B, T, W) bool


def cat(a, b):
  return jnp.concatenate([a, b], axis=1)


def _take(x, idx):
  """x (B, W, ...) rows picked by idx (B, W') along axis 1."""
  return jnp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1)


def search(follower, params, world: sim.World, batch: Batch, tokens, tok_mask, width: int,
           horizon: int) -> Candidates:
  """Beam search of width `width` from each episode's start (greedy: no dropout)."""
  B, W, T = tokens.shape[0], width, horizon
  low = follower.low_level
  stop = LOW_STOP if low else world.graphs.num_slots
  wide = lambda x: x.reshape((B, W) + x.shape[1:])
  rep = lambda x: jnp.repeat(x, W, axis=0)  # (B, ...) -> (B * W, ...), beams of an episode together

  ctx, ctx_mask, fs0 = follower.encode(params, tokens, tok_mask)
  params = follower.prepare(params)  # the step's weights once, not once per step
  ctx, ctx_mask, fs0 = rep(ctx), rep(ctx_mask), jax.tree.map(rep, fs0)
  st0 = sim.reset(world, rep(batch.scan), rep(batch.start), rep(batch.heading),
                  rep(batch.goal))
  hist0 = jnp.broadcast_to(wide(st0.node)[..., None], (B, W, T + 1))
  vhist0 = jnp.broadcast_to(wide(st0.view)[..., None], (B, W, T + 1))
  neg = jnp.full((B, W), -jnp.inf, jnp.float32)
  score0 = neg.at[:, 0].set(0.0)  # one beam at the start, so that its successors are not repeated
  zeros = jnp.zeros((B, W), jnp.int32)
  pool0 = (hist0, vhist0, neg, zeros)  # nodes, views, summed logp, actions
  # Per beam (B * W rows): simulator, follower state, previous action; per episode (B, ...): the
  # rest (summed log-probs, actions taken, histories, pool, routes finished, done).
  carry0 = ((st0, fs0, jnp.full((B * W,), LOW_START, jnp.int32)),
            (score0, zeros, hist0, vhist0, pool0, jnp.zeros((B,), jnp.int32),
             jnp.zeros((B,), bool)))

  def body(carry, t):
    (st, fs, prev), (score, nsteps, hist, vhist, pool, nfin, done) = carry
    if low:
      o = sim.observe_low(world, st)
      obs, mask = LowInput(o.front, prev), o.action_mask
    else:
      obs = sim.observe(world, st)
      mask = obs.cand_mask
    fs, logits, _ = follower.step(params, fs, obs, ctx, ctx_mask)
    logp_all = jax.nn.log_softmax(jnp.where(mask, logits, -jnp.inf), axis=-1)
    A = logp_all.shape[-1]
    total = (score[..., None] + wide(logp_all)).reshape(B, W * A)
    vals, idx = jax.lax.top_k(total, W)  # ties: the lower index, as greedy's argmax
    parent, action = (idx // A).astype(jnp.int32), (idx % A).astype(jnp.int32)
    alive = jnp.isfinite(vals)
    ends = alive & (action == stop)
    live = alive & (action != stop)

    # Finished routes join the pool, which keeps the W best by summed log-probability.
    p_nodes, p_views, p_logp, p_steps = pool
    m_logp = cat(p_logp, jnp.where(ends, vals, -jnp.inf))
    keep = jax.lax.top_k(m_logp, W)[1]
    pool = (_take(cat(p_nodes, _take(hist, parent)), keep),
            _take(cat(p_views, _take(vhist, parent)), keep), _take(m_logp, keep),
            _take(cat(p_steps, _take(nsteps, parent) + 1), keep))

    # The live beams: their parents' states, then the chosen action.
    rows = (jnp.arange(B)[:, None] * W + parent).reshape(-1)
    fs, st = jax.tree.map(lambda x: x[rows], (fs, st))
    a = jnp.where(live, action, stop).reshape(-1)
    if low:
      new = sim.step_low(world, st, a)
    else:
      fs = follower.record_action(fs, obs.cand[rows], a)
      new = sim.step(world, st, a)
    at = (jnp.arange(T + 1) == t + 1)[None, None]
    hist = jnp.where(at, wide(new.node)[..., None], _take(hist, parent))
    vhist = jnp.where(at, wide(new.view)[..., None], _take(vhist, parent))
    out = (jnp.where(done[:, None], 0, wide(new.node)), live & ~done[:, None])
    nfin2 = nfin + ends.sum(-1).astype(jnp.int32)
    new_rows = (new, fs, a)
    new_eps = (jnp.where(live, vals, -jnp.inf), _take(nsteps, parent) + 1, hist, vhist, pool,
               nfin2, done | (nfin2 >= W) | ~live.any(-1))
    # Episodes already done keep everything as it was.
    keep = lambda d: lambda old, nw: jnp.where(d.reshape(d.shape + (1,) * (nw.ndim - 1)), old, nw)
    return (jax.tree.map(keep(jnp.repeat(done, W)), carry[0], new_rows),
            jax.tree.map(keep(done), carry[1], new_eps)), out

  def finished(carry, t):
    return carry, (jnp.zeros((B, W), jnp.int32), jnp.zeros((B, W), bool))

  def step(carry, t):
    return skip_step(jnp.any(~carry[1][-1]), body, carry, t, finished)

  final, (visited, visited_ok) = jax.lax.scan(step, carry0, jnp.arange(T))
  score, nsteps, hist, vhist, pool, nfin, _ = final[1]
  # W candidates: the finished routes (best first), then, where the horizon rather than W
  # finished routes ended the search, the best live beams in the slots left.
  live_ok = jnp.isfinite(score) & (nfin < W)[:, None]
  pool_rank = jnp.where(jnp.isfinite(pool[2]), jnp.arange(W, dtype=jnp.float32)[None], jnp.inf)
  live_rank = jnp.where(live_ok, W - score, jnp.inf)  # >= W: after every finished route
  pick = jnp.argsort(cat(pool_rank, live_rank), axis=1, stable=True)[:, :W]
  take = lambda x: _take(x, pick)
  logp = take(cat(pool[2], jnp.where(live_ok, score, -jnp.inf)))
  done_ = take(cat(jnp.ones((B, W), bool), jnp.zeros((B, W), bool)))
  steps = take(cat(pool[3], nsteps))
  ok = jnp.isfinite(logp)
  nodes, views = take(cat(pool[0], hist)), take(cat(pool[1], vhist))
  # Entries after the route's last move: the last viewpoint (a finished route's STOP adds none).
  moves = jnp.where(done_, steps - 1, steps)
  on = jnp.arange(T + 1)[None, None] <= moves[..., None]
  last = lambda x: jnp.take_along_axis(x, jnp.maximum(moves, 0)[..., None], axis=2)
  return Candidates(nodes=jnp.where(on, nodes, last(nodes)), views=jnp.where(on, views, last(views)),
                    valid=on & ok[..., None], logp=logp, steps=steps, finished=done_ & ok, ok=ok,
                    visited=jnp.moveaxis(visited, 0, 1), visited_ok=jnp.moveaxis(visited_ok, 0, 1))


def speaker_logp(speaker, params, world: sim.World, batch: Batch, cands: Candidates,
                 max_route: int) -> jax.Array:
  """(B, C) log P_s(X | route) per word of each episode's instruction X, for every candidate."""
  B, C, T1 = cands.nodes.shape
  rep = lambda x: jnp.repeat(jnp.asarray(x), C, axis=0)
  nodes, length = rollout.compact_path(cands.nodes.reshape(B * C, T1),
                                       cands.valid.reshape(B * C, T1))
  length = jnp.maximum(length, 1)
  route = rollout.route_from_nodes(world, rep(batch.scan), nodes[:, :max_route],
                                   jnp.minimum(length, max_route), rep(batch.heading))
  mem, mask = speaker.encode(params, route.pano, route.act, route.mask)
  tokens = rep(batch.tokens)
  logp, tmask = speaker.teacher_force(params, mem, mask, tokens, tokens != PAD)
  return losses.mean_logp(logp, tmask).reshape(B, C)


def make_beam_eval(follower, speaker, width: int, horizon: int, max_route: int | None = None):
  """(follower params, speaker params or None, world, batch) -> per-candidate arrays, jitted:
  the Candidates, their navigation metrics ((B, C) each), the normalised follower score and
  (with speaker params) the speaker's per-word score."""
  max_route = max_route or horizon + 1

  @functools.partial(jax.jit, compiler_options=xla.compiler_options())
  def run(f_params, s_params, world: sim.World, batch: Batch):
    tokens = batch.tokens
    c = search(follower, f_params, world, batch, tokens, tokens != PAD, width, horizon)
    B, C, T1 = c.nodes.shape
    rep = lambda x: jnp.repeat(x, C, axis=0)
    per = metrics.navigation_metrics(
        world.graphs.dist, rep(batch.scan), c.nodes.reshape(-1, T1), c.valid.reshape(-1, T1),
        rep(batch.start), rep(batch.goal), rep(batch.path), rep(batch.path_len))
    per = {k: v.reshape(B, C) for k, v in per.items()}
    f_score = jnp.where(c.ok, c.logp / jnp.maximum(c.steps, 1), -jnp.inf)
    s_score = (jnp.zeros_like(f_score) if s_params is None else
               speaker_logp(speaker, s_params, world, batch, c, max_route))
    return c, per, f_score, s_score

  return run


def choose(f_score, s_score, ok, alpha: float) -> np.ndarray:
  """(B,) index of the candidate with the best (1 - α) f + α s (first on ties; α = 0: the
  follower's own best route)."""
  ok = np.asarray(ok, bool)
  f, s = (np.where(ok, np.asarray(x, np.float64), 0.0) for x in (f_score, s_score))
  total = np.where(ok, (1.0 - alpha) * f + alpha * s, -np.inf)
  return np.argmax(total, axis=1)


def traversal(dist, next_hop, nbr, start, visited, visited_ok, end):
  """The physical traversal of one episode's search: every viewpoint the beams reached, in the
  order they were reached, joined by shortest paths, then to the chosen route's end `end`
  (what the R2R leaderboard asks of a beam-search entry). -> (node list, length in metres).
  dist, next_hop, nbr: the scan's (N, N), (N, N) and (N, K) tables (numpy)."""
  K = nbr.shape[1]
  path, here, length = [int(start)], int(start), 0.0

  def walk(to):
    nonlocal here, length
    length += float(dist[here, to])
    while here != to:
      slot = int(next_hop[here, to])
      if slot >= K:
        raise ValueError(f"no path from viewpoint {here} to {to}")
      here = int(nbr[here, slot])
      path.append(here)

  for t in range(visited.shape[0]):
    for w in range(visited.shape[1]):
      if visited_ok[t, w]:
        walk(int(visited[t, w]))
  walk(int(end))
  return path, length
