"""Synthetic houses: floor plans, stairs, viewpoints, navigation graphs and furniture.

A house is a rectangular footprint cut into rooms by binary space partition; every floor reuses
the partition (walls stack), but gets its own room types, doors and furniture. Floors are 3 m apart
and joined by a staircase room at the same place on each floor, whose flight viewpoints climb in
between. Viewpoints sit on a jittered ~2.2 m grid in each room plus one in every doorway; edges join
grid neighbours (some diagonals), doorways to the nearest viewpoints on both sides, and the
flights. All coordinates are metres, z up; a viewpoint's z is its camera (floor + ~1.5 m).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import Sequence

import numpy as np

from cccjax.data.synthetic.lexicon import CATEGORIES, CLUTTER, PALETTES

FLOOR_HEIGHT = 3.0  # floor-to-floor, m
CAMERA_HEIGHT = 1.5  # camera above its floor, m (jittered per viewpoint)
MIN_ROOM = 2.6  # smallest room side, m
HALL_WIDTH = (1.7, 2.3)  # hallway strips cut off large rooms
GRID_STEP = 2.0  # target spacing of room viewpoints, m
JITTER = 0.2  # viewpoint jitter, m
LINK_RADIUS = 3.1  # doorway / landing links reach this far, m
DOOR_CLEARANCE = 1.2  # grid viewpoints closer than this to a doorway viewpoint are dropped
STAIR_WIDTH = 1.1  # the staircase strip along one long wall of the stairs room
MAX_DEGREE = 10
NEAR_LINK = 3.2  # room viewpoints this close are always joined
DIAGONAL_P = 0.85  # share of grid diagonals that are edges (mean degree ~4 like R2R)
VP_RANGE = (20, 200)  # viewpoints per house, like R2R's scans


@dataclasses.dataclass(frozen=True)
class Rect:
  x0: float
  y0: float
  x1: float
  y1: float

  @property
  def w(self) -> float:
    return self.x1 - self.x0

  @property
  def h(self) -> float:
    return self.y1 - self.y0

  @property
  def area(self) -> float:
    return self.w * self.h

  def contains(self, x: float, y: float, eps: float = 1e-9) -> bool:
    return self.x0 - eps <= x <= self.x1 + eps and self.y0 - eps <= y <= self.y1 + eps


@dataclasses.dataclass
class Room:
  floor: int
  leaf: int  # index of the footprint cell; the same cell on every floor
  rect: Rect
  type: str
  doors: list[int] = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True)
class Door:
  floor: int
  rooms: tuple[int, int]
  axis: int  # 0: the wall is x = coord (crossed along x); 1: the wall is y = coord
  coord: float
  centre: float  # position along the wall
  width: float

  def other(self, room: int) -> int:
    return self.rooms[1] if self.rooms[0] == room else self.rooms[0]


@dataclasses.dataclass
class Viewpoint:
  pos: np.ndarray  # (3,) camera position
  floor: int
  room: int  # doorways: the first of their two rooms
  kind: str  # "room" | "door" | "landing" | "stair"
  door: int = -1
  flight: int = -1  # landings and flight viewpoints: their staircase flight
  included: bool = True


@dataclasses.dataclass
class Obj:
  category: str
  colour: str
  pos: np.ndarray  # (3,) centre
  floor: int
  room: int
  flight: int = -1  # stairs: which flight


@dataclasses.dataclass
class House:
  scan: str
  n_floors: int
  floor_z: tuple[float, ...]
  rooms: list[Room]
  doors: list[Door]
  vps: list[Viewpoint]
  ids: list[str]
  heights: list[float]
  yaws: list[float]
  edges: list[tuple[int, int]]  # undirected, i < j, between included viewpoints
  objects: list[Obj]
  flights: list[list[int]]  # viewpoints of each flight, bottom to top

  @property
  def pos(self) -> np.ndarray:
    return np.stack([v.pos for v in self.vps])

  def neighbours(self) -> list[list[int]]:
    nb: list[list[int]] = [[] for _ in self.vps]
    for i, j in self.edges:
      nb[i].append(j)
      nb[j].append(i)
    return [sorted(x) for x in nb]

  def rooms_on(self, floor: int) -> list[int]:
    return [r for r, room in enumerate(self.rooms) if room.floor == floor]


# ---- floor plan ---------------------------------------------------------------------------------

def _partition(rng: np.random.Generator, rect: Rect) -> list[Rect]:
  """BSP cut of the footprint into rooms; large rooms sometimes lose a hallway strip."""
  out: list[Rect] = []
  stack = [rect]
  while stack:
    r = stack.pop()
    long_ax = 0 if r.w >= r.h else 1
    long, short = max(r.w, r.h), min(r.w, r.h)
    thin = short < MIN_ROOM - 1e-9
    if thin:
      if long > 9.0:  # long hallways are cut into segments
        t = rng.uniform(3.0, long - 3.0)
        stack.extend(_cut(r, long_ax, t))
      else:
        out.append(r)
      continue
    must = long > 8.5 or r.area > 40.0
    may = r.area > 22.0 and long >= 2 * MIN_ROOM and rng.random() < 0.45
    if not (must or may) or long < 2 * MIN_ROOM:
      out.append(r)
      continue
    if r.area > 35.0 and short >= MIN_ROOM + HALL_WIDTH[0] and rng.random() < 0.25:
      hw = min(rng.uniform(*HALL_WIDTH), short - MIN_ROOM)
      t = hw if rng.random() < 0.5 else short - hw
      stack.extend(_cut(r, 1 - long_ax, t))  # a strip running along the long side
    else:
      t = rng.uniform(MIN_ROOM, long - MIN_ROOM)
      stack.extend(_cut(r, long_ax, t))
  return sorted(out, key=lambda q: (q.y0, q.x0))


def _cut(r: Rect, axis: int, t: float) -> list[Rect]:
  if axis == 0:
    return [Rect(r.x0, r.y0, r.x0 + t, r.y1), Rect(r.x0 + t, r.y0, r.x1, r.y1)]
  return [Rect(r.x0, r.y0, r.x1, r.y0 + t), Rect(r.x0, r.y0 + t, r.x1, r.y1)]


def _adjacency(leaves: Sequence[Rect]) -> list[tuple[int, int, int, float, float, float]]:
  """Shared walls long enough for a door: (a, b, axis, coord, lo, hi)."""
  out = []
  for a in range(len(leaves)):
    for b in range(a + 1, len(leaves)):
      p, q = leaves[a], leaves[b]
      for axis, (pc0, pc1, qc0, qc1, plo, phi, qlo, qhi) in enumerate((
          (p.x0, p.x1, q.x0, q.x1, p.y0, p.y1, q.y0, q.y1),
          (p.y0, p.y1, q.y0, q.y1, p.x0, p.x1, q.x0, q.x1))):
        for coord in (c for c in (pc0, pc1) if abs(c - qc0) < 1e-9 or abs(c - qc1) < 1e-9):
          lo, hi = max(plo, qlo), min(phi, qhi)
          if hi - lo >= 1.4:
            out.append((a, b, axis, coord, lo, hi))
  return out


def _room_types(rng: np.random.Generator, leaves: Sequence[Rect], floor: int, n_floors: int,
                stairs_leaf: int) -> list[str]:
  types = [""] * len(leaves)
  free = []
  for i, r in enumerate(leaves):
    if i == stairs_leaf:
      types[i] = "stairs"
    elif min(r.w, r.h) < MIN_ROOM - 1e-9:
      types[i] = "hallway"
    else:
      free.append(i)
  free.sort(key=lambda i: -leaves[i].area)
  if n_floors == 1:
    required = ["living room", "kitchen", "bedroom", "bathroom"]
  elif floor == 0:
    required = ["living room", "kitchen", "dining room"]
  else:
    required = ["bedroom", "bathroom", "bedroom"]
  fill = ({"dining room": 1, "bathroom": 1.5, "office": 1.5, "bedroom": 1.5, "laundry room": 1,
           "game room": 0.8, "gym": 0.7, "entryway": 0.5, "closet": 0.5} if floor == 0 else
          {"bedroom": 3, "bathroom": 2, "office": 1.5, "closet": 1, "game room": 1, "gym": 0.5,
           "laundry room": 0.5})
  small_fill = {"bathroom": 3, "closet": 1.5, "laundry room": 1}
  # The largest room is the living room (bedroom upstairs); the rest draw their place.
  order = free[:1] + [free[k] for k in rng.permutation(len(free) - 1) + 1] if free else []
  for k, i in enumerate(order):
    if k < len(required):
      t = required[k]
      if t == "bathroom" and leaves[i].area > 14.0 and k > 0:
        t = "bedroom"  # huge bathrooms look odd; the fill may still add one
      types[i] = t
    else:
      pool = small_fill if leaves[i].area < 9.0 else fill
      names = sorted(pool)
      p = np.array([pool[n] for n in names], np.float64)
      types[i] = names[rng.choice(len(names), p=p / p.sum())]
  return types


# ---- viewpoints and edges -----------------------------------------------------------------------

def _grid(rng: np.random.Generator, r: Rect) -> tuple[list[tuple[float, float]], dict]:
  nx = max(1, int(round(r.w / GRID_STEP)))
  ny = max(1, int(round(r.h / GRID_STEP)))
  pts, cell = [], {}
  for j in range(ny):
    for i in range(nx):
      x = r.x0 + (i + 0.5) * r.w / nx + rng.uniform(-JITTER, JITTER)
      y = r.y0 + (j + 0.5) * r.h / ny + rng.uniform(-JITTER, JITTER)
      cell[(i, j)] = len(pts)
      pts.append((x, y))
  return pts, cell


def _components(n: int, edges: set[tuple[int, int]]) -> list[int]:
  parent = list(range(n))

  def find(a):
    while parent[a] != a:
      parent[a] = parent[parent[a]]
      a = parent[a]
    return a

  for a, b in edges:
    parent[find(a)] = find(b)
  return [find(a) for a in range(n)]


def viewpoint_id(seed: int, scan: str, k: int) -> str:
  """32-hex ids like Matterport's, derived from (seed, scan, k) so they never collide."""
  return hashlib.sha256(f"cccjax-synthetic/{seed}/{scan}/{k}".encode()).hexdigest()[:32]


