"""A pure-JAX navigation simulator over padded graph tensors.

Every function works on any leading batch shape (a scalar episode included), so per-episode code
can be vmapped and batched code called directly.

Everything is a gather on `Graphs` and the feature table, batched over episodes from any mix of
scans, so one compile serves every batch. The agent's camera is discretised (REFERENCE C6): its
state is a view index 0..35 = heading column + 12 * elevation row.

Two action spaces:
  panoramic: choose one of K + 1 candidate slots; slot k < K moves to neighbour k, slot K stops.
  low-level: left, right, up, down, forward (to the nearest neighbour in view), stop.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
import numpy as np

from cccjax.constants import (HALF_HFOV, LEVEL_ROW, LOW_DOWN, LOW_FORWARD,
                              LOW_LEFT, LOW_RIGHT, LOW_STOP, LOW_UP, NUM_ELEVATIONS, NUM_HEADINGS,
                              NUM_VIEWS, SUCCESS_RADIUS, VIEW_STEP)
from cccjax.data.graphs import Graphs


@struct.dataclass
class World:
  """What the simulator reads: graphs plus the view features they index."""
  graphs: Graphs
  features: jax.Array  # (R, 36, F) float16/float32; F may be 0 (angle features only)

  @property
  def feature_dim(self) -> int:
    return int(self.features.shape[-1])


def make_world(graphs: Graphs, features=None) -> World:
  """features: (R, 36, F) array-like, or None for no visual features (F = 0)."""
  if features is None:
    features = jnp.zeros((1, NUM_VIEWS, 0), jnp.float32)
  elif isinstance(features, np.ndarray):
    # device_put, not jnp.asarray: asarray of a host array took a second transient copy (1.5 GB
    # more peak memory for R2R's 2048-d float16 store, most of it kept; docs/performance.md).
    # On CPU a 64-byte-aligned array, as a memory-mapped store is, is used in place (no copy).
    features = jax.device_put(features)
  return World(graphs=graphs, features=jnp.asarray(features))


@struct.dataclass
class SimState:
  scan: jax.Array  # (B,) int32
  node: jax.Array  # (B,) int32
  view: jax.Array  # (B,) int32 camera view index 0..35
  goal: jax.Array  # (B,) int32
  stopped: jax.Array  # (B,) bool the agent chose STOP
  t: jax.Array  # (B,) int32 actions taken


class PanoObs(NamedTuple):
  pano: jax.Array  # (B, 36, F + 4) view features, angles relative to the camera heading
  cand: jax.Array  # (B, K + 1, F + 4) candidate features; slot K (STOP) is zeros
  cand_mask: jax.Array  # (B, K + 1) bool; STOP always valid
  cand_view: jax.Array  # (B, K + 1) int32 view each candidate is seen in (STOP: camera view)
  heading_feat: jax.Array  # (B, 4) angle feature of the camera's absolute heading/elevation


class LowObs(NamedTuple):
  front: jax.Array  # (B, F + 4) feature of the camera's current view
  forward_ok: jax.Array  # (B,) bool some neighbour is in view
  action_mask: jax.Array  # (B, 6) bool valid low-level actions


def angle_feature(heading, elevation):
  """(..., 4): [sin h, cos h, sin e, cos e], EnvDrop's order; EnvDrop repeats them 32 times, which
  the layers reading them account for in their weights (REFERENCE C8, models/layers.py)."""
  h = jnp.asarray(heading, jnp.float32)
  e = jnp.asarray(elevation, jnp.float32)
  return jnp.stack([jnp.sin(h), jnp.cos(h), jnp.sin(e), jnp.cos(e)], axis=-1)


def view_heading(view):
  return (view % NUM_HEADINGS).astype(jnp.float32) * VIEW_STEP


def view_elevation(view):
  return (view // NUM_HEADINGS - LEVEL_ROW).astype(jnp.float32) * VIEW_STEP


def pano_angles(view):
  """(..., 36, 4) angle features of the 36 views relative to the camera at `view` (computed, not a
  table: a constant table would be embedded in every compiled program)."""
  ix = jnp.arange(NUM_VIEWS)
  rel_h = view_heading(ix) - view_heading(view)[..., None]
  return angle_feature(rel_h, jnp.broadcast_to(view_elevation(ix), rel_h.shape))


def heading_to_view(heading, elevation_row=LEVEL_ROW):
  """Snaps a heading (radians) to the nearest 30-degree column (choice: round to nearest)."""
  col = jnp.round(jnp.asarray(heading) / VIEW_STEP).astype(jnp.int32) % NUM_HEADINGS
  return col + NUM_HEADINGS * elevation_row


def reset(world: World, scan, start, heading, goal) -> SimState:
  del world  # the state is indices only; kept for a uniform signature
  scan = jnp.asarray(scan, jnp.int32)
  return SimState(scan=scan, node=jnp.asarray(start, jnp.int32),
                  view=heading_to_view(heading), goal=jnp.asarray(goal, jnp.int32),
                  stopped=jnp.zeros(scan.shape, bool), t=jnp.zeros(scan.shape, jnp.int32))


def distance(world: World, state: SimState, target=None):
  """(B,) graph distance from the agent to `target` (default: the goal)."""
  target = state.goal if target is None else target
  return world.graphs.dist[state.scan, state.node, target]


def view_features(world: World, scan, node):
  """(B, 36, F) float32 visual features of the viewpoints."""
  rows = world.graphs.feat_row[scan, node]
  return world.features[rows].astype(jnp.float32)


# ---------------------------------------------------------------------------------------------
# Panoramic action space.


def observe(world: World, state: SimState, visual=None) -> PanoObs:
  """Panorama and candidates; `visual` (B, 36, F), when given, replaces the stored features of
  the current viewpoints (a counterfactual scene)."""
  g = world.graphs
  s, n = state.scan, state.node
  if visual is None:
    visual = view_features(world, s, n)  # (B, 36, F)
  pano = jnp.concatenate([visual, pano_angles(state.view)], axis=-1)
  nview = g.nbr_view[s, n]  # (B, K)
  mask = g.nbr_mask[s, n]
  # STOP's zero row is a masked slot of the same gather, and the visual and angle parts are
  # masked apart and joined last: the layers reading the visual part then slice away a plain
  # concatenation, and XLA fuses gather, mask and dropout into one pass (docs/performance.md).
  slot_mask = jnp.concatenate([mask, jnp.zeros_like(mask[..., :1])], -1)[..., None]  # (B, K + 1, 1)
  slot_view = jnp.concatenate([nview, jnp.zeros_like(nview[..., :1])], -1)
  cand_vis = jnp.take_along_axis(visual, slot_view[..., None], axis=-2)  # (B, K + 1, F)
  cand_ang = neighbour_angles(world, state)
  cand_ang = jnp.concatenate([cand_ang, jnp.zeros_like(cand_ang[..., :1, :])], -2)  # (B, K + 1, 4)
  cand = jnp.concatenate([jnp.where(slot_mask, cand_vis, 0.0), jnp.where(slot_mask, cand_ang, 0.0)],
                         axis=-1)
  return PanoObs(
      pano=pano, cand=cand,
      cand_mask=jnp.concatenate([mask, jnp.ones(mask.shape[:-1] + (1,), bool)], axis=-1),
      cand_view=jnp.concatenate([nview, state.view[..., None]], axis=-1),
      heading_feat=angle_feature(view_heading(state.view), view_elevation(state.view)))


def neighbour_angles(world: World, state: SimState):
  """(B, K, 4) angle features of the neighbour slots, heading relative to the camera's."""
  g = world.graphs
  s, n = state.scan, state.node
  rel_h = g.nbr_heading[s, n] - view_heading(state.view)[..., None]
  return angle_feature(rel_h, g.nbr_elevation[s, n])


