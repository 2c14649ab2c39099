"""View features: what each of a viewpoint's 36 views sees, as one vector of dim F.

A view (heading (ix % 12) * 30 deg clockwise from +y, elevation (ix // 12 - 1) * 30 deg; REFERENCE
A1/C6) sums
  - the room-type codes of the rooms its central rays cross (rays pass through doorways, stop at
    walls; level views look ~12 m with a 5 m falloff, down/up views only reach the floor/ceiling
    ~2.5 m away), so a doorway shows the code of the room behind it;
  - the code of every object it can see (line of sight through the floor plan), weighted by the
    angle between the view centre and the object (the object's apparent size widens it) and faded
    with distance; an instance adds its colour code and a small instance-specific vector;
  - a floor / ceiling code on the down / up rows, and Gaussian noise;
then scaled by 0.5 sqrt(F), so a dimension is about as large as an angle-feature dimension.
Codes are random unit vectors drawn from a FIXED seed (`APPEARANCE_SEED`) and the dimension only, so
every house, split and world seed shares one visual vocabulary: vision learned in training houses
transfers to unseen ones.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cccjax.constants import NUM_HEADINGS, NUM_VIEWS, VIEW_STEP
from cccjax.data.graphs import direction
from cccjax.data.synthetic.houses import House
from cccjax.data.synthetic.lexicon import CATEGORIES, COLOURS, ROOM_TYPES

APPEARANCE_SEED = 20220613
ROOM_GAIN = 1.0
OBJ_GAIN = 1.6
SURFACE_GAIN = 0.3
COLOUR_GAIN = 0.5
INSTANCE_GAIN = 0.3
NOISE = 0.25  # norm of the per-view noise vector
VIEW_SIGMA = math.radians(14.0)
FADE = 3.5  # m; an object's weight halves at this distance
ROW_REACH = (2.6, 12.0, 2.1)  # how far the down / level / up rows see, m
LEVEL_FALLOFF = 5.0
SUB_RAYS = (-math.radians(12.0), 0.0, math.radians(12.0))
LANDMARK_MIN_WEIGHT = 0.25
FEATURE_SCALE = 0.5  # per-dim RMS of a unit code once scaled  # a view "shows" an object when its weight reaches this

_VIEW_H = np.array([(ix % NUM_HEADINGS) * VIEW_STEP for ix in range(NUM_VIEWS)])
_VIEW_E = np.array([(ix // NUM_HEADINGS - 1) * VIEW_STEP for ix in range(NUM_VIEWS)])


@dataclasses.dataclass(frozen=True)
class Codes:
  room: dict[str, np.ndarray]
  obj: dict[str, np.ndarray]
  colour: dict[str, np.ndarray]
  surface: dict[str, np.ndarray]  # "floor", "ceiling"


def appearance_codes(dim: int) -> Codes:
  """The world-independent appearance vocabulary for feature dim `dim` (unit vectors)."""
  names = ([("room", n) for n in ROOM_TYPES] + [("obj", n) for n in sorted(CATEGORIES)]
           + [("colour", n) for n in COLOURS] + [("surface", n) for n in ("ceiling", "floor")])
  rng = np.random.default_rng([APPEARANCE_SEED, dim])
  v = rng.standard_normal((len(names), dim))
  v /= np.linalg.norm(v, axis=1, keepdims=True)
  out: dict[str, dict[str, np.ndarray]] = {"room": {}, "obj": {}, "colour": {}, "surface": {}}
  for (kind, n), row in zip(names, v):
    out[kind][n] = row
  return Codes(**out)


class Plan:
  """Ray casting through one house's floor plans (walls block, doorways let through)."""

  def __init__(self, house: House):
    self.house = house
    self.by_floor = {f: house.rooms_on(f) for f in range(house.n_floors)}

  def room_at(self, floor: int, x: float, y: float) -> int:
    for r in self.by_floor[floor]:
      if self.house.rooms[r].rect.contains(x, y):
        return r
    return -1

  def cast(self, floor: int, x: float, y: float, dx: float, dy: float, max_t: float,
           start: int = -1) -> list[tuple[int, float, float]]:
    """Segments (room, t0, t1) of the ray (x, y) + t (dx, dy), t in [0, max_t], until a wall.

    start: the room the ray starts in when known (-1: look it up; doorway viewpoints must, as
    their room depends on the side the ray goes to).
    """
    room = start if start >= 0 else self.room_at(floor, x + dx * 1e-6, y + dy * 1e-6)
    segs: list[tuple[int, float, float]] = []
    t = 0.0
    for _ in range(12):
      if room < 0:
        break
      rect = self.house.rooms[room].rect
      tx = ((rect.x1 - x) / dx if dx > 1e-12 else (rect.x0 - x) / dx if dx < -1e-12 else math.inf)
      ty = ((rect.y1 - y) / dy if dy > 1e-12 else (rect.y0 - y) / dy if dy < -1e-12 else math.inf)
      t_exit = max(min(tx, ty), t)
      segs.append((room, t, min(t_exit, max_t)))
      if t_exit >= max_t:
        break
      axis = 0 if tx <= ty else 1
      coord = (rect.x1 if dx > 0 else rect.x0) if axis == 0 else (rect.y1 if dy > 0 else rect.y0)
      along = y + t_exit * dy if axis == 0 else x + t_exit * dx
      nxt = -1
      for d in self.house.rooms[room].doors:
        door = self.house.doors[d]
        if door.axis == axis and abs(door.coord - coord) < 1e-6 and \
            abs(along - door.centre) <= door.width / 2:
          nxt = door.other(room)
          break
      room, t = nxt, t_exit
    return segs

  def sees(self, floor: int, src: np.ndarray, dst: np.ndarray, start: int = -1) -> bool:
    """Line of sight between two points of one floor (plan view)."""
    d = np.asarray(dst[:2], np.float64) - np.asarray(src[:2], np.float64)
    n = float(np.hypot(d[0], d[1]))
    if n < 1e-6:
      return True
    segs = self.cast(floor, float(src[0]), float(src[1]), d[0] / n, d[1] / n, n, start)
    return bool(segs) and segs[-1][2] >= n - 1e-6


