"""Top-down picture of one house with one episode (matplotlib, Agg backend)."""

from __future__ import annotations

import json
import os
import textwrap

import numpy as np

from cccjax.data.synthetic.lexicon import ROOM_TYPES


def render_example(world_dir: str, png_path: str, path_id: int | None = None) -> dict:
  """Draws the house of a train episode (default: the first one that climbs stairs, else the first).

  One panel per floor: room outlines, viewpoints coloured by room type, edges, the path as arrows
  with start and goal marked, and the episode's first instruction as the caption.
  """
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  with open(os.path.join(world_dir, "annotations", "R2R_train.json")) as f:
    items = json.load(f)
  with open(os.path.join(world_dir, "scenes.json")) as f:
    scenes = json.load(f)
  if path_id is None:
    climbing = [it for it in items if scenes[it["scan"]]["floors"] > 1 and _floors_of(
        scenes[it["scan"]], it["path"]) > 1]
    item = (climbing or items)[0]
  else:
    item = next(it for it in items if it["path_id"] == path_id)
  scan = item["scan"]
  scene = scenes[scan]
  with open(os.path.join(world_dir, "connectivity", f"{scan}_connectivity.json")) as f:
    recs = json.load(f)
  pos = np.array([[r["pose"][3], r["pose"][7], r["pose"][11]] for r in recs])
  index = {r["image_id"]: i for i, r in enumerate(recs)}
  vps = scene["viewpoints"]
  rooms = scene["rooms"]
  n_floors = scene["floors"]
  cmap = plt.get_cmap("tab20")
  colour = {t: cmap(k % 20) for k, t in enumerate(ROOM_TYPES)}

  fig, axes = plt.subplots(1, n_floors, figsize=(6.5 * n_floors, 7.2), squeeze=False)
  path = [index[v] for v in item["path"]]
  for f, ax in enumerate(axes[0]):
    for room in rooms:
      if room["floor"] != f:
        continue
      x0, y0, x1, y1 = room["rect"]
      ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=True, alpha=0.12,
                                 color=colour[room["type"]], lw=0))
      ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="0.35", lw=1.2))
      ax.text((x0 + x1) / 2, y1 - 0.25, room["type"], ha="center", va="top", fontsize=7,
              color="0.3")
    on = [i for i, v in enumerate(vps) if v["floor"] == f and v["included"]]
    on_set = set(on)
    for i in on:
      for j in np.flatnonzero(recs[i]["unobstructed"]):
        if j > i and (j in on_set or vps[j]["kind"] in ("stair", "landing")):
          ax.plot(pos[[i, j], 0], pos[[i, j], 1], color="0.7", lw=0.8, zorder=1)
    for t in sorted({rooms[vps[i]["room"]]["type"] for i in on}):
      pts = [i for i in on if rooms[vps[i]["room"]]["type"] == t and vps[i]["kind"] != "door"]
      if pts:
        ax.scatter(pos[pts, 0], pos[pts, 1], s=28, color=colour[t], edgecolor="k", lw=0.4,
                   zorder=3, label=t)
    doors = [i for i in on if vps[i]["kind"] == "door"]
    if doors:
      ax.scatter(pos[doors, 0], pos[doors, 1], s=22, marker="s", color="white", edgecolor="k",
                 lw=0.6, zorder=3, label="doorway")
    for a, b in zip(path, path[1:]):
      if vps[a]["floor"] == f or vps[b]["floor"] == f:
        ax.annotate("", xy=pos[b, :2], xytext=pos[a, :2], zorder=4,
                    arrowprops=dict(arrowstyle="-|>", color="crimson", lw=2.0))
    if vps[path[0]]["floor"] == f:
      ax.scatter(*pos[path[0], :2], s=160, marker="o", facecolor="none", edgecolor="green",
                 lw=2.5, zorder=5, label="start")
      h = item["heading"]
      ax.annotate("", xy=pos[path[0], :2] + 0.9 * np.array([np.sin(h), np.cos(h)]),
                  xytext=pos[path[0], :2], zorder=5,
                  arrowprops=dict(arrowstyle="->", color="green", lw=1.5))
    if vps[path[-1]]["floor"] == f:
      ax.scatter(*pos[path[-1], :2], s=220, marker="*", color="gold", edgecolor="k", zorder=5,
                 label="goal")
    ax.set_aspect("equal")
    ax.set_title(f"{scan}, floor {f}" + (f" (z = {scene['floor_z'][f]:.1f} m)" if n_floors > 1
                                         else ""))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=7, frameon=False)
  caption = textwrap.fill(f"path {item['path_id']} ({len(path)} viewpoints, {item['distance']} m): "
                          f"\"{item['instructions'][0]}\"", width=95 * n_floors)
  fig.text(0.02, 0.01, caption, fontsize=9, va="bottom", ha="left")
  fig.tight_layout(rect=(0, 0.1, 1, 1))
  os.makedirs(os.path.dirname(os.path.abspath(png_path)), exist_ok=True)
  fig.savefig(png_path, dpi=110, metadata={"Software": None})
  plt.close(fig)
  return dict(scan=scan, path_id=item["path_id"], instruction=item["instructions"][0])


def _floors_of(scene: dict, path: list[str]) -> int:
  by_id = {v["id"]: v for v in scene["viewpoints"]}
  return len({by_id[v]["floor"] for v in path})
