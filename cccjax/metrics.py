"""Navigation metrics (REFERENCE D1) from rollouts, and the official R2R trajectory-file format.

`navigation_metrics` is one pure function of padded arrays that computes every per-episode metric
inside jit (NE, SR, OSR, TL, SPL, steps, nDTW, SDTW, CLS). The file scorer validates a trajectory
file, turns it into the same arrays and calls the same function, so in-jit scoring during training
and offline scoring of a submitted file cannot drift apart.

All distances d(a, b) are graph shortest-path metres from the `dist` table (Dijkstra / Floyd on
3-D edge lengths, REFERENCE C5), never the JSON `distance` field.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from cccjax.constants import SUCCESS_RADIUS
from cccjax.data.graphs import GraphError, GraphIndex
from cccjax.data.jsonio import read_json, write_json
from cccjax.data.r2r import Episodes

# SPL's denominator floor (EnvDrop eval.py): a zero-length start == goal episode scores 0/0.01.
_SPL_FLOOR = 0.01
# Trajectory files are padded to a multiple of this many entries, so files whose longest
# trajectory differs a little share one compile.
_PAD_MULTIPLE = 16

SUMMARY_KEYS = ("ne", "sr", "osr", "spl", "tl", "ndtw", "sdtw", "cls", "n")


class MetricsError(ValueError):
  """A trajectory file that is missing, malformed, or does not fit the split and the graphs."""


# ----------------------------------------------------------------------------------------------
# In-jit metrics.


def _dtw(cost: jax.Array, keep: jax.Array, ref_len: jax.Array) -> jax.Array:
  """DTW(Q, R[:ref_len]) of Ilharco et al. 2019 with Q = the rows of `cost` where `keep`.

  cost: (T1, P) d(q_i, r_j) for every trajectory entry and every padded reference slot.
  keep: (T1,) bool, the entries that form Q. A dropped row leaves the DP row unchanged, which is
  the same as deleting that entry from Q, so no compaction is needed under static shapes.
  Returns the DP table read at (|Q|, ref_len).
  """
  P = cost.shape[1]
  inf = jnp.array(jnp.inf, cost.dtype)
  row0 = jnp.full((P + 1,), inf).at[0].set(0.0)  # dtw[0, 0] = 0, dtw[0, j > 0] = inf

  def next_row(prev, inputs):
    c, k = inputs  # (P,), ()
    # dtw[i, j] = c_j + min(dtw[i-1, j], dtw[i-1, j-1], dtw[i, j-1]); the first two are known.
    up_or_diag = jnp.minimum(prev[1:], prev[:-1])

    def next_col(left, x):
      a, cj = x
      v = cj + jnp.minimum(a, left)
      return v, v

    _, row = lax.scan(next_col, inf, (up_or_diag, c))  # dtw[i, 0] = inf
    row = jnp.concatenate([inf[None], row])
    return jnp.where(k, row, prev), None

  last, _ = lax.scan(next_row, row0, (cost, keep))
  return last[ref_len]


def _episode_metrics(dist: jax.Array, scan: jax.Array, nodes: jax.Array, valid: jax.Array,
                     start: jax.Array, goal: jax.Array, gt_path: jax.Array,
                     gt_len: jax.Array) -> dict[str, jax.Array]:
  """Metrics of one episode; `navigation_metrics` vmaps it over the batch."""
  N = dist.shape[-1]
  T1 = nodes.shape[0]
  P = gt_path.shape[0]
  radius = jnp.float32(SUCCESS_RADIUS)
  inf = jnp.float32(jnp.inf)
  # Clamp before gathering so padding never reads out of range; masks decide what counts.
  nodes = jnp.clip(nodes, 0, N - 1)
  gt_path = jnp.clip(gt_path, 0, N - 1)

  def d(a, b):
    return dist[scan, a, b]

  # `valid` is a prefix (the rollout contract); entry 0, the start, always counts.
  length = jnp.maximum(jnp.sum(valid.astype(jnp.int32)), 1)
  on = jnp.arange(T1) < length
  ref_len = jnp.clip(gt_len, 1, P)
  ref_on = jnp.arange(P) < ref_len

  to_goal = d(nodes, goal)  # (T1,)
  ne = to_goal[length - 1]
  success = (ne < radius).astype(jnp.float32)
  oracle_success = (jnp.min(jnp.where(on, to_goal, inf)) < radius).astype(jnp.float32)

  # Repeated nodes (turns in place) add d(v, v) = 0, so TL is also PL(Q) of the de-duplicated Q.
  tl = jnp.sum(jnp.where(on[1:], d(nodes[:-1], nodes[1:]), 0.0))
  shortest = d(start, goal)
  spl = success * shortest / jnp.maximum(jnp.maximum(shortest, tl), _SPL_FLOOR)

  cost = dist[scan, nodes[:, None], gt_path[None, :]]  # (T1, P) d(q_i, r_j)

  # nDTW. Choice: Q drops consecutive duplicates, a turn in place is not a new position.
  prev = jnp.concatenate([nodes[:1], nodes[:-1]])
  keep = on & ((jnp.arange(T1) == 0) | (nodes != prev))
  dtw = _dtw(cost, keep, ref_len)
  ndtw = jnp.exp(-dtw / (ref_len.astype(jnp.float32) * radius))

  # CLS (Jain et al. 2019): path coverage times length score.
  ref_pl = jnp.sum(jnp.where(ref_on[1:], d(gt_path[:-1], gt_path[1:]), 0.0))
  to_traj = jnp.min(jnp.where(on[:, None], cost, inf), axis=0)  # (P,) d(r_j, Q)
  pc = jnp.sum(jnp.where(ref_on, jnp.exp(-to_traj / radius), 0.0)) / ref_len
  epl = pc * ref_pl
  denom = epl + jnp.abs(epl - tl)
  ls = jnp.where(denom > 0, epl / jnp.where(denom > 0, denom, 1.0), 1.0)  # 0/0 -> 1 by choice

  return dict(ne=ne, success=success, oracle_success=oracle_success, tl=tl, spl=spl,
              steps=length - 1, ndtw=ndtw, sdtw=success * ndtw, cls=pc * ls)


def navigation_metrics(dist: jax.Array, scan: jax.Array, nodes: jax.Array, valid: jax.Array,
                       start: jax.Array, goal: jax.Array, gt_path: jax.Array,
                       gt_len: jax.Array) -> dict[str, jax.Array]:
  """Per-episode navigation metrics; pure jnp with static shapes (jit it, or call it inside jit).

  dist: (S, N, N) float32 shortest-path metres (inf unreachable).
  scan, start, goal, gt_len: (B,) int32; gt_path: (B, P) int32 padded with its last node.
  nodes: (B, T+1) int32 visited nodes, entry 0 = start, constant after the episode ends.
  valid: (B, T+1) bool, a prefix mask of the entries on the trajectory.
  Returns (B,) arrays: ne, success, oracle_success, tl, spl, ndtw, sdtw, cls (float32) and
  steps (int32: valid entries - 1, turns in place included, as EnvDrop counts).
  """
  dist = jnp.asarray(dist, jnp.float32)
  per = jax.vmap(_episode_metrics, in_axes=(None, 0, 0, 0, 0, 0, 0, 0))
  return per(dist, jnp.asarray(scan, jnp.int32), jnp.asarray(nodes, jnp.int32),
             jnp.asarray(valid, bool), jnp.asarray(start, jnp.int32),
             jnp.asarray(goal, jnp.int32), jnp.asarray(gt_path, jnp.int32),
             jnp.asarray(gt_len, jnp.int32))


def summarize(per_episode: Mapping[str, Any], mask: Any = None) -> dict[str, float]:
  """Split-level means as Python numbers (rates as fractions); `mask` drops padded episodes."""
  ne = np.asarray(per_episode["ne"], np.float64)
  keep = np.ones(ne.shape, bool) if mask is None else np.asarray(mask, bool)
  n = int(keep.sum())
  if n == 0:
    raise ValueError("summarize: no episodes to average")

  def mean(key):
    return float(np.asarray(per_episode[key], np.float64)[keep].mean())

  return dict(ne=mean("ne"), sr=mean("success"), osr=mean("oracle_success"), spl=mean("spl"),
              tl=mean("tl"), ndtw=mean("ndtw"), sdtw=mean("sdtw"), cls=mean("cls"), n=n,
              steps=mean("steps"))


# ----------------------------------------------------------------------------------------------
# Trajectory files: [{"instr_id": "<path_id>_<k>", "trajectory": [[vp, heading, elev], ...]}].


def trajectories_from_rollout(index: GraphIndex, scan: Any, nodes: Any, valid: Any,
                              heading: Any = None, elevation: Any = None) -> list[list[list]]:
  """Rollout arrays -> trajectories of [viewpoint, heading, elevation] (valid entries only).

  heading, elevation: optional (B, T+1) radians; 0.0 where not given.
  """
  scan, nodes, valid = np.asarray(scan), np.asarray(nodes), np.asarray(valid, bool)
  out = []
  for b in range(nodes.shape[0]):
    length = max(int(valid[b].sum()), 1)
    vps = index.viewpoints[int(scan[b])]
    out.append([[vps[int(nodes[b, t])],
                 0.0 if heading is None else float(np.asarray(heading)[b, t]),
                 0.0 if elevation is None else float(np.asarray(elevation)[b, t])]
                for t in range(length)])
  return out


def write_trajectories(path: str, instr_ids: Sequence[str],
                       trajectories: Sequence[Sequence[Sequence[Any]]],
                       check: Callable[[str], Any] | None = None) -> None:
  """Writes the official evaluator's JSON (atomically: a crash never leaves half a file);
  `check(tmp_path)`, when given, validates the written file before it takes `path`'s place."""
  if len(instr_ids) != len(trajectories):
    raise ValueError(f"{path}: {len(instr_ids)} instr_ids but {len(trajectories)} trajectories")
  records = [dict(instr_id=str(i), trajectory=[[str(v), float(h), float(e)] for v, h, e in traj])
             for i, traj in zip(instr_ids, trajectories)]
  write_json(path, records, check)