@dataclasses.dataclass
class Rendered:
  features: np.ndarray  # (n_included, 36, F) float32, rows in included-viewpoint order
  weights: np.ndarray  # (n_vp, n_obj, 36) float32: object weight in each view (0 if unseen)
  visible: np.ndarray  # (n_vp, n_obj) bool: line of sight from the viewpoint
  room_mix: np.ndarray  # (n_vp, 36, n_room_types) float32: room-type weights of each view


def object_weights(view_h: np.ndarray, view_e: np.ndarray, obj_h: np.ndarray, obj_e: np.ndarray,
                   dist: np.ndarray, size: np.ndarray) -> np.ndarray:
  """(views, objects) weights: angular proximity to the view centre times distance fade."""
  cos_a = (np.sin(view_e)[:, None] * np.sin(obj_e)[None] + np.cos(view_e)[:, None]
           * np.cos(obj_e)[None] * np.cos(view_h[:, None] - obj_h[None]))
  alpha = np.arccos(np.clip(cos_a, -1.0, 1.0))
  rho = np.arctan2(size, np.maximum(dist, 0.3))[None]
  w = np.exp(-0.5 * (np.maximum(alpha - rho, 0.0) / VIEW_SIGMA) ** 2)
  w = w * OBJ_GAIN / (1.0 + (dist[None] / FADE) ** 2)
  return np.where(w < 0.02, 0.0, w)