def teacher_action(world: World, state: SimState):
  """(B,) int32 slot of the next hop on a shortest path to the goal; K (STOP) when there."""
  return world.graphs.next_hop[state.scan, state.node, state.goal]


def step(world: World, state: SimState, action) -> SimState:
  """Takes candidate slot `action` (B,); finished episodes do not move. After a move the camera
  faces the view the neighbour was seen in (REFERENCE C7 step 6)."""
  g = world.graphs
  K = g.num_slots
  active = ~state.stopped
  slot = jnp.minimum(action, K - 1)
  valid = g.nbr_mask[state.scan, state.node, slot]
  move = active & (action < K) & valid
  node = jnp.where(move, g.nbr[state.scan, state.node, slot], state.node)
  view = jnp.where(move, g.nbr_view[state.scan, state.node, slot], state.view)
  return state.replace(node=node, view=view, stopped=state.stopped | (active & (action >= K)),
                       t=state.t + active.astype(jnp.int32))


def reward(world: World, prev: SimState, new: SimState, action):
  """EnvDrop's reward (REFERENCE B1): STOP +2 / -2 by success, a move sign(d_prev - d_new);
  zero for episodes that had already stopped before this step."""
  K = world.graphs.num_slots
  d_prev, d_new = distance(world, prev), distance(world, new)
  stop_r = jnp.where(d_prev < SUCCESS_RADIUS, 2.0, -2.0)
  move_r = jnp.sign(d_prev - d_new)
  r = jnp.where(action >= K, stop_r, move_r)
  return jnp.where(prev.stopped, 0.0, r)


# ---------------------------------------------------------------------------------------------
# Low-level (visuomotor) action space of the Seq2Seq baseline (REFERENCE A5).