def _is_number(x: Any) -> bool:
  return isinstance(x, (int, float)) and not isinstance(x, bool)


def _read_records(path: str) -> list:
  records = read_json(path, MetricsError, "trajectory file missing")
  if not isinstance(records, list):
    raise MetricsError(f"{path}: expected a JSON list of {{instr_id, trajectory}} records,"
                       f" got {type(records).__name__}")
  return records


def _record_nodes(path: str, i: int, rec: Any, row_of: Mapping[str, int], seen: set,
                  episodes: Episodes, index: GraphIndex,
                  neighbours: Callable[[int, int], frozenset]) -> tuple[int, list[int]]:
  """Validates one record; returns (episode row, node indices)."""
  if not isinstance(rec, dict):
    raise MetricsError(f"{path}: record {i}: not an object")
  iid = rec.get("instr_id", "?")

  def fail(field, why):
    raise MetricsError(f"{path}: record {i} (instr_id {iid!r}), field {field!r}: {why}")

  for field in ("instr_id", "trajectory"):
    if field not in rec:
      fail(field, "missing")
  if not isinstance(iid, str):
    fail("instr_id", f"expected a string like '<path_id>_<k>', got {iid!r}")
  if iid not in row_of:
    fail("instr_id", "unknown instr_id: not an episode of the split")
  if iid in seen:
    fail("instr_id", "duplicate instr_id: a second trajectory for the same episode")
  seen.add(iid)
  e = row_of[iid]
  s = int(episodes.scan[e])
  scan = index.scans[s]
  traj = rec["trajectory"]
  if not isinstance(traj, list) or not traj:
    fail("trajectory", "expected a non-empty list of [viewpoint, heading, elevation]")
  nodes = []
  for t, entry in enumerate(traj):
    if not isinstance(entry, (list, tuple)) or len(entry) != 3:
      fail(f"trajectory[{t}]", f"expected [viewpoint, heading, elevation], got {entry!r}")
    vp, heading, elevation = entry
    if not isinstance(vp, str):
      fail(f"trajectory[{t}][0] (viewpoint)", f"expected a viewpoint id string, got {vp!r}")
    try:
      n = index.node_id(scan, vp)
    except GraphError as err:
      n, why = None, str(err)
    if n is None:
      fail(f"trajectory[{t}][0] (viewpoint)", why)
    for name, k, x in (("heading", 1, heading), ("elevation", 2, elevation)):
      if not _is_number(x) or not math.isfinite(x):
        fail(f"trajectory[{t}][{k}] ({name})", f"not a finite number: {x!r}")
    if t == 0 and n != int(episodes.start[e]):
      fail("trajectory[0][0] (viewpoint)",
           f"the trajectory starts at {vp!r}, not at the episode's start"
           f" {index.viewpoint(s, int(episodes.start[e]))!r}")
    if t > 0 and n != nodes[-1] and n not in neighbours(s, nodes[-1]):
      fail(f"trajectory[{t}][0] (viewpoint)",
           f"move {index.viewpoint(s, nodes[-1])!r} -> {vp!r} is not an edge of the navigation"
           f" graph of scan {scan!r} (consecutive entries must be one viewpoint or neighbours)")
    nodes.append(n)
  return e, nodes


