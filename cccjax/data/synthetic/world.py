"""Builds a whole synthetic world and writes it in the R2R layout (see the package docstring)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
from typing import Any, Mapping

import numpy as np

from cccjax.data.dataset import UNLABELED_SCANS
from cccjax.data.features import write_store
from cccjax.data.synthetic import stats as stats_mod
from cccjax.constants import SPLITS
from cccjax.data.synthetic.config import GENERATOR_VERSION, WorldConfig, world_config
from cccjax.data.synthetic.episodes import Episode, PathPool, check_pools, path_length, sample_split
from cccjax.data.synthetic.houses import House, build_house
from cccjax.data.synthetic.language import Describer, Mention, build_vocab
from cccjax.data.synthetic.render import Rendered, appearance_codes, landmark_views, render_house

# House groups: (name, config field, scan id prefix). val_seen reuses the train houses; the
# unlabeled ones hold no split (appended last: the other groups' streams and bytes stay as they were).
GROUPS = (("train", "train_houses", "syntr"), ("val_unseen", "val_unseen_houses", "synvu"),
          ("test", "test_houses", "synte"), ("unlabeled", "unlabeled_houses", "synun"))
# Independent random streams, so changing one part (say the grammar) leaves the others' bytes alone.
STREAM_HOUSE, STREAM_PATHS, STREAM_RENDER, STREAM_LANG, STREAM_IDS = range(1, 6)
MANIFEST = "world.json"
OWN_FILES = ("connectivity", "annotations", "vocab", "features", "landmarks.json", "scenes.json")


@dataclasses.dataclass
class GeneratedWorld:
  cfg: WorldConfig
  seed: int
  houses: dict[str, list[House]]  # group -> houses
  rendered: dict[str, list[Rendered]]
  episodes: list[tuple[int, Episode, list[str], list[list[Mention]]]]  # path_id, episode, texts, mentions


def _check_seed(seed: Any) -> int:
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ValueError(f"synthetic world setting seed={seed!r}: must be a non-negative integer")
  return int(seed)


def build_world(cfg: WorldConfig, seed: int) -> GeneratedWorld:
  """Everything in memory; settings that cannot work fail here, before any file is written."""
  houses: dict[str, list[House]] = {}
  probs = np.asarray(cfg.floor_probs, np.float64)
  for g, (group, field, prefix) in enumerate(GROUPS):
    houses[group] = []
    for i in range(getattr(cfg, field)):
      rng = np.random.default_rng([seed, STREAM_HOUSE, g, i])
      n_floors = int(rng.choice(len(probs), p=probs / probs.sum())) + 1
      if group == "train" and i == 0 and len(probs) > 1 and probs[1:].sum() > 0:
        n_floors = max(n_floors, 2)  # every world has stairs to learn from
      area = float(rng.uniform(*cfg.floor_area))
      houses[group].append(build_house(rng, f"{prefix}{i:02d}", seed, n_floors, area))

  # Paths first: impossible length settings fail before the expensive rendering.
  pools = {group: [PathPool(h, cfg) for h in hs] for group, hs in houses.items()
           if group != "unlabeled"}
  for group in pools:
    check_pools(pools[group], cfg, group)
  raw: list[Episode] = []
  for k, split in enumerate(SPLITS):
    group = "train" if split == "val_seen" else split
    rng = np.random.default_rng([seed, STREAM_PATHS, k])
    for h, path in sample_split(rng, pools[group], cfg.splits[split], cfg, split):
      heading = round(float(rng.uniform(0.0, 2 * math.pi)), 3) % round(2 * math.pi, 3)
      dist = round(path_length(houses[group][h], path), 2)
      raw.append(Episode(split, h, path, heading, dist))

  codes = appearance_codes(cfg.feature_dim)
  rendered = {group: [render_house(h, codes, np.random.default_rng([seed, STREAM_RENDER, g, i]))
                      for i, h in enumerate(hs)]
              for g, (group, hs) in enumerate(houses.items())}

  ids = np.random.default_rng([seed, STREAM_IDS]).permutation(len(raw)) + 1
  episodes = []
  describers: dict[tuple[str, int], Describer] = {}
  for n, ep in enumerate(raw):
    group = "train" if ep.split == "val_seen" else ep.split
    key = (group, ep.house)
    if key not in describers:
      describers[key] = Describer(houses[group][ep.house], rendered[group][ep.house])
    d = describers[key]
    rng = np.random.default_rng([seed, STREAM_LANG, n])
    events = d.events(ep.path, ep.heading)
    texts: list[str] = []
    mentions: list[list[Mention]] = []
    for _ in range(cfg.instructions_per_path):
      for _try in range(10):  # three different wordings where the grammar allows
        text, ment = d.instruction(events, rng)
        if text not in texts:
          break
      texts.append(text)
      mentions.append(ment)
    episodes.append((int(ids[n]), ep, texts, mentions))
  return GeneratedWorld(cfg, seed, houses, rendered, episodes)


# ---- writing ------------------------------------------------------------------------------------

def _pose(pos: np.ndarray, yaw: float) -> list[float]:
  """Camera-to-world 4x4, row-major: camera x right, y down, z forward (like Matterport's)."""
  s, c = math.sin(yaw), math.cos(yaw)
  rot = np.array([[c, 0.0, s], [-s, 0.0, c], [0.0, -1.0, 0.0]])
  m = np.eye(4)
  m[:3, :3] = rot
  m[:3, 3] = pos
  return [float(round(x, 6)) + 0.0 for x in m.reshape(-1)]


def connectivity_records(house: House) -> list[dict]:
  n = len(house.vps)
  unob = np.zeros((n, n), bool)
  for a, b in house.edges:
    unob[a, b] = unob[b, a] = True
  # visible: same floor and the same room or rooms joined by a doorway (plus every edge).
  rooms_of = [set(house.doors[v.door].rooms) if v.kind == "door" else {v.room} for v in house.vps]
  near_rooms = [set(r) for r in rooms_of]
  for d in house.doors:
    a, b = d.rooms
    for s in near_rooms:
      if a in s or b in s:
        s.update((a, b))
  vis = unob.copy()
  for i in range(n):
    for j in range(n):
      if i != j and house.vps[i].floor == house.vps[j].floor and rooms_of[j] & near_rooms[i]:
        vis[i, j] = vis[j, i] = True
  return [dict(image_id=house.ids[i], pose=_pose(v.pos, house.yaws[i]), included=bool(v.included),
               visible=[bool(x) for x in vis[i]], unobstructed=[bool(x) for x in unob[i]],
               height=house.heights[i])
          for i, v in enumerate(house.vps)]


def _scene_record(house: House) -> dict:
  return dict(
      floors=house.n_floors, floor_z=[round(z, 6) for z in house.floor_z],
      rooms=[dict(floor=r.floor, type=r.type, rect=[round(x, 4) for x in (r.rect.x0, r.rect.y0,
                                                                          r.rect.x1, r.rect.y1)])
             for r in house.rooms],
      doors=[dict(floor=d.floor, rooms=list(d.rooms), axis=d.axis, coord=round(d.coord, 4),
                  centre=round(d.centre, 4), width=round(d.width, 4)) for d in house.doors],
      viewpoints=[dict(id=house.ids[i], room=v.room, kind=v.kind, floor=v.floor,
                       included=v.included) for i, v in enumerate(house.vps)],
      objects=[dict(category=o.category, colour=o.colour, pos=[float(x) for x in o.pos],
                    floor=o.floor, room=o.room) for o in house.objects])


def _write_json(path: str, obj: Any, **kw) -> None:
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "w") as f:
    json.dump(obj, f, **kw)
    f.write("\n")


