"""The data layer on the real R2R files: graphs, tokenizer, episodes, sampler, bad input."""

import heapq
import json
import math
import os
import shutil

import numpy as np
import pytest

from cccjax.constants import EOS, PAD, UNK
from cccjax.data import graphs, r2r, vocab


# --- tokenizer -------------------------------------------------------------------------------

def test_split_sentence_matches_reference_rules():
  assert vocab.split_sentence("Walk past the sofa, then turn LEFT.") == [
      "walk", "past", "the", "sofa", ",", "then", "turn", "left", "."]
  assert vocab.split_sentence("Stop!? Wait...") == ["stop", "!", "?", "wait", "..."]
  assert vocab.split_sentence("don't") == ["don", "'", "t"]
  assert vocab.split_sentence("   ") == []


def test_encode_bos_eos_unk_and_truncation():
  v = vocab.Vocab(("<PAD>", "<UNK>", "<EOS>", "walk", "left", "<BOS>"))
  ids, cut = v.encode("Walk zebra left", max_len=8)
  assert list(ids) == [v.bos, 3, UNK, 4, EOS, PAD, PAD, PAD] and not cut
  ids, cut = v.encode("walk " * 10, max_len=6)
  assert cut and list(ids) == [v.bos, 3, 3, 3, 3, EOS]
  assert v.decode(ids) == "walk walk walk walk"


def test_real_vocab(r2r_vocab):
  assert len(r2r_vocab) == 992 and r2r_vocab.bos == 991
  assert r2r_vocab.words[:4] == ("<PAD>", "<UNK>", "<EOS>", "the")


# --- graphs ----------------------------------------------------------------------------------

def test_graph_counts_match_sources(r2r_graphs):
  a, index = r2r_graphs
  assert len(index.scans) == 90
  assert a["node_mask"].sum() == 10567
  assert a["nbr_mask"].sum() == 42936  # 21,468 undirected edges between included viewpoints
  assert a["nbr"].shape[1:] == (348, 13)
  assert (a["dist"] == a["dist"].transpose(0, 2, 1)).all()


def _plain_dijkstra(conn_file, source):
  recs = json.load(open(conn_file))
  inc = [r for r in recs if r["included"]]
  ids = {r["image_id"]: i for i, r in enumerate(recs)}
  pos = {r["image_id"]: (r["pose"][3], r["pose"][7], r["pose"][11]) for r in inc}
  best = {source: 0.0}
  heap = [(0.0, source)]
  while heap:
    d, u = heapq.heappop(heap)
    if d > best[u]:
      continue
    for j, ok in enumerate(recs[ids[u]]["unobstructed"]):
      v = recs[j]["image_id"]
      if ok and v in pos:
        nd = d + math.dist(pos[u], pos[v])
        if nd < best.get(v, math.inf):
          best[v] = nd
          heapq.heappush(heap, (nd, v))
  return best


@pytest.mark.parametrize("scan", ["17DRP5sb8fy", "B6ByNegPMKs", "zsNo4HB9uLZ"])
def test_dist_and_next_hop_match_plain_dijkstra(r2r_dir, r2r_graphs, scan):
  a, index = r2r_graphs
  s = index.scan_id(scan)
  src = index.viewpoints[s][0]
  best = _plain_dijkstra(os.path.join(r2r_dir, "connectivity", f"{scan}_connectivity.json"), src)
  for n, vp in enumerate(index.viewpoints[s]):
    expect = best.get(vp, math.inf)
    got = float(a["dist"][s, 0, n])
    assert (math.isinf(expect) and math.isinf(got)) or abs(got - expect) < 1e-3
    if math.isfinite(expect) and n != 0:
      path = r2r.shortest_path(a, s, n, 0)  # follows next_hop back to the source
      length = sum(a["dist"][s, u, v] for u, v in zip(path, path[1:]))
      assert abs(length - expect) < 1e-3