def check_trajectory_file(path: str, episodes: Episodes, index: GraphIndex, *, nbr: np.ndarray,
                          nbr_mask: np.ndarray) -> dict[int, list[int]]:
  """Validates a trajectory file against a split (goals not needed: the R2R test server's
  format check): one record per instr_id of the split, each a chain of graph edges (or stays)
  from the episode's start. nbr, nbr_mask: (S, N, K) adjacency. -> episode row -> node indices."""
  records = _read_records(path)
  row_of = {iid: e for e, iid in enumerate(episodes.instr_ids)}
  nbr, nbr_mask = np.asarray(nbr), np.asarray(nbr_mask)
  cache: dict[tuple[int, int], frozenset] = {}

  def neighbours(s: int, n: int) -> frozenset:
    if (s, n) not in cache:
      cache[(s, n)] = frozenset(int(j) for j in nbr[s, n][nbr_mask[s, n]])
    return cache[(s, n)]

  seen: set = set()
  found: dict[int, list[int]] = {}
  for i, rec in enumerate(records):
    e, nodes = _record_nodes(path, i, rec, row_of, seen, episodes, index, neighbours)
    found[e] = nodes
  missing = [iid for iid in episodes.instr_ids if iid not in seen]
  if missing:
    raise MetricsError(f"{path}: {len(missing)} instr_id(s) of the split have no trajectory"
                       f" (all are required), e.g. {missing[:5]}")
  return found


