"""R2R split files -> episodes as arrays; the sampler of unlabeled paths.

An episode is one (path, instruction) pair: instr_id "<path_id>_<k>". Goals, teacher actions and
SPL always use graph distances, never the JSON's `distance` field (8 val_unseen paths are not
shortest paths in the current graphs).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from typing import Mapping, NamedTuple, Sequence

import numpy as np

from cccjax.constants import MAX_INSTR_LEN, PAD
from cccjax.data.graphs import GraphError, GraphIndex
from cccjax.data.jsonio import read_json
from cccjax.data.vocab import Vocab, split_sentence



class Batch(NamedTuple):
  """A batch of episodes as the simulator and the agents take it (`Episodes.take`): numpy on the
  host, device arrays inside jit. The fields in name order, as a dict's pytree had them."""
  goal: np.ndarray  # (B,) int32
  heading: np.ndarray  # (B,) float32 start heading, radians
  path: np.ndarray  # (B, P) int32 ground-truth path, padded with its last node
  path_len: np.ndarray  # (B,) int32 viewpoints on the path
  scan: np.ndarray  # (B,) int32
  start: np.ndarray  # (B,) int32
  tokens: np.ndarray  # (B, L) int32 [BOS] words [EOS] PAD...


class EpisodeError(ValueError):
  """A split file that is missing or malformed, or names something the graphs do not have."""


@dataclasses.dataclass(frozen=True)
class Episodes:
  """Host-side episodes of one split (numpy; batches go to device through `take`)."""
  instr_ids: tuple[str, ...]  # "<path_id>_<k>"
  scan: np.ndarray  # (E,) int32 scan index in the GraphIndex
  start: np.ndarray  # (E,) int32
  heading: np.ndarray  # (E,) float32 start heading, radians
  goal: np.ndarray  # (E,) int32 (== start where the split has no goals)
  path: np.ndarray  # (E, P) int32 ground-truth path, padded with its last node
  path_len: np.ndarray  # (E,) int32 viewpoints on the path
  tokens: np.ndarray  # (E, L) int32 [BOS] words [EOS] PAD...
  has_goal: bool = True
  num_truncated: int = 0  # instructions cut to the token limit

  def __len__(self) -> int:
    return len(self.instr_ids)

  def subset(self, idx) -> "Episodes":
    """The episodes at `idx`, as a split of their own."""
    idx = np.asarray(idx)
    return dataclasses.replace(self, instr_ids=tuple(self.instr_ids[i] for i in idx),
                               **self.take(idx)._asdict())

  def take(self, idx) -> Batch:
    """The episodes at `idx` as a batch."""
    idx = np.asarray(idx)
    return Batch(**{f: getattr(self, f)[idx] for f in Batch._fields})


def _fail(path, record, field, why):
  raise EpisodeError(f"{path}: record {record}, field {field!r}: {why}")


def read_split(path: str) -> list[dict]:
  items = read_json(path, EpisodeError, "split file missing")
  if not isinstance(items, list):
    raise EpisodeError(f"{path}: expected a JSON list of path records")
  return items


def load_episodes(path: str, index: GraphIndex, vocab: Vocab, max_len: int = MAX_INSTR_LEN,
                  max_path: int = 7) -> Episodes:
  """Reads `R2R_<split>.json`; every viewpoint must be an included viewpoint of its scan."""
  return episodes_from_items(read_split(path), path, index, vocab, max_len, max_path)


def episodes_from_items(items: Sequence, path: str, index: GraphIndex, vocab: Vocab,
                        max_len: int = MAX_INSTR_LEN, max_path: int = 7) -> Episodes:
  """Validates R2R path records (errors name `path`, the record and the field) and encodes them."""
  rows = []
  num_truncated = 0
  has_goal = None
  for i, item in enumerate(items):
    rec = f"{i} (path_id {item.get('path_id', '?')})" if isinstance(item, dict) else str(i)
    if not isinstance(item, dict):
      _fail(path, rec, "<record>", "not an object")
    for field in ("scan", "path", "path_id", "heading", "instructions"):
      if field not in item:
        _fail(path, rec, field, "missing")
    where = f"{path}: record {rec}: "
    try:
      s = index.scan_id(item["scan"], where)
      nodes = [index.node_id(item["scan"], v, where) for v in item["path"]]
    except GraphError as e:
      raise EpisodeError(str(e)) from None
    if not nodes:
      _fail(path, rec, "path", "empty")
    if len(nodes) > max_path:
      _fail(path, rec, "path", f"{len(nodes)} viewpoints, more than max_path={max_path}")
    if has_goal is None:
      has_goal = len(nodes) > 1
    heading = item["heading"]
    if not isinstance(heading, (int, float)) or not math.isfinite(heading):
      _fail(path, rec, "heading", f"not a finite number: {heading!r}")
    instrs = item["instructions"]
    if not isinstance(instrs, list) or not instrs:
      _fail(path, rec, "instructions", "expected a non-empty list of strings")
    for k, text in enumerate(instrs):
      if not isinstance(text, str) or not split_sentence(text):
        _fail(path, rec, f"instructions[{k}]", "empty instruction")
      tokens, cut = vocab.encode(text, max_len)
      num_truncated += cut
      rows.append((f"{item['path_id']}_{k}", s, nodes, float(heading), tokens))
  if not rows:
    raise EpisodeError(f"{path}: no episodes")
  if num_truncated:
    warnings.warn(f"{path}: {num_truncated} instruction(s) longer than {max_len} tokens were cut")
  P = max_path  # fixed, so every split batches to the same shapes
  padded = np.array([r[2] + [r[2][-1]] * (P - len(r[2])) for r in rows], np.int32)
  return Episodes(
      instr_ids=tuple(r[0] for r in rows), scan=np.array([r[1] for r in rows], np.int32),
      start=padded[:, 0].copy(), heading=np.array([r[3] for r in rows], np.float32),
      goal=np.array([r[2][-1] for r in rows], np.int32), path=padded,
      path_len=np.array([len(r[2]) for r in rows], np.int32),
      tokens=np.stack([r[4] for r in rows]), has_goal=bool(has_goal),
      num_truncated=num_truncated)