class _Redraw(Exception):
  """A draw of `_try_build` that gives no valid house: draw again, with the floor area scaled by
  `area_factor` (a house with too few or too many viewpoints for VP_RANGE nudges its footprint)."""

  def __init__(self, why: str, area_factor: float = 1.0):
    super().__init__(why)
    self.area_factor = area_factor


def build_house(rng: np.random.Generator, scan: str, seed: int, n_floors: int,
                floor_area: float) -> House:
  area = floor_area
  for _ in range(50):
    try:
      return _try_build(rng, scan, seed, n_floors, area)
    except _Redraw as redraw:
      area *= redraw.area_factor
  raise RuntimeError(f"house {scan}: no valid floor plan ({n_floors} floors, {floor_area:.0f} m^2"
                     f" each) after 50 tries")


def _try_build(rng, scan, seed, n_floors, floor_area) -> House:
  """One draw, in named steps, each drawing from `rng` in turn; a draw that fails raises _Redraw."""
  leaves, stairs_leaf, adj, floor_z = _floor_plan(rng, n_floors, floor_area)
  rooms, doors = _rooms_and_doors(rng, leaves, adj, n_floors, stairs_leaf)
  vps, edges, flights, removed = _viewpoints(rng, rooms, doors, floor_z, n_floors)
  vps, edges, flights = _renumber(rng, vps, edges, flights, removed)
  return _finish(rng, scan, seed, n_floors, floor_z, rooms, doors, vps, edges, flights)