def test_graph_cache_reused_and_keyed_by_content(r2r_dir, tmp_path):
  conn = tmp_path / "connectivity"
  conn.mkdir()
  for scan in ("8194nk5LbLH", "gZ6f7yhEvPG"):
    shutil.copy(os.path.join(r2r_dir, "connectivity", f"{scan}_connectivity.json"), conn)
  cache = tmp_path / "cache"
  a1, i1 = graphs.load_graphs(str(conn), cache_dir=str(cache))
  files = os.listdir(cache)
  a2, i2 = graphs.load_graphs(str(conn), cache_dir=str(cache))
  assert os.listdir(cache) == files and i1 == i2
  assert all((a1[k] == a2[k]).all() for k in a1)
  f = conn / "gZ6f7yhEvPG_connectivity.json"
  recs = json.loads(f.read_text())
  recs[0]["pose"][3] += 1.0
  f.write_text(json.dumps(recs))
  a3, _ = graphs.load_graphs(str(conn), cache_dir=str(cache))
  assert len(os.listdir(cache)) == 2
  assert not (a3["pos"] == a1["pos"]).all()


def test_bad_connectivity_files(tmp_path):
  bad = tmp_path / "abc_connectivity.json"
  bad.write_text('[{"image_id": "x", "pose": [1, 2')
  with pytest.raises(graphs.GraphError, match="abc_connectivity.json: malformed or truncated"):
    graphs.load_connectivity(str(bad))
  bad.write_text(json.dumps([{"image_id": "x", "pose": [0.0] * 16, "included": True}]))
  with pytest.raises(graphs.GraphError, match=r"record 0 \(x\), field 'unobstructed': missing"):
    graphs.load_connectivity(str(bad))
  with pytest.raises(graphs.GraphError, match="scan 'nope' has no navigation graph"):
    graphs.load_graphs(str(tmp_path), scans=["nope"])


# --- episodes ---------------------------------------------------------------------------------

@pytest.mark.parametrize("split,count,mean_dist", [
    ("train", 14039, 9.911), ("val_seen", 1021, 10.186), ("val_unseen", 2349, 9.480)])
def test_episode_counts_and_graph_distances(r2r_graphs, r2r_episodes, split, count, mean_dist):
  a, _ = r2r_graphs
  e = r2r_episodes(split)
  assert len(e) == count and e.has_goal
  d = a["dist"][e.scan, e.start, e.goal]
  assert abs(d.mean() - mean_dist) < 2e-3
  assert e.tokens.shape == (count, 80) and (e.tokens[:, 0] == 991).all()


def test_test_split_has_no_goals(r2r_episodes):
  e = r2r_episodes("test")
  assert len(e) == 4173 and not e.has_goal and (e.path_len == 1).all()


def test_train_truncation_is_counted(r2r_episodes):
  e = r2r_episodes("train")
  assert 60 <= e.num_truncated <= 100  # REFERENCE C4: about 80
  # The speaker's decoding limit holds every instruction as loaded (the cut ones fill it).
  from cccjax import models
  lengths = (e.tokens != PAD).sum(1)
  assert models.decode_limit(e.tokens) == lengths.max() == 80
  assert (lengths == 80).sum() >= e.num_truncated


def test_eight_val_unseen_paths_are_not_shortest(r2r_graphs, r2r_episodes):
  a, _ = r2r_graphs
  e = r2r_episodes("val_unseen")
  along = np.zeros(len(e))
  for k in range(e.path.shape[1] - 1):
    along += a["dist"][e.scan, e.path[:, k], e.path[:, k + 1]]
  longer = along > a["dist"][e.scan, e.start, e.goal] + 1e-3
  ids = sorted({int(i.split("_")[0]) for i, l in zip(e.instr_ids, longer) if l})
  assert ids == [601, 1404, 2847, 3090, 3108, 5476, 6939, 7053]


def _write_split(tmp_path, items):
  p = tmp_path / "R2R_x.json"
  p.write_text(json.dumps(items))
  return str(p)


def _good_item(r2r_episodes, r2r_graphs):
  _, index = r2r_graphs
  e = r2r_episodes("val_seen")
  s = int(e.scan[0])
  return dict(scan=index.scans[s], path_id=1, heading=0.5, distance=1.0,
              path=[index.viewpoints[s][int(n)] for n in e.path[0, :e.path_len[0]]],
              instructions=["walk forward and stop ."])