def shortest_path(arrays: Mapping[str, np.ndarray], s: int, i: int, j: int) -> list[int]:
  """Node sequence i -> j following the teacher's next hops."""
  K = arrays["nbr"].shape[-1]
  out = [i]
  while out[-1] != j:
    hop = arrays["next_hop"][s, out[-1], j]
    if hop == K:
      raise GraphError(f"no path from node {i} to node {j} in scan index {s}")
    out.append(int(arrays["nbr"][s, out[-1], hop]))
  return out


def hop_counts(arrays: Mapping[str, np.ndarray], s: int) -> np.ndarray:
  """(N, N) number of edges on the teacher's shortest path; -1 where unreachable or padding."""
  nbr, nh = arrays["nbr"][s], arrays["next_hop"][s]
  N, K = nbr.shape
  goal = np.broadcast_to(np.arange(N)[None, :], (N, N))
  cur = np.broadcast_to(np.arange(N)[:, None], (N, N)).copy()
  hops = np.zeros((N, N), np.int32)
  alive = np.isfinite(arrays["dist"][s]) & (cur != goal)
  for _ in range(N):
    if not alive.any():
      break
    slot = nh[cur, goal]
    nxt = nbr[cur, np.minimum(slot, K - 1)]
    cur = np.where(alive, nxt, cur)
    hops += alive
    alive &= cur != goal
  hops[~np.isfinite(arrays["dist"][s])] = -1
  return hops


def sample_paths(arrays: Mapping[str, np.ndarray], index: GraphIndex, scans: Sequence[str],
                 num: int, seed: int, min_edges: int = 4, max_edges: int = 6,
                 min_dist: float = 5.0, max_len: int = MAX_INSTR_LEN) -> Episodes:
  """Unlabeled paths for the cycle loss (R2R protocol): shortest paths of `min_edges`-`max_edges`
  edges and at least `min_dist` metres between viewpoints of the given scans, drawn uniformly
  over all such pairs without replacement (with replacement only if `num` exceeds them)."""
  pairs, longest = [], 0
  for scan in sorted(set(scans)):
    s = index.scan_id(scan)
    h = hop_counts(arrays, s)
    ok = (h >= min_edges) & (h <= max_edges) & (arrays["dist"][s] >= min_dist)
    i, j = np.nonzero(ok)
    pairs.append(np.stack([np.full_like(i, s), i, j], -1))
    longest = max(longest, int(h[arrays["dist"][s] >= min_dist].max(initial=0)))
  pairs = np.concatenate(pairs)
  if len(pairs) == 0:
    raise EpisodeError(f"no viewpoint pairs with {min_edges}-{max_edges} edges and >= {min_dist} m"
                       f" in the {len(set(scans))} scans (their longest such shortest path has"
                       f" {longest} edges)")
  rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5A3F]))
  pick = rng.choice(len(pairs), size=num, replace=num > len(pairs))
  chosen = pairs[pick]
  paths = [shortest_path(arrays, int(s), int(i), int(j)) for s, i, j in chosen]
  P = max_edges + 1
  padded = np.array([p + [p[-1]] * (P - len(p)) for p in paths], np.int32)
  heading = rng.uniform(0.0, 2 * math.pi, size=num).astype(np.float32)
  return Episodes(
      instr_ids=tuple(f"aug{k}_0" for k in range(num)), scan=chosen[:, 0].astype(np.int32),
      start=padded[:, 0].copy(), heading=heading, goal=padded[:, -1].copy(), path=padded,
      path_len=np.array([len(p) for p in paths], np.int32),
      tokens=np.full((num, max_len), PAD, np.int32))


def check_path_edges(episodes: Episodes, arrays: Mapping[str, np.ndarray], path: str) -> None:
  """Every consecutive pair of a ground-truth path must be a navigation-graph edge."""
  for k in range(episodes.path.shape[1] - 1):
    u, v = episodes.path[:, k], episodes.path[:, k + 1]
    step = (k + 1 < episodes.path_len)
    nb = arrays["nbr"][episodes.scan, u]
    edge = ((nb == v[:, None]) & arrays["nbr_mask"][episodes.scan, u]).any(-1)
    bad = np.flatnonzero(step & ~edge)
    if len(bad):
      i = int(bad[0])
      raise EpisodeError(f"{path}: record with path_id {episodes.instr_ids[i].rsplit('_', 1)[0]},"
                         f" field 'path[{k + 1}]': not a neighbour of path[{k}] in the"
                         f" navigation graph ({len(bad)} such episode(s))")