def _floor_plan(rng, n_floors: int, floor_area: float):
  """The footprint cut into room rectangles (`leaves`, the same on every floor), the stairs' leaf
  (-1 with one floor), the leaves' shared walls and each floor's height."""
  aspect = rng.uniform(0.7, 1.5)
  W = math.sqrt(floor_area * aspect)
  H = floor_area / W
  ox, oy = rng.uniform(-8, 8, size=2)
  leaves = _partition(rng, Rect(ox, oy, ox + W, oy + H))
  if len(leaves) < 2:
    raise _Redraw("one room")
  stairs_leaf = -1
  if n_floors > 1:
    ok = [i for i, r in enumerate(leaves) if max(r.w, r.h) >= 4.2 and min(r.w, r.h) >= MIN_ROOM
          and r.area <= 30.0]
    if not ok:
      raise _Redraw("no room fits the stairs")
    stairs_leaf = ok[rng.integers(len(ok))]
  adj = _adjacency(leaves)
  base_z = rng.uniform(-1.0, 1.0)
  floor_z = tuple(base_z + f * FLOOR_HEIGHT for f in range(n_floors))
  return leaves, stairs_leaf, adj, floor_z


def _rooms_and_doors(rng, leaves, adj, n_floors: int, stairs_leaf: int):
  """Each floor's rooms (typed) and doors."""
  rooms: list[Room] = []
  doors: list[Door] = []
  for f in range(n_floors):
    types = _room_types(rng, leaves, f, n_floors, stairs_leaf)
    first = len(rooms)
    rooms.extend(Room(f, i, leaves[i], types[i]) for i in range(len(leaves)))
    # Doors: a random spanning tree of the adjacency (every room reachable) plus a few extras.
    order = rng.permutation(len(adj))
    comp = list(range(len(leaves)))

    def find(a):
      while comp[a] != a:
        a = comp[a]
      return a

    chosen = []
    for k in order:
      a, b = adj[k][:2]
      ra, rb = find(a), find(b)
      hall = "hallway" in (types[a], types[b])
      if ra != rb:
        comp[ra] = rb
        chosen.append(k)
      elif rng.random() < (0.45 if hall else 0.2):
        chosen.append(k)
    if len({find(a) for a in range(len(leaves))}) != 1:
      raise _Redraw("a room is unreachable")  # the partition's walls left it so
    for k in sorted(chosen):
      a, b, axis, coord, lo, hi = adj[k]
      width = rng.uniform(0.9, 1.3)
      margin = 0.35 + width / 2
      centre = rng.uniform(lo + margin, hi - margin) if hi - lo > 2 * margin else (lo + hi) / 2
      d = len(doors)
      doors.append(Door(f, (first + a, first + b), axis, coord, centre, width))
      rooms[first + a].doors.append(d)
      rooms[first + b].doors.append(d)

  return rooms, doors