def write_world(world: GeneratedWorld, out_dir: str, size_name: str) -> dict:
  cfg = world.cfg
  groups = world.houses
  all_houses = [h for hs in groups.values() for h in hs]
  for sub in ("connectivity", "annotations", "vocab"):
    os.makedirs(os.path.join(out_dir, sub), exist_ok=True)
  for h in all_houses:
    _write_json(os.path.join(out_dir, "connectivity", f"{h.scan}_connectivity.json"),
                connectivity_records(h), separators=(",", ":"))
  with open(os.path.join(out_dir, "connectivity", "scans.txt"), "w") as f:
    f.write("".join(f"{s}\n" for s in sorted(h.scan for h in all_houses)))

  by_split: dict[str, list[dict]] = {s: [] for s in SPLITS}
  landmarks: dict[str, dict] = {}
  for pid, ep, texts, mentions in sorted(world.episodes, key=lambda e: e[0]):
    group = "train" if ep.split == "val_seen" else ep.split
    house = world.houses[group][ep.house]
    rend = world.rendered[group][ep.house]
    by_split[ep.split].append(dict(
        distance=ep.distance, scan=house.scan, path_id=pid,
        path=[house.ids[v] for v in ep.path], heading=ep.heading, instructions=texts))
    landmarks[str(pid)] = _landmark_record(house, rend, ep, mentions)
  for split, items in by_split.items():
    _write_json(os.path.join(out_dir, "annotations", f"R2R_{split}.json"), items, indent=2)
  if groups["unlabeled"]:
    with open(os.path.join(out_dir, UNLABELED_SCANS), "w") as f:
      f.write("".join(f"{h.scan}\n" for h in groups["unlabeled"]))
  vocab = build_vocab((t for it in by_split["train"] for t in it["instructions"]),
                      cfg.vocab_min_count)
  with open(os.path.join(out_dir, "vocab", "train_vocab.txt"), "w") as f:
    f.write("".join(f"{w}\n" for w in vocab))
  _write_json(os.path.join(out_dir, "landmarks.json"), landmarks)
  _write_json(os.path.join(out_dir, "scenes.json"),
              {h.scan: _scene_record(h) for h in all_houses}, separators=(",", ":"))

  keys, feats = [], []
  for group, hs in groups.items():
    for h, rend in zip(hs, world.rendered[group]):
      keys.extend(f"{h.scan}/{h.ids[i]}" for i, v in enumerate(h.vps) if v.included)
      feats.append(rend.features)
  features = np.concatenate(feats).astype(np.float16)
  if not np.isfinite(features).all():
    raise RuntimeError("synthetic features overflowed float16")
  write_store(os.path.join(out_dir, "features"), keys, features,
              source=f"cccjax synthetic world {size_name} seed {world.seed} v{GENERATOR_VERSION}")

  counts = dict(houses={g: len(hs) for g, hs in groups.items()},
                viewpoints=int(sum(v.included for h in all_houses for v in h.vps)),
                edges=int(sum(len(h.edges) for h in all_houses)),
                paths={s: len(v) for s, v in by_split.items()},
                instructions={s: sum(len(it["instructions"]) for it in v)
                              for s, v in by_split.items()},
                vocab=len(vocab))
  files = {}  # only what the generator wrote: a picture or notes beside it are not the world
  for entry in OWN_FILES:
    top = os.path.join(out_dir, entry)
    paths = [top] if os.path.isfile(top) else [os.path.join(r, n) for r, _, ns in os.walk(top)
                                              for n in ns]
    for p in paths:
      files[os.path.relpath(p, out_dir).replace(os.sep, "/")] = _sha256(p)
  manifest = dict(generator="cccjax.data.synthetic", version=GENERATOR_VERSION, size=size_name,
                  seed=world.seed, feature_dim=cfg.feature_dim, config=dataclasses.asdict(cfg),
                  counts=counts, files=dict(sorted(files.items())))
  _write_json(os.path.join(out_dir, MANIFEST), manifest, indent=1)  # last: marks the world whole
  return manifest


