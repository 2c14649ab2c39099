"""Episode paths: graph shortest paths of R2R length, sampled without reuse.

Dijkstra runs on each house's graph with 3-D Euclidean edge weights (REFERENCE C5). A path is a
candidate when its shortest path has `min_path_len`..`max_path_len` viewpoints and its goal lies at
least `min_goal_distance` metres away, so stopping at the start never succeeds. Each unordered
(start, goal) pair is used at most once per world, which keeps train and val_seen disjoint.
"""

from __future__ import annotations

import dataclasses
import heapq
import math

import numpy as np

from cccjax.data.synthetic.config import WorldConfig
from cccjax.data.synthetic.houses import House


@dataclasses.dataclass(frozen=True)
class Episode:
  split: str
  house: int  # index into the split's house list of the world
  path: tuple[int, ...]  # viewpoint indices of the house
  heading: float  # start heading, radians, rounded as written
  distance: float  # metres along the path, rounded to 2 decimals as written


def dijkstra(house: House) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """All-pairs shortest paths: (dist (n, n), predecessor (n, n), viewpoints on the path (n, n))."""
  n = len(house.vps)
  pos = house.pos
  # Edge weights once, as Python floats: the relaxation loop is the hot path.
  nb = [[(j, float(np.linalg.norm(pos[i] - pos[j]))) for j in nbrs]
        for i, nbrs in enumerate(house.neighbours())]
  dist = np.full((n, n), math.inf)
  pred = np.full((n, n), -1, np.int64)
  count = np.zeros((n, n), np.int64)
  for s in range(n):
    if not house.vps[s].included:
      continue
    d = [math.inf] * n
    p = [-1] * n
    c = [0] * n
    d[s], c[s] = 0.0, 1
    heap = [(0.0, s)]
    done = [False] * n
    while heap:
      du, u = heapq.heappop(heap)
      if done[u]:
        continue
      done[u] = True
      for v, w in nb[u]:
        dv = du + w
        if dv < d[v] - 1e-12:
          d[v], p[v], c[v] = dv, u, c[u] + 1
          heapq.heappush(heap, (dv, v))
    dist[s], pred[s], count[s] = d, p, c
  return dist, pred, count


def reconstruct(pred: np.ndarray, s: int, g: int) -> tuple[int, ...]:
  path = [g]
  while path[-1] != s:
    path.append(int(pred[s, path[-1]]))
  return tuple(reversed(path))


def path_length(house: House, path: tuple[int, ...]) -> float:
  pos = house.pos
  return float(sum(np.linalg.norm(pos[a] - pos[b]) for a, b in zip(path, path[1:])))


class PathPool:
  """The unused candidate (start, goal) pairs of one house, grouped by path length."""

  def __init__(self, house: House, cfg: WorldConfig):
    self.house = house
    self.dist, self.pred, count = dijkstra(house)
    self.longest = int(count.max())
    self.by_len: dict[int, list[tuple[int, int]]] = {}
    inc = [i for i, v in enumerate(house.vps) if v.included]
    for s in inc:
      for g in inc:
        L = int(count[s, g])
        if g != s and cfg.min_path_len <= L <= cfg.max_path_len and \
            self.dist[s, g] >= cfg.min_goal_distance:
          self.by_len.setdefault(L, []).append((s, g))
    self.used: set[tuple[int, int]] = set()
    self._order: dict[int, list[tuple[int, int]]] | None = None

  def _free(self, L: int) -> list[tuple[int, int]]:
    """The shuffled candidates of length L, trimmed of used pairs at the end (pop order)."""
    q = self._order[L]
    while q and (min(q[-1]), max(q[-1])) in self.used:
      q.pop()
    return q

  def available(self) -> int:
    return sum(1 for pairs in self.by_len.values() for s, g in pairs
               if (min(s, g), max(s, g)) not in self.used)

  def draw(self, rng: np.random.Generator, weights: dict[int, float]) -> tuple[int, ...] | None:
    if self._order is None:  # one shuffle, then pops: uniform over the unused pairs
      self._order = {L: [pairs[k] for k in rng.permutation(len(pairs))]
                     for L, pairs in sorted(self.by_len.items())}
    lengths = [L for L in sorted(self._order) if L in weights and self._free(L)]
    if not lengths:
      return None
    p = np.array([weights[L] for L in lengths], np.float64)
    L = lengths[rng.choice(len(lengths), p=p / p.sum())]
    s, g = self._order[L].pop()
    self.used.add((min(s, g), max(s, g)))
    return reconstruct(self.pred, s, g)


def check_pools(pools: list[PathPool], cfg: WorldConfig, what: str) -> None:
  """Fails with the offending setting when no house can hold a path of the requested length."""
  if all(p.available() == 0 for p in pools):
    longest = max(p.longest for p in pools)
    field = "min_path_len" if cfg.min_path_len > longest else "min_goal_distance"
    value = getattr(cfg, field)
    raise ValueError(
        f"synthetic world setting {field}={value!r}: no {what} house has a shortest path of"
        f" {cfg.min_path_len}-{cfg.max_path_len} viewpoints and >= {cfg.min_goal_distance} m"
        f" (its longest shortest path has {longest} viewpoints)")


def sample_split(rng: np.random.Generator, pools: list[PathPool], n_paths: int, cfg: WorldConfig,
                 split: str) -> list[tuple[int, tuple[int, ...]]]:
  """n_paths (house, path) pairs spread evenly over the houses; a full house passes its share on."""
  weights = cfg.path_len_weights()
  H = len(pools)
  quota = [n_paths // H + (1 if h < n_paths % H else 0) for h in range(H)]
  out: list[tuple[int, tuple[int, ...]]] = []
  short = 0
  for h in range(H):
    for _ in range(quota[h]):
      p = pools[h].draw(rng, weights)
      if p is None:
        short += 1
      else:
        out.append((h, p))
  while short:
    open_ = [h for h in range(H) if pools[h].available()]
    if not open_:
      field = f"{split}_paths"
      raise ValueError(
          f"synthetic world setting {field}={n_paths}: its houses hold only {n_paths - short}"
          f" distinct shortest paths of {cfg.min_path_len}-{cfg.max_path_len} viewpoints")
    h = open_[int(rng.integers(len(open_)))]
    out.append((h, pools[h].draw(rng, weights)))
    short -= 1
  return sorted(out, key=lambda hp: hp[0])