def _viewpoints(rng, rooms, doors, floor_z, n_floors: int):
  """Viewpoints (a grid per room, stair landings and flights, one per door), their edges, the
  flights' chains and the grid viewpoints removed near doors (dropped by `_renumber`)."""
  vps: list[Viewpoint] = []
  edges: set[tuple[int, int]] = set()

  def add_vp(x, y, f, room, kind, **kw) -> int:
    vps.append(Viewpoint(np.array([x, y, floor_z[f] + CAMERA_HEIGHT]), f, room, kind, **kw))
    return len(vps) - 1

  def link(a, b):
    if a != b:
      edges.add((min(a, b), max(a, b)))

  # Stairs geometry: a strip along one long wall; landing k sits at end (k % 2) of the strip.
  stair_side = rng.integers(2)
  landing_of: dict[int, int] = {}
  room_grid: dict[int, tuple[list[int], dict]] = {}
  for r, room in enumerate(rooms):
    rect = room.rect
    free = rect
    if room.type == "stairs":
      if rect.w >= rect.h:
        free = Rect(rect.x0, rect.y0 + STAIR_WIDTH, rect.x1, rect.y1) if stair_side == 0 else \
            Rect(rect.x0, rect.y0, rect.x1, rect.y1 - STAIR_WIDTH)
      else:
        free = Rect(rect.x0 + STAIR_WIDTH, rect.y0, rect.x1, rect.y1) if stair_side == 0 else \
            Rect(rect.x0, rect.y0, rect.x1 - STAIR_WIDTH, rect.y1)
    pts, cell = _grid(rng, free)
    ids = [add_vp(x, y, room.floor, r, "room") for x, y in pts]
    room_grid[r] = (ids, {c: ids[k] for c, k in cell.items()})
    if room.type == "stairs":
      ends = _stair_ends(rect, stair_side)
      x, y = ends[room.floor % 2]
      landing_of[room.floor] = add_vp(x, y, room.floor, r, "landing")
  flights: list[list[int]] = []
  stairs_rooms = {room.floor: r for r, room in enumerate(rooms) if room.type == "stairs"}
  for f in range(n_floors - 1):
    a, b = landing_of[f], landing_of[f + 1]
    pa, pb = vps[a].pos, vps[b].pos
    run = float(np.hypot(*(pb[:2] - pa[:2])))
    n_seg = max(2, int(round(run / 2.0)))
    chain = [a]
    for s in range(1, n_seg):
      p = pa + (pb - pa) * s / n_seg
      chain.append(add_vp(p[0], p[1], f, stairs_rooms[f], "stair", flight=f))
      vps[chain[-1]].pos[2] = p[2]
    chain.append(b)
    vps[a].flight = f if vps[a].flight < 0 else vps[a].flight
    vps[b].flight = f if vps[b].flight < 0 else vps[b].flight
    for u, v in zip(chain, chain[1:]):
      link(u, v)
    flights.append(chain)

  door_vp = {}
  for d, door in enumerate(doors):
    x, y = (door.coord, door.centre) if door.axis == 0 else (door.centre, door.coord)
    door_vp[d] = add_vp(x, y, door.floor, door.rooms[0], "door", door=d)

  removed: set[int] = set()
  for r, room in enumerate(rooms):
    ids, cell = room_grid[r]
    for d in room.doors:
      dp = vps[door_vp[d]].pos
      near = [i for i in ids if i not in removed and np.hypot(*(vps[i].pos[:2] - dp[:2]))
              < DOOR_CLEARANCE]
      for i in near:
        if len([j for j in ids if j not in removed]) > 1:
          removed.add(i)
  for r, room in enumerate(rooms):
    ids, cell = room_grid[r]
    for (i, j), v in cell.items():
      if v in removed:
        continue
      for di, dj, p in ((1, 0, 1.0), (0, 1, 1.0), (1, 1, DIAGONAL_P), (1, -1, DIAGONAL_P)):
        w = cell.get((i + di, j + dj))
        if w is None or w in removed or rng.random() >= p:
          continue
        if np.linalg.norm(vps[v].pos - vps[w].pos) <= 3.6:
          link(v, w)
    members = [i for i in ids if i not in removed]
    for a in members:  # rooms are convex: nearby viewpoints see and reach each other
      for b in members:
        if a < b and np.linalg.norm(vps[a].pos - vps[b].pos) <= NEAR_LINK:
          link(a, b)
    special = [door_vp[d] for d in room.doors]
    if room.type == "stairs":
      special.append(landing_of[room.floor])
    for s in special:
      others = [m for m in members + special if m != s]
      dist = sorted((float(np.linalg.norm(vps[s].pos[:2] - vps[m].pos[:2])), m) for m in others)
      picked = [m for dd, m in dist if dd <= LINK_RADIUS][:4] or [dist[0][1]]
      for m in picked:
        link(s, m)
    # Rooms are convex: join any pieces left apart by the shortest missing link.
    nodes = members + special
    while True:
      local = {n: k for k, n in enumerate(nodes)}
      sub = {(local[a], local[b]) for a, b in edges if a in local and b in local}
      comp = _components(len(nodes), sub)
      if len(set(comp)) == 1:
        break
      best = min((float(np.linalg.norm(vps[a].pos - vps[b].pos)), a, b)
                 for ka, a in enumerate(nodes) for kb, b in enumerate(nodes)
                 if comp[ka] != comp[kb])
      link(best[1], best[2])

  return vps, edges, flights, removed