def _landmark_record(house: House, rend: Rendered, ep: Episode,
                     mentions: list[list[Mention]]) -> dict:
  by_cat: dict[str, set[int]] = {}
  phrases: dict[str, set[str]] = {}
  for ment in mentions:
    for m in ment:
      by_cat.setdefault(m.category, set()).update(m.objects)
      phrases.setdefault(m.category, set()).add(m.phrase)
  named = sorted(by_cat)
  every = sorted({k for objs in by_cat.values() for k in objs})
  return dict(
      scan=house.scan, split=ep.split, named=named,
      instruction_named=[sorted({m.category for m in ment}) for ment in mentions],
      phrases={c: sorted(phrases[c]) for c in named},
      views=[landmark_views(rend, v, every) for v in ep.path],
      views_by_name={c: [landmark_views(rend, v, sorted(by_cat[c])) for v in ep.path]
                     for c in named})


def _sha256(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(1 << 20), b""):
      h.update(chunk)
  return h.hexdigest()


# ---- public entry points ------------------------------------------------------------------------

def generate_world(out_dir: str, size: str | WorldConfig, seed: int,
                   feature_dim: int | None = None,
                   overrides: Mapping[str, Any] | None = None) -> dict:
  """Generates a world into out_dir (replacing its generated files); returns its statistics.

  size: a name in SIZES or a WorldConfig; overrides: WorldConfig fields to change.
  Raises ValueError naming the setting for settings that cannot work.
  """
  cfg = world_config(size, feature_dim, overrides)
  seed = _check_seed(seed)
  t0 = time.perf_counter()
  world = build_world(cfg, seed)
  os.makedirs(out_dir, exist_ok=True)
  for entry in (MANIFEST,) + OWN_FILES:  # no stale scans or splits from an earlier world
    p = os.path.join(out_dir, entry)
    if os.path.isdir(p):
      shutil.rmtree(p)
    elif os.path.exists(p):
      os.remove(p)
  manifest = write_world(world, out_dir, cfg.name)
  stats = stats_mod.world_stats(out_dir)
  stats["counts"] = manifest["counts"]
  stats["seconds"] = round(time.perf_counter() - t0, 2)
  return stats


