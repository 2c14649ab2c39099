"""Walkers: the R2R paper's baseline agents (REFERENCE D2) and a generic jitted walk over policies.

`walk` runs any policy `(carry, state, key) -> (carry, action)` for a fixed horizon with
`lax.scan`, recording the trajectory the way the R2R evaluator expects: one entry per action
that was taken before stopping, so turns in place repeat a viewpoint and STOP adds nothing.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from cccjax import sim
from cccjax.constants import LOW_FORWARD, LOW_RIGHT, LOW_STOP, NUM_HEADINGS
from cccjax.data.r2r import Batch

AGENTS = ("stop", "shortest", "random")
RANDOM_HORIZON = 30  # M3DSim RandomAgent: at most 30 actions
PANO_HORIZON = 10  # R2R paths have at most 6 edges; the teacher stops at the goal


class Walk(NamedTuple):
  nodes: jax.Array  # (B, T + 1) int32 node after each action (entry 0: start)
  views: jax.Array  # (B, T + 1) int32 camera view after each action
  valid: jax.Array  # (B, T + 1) bool entry belongs to the trajectory
  final: sim.SimState


def walk(world: sim.World, state: sim.SimState, policy: Callable, carry, key, horizon: int,
         low_level: bool) -> Walk:
  step = sim.step_low if low_level else sim.step
  stop_action = LOW_STOP if low_level else world.graphs.num_slots

  def body(c, t):
    st, pc = c
    pc, action = policy(pc, st, jax.random.fold_in(key, t))
    new = step(world, st, action)
    valid = ~st.stopped & (action != stop_action)
    return (new, pc), (new.node, new.view, valid)

  (final, _), (nodes, views, valid) = jax.lax.scan(body, (state, carry), jnp.arange(horizon))
  B = state.node.shape[0]
  cat = lambda first, rest: jnp.concatenate([first[:, None], rest.T], axis=1)
  return Walk(nodes=cat(state.node, nodes), views=cat(state.view, views),
              valid=cat(jnp.ones((B,), bool), valid), final=final)


def _stop_policy(world):
  K = world.graphs.num_slots
  return lambda c, st, key: (c, jnp.full(st.node.shape, K, jnp.int32))


def _shortest_policy(world):
  return lambda c, st, key: (c, sim.teacher_action(world, st))


def _random_policy(world):
  """M3DSim RandomAgent: turn right 0-11 times, then forward 5 times (turning right whenever
  nothing is in view), then stop. The carry counts like the reference: -turns .. 5."""
  def policy(count, st, key):
    fwd_ok = sim.observe_low(world, st).forward_ok
    action = jnp.where(count >= 5, LOW_STOP, jnp.where(
        count < 0, LOW_RIGHT, jnp.where(fwd_ok, LOW_FORWARD, LOW_RIGHT)))
    count = count + ((count < 0) | ((count < 5) & fwd_ok)).astype(jnp.int32)
    return count, action.astype(jnp.int32)
  return policy


def run_baseline(world: sim.World, batch: Batch, agent: str, key) -> Walk:
  """Runs a baseline agent on a batch (dict from `Episodes.take`)."""
  state = sim.reset(world, batch.scan, batch.start, batch.heading, batch.goal)
  B = state.node.shape[0]
  if agent == "stop":
    return walk(world, state, _stop_policy(world), (), key, 1, low_level=False)
  if agent == "shortest":
    return walk(world, state, _shortest_policy(world), (), key, PANO_HORIZON, low_level=False)
  if agent == "random":
    key, turn_key = jax.random.split(key)
    turns = jax.random.randint(turn_key, (B,), 0, NUM_HEADINGS)
    return walk(world, state, _random_policy(world), -turns, key, RANDOM_HORIZON, low_level=True)
  raise ValueError(f"unknown agent {agent!r}; valid agents: {', '.join(AGENTS)}")


run_baseline_jit = jax.jit(run_baseline, static_argnames=("agent",))