def _renumber(rng, vps, edges, flights, removed):
  """Without the removed grid viewpoints; plus a few excluded ones like the real data."""
  keep = [i for i in range(len(vps)) if i not in removed]
  new = {old: k for k, old in enumerate(keep)}
  vps = [vps[i] for i in keep]
  edges = {(new[a], new[b]) for a, b in edges if a in new and b in new}
  flights = [[new[v] for v in fl] for fl in flights]
  for _ in range(int(rng.integers(0, 3))):
    src = vps[int(rng.integers(len(vps)))]
    if src.kind != "room":
      continue
    ang = rng.uniform(0, 2 * math.pi)
    p = src.pos + np.array([0.3 * math.sin(ang), 0.3 * math.cos(ang), 0.0])
    vps.append(Viewpoint(p, src.floor, src.room, "room", included=False))
  return vps, edges, flights


def _finish(rng, scan, seed, n_floors, floor_z, rooms, doors, vps, edges, flights) -> House:
  """Degree cap, objects, camera heights and yaws, ids; too few or too many viewpoints: _Redraw."""
  edges = _cap_degree(vps, edges)
  objects = _furnish(rng, rooms, doors, vps, floor_z, flights)
  n = len(vps)
  heights = [float(round(CAMERA_HEIGHT + rng.uniform(-0.06, 0.06), 6)) for _ in range(n)]
  for v, hgt in zip(vps, heights):
    if v.kind != "stair":
      v.pos[2] = floor_z[v.floor] + hgt
    v.pos = np.round(v.pos, 6)  # what the files hold: every distance is computed from these
  yaws = [float(rng.uniform(0, 2 * math.pi)) for _ in range(n)]
  ids = [viewpoint_id(seed, scan, k) for k in range(n)]
  n_inc = sum(v.included for v in vps)
  if n_inc < VP_RANGE[0]:
    raise _Redraw(f"{n_inc} viewpoints", area_factor=1.07)
  if n_inc > VP_RANGE[1]:
    raise _Redraw(f"{n_inc} viewpoints", area_factor=0.93)
  house = House(scan, n_floors, floor_z, rooms, doors, vps, ids, heights, yaws,
                sorted(edges), objects, flights)
  _check(house)
  return house