def render_house(house: House, codes: Codes, rng: np.random.Generator) -> Rendered:
  dim = len(next(iter(codes.room.values())))
  plan = Plan(house)
  n, m = len(house.vps), len(house.objects)
  type_ix = {t: k for k, t in enumerate(ROOM_TYPES)}
  room_mat = np.stack([codes.room[t] for t in ROOM_TYPES])
  obj_pos = np.stack([o.pos for o in house.objects]) if m else np.zeros((0, 3))
  obj_size = np.array([CATEGORIES[o.category].size for o in house.objects])
  obj_floor = np.array([o.floor for o in house.objects], np.int64)
  obj_vec = np.zeros((m, dim))
  for k, o in enumerate(house.objects):
    inst = rng.standard_normal(dim)
    inst /= np.linalg.norm(inst)
    obj_vec[k] = codes.obj[o.category] + COLOUR_GAIN * codes.colour[o.colour] + INSTANCE_GAIN * inst
  surface = np.zeros((NUM_VIEWS, dim))
  surface[:NUM_HEADINGS] = SURFACE_GAIN * codes.surface["floor"]
  surface[2 * NUM_HEADINGS:] = SURFACE_GAIN * codes.surface["ceiling"]

  weights = np.zeros((n, m, NUM_VIEWS), np.float32)
  visible = np.zeros((n, m), bool)
  room_mix = np.zeros((n, NUM_VIEWS, len(ROOM_TYPES)), np.float32)
  feats = []
  for i, vp in enumerate(house.vps):
    if not vp.included:
      continue
    start = -1 if vp.kind == "door" else vp.room
    # Rooms along the rays of each heading column.
    for c in range(NUM_HEADINGS):
      acc = np.zeros((3, len(ROOM_TYPES)))
      for off in SUB_RAYS:
        h = c * VIEW_STEP + off
        segs = plan.cast(vp.floor, vp.pos[0], vp.pos[1], math.sin(h), math.cos(h), ROW_REACH[1],
                         start)
        for room, t0, t1 in segs:
          k = type_ix[house.rooms[room].type]
          for row in (0, 2):
            reach = ROW_REACH[row]
            acc[row, k] += max(0.0, min(t1, reach) - min(t0, reach))
          acc[1, k] += LEVEL_FALLOFF * (math.exp(-t0 / LEVEL_FALLOFF) - math.exp(-t1 / LEVEL_FALLOFF))
      home = type_ix[house.rooms[vp.room].type]
      for row in range(3):
        s = acc[row].sum()
        if s <= 1e-9:
          acc[row, home] = s = 1.0  # looking straight along a wall: the room one stands in
        room_mix[i, row * NUM_HEADINGS + c] = acc[row] / s
    # Objects in line of sight on this floor.
    close = np.flatnonzero((obj_floor == vp.floor)
                           & (np.hypot(*(obj_pos[:, :2] - vp.pos[:2]).T) < 12.0)) if m else []
    seen = [int(k) for k in close if plan.sees(vp.floor, vp.pos, obj_pos[k], start)]
    if seen:
      oh, oe = direction(vp.pos, obj_pos[seen])
      dist = np.linalg.norm(obj_pos[seen] - vp.pos, axis=1)
      w = object_weights(_VIEW_H, _VIEW_E, oh, oe, dist, obj_size[seen])  # (36, s)
      weights[i, seen] = w.T
      visible[i, seen] = True
    f = ROOM_GAIN * room_mix[i].astype(np.float64) @ room_mat + surface
    if m:
      f = f + weights[i].T.astype(np.float64) @ obj_vec
    f = f + rng.standard_normal((NUM_VIEWS, dim)) * (NOISE / math.sqrt(dim))
    feats.append(f)
  # Unit codes have per-dim RMS 1/sqrt(F); scaled, a dim is about as large as an angle-feature dim
  # (and a ResNet feature), so a freshly initialised layer does not start out deaf to vision.
  features = (np.stack(feats) * (FEATURE_SCALE * math.sqrt(dim))).astype(np.float32)
  return Rendered(features, weights, visible, room_mix)


def landmark_views(rendered: Rendered, vp: int, objects: list[int]) -> list[int]:
  """Views (0..35) of viewpoint `vp` that show any of the given object instances."""
  if not objects:
    return []
  w = rendered.weights[vp, objects].max(axis=0)
  return [int(ix) for ix in np.flatnonzero(w >= LANDMARK_MIN_WEIGHT)]