def cache_dir_name(size: str, seed: int, feature_dim: int | None = None) -> str:
  fd = "" if feature_dim is None else f"-f{feature_dim}"
  return f"{size}-seed{seed}{fd}-v{GENERATOR_VERSION}"


def is_complete(path: str, size: str | None = None, seed: int | None = None,
                cfg: WorldConfig | None = None) -> bool:
  """True when path holds a whole world: manifest present, every file there with its hash (and,
  given `cfg`, generated with exactly those settings: a size's settings may change)."""
  mpath = os.path.join(path, MANIFEST)
  try:
    with open(mpath) as f:
      m = json.load(f)
  except (OSError, ValueError):
    return False
  if m.get("version") != GENERATOR_VERSION or (size is not None and m.get("size") != size) or \
      (seed is not None and m.get("seed") != seed):
    return False
  if cfg is not None and m.get("config") != json.loads(json.dumps(dataclasses.asdict(cfg))):
    return False
  for rel, digest in m.get("files", {}).items():
    p = os.path.join(path, rel)
    if not os.path.isfile(p) or _sha256(p) != digest:
      return False
  return bool(m.get("files"))


def ensure_world(cache_dir: str, size: str, seed: int, feature_dim: int | None = None) -> str:
  """The path of a cached world, generating it first if missing or half-written."""
  cfg = world_config(size, feature_dim)
  seed = _check_seed(seed)
  path = os.path.join(cache_dir, cache_dir_name(cfg.name, seed, feature_dim))
  if is_complete(path, cfg.name, seed, cfg):
    return path
  tmp = f"{path}.tmp-{os.getpid()}"
  shutil.rmtree(tmp, ignore_errors=True)
  generate_world(tmp, cfg, seed)
  shutil.rmtree(path, ignore_errors=True)  # a half-written world is replaced, never reused
  os.replace(tmp, path)
  return path