def _stair_ends(rect: Rect, side: int) -> tuple[tuple[float, float], tuple[float, float]]:
  """Both ends of the staircase strip (where the landings stand)."""
  half = STAIR_WIDTH / 2
  if rect.w >= rect.h:
    y = rect.y0 + half if side == 0 else rect.y1 - half
    return (rect.x0 + 0.5, y), (rect.x1 - 0.5, y)
  x = rect.x0 + half if side == 0 else rect.x1 - half
  return (x, rect.y0 + 0.5), (x, rect.y1 - 0.5)


def _cap_degree(vps, edges: set[tuple[int, int]]) -> set[tuple[int, int]]:
  """Drops the longest edges of over-connected viewpoints while the graph stays connected."""
  edges = set(edges)
  inc = [i for i, v in enumerate(vps) if v.included]
  for _ in range(100):
    deg = np.zeros(len(vps), int)
    for a, b in edges:
      deg[a] += 1
      deg[b] += 1
    over = [i for i in inc if deg[i] > MAX_DEGREE]
    if not over:
      break
    i = over[0]
    mine = sorted(((float(np.linalg.norm(vps[a].pos - vps[b].pos)), (a, b)) for a, b in edges
                   if i in (a, b)), reverse=True)
    for _, e in mine:
      trial = edges - {e}
      if len(set(_components(len(vps), trial)[k] for k in inc)) == 1:
        edges = trial
        break
    else:
      break
  return edges