def test_bad_episode_files(tmp_path, r2r_graphs, r2r_vocab, r2r_episodes):
  _, index = r2r_graphs
  good = _good_item(r2r_episodes, r2r_graphs)
  assert len(r2r.load_episodes(_write_split(tmp_path, [good]), index, r2r_vocab)) == 1
  cases = [
      (dict(good, path=good["path"] + ["deadbeef"]), "viewpoint 'deadbeef' is not an included"),
      (dict(good, scan="noSuchScan"), "scan 'noSuchScan' has no navigation graph"),
      (dict(good, instructions=["walk", "  "]), r"field 'instructions\[1\]': empty instruction"),
      (dict(good, heading=float("nan")), "field 'heading': not a finite number"),
      ({k: v for k, v in good.items() if k != "path"}, "field 'path': missing"),
  ]
  for item, msg in cases:
    with pytest.raises(r2r.EpisodeError, match=msg) as err:
      r2r.load_episodes(_write_split(tmp_path, [good, item]), index, r2r_vocab)
    assert "R2R_x.json: record 1 (path_id" in str(err.value)
  p = tmp_path / "R2R_trunc.json"
  p.write_text(json.dumps([good])[:-7])
  with pytest.raises(r2r.EpisodeError, match="R2R_trunc.json: malformed or truncated JSON"):
    r2r.load_episodes(str(p), index, r2r_vocab)


def test_missing_feature_row_is_an_error(r2r_graphs):
  a, index = r2r_graphs
  rows = {f"{s}/{v}": 0 for s, vps in zip(index.scans, index.viewpoints) for v in vps}
  rows.pop(f"{index.scans[3]}/{index.viewpoints[3][5]}")
  with pytest.raises(graphs.GraphError, match=f"no row for 1 viewpoint.*{index.viewpoints[3][5]}"):
    graphs.with_feature_rows(a, index, rows)


# --- unlabeled paths ------------------------------------------------------------------------

def test_sampled_paths_follow_the_protocol(r2r_graphs, r2r_episodes):
  a, index = r2r_graphs
  train = r2r_episodes("train")
  scans = sorted({index.scans[s] for s in train.scan})[:8]
  u = r2r.sample_paths(a, index, scans, 300, seed=3)
  again = r2r.sample_paths(a, index, scans, 300, seed=3)
  other = r2r.sample_paths(a, index, scans, 300, seed=4)
  assert (u.path == again.path).all() and (u.heading == again.heading).all()
  assert not (u.path == other.path).all()
  assert {index.scans[s] for s in u.scan} <= set(scans)
  edges = u.path_len - 1
  assert edges.min() >= 4 and edges.max() <= 6
  assert (a["dist"][u.scan, u.start, u.goal] >= 5.0).all()
  for k in range(6):  # consecutive entries are graph edges (or padding repeats)
    step = u.path[:, k] != u.path[:, k + 1]
    nb = a["nbr"][u.scan, u.path[:, k]]
    is_edge = (nb == u.path[:, k + 1][:, None]).any(-1)
    assert (is_edge | ~step).all()


def test_path_that_is_not_a_chain_of_edges(tmp_path, r2r_graphs, r2r_vocab, r2r_episodes):
  a, index = r2r_graphs
  good = _good_item(r2r_episodes, r2r_graphs)
  s = index.scan_id(good["scan"])
  # Replace the second viewpoint by one that is not adjacent to the first.
  first = index.node_id(good["scan"], good["path"][0])
  far = int(np.argmax(a["dist"][s, first, :len(index.viewpoints[s])]))
  item = dict(good, path=[good["path"][0], index.viewpoints[s][far]])
  path = _write_split(tmp_path, [good, item])
  e = r2r.load_episodes(path, index, r2r_vocab)
  with pytest.raises(r2r.EpisodeError, match=r"record with path_id 1, field 'path\[1\]': not a neigh"):
    r2r.check_path_edges(e, a, path)
  r2r.check_path_edges(r2r_episodes("val_seen"), a, "R2R_val_seen.json")  # real paths are fine
