"""Navigation graphs: connectivity JSON -> padded graph tensors (host side, numpy, cached).

Conventions (Matterport3D simulator): position = pose translation, heading = atan2(dx, dy)
(clockwise from +y), elevation = atan2(dz, |dxy|). Edges join included viewpoints whose
`unobstructed` flag is set; their weight is the 3-D Euclidean length.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from typing import Mapping, Sequence

import jax
import numpy as np
from flax import struct

from cccjax.constants import HALF_HFOV, NUM_HEADINGS, VIEW_STEP
from cccjax.data.jsonio import read_json

CACHE_VERSION = 1


class GraphError(ValueError):
  """A connectivity file that is missing or malformed."""


@dataclasses.dataclass(frozen=True)
class ScanGraph:
  """One scan's included viewpoints and edges, before padding."""
  scan: str
  viewpoints: tuple[str, ...]  # included viewpoints, in file order
  pos: np.ndarray  # (n, 3) float64
  neighbours: tuple[tuple[int, ...], ...]  # per viewpoint, neighbour indices in candidate order


def _wrap(a):
  """Wraps angles to [-pi, pi)."""
  return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def direction(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """Absolute heading (clockwise from +y) and elevation of dst seen from src."""
  d = np.asarray(dst, np.float64) - np.asarray(src, np.float64)
  heading = np.arctan2(d[..., 0], d[..., 1]) % (2 * math.pi)
  elevation = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
  return heading, elevation


def assigned_view(heading: np.ndarray, elevation: np.ndarray) -> np.ndarray:
  """The view (0..35) a neighbour is seen in: nearest heading column, then nearest elevation row.

  REFERENCE C7: the minimum of sqrt(rel_h^2 + rel_e^2) over views where it is visible; ties go to
  the lower view index. Column and row separate because rel_h does not depend on the row.
  """
  col_dist = np.abs(_wrap(heading[..., None] - VIEW_STEP * np.arange(NUM_HEADINGS)))
  col = np.argmin(np.round(col_dist, 9), axis=-1)  # rounding makes exact ties go to the lower index
  row_dist = np.abs(elevation[..., None] - VIEW_STEP * (np.arange(3) - 1))
  row = np.argmin(np.round(row_dist, 9), axis=-1)
  return (row * NUM_HEADINGS + col).astype(np.int32)


def candidate_order(heading: np.ndarray, elevation: np.ndarray) -> list[int]:
  """Order of a viewpoint's neighbours in the reference candidate list (REFERENCE C7 step 3).

  Visibility ignores elevation, so every neighbour first appears in the down row (views 0-11):
  scan columns c = 0..11, and within a column add the newly visible neighbours by their angular
  distance to that view's centre (heading c*30 deg, elevation -30 deg).
  """
  # Each neighbour sorts by the first column that sees it, then by its distance there, then
  # by index: the column-by-column scan in one lexsort.
  rel_h = _wrap(heading[None, :] - VIEW_STEP * np.arange(NUM_HEADINGS)[:, None])  # (12, k)
  visible = np.cos(rel_h) >= math.cos(HALF_HFOV) - 1e-12
  ang = np.sqrt(rel_h ** 2 + (elevation + VIEW_STEP)[None, :] ** 2)
  js = np.flatnonzero(visible.any(0))
  first = visible.argmax(0)[js]
  return js[np.lexsort((js, ang[first, js], first))].tolist()


def _fail(path, record, field, why):
  raise GraphError(f"{path}: record {record}, field {field!r}: {why}")


def load_connectivity(path: str) -> ScanGraph:
  """Parses one `<scan>_connectivity.json`, validating every field it uses."""
  scan = os.path.basename(path).replace("_connectivity.json", "")
  records = read_json(path, GraphError, f"no navigation graph for scan {scan!r} (file missing)")
  if not isinstance(records, list) or not records:
    raise GraphError(f"{path}: expected a non-empty JSON list of viewpoint records")
  n_all = len(records)
  for i, r in enumerate(records):
    if not isinstance(r, dict):
      _fail(path, i, "<record>", "not an object")
    for field in ("image_id", "pose", "included", "unobstructed"):
      if field not in r:
        _fail(path, f"{i} ({r.get('image_id', '?')})", field, "missing")
    if len(r["pose"]) != 16 or not all(math.isfinite(float(x)) for x in r["pose"]):
      _fail(path, f"{i} ({r['image_id']})", "pose", "expected 16 finite numbers")
    if len(r["unobstructed"]) != n_all:
      _fail(path, f"{i} ({r['image_id']})", "unobstructed",
            f"length {len(r['unobstructed'])}, expected {n_all}")
  keep = [i for i, r in enumerate(records) if r["included"]]
  local = {g: l for l, g in enumerate(keep)}
  viewpoints = tuple(records[i]["image_id"] for i in keep)
  if len(set(viewpoints)) != len(viewpoints):
    raise GraphError(f"{path}: duplicate image_id among included viewpoints")
  pos = np.array([[records[i]["pose"][3], records[i]["pose"][7], records[i]["pose"][11]]
                  for i in keep], np.float64)
  neighbours = []
  for i in keep:
    nbrs = [local[j] for j, u in enumerate(records[i]["unobstructed"])
            if u and j in local and j != i]
    h, e = direction(pos[local[i]], pos[nbrs]) if nbrs else (np.zeros(0), np.zeros(0))
    neighbours.append(tuple(nbrs[k] for k in candidate_order(h, e)))
  return ScanGraph(scan=scan, viewpoints=viewpoints, pos=pos, neighbours=tuple(neighbours))


@struct.dataclass
class Graphs:
  """Padded graph tensors for S scans, N viewpoints and K neighbour slots (DESIGN.md)."""
  pos: jax.Array  # (S, N, 3) float32 viewpoint positions
  node_mask: jax.Array  # (S, N) bool real viewpoint vs padding
  nbr: jax.Array  # (S, N, K) int32 neighbour index, 0 where padded (read with nbr_mask)
  nbr_mask: jax.Array  # (S, N, K) bool
  nbr_heading: jax.Array  # (S, N, K) float32 absolute heading to the neighbour, [0, 2pi)
  nbr_elevation: jax.Array  # (S, N, K) float32 absolute elevation to the neighbour
  nbr_view: jax.Array  # (S, N, K) int32 view (0..35) the neighbour is seen in
  dist: jax.Array  # (S, N, N) float32 shortest-path metres, inf if unreachable
  next_hop: jax.Array  # (S, N, N) int32 slot of the first move towards the goal; K when there
  feat_row: jax.Array  # (S, N) int32 row in the feature store (0 where padded)

  @property
  def num_slots(self) -> int:
    """K: neighbour slots; the STOP candidate is slot K."""
    return int(self.nbr.shape[-1])


@dataclasses.dataclass(frozen=True)
class GraphIndex:
  """Host-side names for the padded tensors: scan and viewpoint ids <-> indices."""
  scans: tuple[str, ...]
  viewpoints: tuple[tuple[str, ...], ...]

  def __post_init__(self):
    object.__setattr__(self, "_scan_index", {s: i for i, s in enumerate(self.scans)})
    object.__setattr__(self, "_vp_index", [{v: j for j, v in enumerate(vps)}
                                           for vps in self.viewpoints])

  def scan_id(self, scan: str, where: str = "") -> int:
    try:
      return self._scan_index[scan]
    except KeyError:
      raise GraphError(f"{where}scan {scan!r} has no navigation graph") from None

  def node_id(self, scan: str, viewpoint: str, where: str = "") -> int:
    s = self.scan_id(scan, where)
    try:
      return self._vp_index[s][viewpoint]
    except KeyError:
      raise GraphError(f"{where}viewpoint {viewpoint!r} is not an included viewpoint of scan"
                       f" {scan!r}") from None

  def viewpoint(self, s: int, n: int) -> str:
    return self.viewpoints[s][n]


def all_pairs_shortest(pos: np.ndarray, neighbours: Sequence[Sequence[int]]) -> np.ndarray:
  """All-pairs shortest path lengths (Floyd-Warshall, float64); inf where unreachable."""
  n = len(neighbours)
  d = np.full((n, n), np.inf)
  np.fill_diagonal(d, 0.0)
  for i, nbrs in enumerate(neighbours):
    for j in nbrs:
      d[i, j] = np.linalg.norm(pos[i] - pos[j])
  for k in range(n):
    np.minimum(d, d[:, k:k + 1] + d[k:k + 1, :], out=d)
  return d


def pad_graphs(graphs: Sequence[ScanGraph]) -> tuple[dict[str, np.ndarray], GraphIndex]:
  """Builds the padded tensors as numpy arrays (feat_row set to 0; see `with_feature_rows`)."""
  S = len(graphs)
  N = max(len(g.viewpoints) for g in graphs)
  K = max(max((len(nb) for nb in g.neighbours), default=0) for g in graphs)
  K = max(K, 1)
  out = dict(
      pos=np.zeros((S, N, 3), np.float32), node_mask=np.zeros((S, N), bool),
      nbr=np.zeros((S, N, K), np.int32), nbr_mask=np.zeros((S, N, K), bool),
      nbr_heading=np.zeros((S, N, K), np.float32), nbr_elevation=np.zeros((S, N, K), np.float32),
      nbr_view=np.zeros((S, N, K), np.int32), dist=np.full((S, N, N), np.inf, np.float32),
      next_hop=np.full((S, N, N), K, np.int32), feat_row=np.zeros((S, N), np.int32))
  for s, g in enumerate(graphs):
    n = len(g.viewpoints)
    out["pos"][s, :n] = g.pos
    out["node_mask"][s, :n] = True
    d = all_pairs_shortest(g.pos, g.neighbours)
    out["dist"][s, :n, :n] = d
    for i, nbrs in enumerate(g.neighbours):
      if not nbrs:
        continue
      k = len(nbrs)
      nb = np.asarray(nbrs)
      h, e = direction(g.pos[i], g.pos[nb])
      out["nbr"][s, i, :k] = nb
      out["nbr_mask"][s, i, :k] = True
      out["nbr_heading"][s, i, :k] = h
      out["nbr_elevation"][s, i, :k] = e
      out["nbr_view"][s, i, :k] = assigned_view(h, e)
      # Teacher: the neighbour on a shortest path to each goal (argmin of edge + remaining).
      via = np.linalg.norm(g.pos[nb] - g.pos[i], axis=-1)[:, None] + d[nb]  # (k, n)
      hop = np.argmin(via, axis=0).astype(np.int32)
      reachable = np.isfinite(d[i])
      hop[~reachable] = K
      hop[i] = K
      out["next_hop"][s, i, :n] = hop
  return out, GraphIndex(scans=tuple(g.scan for g in graphs),
                         viewpoints=tuple(g.viewpoints for g in graphs))


def _cache_key(files: Sequence[str]) -> str:
  h = hashlib.sha256(f"cccjax-graphs-v{CACHE_VERSION}".encode())
  for f in files:
    h.update(os.path.basename(f).encode())
    with open(f, "rb") as fh:
      h.update(hashlib.sha256(fh.read()).digest())
  return h.hexdigest()[:20]


def connectivity_files(connectivity_dir: str, scans: Sequence[str] | None) -> list[str]:
  if not os.path.isdir(connectivity_dir):
    raise GraphError(f"{connectivity_dir}: connectivity directory does not exist")
  if scans is None:
    scans = sorted(f[:-len("_connectivity.json")] for f in os.listdir(connectivity_dir)
                   if f.endswith("_connectivity.json"))
    if not scans:
      raise GraphError(f"{connectivity_dir}: no *_connectivity.json files")
  files = [os.path.join(connectivity_dir, f"{s}_connectivity.json") for s in scans]
  for s, f in zip(scans, files):
    if not os.path.exists(f):
      raise GraphError(f"{f}: scan {s!r} has no navigation graph (file missing)")
  return files


def load_graphs(connectivity_dir: str, scans: Sequence[str] | None = None,
                cache_dir: str | None = None) -> tuple[dict[str, np.ndarray], GraphIndex]:
  """Loads (and caches) the padded tensors of the given scans (default: every file in the dir).

  The cache key hashes the files' contents, so edited graphs are rebuilt, never served stale.
  """
  files = connectivity_files(connectivity_dir, scans)
  cache_path = None
  if cache_dir is not None:
    cache_path = os.path.join(cache_dir, f"graphs-{_cache_key(files)}.npz")
    if os.path.exists(cache_path):
      try:
        with np.load(cache_path, allow_pickle=False) as z:
          arrays = {k: z[k] for k in z.files if not k.startswith("_")}
          meta = json.loads(str(z["_index"]))
        return arrays, GraphIndex(scans=tuple(meta["scans"]),
                                  viewpoints=tuple(tuple(v) for v in meta["viewpoints"]))
      except (OSError, ValueError, KeyError):
        pass  # a partial or stale cache file is rebuilt below
  arrays, index = pad_graphs([load_connectivity(f) for f in files])
  if cache_path is not None:
    os.makedirs(cache_dir, exist_ok=True)
    tmp = cache_path + f".tmp{os.getpid()}.npz"
    meta = json.dumps(dict(scans=index.scans, viewpoints=index.viewpoints))
    np.savez(tmp, _index=np.array(meta), **arrays)
    os.replace(tmp, cache_path)
  return arrays, index


def feature_row_table(arrays: Mapping[str, np.ndarray], index: GraphIndex,
                      row_of: Mapping[str, int] | None) -> np.ndarray:
  """(S, N) int32 feature-store row of every viewpoint; zeros when `row_of` is None (F = 0).

  Every included viewpoint must have a row: an agent can walk anywhere, so a gap is an error
  here, not a silent zero vector later.
  """
  feat_row = np.zeros_like(arrays["feat_row"])
  if row_of is None:
    return feat_row
  missing = []
  for s, (scan, vps) in enumerate(zip(index.scans, index.viewpoints)):
    for n, vp in enumerate(vps):
      r = row_of.get(f"{scan}/{vp}")
      if r is None:
        missing.append(f"{scan}/{vp}")
      else:
        feat_row[s, n] = r
  if missing:
    raise GraphError(f"feature store has no row for {len(missing)} viewpoint(s) of the graphs,"
                     f" e.g. {missing[:3]}")
  return feat_row


def to_device(arrays: Mapping[str, np.ndarray], feat_row: np.ndarray) -> Graphs:
  fields = dict(arrays, feat_row=feat_row)
  return Graphs(**{k: jax.numpy.asarray(fields[k]) for k in Graphs.__dataclass_fields__})


def with_feature_rows(arrays: Mapping[str, np.ndarray], index: GraphIndex,
                      row_of: Mapping[str, int] | None) -> Graphs:
  """Attaches feature-store rows and moves the tensors to device as a `Graphs` pytree."""
  return to_device(arrays, feature_row_table(arrays, index, row_of))
