"""Statistics of an R2R-layout directory (synthetic or real), and a side-by-side table."""

from __future__ import annotations

import glob
import json
import os
from typing import Any

import numpy as np

from cccjax.constants import SPLITS
from cccjax.data.synthetic.language import tokenize



def _summary(x) -> dict[str, float]:
  x = np.asarray(x, np.float64)
  if not x.size:
    return {}
  return dict(mean=float(x.mean()), std=float(x.std()), min=float(x.min()),
              p50=float(np.median(x)), max=float(x.max()))


def world_stats(root: str) -> dict[str, Any]:
  """Graph, split, vocabulary and instruction statistics of root/{connectivity,annotations,vocab}."""
  out: dict[str, Any] = {}
  files = sorted(glob.glob(os.path.join(root, "connectivity", "*_connectivity.json")))
  n_vp, degrees, lengths, elev = [], [], [], []
  n_edges = 0
  pos_of: dict[tuple[str, str], np.ndarray] = {}
  for f in files:
    scan = os.path.basename(f)[:-len("_connectivity.json")]
    with open(f) as fh:
      recs = json.load(fh)
    inc = np.array([r["included"] for r in recs], bool)
    pos = np.array([[r["pose"][3], r["pose"][7], r["pose"][11]] for r in recs], np.float64)
    unob = np.array([r["unobstructed"] for r in recs], bool) & inc[None] & inc[:, None]
    np.fill_diagonal(unob, False)
    n_vp.append(int(inc.sum()))
    degrees.extend(unob.sum(1)[inc].tolist())
    a, b = np.nonzero(np.triu(unob))
    n_edges += len(a)
    d = pos[b] - pos[a]
    lengths.extend(np.linalg.norm(d, axis=1).tolist())
    elev.extend(np.degrees(np.arctan2(np.abs(d[:, 2]), np.hypot(d[:, 0], d[:, 1]))).tolist())
    for k, r in enumerate(recs):
      pos_of[(scan, r["image_id"])] = pos[k]
  out["houses"] = len(files)
  out["viewpoints"] = int(sum(n_vp))
  out["viewpoints_per_house"] = _summary(n_vp)
  out["edges"] = n_edges
  out["degree"] = _summary(degrees)
  out["edge_length"] = _summary(lengths)
  out["stairs_edge_fraction"] = float(np.mean(np.asarray(elev) > 15)) if elev else 0.0

  splits: dict[str, Any] = {}
  for split in SPLITS:
    p = os.path.join(root, "annotations", f"R2R_{split}.json")
    if not os.path.exists(p):
      continue
    with open(p) as fh:
      items = json.load(fh)
    instr = [s for it in items for s in it["instructions"]]
    plen = [len(it["path"]) for it in items]
    s: dict[str, Any] = dict(
        paths=len(items), instructions=len(instr), scans=len({it["scan"] for it in items}),
        tokens=_summary([len(tokenize(x)) for x in instr]),
        words=_summary([len(x.split()) for x in instr]),
        path_len=dict(sorted((int(k), int(v)) for k, v in
                             zip(*np.unique(plen, return_counts=True)))) if plen else {},
        distance=_summary([it["distance"] for it in items if "distance" in it]))
    # Start-to-goal straight-line distance: how far a goal is from "stop at once".
    sg = [np.linalg.norm(pos_of[(it["scan"], it["path"][-1])] - pos_of[(it["scan"], it["path"][0])])
          for it in items if len(it["path"]) > 1 and (it["scan"], it["path"][0]) in pos_of]
    s["start_goal_euclid"] = _summary(sg)
    splits[split] = s
  out["splits"] = splits
  vocab = os.path.join(root, "vocab", "train_vocab.txt")
  if os.path.exists(vocab):
    with open(vocab) as fh:
      out["vocab"] = sum(1 for line in fh if line.strip())
  return out


def _fmt(x: Any) -> str:
  if x is None:
    return "-"
  if isinstance(x, float):
    return f"{x:.2f}" if abs(x) < 1000 else f"{x:,.0f}"
  if isinstance(x, int):
    return f"{x:,}"
  return str(x)


def _rows(st: dict[str, Any]) -> list[tuple[str, str]]:
  def g(*keys):
    cur: Any = st
    for k in keys:
      if not isinstance(cur, dict) or k not in cur:
        return None
      cur = cur[k]
    return cur

  def dist(*keys, f="{mean:.2f} ({min:.2f}-{max:.2f})"):
    d = g(*keys)
    return f.format(**d) if d else "-"

  rows = [("houses (scans)", _fmt(g("houses"))), ("viewpoints (included)", _fmt(g("viewpoints"))),
          ("viewpoints per house mean (min-max)", dist("viewpoints_per_house", f="{mean:.1f} ({min:.0f}-{max:.0f})")),
          ("edges (undirected)", _fmt(g("edges"))),
          ("degree mean (min-max)", dist("degree", f="{mean:.2f} ({min:.0f}-{max:.0f})")),
          ("edge length m mean (min-max)", dist("edge_length")),
          ("stairs edges (|elev| > 15 deg)", f"{100 * st.get('stairs_edge_fraction', 0):.1f}%"),
          ("vocabulary (train_vocab.txt lines)", _fmt(g("vocab")))]
  for split in SPLITS:
    rows.append((f"{split}: paths / instructions / scans",
                 "-" if g("splits", split) is None else
                 f"{g('splits', split, 'paths'):,} / {g('splits', split, 'instructions'):,} / "
                 f"{g('splits', split, 'scans')}"))
  rows += [
      ("train instr. tokens mean (min-max)", dist("splits", "train", "tokens", f="{mean:.1f} ({min:.0f}-{max:.0f})")),
      ("train instr. words mean", dist("splits", "train", "words", f="{mean:.1f}")),
      ("train path viewpoints 4/5/6/7",
       "/".join(str(g("splits", "train", "path_len").get(k, 0)) for k in (4, 5, 6, 7))
       if g("splits", "train", "path_len") is not None else "-"),
      ("train distance m mean (min-max)", dist("splits", "train", "distance")),
      ("train distance m std", dist("splits", "train", "distance", f="{std:.2f}")),
      ("val_unseen distance m mean (min-max)", dist("splits", "val_unseen", "distance")),
      ("train start-goal straight line m mean (min)", dist("splits", "train", "start_goal_euclid",
                                                         f="{mean:.2f} ({min:.2f})")),
  ]
  return rows


def table(columns: dict[str, dict[str, Any] | None], notes: list[str] | None = None) -> str:
  """A text table: one row per statistic, one column per named stats dict (None: skipped)."""
  names = list(columns)
  built = {n: dict(_rows(s)) if s is not None else None for n, s in columns.items()}
  labels = [label for label, _ in _rows(next(s for s in columns.values() if s is not None))]
  widths = [max(len(x) for x in labels + ["statistic"])]
  for n in names:
    vals = [built[n][lb] if built[n] is not None else "(absent)" for lb in labels]
    widths.append(max(len(x) for x in vals + [n]))
  lines = ["  ".join(x.ljust(w) for x, w in zip(["statistic"] + names, widths)),
           "  ".join("-" * w for w in widths)]
  for lb in labels:
    vals = [built[n][lb] if built[n] is not None else "(absent)" for n in names]
    lines.append("  ".join(x.ljust(w) for x, w in zip([lb] + vals, widths)))
  for note in notes or []:
    lines.append(note)
  return "\n".join(lines)