def score_trajectory_file(path: str, episodes: Episodes, index: GraphIndex, dist_np: np.ndarray,
                          *, nbr: np.ndarray, nbr_mask: np.ndarray
                          ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
  """Validates (`check_trajectory_file`) and scores a trajectory file against a split with the
  jitted metrics. dist_np: (S, N, N) graph distances. Returns (per-episode numpy arrays in
  `episodes` order, summary)."""
  found = check_trajectory_file(path, episodes, index, nbr=nbr, nbr_mask=nbr_mask)
  E = len(episodes)
  longest = max(len(v) for v in found.values())
  T1 = -(-longest // _PAD_MULTIPLE) * _PAD_MULTIPLE
  nodes = np.zeros((E, T1), np.int32)
  valid = np.zeros((E, T1), bool)
  for e, seq in found.items():
    nodes[e, :len(seq)] = seq
    nodes[e, len(seq):] = seq[-1]  # the rollout convention: the node stays after the stop
    valid[e, :len(seq)] = True
  # The same function as in training, so file scores and in-jit scores cannot disagree.
  per = jax.jit(navigation_metrics)(
      dist_np, episodes.scan, nodes, valid, episodes.start, episodes.goal, episodes.path,
      episodes.path_len)
  per = {k: np.asarray(v) for k, v in per.items()}
  return per, summarize(per)