def _relative(world: World, state: SimState):
  """Per neighbour slot: heading relative to the camera, wrapped to [-pi, pi), and elevation
  relative to the camera."""
  g = world.graphs
  s, n = state.scan, state.node
  rel_h = g.nbr_heading[s, n] - view_heading(state.view)[..., None]
  rel_h = (rel_h + math.pi) % (2 * math.pi) - math.pi
  rel_e = g.nbr_elevation[s, n] - view_elevation(state.view)[..., None]
  return rel_h, rel_e


def _forward_slot(world: World, state: SimState):
  """The neighbour `forward` goes to: navigableLocations[1], the visible neighbour (within the
  horizontal half-FOV) nearest the camera centre; (B,) slot and (B,) whether one exists."""
  rel_h, rel_e = _relative(world, state)
  visible = world.graphs.nbr_mask[state.scan, state.node] & (
      jnp.cos(rel_h) >= math.cos(HALF_HFOV) - 1e-6)
  ang = jnp.where(visible, jnp.sqrt(rel_h ** 2 + rel_e ** 2), jnp.inf)
  return jnp.argmin(ang, axis=-1).astype(jnp.int32), visible.any(axis=-1), visible


def observe_low(world: World, state: SimState, visual=None) -> LowObs:
  if visual is None:
    visual = view_features(world, state.scan, state.node)
  front_vis = jnp.take_along_axis(visual, state.view[..., None, None], axis=-2)[..., 0, :]
  front = jnp.concatenate(
      [front_vis, angle_feature(jnp.zeros_like(state.view, jnp.float32),
                                view_elevation(state.view))], axis=-1)
  _, fwd_ok, _ = _forward_slot(world, state)
  row = state.view // NUM_HEADINGS
  mask = jnp.stack([jnp.ones_like(fwd_ok), jnp.ones_like(fwd_ok), row < NUM_ELEVATIONS - 1,
                    row > 0, fwd_ok, jnp.ones_like(fwd_ok)], axis=-1)
  return LowObs(front=front, forward_ok=fwd_ok, action_mask=mask)


def step_low(world: World, state: SimState, action) -> SimState:
  """left/right turn 30 deg, up/down tilt 30 deg (clamped to the 3 rows), forward moves to the
  nearest neighbour in view (a no-op when none is), stop ends the episode."""
  g = world.graphs
  active = ~state.stopped
  col, row = state.view % NUM_HEADINGS, state.view // NUM_HEADINGS
  col = jnp.where(action == LOW_LEFT, col - 1, jnp.where(action == LOW_RIGHT, col + 1, col))
  col = col % NUM_HEADINGS
  row = jnp.where(action == LOW_UP, row + 1, jnp.where(action == LOW_DOWN, row - 1, row))
  row = jnp.clip(row, 0, NUM_ELEVATIONS - 1)
  slot, fwd_ok, _ = _forward_slot(world, state)
  move = active & (action == LOW_FORWARD) & fwd_ok
  node = jnp.where(move, g.nbr[state.scan, state.node, slot], state.node)
  view = jnp.where(active, col + NUM_HEADINGS * row, state.view)
  return state.replace(node=node, view=view,
                       stopped=state.stopped | (active & (action == LOW_STOP)),
                       t=state.t + active.astype(jnp.int32))


def teacher_action_low(world: World, state: SimState):
  """The R2R Seq2Seq teacher (REFERENCE A5): if the next hop is in view, turn or tilt until it is
  within 30 deg, then go forward; if not in view, level the camera, then turn toward it."""
  g = world.graphs
  K = g.num_slots
  target = teacher_action(world, state)
  at_goal = target >= K
  slot = jnp.minimum(target, K - 1)
  rel_h, rel_e = _relative(world, state)
  _, _, visible = _forward_slot(world, state)
  pick = lambda x: jnp.take_along_axis(x, slot[..., None], -1)[..., 0]
  th, te, seen = pick(rel_h), pick(rel_e), pick(visible)
  row = state.view // NUM_HEADINGS
  thirty = VIEW_STEP * (1 + 1e-4)
  in_view = jnp.where(th > thirty, LOW_RIGHT, jnp.where(
      th < -thirty, LOW_LEFT, jnp.where(
          (te > thirty) & (row < NUM_ELEVATIONS - 1), LOW_UP, jnp.where(
              (te < -thirty) & (row > 0), LOW_DOWN, LOW_FORWARD))))
  out_of_view = jnp.where(row < LEVEL_ROW, LOW_UP, jnp.where(
      row > LEVEL_ROW, LOW_DOWN, jnp.where(th < 0, LOW_LEFT, LOW_RIGHT)))
  act = jnp.where(seen, in_view, out_of_view)
  return jnp.where(at_goal, LOW_STOP, act).astype(jnp.int32)