def _furnish(rng, rooms: list[Room], doors: list[Door], vps: list[Viewpoint], floor_z,
             flights: list[list[int]]) -> list[Obj]:
  objects: list[Obj] = []
  xy_by_floor: dict[int, np.ndarray] = {}
  for f in range(len(floor_z)):
    xy_by_floor[f] = np.array([v.pos[:2] for v in vps if v.floor == f and v.included]
                              or np.zeros((0, 2)))

  def clear(f, x, y, min_vp=0.7, min_obj=0.6) -> bool:
    pts = xy_by_floor[f]
    if len(pts) and np.min(np.hypot(pts[:, 0] - x, pts[:, 1] - y)) < min_vp:
      return False
    return all(o.floor != f or math.hypot(o.pos[0] - x, o.pos[1] - y) >= min_obj
               for o in objects)

  def door_gap(room: Room, axis: int, coord: float, along: float) -> bool:
    for d in room.doors:
      door = doors[d]
      if door.axis == axis and abs(door.coord - coord) < 1e-9 and \
          abs(door.centre - along) < door.width / 2 + 0.4:
        return True
    return False

  for r, room in enumerate(rooms):
    pal = PALETTES[room.type]
    names = sorted(pal)
    p = np.array([pal[n] for n in names], np.float64)
    k = int(np.clip(round(room.rect.area / 8.0) + 1, 1, 4))
    k = min(k, len(names))
    picks = [names[i] for i in rng.choice(len(names), size=k, replace=False, p=p / p.sum())]
    clutter = sorted(CLUTTER)
    picks += [clutter[i] for i in rng.integers(len(clutter), size=int(rng.integers(0, 3)))]
    rect = room.rect
    for cat_name in picks:
      cat = CATEGORIES[cat_name]
      for _ in range(30):
        if cat.place == "wall":
          side = int(rng.integers(4))
          axis, coord = ((0, rect.x0), (0, rect.x1), (1, rect.y0), (1, rect.y1))[side]
          inward = 0.35 if side in (0, 2) else -0.35
          if axis == 0:
            along = rng.uniform(rect.y0 + 0.4, rect.y1 - 0.4)
            x, y = coord + inward, along
          else:
            along = rng.uniform(rect.x0 + 0.4, rect.x1 - 0.4)
            x, y = along, coord + inward
          if door_gap(room, axis, coord, along):
            continue
        else:
          x = rng.uniform(rect.x0 + 0.5, rect.x1 - 0.5)
          y = rng.uniform(rect.y0 + 0.5, rect.y1 - 0.5)
        if clear(room.floor, x, y):
          colour = cat.colours[int(rng.integers(len(cat.colours)))]
          z = floor_z[room.floor] + cat.height
          objects.append(Obj(cat_name, colour, np.array([x, y, z]), room.floor, r))
          break
  # Staircases: one "stairs" object seen from below and one seen from above, per flight.
  colour_st = CATEGORIES["stairs"].colours[int(rng.integers(len(CATEGORIES["stairs"].colours)))]
  for f, chain in enumerate(flights):
    pa, pb = vps[chain[0]].pos, vps[chain[-1]].pos
    lower = pa + (pb - pa) * 0.35
    upper = pa + (pb - pa) * 0.6
    room_lo = vps[chain[0]].room
    room_hi = vps[chain[-1]].room
    objects.append(Obj("stairs", colour_st, np.array([lower[0], lower[1], floor_z[f] + 0.9]),
                       f, room_lo, flight=f))
    objects.append(Obj("stairs", colour_st,
                       np.array([upper[0], upper[1], floor_z[f + 1] - 0.3]), f + 1, room_hi,
                       flight=f))
  for o in objects:
    o.pos = np.round(o.pos, 4)
  return objects


def _check(house: House) -> None:
  inc = [i for i, v in enumerate(house.vps) if v.included]
  comp = _components(len(house.vps), set(house.edges))
  if len({comp[i] for i in inc}) != 1:
    raise RuntimeError(f"house {house.scan}: navigation graph is not connected")
  deg = np.zeros(len(house.vps), int)
  for a, b in house.edges:
    deg[a] += 1
    deg[b] += 1
  if deg[inc].min() < 1 or deg[inc].max() > MAX_DEGREE:
    raise RuntimeError(f"house {house.scan}: degree outside 1..{MAX_DEGREE}")
