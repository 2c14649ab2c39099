"""The built-in synthetic world: formats, graph statistics, paths, language, ground truth, CLI."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from cccjax.constants import NUM_VIEWS, SPLITS, SUCCESS_RADIUS
from cccjax.data.features import open_store
from cccjax.data.graphs import load_connectivity, load_graphs, with_feature_rows
from cccjax.data.synthetic import (GENERATOR_VERSION, appearance_codes, ensure_world,
                                   generate_world, is_complete, tokenize, world_config)
from cccjax.data.synthetic.__main__ import main as cli_main
from cccjax.data.synthetic.language import turn_class

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "r2r"


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> tuple[Path, dict]:
  out = tmp_path_factory.mktemp("syn") / "tiny"
  stats = generate_world(str(out), "tiny", 0)
  return out, stats


def _items(root: Path, split: str) -> list[dict]:
  with open(root / "annotations" / f"R2R_{split}.json") as f:
    return json.load(f)


def _files(root: Path) -> dict[str, bytes]:
  return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_loaders(world):
  root, stats = world
  for rel in ["connectivity/scans.txt", "vocab/train_vocab.txt", "landmarks.json", "scenes.json",
              "world.json"] + [f"annotations/R2R_{s}.json" for s in SPLITS]:
    assert (root / rel).is_file(), rel
  scans = (root / "connectivity" / "scans.txt").read_text().split()
  assert sorted(scans) == sorted(p.name[:-len("_connectivity.json")]
                                 for p in (root / "connectivity").glob("*_connectivity.json"))
  assert len(scans) == 4 + 2 + 1 == stats["houses"]
  arrays, index = load_graphs(str(root / "connectivity"))
  store = open_store(str(root / "features"))
  graphs = with_feature_rows(arrays, index, store.row)  # every included viewpoint has a row
  assert graphs.pos.shape[0] == len(scans)
  assert store.dim == 64 and store.features.dtype == np.float16
  assert store.features.shape == (stats["viewpoints"], NUM_VIEWS, 64)
  assert np.isfinite(np.asarray(store.features, np.float32)).all()
  assert is_complete(str(root), "tiny", 0)


def test_graph_statistics(world):
  root, _ = world
  saw_stairs = False
  for f in sorted((root / "connectivity").glob("*_connectivity.json")):
    recs = json.loads(f.read_text())
    n = len(recs)
    for r in recs:
      assert re.fullmatch(r"[0-9a-f]{32}", r["image_id"])
      assert len(r["pose"]) == 16 and r["pose"][12:] == [0, 0, 0, 1]
      assert len(r["visible"]) == len(r["unobstructed"]) == n
      assert 1.4 <= r["height"] <= 1.6
    unob = np.array([r["unobstructed"] for r in recs])
    assert (unob == unob.T).all() and not unob.diagonal().any()
    g = load_connectivity(str(f))
    assert 20 <= len(g.viewpoints) <= 200, f.name
    deg = np.array([len(nb) for nb in g.neighbours])
    assert deg.min() >= 1 and deg.max() <= 10, f.name
    seen, todo = {0}, [0]  # connected
    while todo:
      for j in g.neighbours[todo.pop()]:
        if j not in seen:
          seen.add(j)
          todo.append(j)
    assert len(seen) == len(g.viewpoints), f.name
    lengths, stairs = [], []
    for i, nb in enumerate(g.neighbours):
      for j in nb:
        if j > i:
          d = g.pos[j] - g.pos[i]
          elev = math.degrees(math.atan2(abs(d[2]), math.hypot(d[0], d[1])))
          (stairs if elev > 15 else lengths).append(float(np.linalg.norm(d)))
    lengths = np.array(lengths)
    assert 0.5 <= lengths.min() and lengths.max() <= 3.8, f.name
    assert 1.8 <= lengths.mean() <= 2.6, f.name
    if stairs:
      saw_stairs = True
      assert g.pos[:, 2].max() - g.pos[:, 2].min() >= 2.8  # a floor apart
  assert saw_stairs, "no house of the tiny world has stairs"


def test_r2r_record_format(world):
  root, _ = world
  ids = []
  for split in SPLITS:
    items = _items(root, split)
    assert items, split
    for it in items:
      assert set(it) == {"distance", "scan", "path_id", "path", "heading", "instructions"}
      assert isinstance(it["distance"], float) and round(it["distance"], 2) == it["distance"]
      assert isinstance(it["scan"], str) and "/" not in it["scan"]
      assert isinstance(it["path_id"], int) and isinstance(it["heading"], float)
      assert 0.0 <= it["heading"] < 2 * math.pi
      assert all(isinstance(v, str) for v in it["path"]) and 4 <= len(it["path"]) <= 7
      assert len(it["instructions"]) == 3 and all(isinstance(s, str) for s in it["instructions"])
      assert len(set(it["instructions"])) == 3
      ids.append(it["path_id"])
  assert len(ids) == len(set(ids))  # unique across splits


def test_r2r_keys_match_real(world):
  real = REAL / "annotations" / "R2R_train.json"
  if not real.exists():
    pytest.skip(f"real R2R annotations not found at {real}")
  with open(real) as f:
    rec = json.load(f)[0]
  root, _ = world
  for split in SPLITS:
    for it in _items(root, split):
      assert set(it) == set(rec)  # synthetic test keeps its distance, like real train
      assert all(type(it[k]) is type(rec[k]) for k in rec)


def test_paths_are_shortest_and_splits_disjoint(world):
  root, _ = world
  arrays, index = load_graphs(str(root / "connectivity"))
  scans_of = {s: {it["scan"] for it in _items(root, s)} for s in SPLITS}
  assert scans_of["val_seen"] <= scans_of["train"]
  assert not scans_of["train"] & scans_of["val_unseen"] and not scans_of["train"] & scans_of["test"]
  assert not scans_of["val_unseen"] & scans_of["test"]
  pairs = {}
  for split in SPLITS:
    pairs[split] = set()
    for it in _items(root, split):
      s = index.scan_id(it["scan"])
      nodes = [index.node_id(it["scan"], v) for v in it["path"]]
      pos = arrays["pos"][s].astype(np.float64)
      walked = 0.0
      for a, b in zip(nodes, nodes[1:]):
        k = arrays["nbr"][s, a][arrays["nbr_mask"][s, a]]
        assert b in k, "consecutive path viewpoints must be joined by an edge"
        walked += float(np.linalg.norm(pos[a] - pos[b]))
      assert abs(walked - it["distance"]) <= 0.006
      assert abs(float(arrays["dist"][s, nodes[0], nodes[-1]]) - walked) <= 1e-3  # shortest
      assert arrays["dist"][s, nodes[0], nodes[-1]] > SUCCESS_RADIUS
      pairs[split].add((it["scan"], frozenset((nodes[0], nodes[-1]))))
  assert not pairs["train"] & pairs["val_seen"]


def test_language_and_vocab(world):
  root, stats = world
  train = [s for it in _items(root, "train") for s in it["instructions"]]
  assert len(train) == 102
  for split in SPLITS:
    for it in _items(root, split):
      for s in it["instructions"]:
        assert re.fullmatch(r"[a-z ,.]+", s), s
        assert s.endswith("."), s
        assert any(w in tokenize(s) for w in ("stop", "wait", "stand")), s  # names where to stop
  vocab = (root / "vocab" / "train_vocab.txt").read_text().splitlines()
  assert vocab[:3] == ["<PAD>", "<UNK>", "<EOS>"]
  counts = Counter(t for s in train for t in tokenize(s))
  assert vocab[3:] == sorted(counts, key=lambda w: (-counts[w], w))
  assert stats["vocab"] == len(vocab) and 60 <= len(vocab) <= 600
  assert tokenize("Turn left, then stop.") == ["turn", "left", ",", "then", "stop", "."]
  tokens = [len(tokenize(s)) for s in train]
  assert 15 <= np.mean(tokens) <= 45


def test_turn_names_follow_relative_heading():
  r = math.radians
  assert turn_class(0.0) == "straight"
  assert turn_class(r(90)) == "right" and turn_class(r(-90)) == "left"
  assert turn_class(r(40)) == "slight right" and turn_class(r(-45)) == "slight left"
  assert turn_class(r(175)) == "around" and turn_class(r(-170)) == "around"
  assert turn_class(r(90) + 2 * math.pi) == "right"  # wraps


def test_landmark_ground_truth(world):
  root, _ = world
  marks = json.loads((root / "landmarks.json").read_text())
  store = open_store(str(root / "features"))
  codes = appearance_codes(store.dim)
  items = [it for s in SPLITS for it in _items(root, s)]
  assert set(marks) == {str(it["path_id"]) for it in items}
  inside, outside, with_views = [], [], 0
  for it in items:
    m = marks[str(it["path_id"])]
    assert m["scan"] == it["scan"] and len(m["views"]) == len(it["path"])
    assert len(m["instruction_named"]) == len(it["instructions"])
    for text, named in zip(it["instructions"], m["instruction_named"]):
      for c in named:  # the landmark's words appear in that instruction
        assert any(p in text for p in m["phrases"][c]), (c, text)
    with_views += any(m["views"])
    for c in m["named"]:
      code = codes.obj[c]
      for t, vp in enumerate(it["path"]):
        views = m["views_by_name"][c][t]
        assert set(views) <= set(m["views"][t]) and all(0 <= v < NUM_VIEWS for v in views)
        if views:
          f = np.asarray(store.features[store.lookup(it["scan"], vp)], np.float32) @ code
          mask = np.zeros(NUM_VIEWS, bool)
          mask[views] = True
          inside.extend(f[mask])
          outside.extend(f[~mask])
  assert with_views >= 0.8 * len(items)
  # The listed views really show the landmark: its appearance code is strong there.
  assert np.mean(inside) > np.mean(outside) + 0.3


def test_determinism(world, tmp_path):
  root, _ = world
  again = tmp_path / "again"
  generate_world(str(again), "tiny", 0)
  assert _files(again) == _files(root)
  other = tmp_path / "other"
  generate_world(str(other), "tiny", 1, feature_dim=16)
  a, b = _files(root), _files(other)
  assert a["connectivity/scans.txt"] == b["connectivity/scans.txt"]  # same house names
  assert a["annotations/R2R_train.json"] != b["annotations/R2R_train.json"]
  assert a["connectivity/syntr00_connectivity.json"] != b["connectivity/syntr00_connectivity.json"]
  assert open_store(str(other / "features")).dim == 16


@pytest.mark.parametrize("kwargs, field", [
    (dict(size="huge"), "size"),
    (dict(feature_dim=0), "feature_dim"),
    (dict(feature_dim=-4), "feature_dim"),
    (dict(overrides=dict(train_houses=0)), "train_houses"),
    (dict(overrides=dict(test_houses=0)), "test_houses"),
    (dict(overrides=dict(min_path_len=5, max_path_len=4)), "max_path_len"),
    (dict(overrides=dict(min_path_len=30, max_path_len=31)), "min_path_len"),
    (dict(overrides=dict(train_paths=100000)), "train_paths"),
    (dict(overrides=dict(no_such_setting=1)), "no_such_setting"),
])
def test_bad_settings_fail_fast(tmp_path, kwargs, field):
  out = tmp_path / "bad"
  args = dict(size="tiny", seed=0)
  args.update(kwargs)
  with pytest.raises(ValueError, match=field):
    generate_world(str(out), **args)
  assert not out.exists() or not any(out.iterdir())  # nothing half-written


def test_cli_exit_code_and_png(tmp_path, capsys):
  out = tmp_path / "cli"
  r = subprocess.run([sys.executable, "-m", "cccjax.data.synthetic", "--size", "tiny", "--out",
                      str(out), "--feature-dim", "0"], capture_output=True, text=True, cwd=REPO)
  assert r.returncode == 2 and "feature_dim" in r.stderr
  assert cli_main(["--size", "huge", "--out", str(out)]) == 2
  assert cli_main(["--size", "tiny", "--out", str(out), "--set", "val_unseen_houses=0"]) == 2
  assert "val_unseen_houses" in capsys.readouterr().err
  png = tmp_path / "pic" / "example.png"
  assert cli_main(["--size", "tiny", "--seed", "3", "--out", str(out), "--png", str(png),
                   "--real", str(tmp_path / "no_r2r_here")]) == 0
  printed = capsys.readouterr().out
  assert "degree mean" in printed and "real R2R column skipped" in printed
  data = png.read_bytes()
  assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_ensure_world_caches_and_repairs(tmp_path):
  path = ensure_world(str(tmp_path), "tiny", 2)
  assert os.path.basename(path) == f"tiny-seed2-v{GENERATOR_VERSION}"
  manifest = json.loads(Path(path, "world.json").read_text())
  assert manifest["size"] == "tiny" and manifest["seed"] == 2 and manifest["feature_dim"] == 64
  marker = Path(path, "vocab", "train_vocab.txt")
  stamp = marker.stat().st_mtime_ns
  assert ensure_world(str(tmp_path), "tiny", 2) == path
  assert marker.stat().st_mtime_ns == stamp  # reused, not regenerated
  original = marker.read_bytes()
  marker.write_bytes(original[: len(original) // 2])  # a half-written file
  assert not is_complete(path)
  assert ensure_world(str(tmp_path), "tiny", 2) == path
  assert marker.read_bytes() == original and is_complete(path, "tiny", 2)


def test_ensure_world_regenerates_when_a_size_changes(tmp_path):
  """A cached world made with other settings of the same size name is not reused."""
  path = ensure_world(str(tmp_path), "tiny", 3)
  world_json = Path(path, "world.json")
  manifest = json.loads(world_json.read_text())
  manifest["config"]["test_paths"] += 1  # as if the size's settings had changed since
  world_json.write_text(json.dumps(manifest))
  assert is_complete(path, "tiny", 3) and not is_complete(path, "tiny", 3, world_config("tiny"))
  assert ensure_world(str(tmp_path), "tiny", 3) == path
  assert is_complete(path, "tiny", 3, world_config("tiny"))


def test_a_larger_val_unseen_split_leaves_training_and_test_paths_unchanged():
  """`lowres2` is `lowres` with more val_unseen houses and paths (docs/results.md, The low-resource
  protocol): the training episodes must be the same, and test the same paths."""
  from cccjax.data.synthetic.world import build_world
  base, wide = world_config("lowres"), world_config("lowres2")
  differ = {f for f in base.__dataclass_fields__ if getattr(base, f) != getattr(wide, f)}
  assert differ == {"name", "val_unseen_houses", "val_unseen_paths"}
  small = world_config("tiny")
  bigger = world_config("tiny", overrides=dict(val_unseen_houses=small.val_unseen_houses + 1,
                                              val_unseen_paths=2 * small.val_unseen_paths))
  episodes = lambda w, split, words: sorted(
      (ep.house, ep.path, ep.heading) + ((tuple(texts),) if words else ())
      for _, ep, texts, _ in w.episodes if ep.split == split)
  a, b = build_world(small, 0), build_world(bigger, 0)
  for split in ("train", "val_seen"):
    assert episodes(a, split, True) == episodes(b, split, True)
  assert episodes(a, "test", False) == episodes(b, "test", False)
  assert episodes(a, "val_unseen", False) != episodes(b, "val_unseen", False)


def test_unlabeled_houses_add_scans_for_augmentation_and_change_nothing_else(tmp_path):
  """`unlabeled_houses` adds graphs and features in no split (`lowres3` is `lowres2` plus 36):
  the splits, landmarks, vocabulary and the other houses' features stay byte for byte, and
  augmentation (run.unlabeled_paths) samples paths there as well as in the train scans."""
  from cccjax import config
  from cccjax.data import dataset
  from cccjax import experiment
  base, more = world_config("lowres2"), world_config("lowres3")
  differ = {f for f in base.__dataclass_fields__ if getattr(base, f) != getattr(more, f)}
  assert differ == {"name", "unlabeled_houses"}
  plain, extra = str(tmp_path / "plain"), str(tmp_path / "extra")
  generate_world(plain, "tiny", 0)
  generate_world(extra, "tiny", 0, overrides=dict(unlabeled_houses=2))
  for rel in ("annotations/R2R_train.json", "annotations/R2R_val_seen.json",
              "annotations/R2R_val_unseen.json", "annotations/R2R_test.json", "landmarks.json",
              "vocab/train_vocab.txt"):
    assert Path(plain, rel).read_bytes() == Path(extra, rel).read_bytes(), rel
  assert not Path(plain, "annotations/unlabeled_scans.txt").exists()
  assert Path(extra, "annotations/unlabeled_scans.txt").read_text() == "synun00\nsynun01\n"
  a, b = open_store(os.path.join(plain, "features")), open_store(os.path.join(extra, "features"))
  assert set(a.row) < set(b.row)
  for key in list(a.row)[:: max(1, len(a.row) // 20)]:
    np.testing.assert_array_equal(a.features[a.row[key]], b.features[b.row[key]])
  ds = dataset.load_dataset(extra, features="none")
  assert ds.unlabeled_scans == ("synun00", "synun01")
  assert not set(ds.unlabeled_scans) & {ds.index.scans[s] for e in ds.splits.values()
                                         for s in e.scan}
  assert ds.augmentation_scans() == sorted(ds.split_scans("train") + ["synun00", "synun01"])
  cfg = config.make_config("sf_bt", "smoke")
  drawn = {ds.index.scans[s] for s in experiment.unlabeled_paths(cfg, ds).scan}
  assert drawn == set(ds.augmentation_scans())
  ds = dataset.load_dataset(plain, features="none")
  assert ds.unlabeled_scans == () and ds.augmentation_scans() == ds.split_scans("train")


def test_an_unknown_or_evaluation_unlabeled_scan_names_the_file_and_line(tmp_path):
  from cccjax.data import dataset, r2r
  from cccjax.data.graphs import GraphError
  root = str(tmp_path / "w")
  generate_world(root, "tiny", 0, overrides=dict(unlabeled_houses=1))
  Path(root, "annotations/unlabeled_scans.txt").write_text("synun00\nnosuchscan\n")
  with pytest.raises(GraphError, match=r"unlabeled_scans.txt: line 2: scan 'nosuchscan' has no"):
    dataset.load_dataset(root, features="none")
  Path(root, "annotations/unlabeled_scans.txt").write_text("synun00\nsynte00\n")
  with pytest.raises(r2r.EpisodeError, match=r"unlabeled_scans.txt: line 2: scan 'synte00' holds"
                                             r" test episodes"):
    dataset.load_dataset(root, features="none")
  Path(root, "annotations/unlabeled_scans.txt").write_text("synun00\nsyntr00\n")  # harmless
  assert dataset.load_dataset(root, features="none").unlabeled_scans == ("synun00", "syntr00")
