"""Navigation metrics: hand-computed values on a tiny graph, trace counts, file validation, and on
real R2R the ground-truth paths plus random walks scored three ways (jit, file, plain Python)."""

from __future__ import annotations

import json
import math
import os

import jax
import numpy as np
import pytest

from cccjax import metrics
from cccjax.data import graphs, r2r, vocab

KEYS = ("ne", "success", "oracle_success", "tl", "spl", "steps", "ndtw", "sdtw", "cls")
RTOL = 1e-4
# The 8 val_unseen paths that are longer than the current graph's shortest path (REFERENCE C2).
NON_SHORTEST = {601, 2847, 3108, 6939, 1404, 3090, 5476, 7053}

# ---------------------------------------------------------------------------------------------
# A tiny hand-made world: a line scan and a square scan, written in the real file formats.
#
#   line:  L0 - L1 - L2 - L3 - L4 - L5 along x at 0, 2, 4, 6, 8, 10 (y = z = 0)
#                    |  \
#                    L6  L7      L6 = (4, 3, 0): 3.0 m from L2; L7 = (4, -1.5, -2): 2.5 m (3-D)
#          L0-L2 are visible but obstructed (not an edge); LX is excluded.
#   square: S0 (0,0) - S1 (4,0) - S2 (4,3) - S3 (0,3) - S0, no diagonals.

LINE = {"L0": (0, 0, 0), "L1": (2, 0, 0), "L2": (4, 0, 0), "L3": (6, 0, 0), "L4": (8, 0, 0),
        "L5": (10, 0, 0), "L6": (4, 3, 0), "L7": (4, -1.5, -2), "LX": (1, 1, 0)}
LINE_EDGES = [("L0", "L1"), ("L1", "L2"), ("L2", "L3"), ("L3", "L4"), ("L4", "L5"), ("L2", "L6"),
              ("L2", "L7"), ("L0", "LX"), ("LX", "L1")]
SQUARE = {"S0": (0, 0, 0), "S1": (4, 0, 0), "S2": (4, 3, 0), "S3": (0, 3, 0)}
SQUARE_EDGES = [("S0", "S1"), ("S1", "S2"), ("S2", "S3"), ("S3", "S0")]
TINY_SPLIT = [
    dict(scan="lineScan", path_id=1, path=["L0", "L1", "L2", "L3"], heading=0.5,
         distance=6.0, instructions=["go", "go there"]),
    dict(scan="lineScan", path_id=2, path=["L0", "L1", "L2"], heading=1.0, distance=4.0,
         instructions=["go", "go there"]),
    dict(scan="squareScan", path_id=3, path=["S0", "S1", "S2"], heading=2.0, distance=7.0,
         instructions=["go", "go there"]),
]


def _write_scan(path, nodes, edges, excluded=()):
  names = list(nodes)
  records = []
  for a in names:
    x, y, z = nodes[a]
    pose = [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]
    adj = [(a, b) in edges or (b, a) in edges for b in names]
    records.append(dict(image_id=a, pose=pose, included=a not in excluded, height=1.5,
                        visible=[True] * len(names), unobstructed=adj))
  with open(path, "w") as f:
    json.dump(records, f)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  root = tmp_path_factory.mktemp("tiny")
  conn = root / "connectivity"
  conn.mkdir()
  _write_scan(conn / "lineScan_connectivity.json", LINE, LINE_EDGES, excluded=("LX",))
  _write_scan(conn / "squareScan_connectivity.json", SQUARE, SQUARE_EDGES)
  arrays, index = graphs.load_graphs(str(conn))
  (root / "vocab.txt").write_text("<PAD>\n<UNK>\n<EOS>\ngo\nthere\n")
  with open(root / "split.json", "w") as f:
    json.dump(TINY_SPLIT, f)
  words = vocab.load_vocab(str(root / "vocab.txt"))
  eps = r2r.load_episodes(str(root / "split.json"), index, words)
  return arrays, index, eps


def _batch(index, rows, T1=9, P=7):
  """rows: (scan, trajectory viewpoints, gt path viewpoints) -> padded metric arguments."""
  B = len(rows)
  out = dict(scan=np.zeros(B, np.int32), nodes=np.zeros((B, T1), np.int32),
             valid=np.zeros((B, T1), bool), start=np.zeros(B, np.int32),
             goal=np.zeros(B, np.int32), gt_path=np.zeros((B, P), np.int32),
             gt_len=np.zeros(B, np.int32))
  for b, (scan, traj, ref) in enumerate(rows):
    s = index.scan_id(scan)
    q = [index.node_id(scan, v) for v in traj]
    r = [index.node_id(scan, v) for v in ref]
    out["scan"][b] = s
    out["nodes"][b] = q + [q[-1]] * (T1 - len(q))
    out["valid"][b, :len(q)] = True
    out["start"][b], out["goal"][b] = r[0], r[-1]
    out["gt_path"][b] = r + [r[-1]] * (P - len(r))
    out["gt_len"][b] = len(r)
  return out


def _run(dist, b):
  return jax.jit(metrics.navigation_metrics)(dist, b["scan"], b["nodes"], b["valid"], b["start"],
                                             b["goal"], b["gt_path"], b["gt_len"])


E = math.exp
PC_C = (1 + E(-2 / 3) + E(-4 / 3) + E(-2)) / 4  # coverage of R = L0..L3 by Q = [L0]
PC_G = (2 + E(-1)) / 3  # S1 is 3 m from Q = [S0, S3, S2]
# (name, scan, trajectory, gt path, expected). Derivations in the comments.
HAND = [
    # Overshoot by one node, turns in place at L0 and L2: ne 2 < 3; TL 8; SPL 6/8;
    # DTW 2 (L4 against L3) over |R| = 4; CLS: PC 1, EPL 6, PL(Q) 8 -> LS 6/8.
    ("overshoot", "lineScan", ["L0", "L0", "L1", "L2", "L2", "L3", "L4"], ["L0", "L1", "L2", "L3"],
     dict(ne=2.0, success=1, oracle_success=1, tl=8.0, spl=0.75, steps=6, ndtw=E(-2 / 12),
          sdtw=E(-2 / 12), cls=0.75)),
    # Past the goal to L3, two turns there, back to L2: Q = [L0 L1 L2 L3 L2], DTW 2 (not 6, which
    # the un-deduplicated trajectory would give); TL 8, SPL 4/8; CLS: PC 1, LS 4/(4+4).
    ("turns_off_path", "lineScan", ["L0", "L1", "L2", "L3", "L3", "L3", "L2"], ["L0", "L1", "L2"],
     dict(ne=0.0, success=1, oracle_success=1, tl=8.0, spl=0.5, steps=6, ndtw=E(-2 / 9),
          sdtw=E(-2 / 9), cls=0.5)),
    # Stops at once: ne 6; DTW = 0+2+4+6 = 12 over 4 -> exp(-1); CLS: PL(Q) 0 -> LS 1/2.
    ("stop_at_start", "lineScan", ["L0"], ["L0", "L1", "L2", "L3"],
     dict(ne=6.0, success=0, oracle_success=0, tl=0.0, spl=0.0, steps=0, ndtw=E(-1), sdtw=0.0,
          cls=PC_C * 0.5)),
    # Ends exactly 3.0 m from the goal: not a success (strict), but the oracle passed the goal.
    # DTW 3 over 3; CLS: PC 1, EPL 4, PL(Q) 7 -> LS 4/7.
    ("boundary_3m", "lineScan", ["L0", "L1", "L2", "L6"], ["L0", "L1", "L2"],
     dict(ne=3.0, success=0, oracle_success=1, tl=7.0, spl=0.0, steps=3, ndtw=E(-1 / 3),
          sdtw=0.0, cls=4 / 7)),
    # 3-D edge of 2.5 m (1.5 horizontal, 2.0 down): a success; SPL 4/6.5; DTW 2.5 over 3;
    # CLS: PC 1, EPL 4, PL(Q) 6.5 -> LS 4/6.5.
    ("three_d", "lineScan", ["L0", "L1", "L2", "L7"], ["L0", "L1", "L2"],
     dict(ne=2.5, success=1, oracle_success=1, tl=6.5, spl=4 / 6.5, steps=3, ndtw=E(-2.5 / 9),
          sdtw=E(-2.5 / 9), cls=4 / 6.5)),
    ("identical", "lineScan", ["L0", "L1", "L2", "L3"], ["L0", "L1", "L2", "L3"],
     dict(ne=0.0, success=1, oracle_success=1, tl=6.0, spl=1.0, steps=3, ndtw=1.0, sdtw=1.0,
          cls=1.0)),
    # The other way round the square (equal length 7): SPL 1; DTW table by hand = 6 over 3;
    # CLS: PC = (1 + e^-1 + 1)/3, EPL = 7 PC, PL(Q) 7 -> LS = PC, CLS = PC^2.
    ("square_other_way", "squareScan", ["S0", "S3", "S2"], ["S0", "S1", "S2"],
     dict(ne=0.0, success=1, oracle_success=1, tl=7.0, spl=1.0, steps=2, ndtw=E(-2 / 3),
          sdtw=E(-2 / 3), cls=PC_G ** 2)),
    # start == goal: SPL = 1 * 0 / max(0, 0, 0.01) = 0; DTW 0; CLS 0/0 -> LS 1 (choice), PC 1.
    ("zero_length", "squareScan", ["S1"], ["S1"],
     dict(ne=0.0, success=1, oracle_success=1, tl=0.0, spl=0.0, steps=0, ndtw=1.0, sdtw=1.0,
          cls=1.0)),
]


def test_hand_computed_values(tiny):
  arrays, index, _ = tiny
  per = _run(arrays["dist"], _batch(index, [(s, q, r) for _, s, q, r, _ in HAND]))
  assert set(per) == set(KEYS)
  for b, (name, *_, want) in enumerate(HAND):
    for k, v in want.items():
      got = float(per[k][b])
      assert got == pytest.approx(v, rel=1e-6, abs=1e-6), f"{name}: {k} = {got}, expected {v}"
  assert per["steps"].dtype == np.int32


def test_padding_after_the_end_is_ignored(tiny):
  """Entries with valid False cannot change any metric, whatever node they hold."""
  arrays, index, _ = tiny
  b = _batch(index, [(s, q, r) for _, s, q, r, _ in HAND])
  ref = _run(arrays["dist"], b)
  rng = np.random.default_rng(0)
  n_line = len(index.viewpoints[index.scan_id("lineScan")])
  garbage = rng.integers(0, n_line, size=b["nodes"].shape).astype(np.int32)
  b2 = dict(b, nodes=np.where(b["valid"], b["nodes"], garbage))
  assert (b2["nodes"] != b["nodes"]).any()
  got = _run(arrays["dist"], b2)
  for k in KEYS:
    np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(ref[k]), err_msg=k)


def test_jits_once_for_a_batch_shape(tiny):
  arrays, index, _ = tiny
  traces = []

  def counted(*args):
    traces.append(1)  # runs only while tracing
    return metrics.navigation_metrics(*args)

  fn = jax.jit(counted)
  b = _batch(index, [(s, q, r) for _, s, q, r, _ in HAND])
  first = fn(arrays["dist"], *(b[k] for k in ("scan", "nodes", "valid", "start", "goal",
                                               "gt_path", "gt_len")))
  perm = np.random.default_rng(1).permutation(len(HAND))
  for _ in range(3):
    bp = {k: v[perm] for k, v in b.items()}
    out = fn(arrays["dist"], *(bp[k] for k in ("scan", "nodes", "valid", "start", "goal",
                                                "gt_path", "gt_len")))
    np.testing.assert_allclose(np.asarray(out["cls"]), np.asarray(first["cls"])[perm])
    perm = np.random.default_rng(perm[0]).permutation(len(HAND))
  assert len(traces) == 1


def test_summarize(tiny):
  arrays, index, _ = tiny
  per = _run(arrays["dist"], _batch(index, [(s, q, r) for _, s, q, r, _ in HAND]))
  summ = metrics.summarize(per)
  assert set(summ) >= set(metrics.SUMMARY_KEYS)
  assert set(summ) - set(metrics.SUMMARY_KEYS) <= {"steps"}
  assert summ["n"] == len(HAND)
  assert summ["sr"] == pytest.approx(np.mean([h[-1]["success"] for h in HAND]))
  assert summ["osr"] == pytest.approx(np.mean([h[-1]["oracle_success"] for h in HAND]))
  assert summ["spl"] == pytest.approx(np.mean([h[-1]["spl"] for h in HAND]), rel=1e-6)
  assert summ["ndtw"] == pytest.approx(np.mean([h[-1]["ndtw"] for h in HAND]), rel=1e-6)
  assert summ["spl"] <= summ["sr"]
  assert all(isinstance(v, (float, int)) and not isinstance(v, np.generic) for v in summ.values())
  masked = metrics.summarize(per, mask=np.arange(len(HAND)) < 2)
  assert masked["n"] == 2 and masked["tl"] == pytest.approx(8.0)
  with pytest.raises(ValueError):
    metrics.summarize(per, mask=np.zeros(len(HAND), bool))


# ---------------------------------------------------------------------------------------------
# Trajectory files on the tiny world.

TINY_TRAJ = {"1_0": ["L0", "L0", "L1", "L2", "L2", "L3", "L4"], "1_1": ["L0"],
             "2_0": ["L0", "L1", "L2", "L3", "L3", "L3", "L2"], "2_1": ["L0", "L1", "L2", "L6"],
             "3_0": ["S0", "S3", "S2"], "3_1": ["S0", "S1", "S2", "S2"]}


def _tiny_file(path, eps):
  ids = list(eps.instr_ids)
  trajs = [[[v, 0.1 * t, 0.0] for t, v in enumerate(TINY_TRAJ[i])] for i in ids]
  metrics.write_trajectories(str(path), ids, trajs)
  return ids


def test_file_scoring_matches_arrays(tiny, tmp_path, monkeypatch):
  arrays, index, eps = tiny
  path = tmp_path / "traj.json"
  ids = _tiny_file(path, eps)
  scan_of = {it["path_id"]: it["scan"] for it in TINY_SPLIT}
  path_of = {it["path_id"]: it["path"] for it in TINY_SPLIT}
  rows = [(scan_of[int(i.split("_")[0])], TINY_TRAJ[i], path_of[int(i.split("_")[0])])
          for i in ids]
  direct = _run(arrays["dist"], _batch(index, rows))
  calls = []
  original = metrics.navigation_metrics

  def spy(*args):
    calls.append(1)
    return original(*args)

  monkeypatch.setattr(metrics, "navigation_metrics", spy)  # the file path must use this function
  per, summ = metrics.score_trajectory_file(str(path), eps, index, arrays["dist"],
                                            nbr=arrays["nbr"], nbr_mask=arrays["nbr_mask"])
  assert calls, "score_trajectory_file did not call navigation_metrics"
  for k in KEYS:
    np.testing.assert_allclose(per[k], np.asarray(direct[k]), rtol=1e-6, err_msg=k)
  assert per["ne"][ids.index("2_1")] == pytest.approx(3.0)
  assert per["success"][ids.index("2_1")] == 0
  assert summ["n"] == 6
  assert summ["sr"] == pytest.approx(4 / 6)


def _records(path):
  with open(path) as f:
    return json.load(f)


def _dump(path, records):
  with open(path, "w") as f:
    json.dump(records, f)  # allow_nan: NaN / Infinity are written as the JSON extensions


def _set(k, t, field, value):
  def edit(recs):
    recs[k]["trajectory"][t][field] = value
  return edit


def _traj(k, vps):
  def edit(recs):
    recs[k]["trajectory"] = [[v, 0.0, 0.0] for v in vps]
  return edit


def _delete(k, key):
  def edit(recs):
    del recs[k][key]
  return edit


def _rename(k, new_id):
  def edit(recs):
    recs[k]["instr_id"] = new_id
  return edit


# (case, edit of the valid records, substrings the message must hold). Record 0 is "1_0"
# (line scan, start L0); record 4 is "3_0" (square scan, start S0).
ERROR_CASES = [
    ("missing_instr_id", _delete(0, "instr_id"), ["record 0", "'instr_id'", "missing"]),
    ("missing_trajectory", _delete(1, "trajectory"), ["record 1", "'1_1'", "'trajectory'",
                                                      "missing"]),
    ("instr_id_not_string", _rename(0, 7), ["record 0", "'instr_id'", "expected a string"]),
    ("unknown_instr_id", _rename(2, "999_0"), ["record 2", "'999_0'", "'instr_id'", "unknown"]),
    ("duplicate_instr_id", _rename(1, "1_0"), ["record 1", "'1_0'", "'instr_id'", "duplicate"]),
    ("missing_instr_ids", lambda recs: recs.pop(3), ["'2_1'", "all are required"]),
    ("record_not_object", lambda recs: recs.insert(0, ["L0"]), ["record 0", "not an object"]),
    ("empty_trajectory", _traj(0, []), ["'1_0'", "'trajectory'", "non-empty"]),
    ("entry_too_short", _set(0, 1, slice(1, 3), []), ["'1_0'", "'trajectory[1]'",
                                                      "[viewpoint, heading, elevation]"]),
    ("viewpoint_not_string", _set(0, 2, 0, 5), ["'1_0'", "trajectory[2][0] (viewpoint)",
                                                "viewpoint id"]),
    ("unknown_viewpoint", _set(0, 2, 0, "nowhere"), ["'1_0'", "trajectory[2][0] (viewpoint)",
                                                     "'nowhere'", "lineScan"]),
    ("viewpoint_of_other_scan", _set(4, 1, 0, "L1"), ["'3_0'", "trajectory[1][0] (viewpoint)",
                                                      "'L1'", "squareScan"]),
    ("excluded_viewpoint", _traj(0, ["L0", "LX"]), ["'1_0'", "trajectory[1][0] (viewpoint)",
                                                    "'LX'"]),
    ("wrong_start", _traj(0, ["L1", "L2"]), ["'1_0'", "trajectory[0][0] (viewpoint)",
                                             "episode's start 'L0'"]),
    ("not_an_edge", _traj(0, ["L0", "L1", "L3"]), ["'1_0'", "trajectory[2][0] (viewpoint)",
                                                   "'L1' -> 'L3'", "not an edge"]),
    ("obstructed_pair", _traj(0, ["L0", "L2"]), ["'1_0'", "trajectory[1][0] (viewpoint)",
                                                 "not an edge"]),
    ("diagonal_of_square", _traj(4, ["S0", "S2"]), ["'3_0'", "trajectory[1][0] (viewpoint)",
                                                    "not an edge"]),
    ("nan_heading", _set(0, 1, 1, float("nan")), ["'1_0'", "trajectory[1][1] (heading)",
                                                  "not a finite number"]),
    ("inf_elevation", _set(2, 0, 2, float("inf")), ["'2_0'", "trajectory[0][2] (elevation)",
                                                    "not a finite number"]),
    ("string_heading", _set(0, 0, 1, "0.5"), ["'1_0'", "trajectory[0][1] (heading)"]),
    ("bool_elevation", _set(0, 0, 2, True), ["'1_0'", "trajectory[0][2] (elevation)"]),
]


@pytest.mark.parametrize("case,edit,expect", ERROR_CASES, ids=[c[0] for c in ERROR_CASES])
def test_file_errors(tiny, tmp_path, case, edit, expect):
  arrays, index, eps = tiny
  path = tmp_path / "traj.json"
  _tiny_file(path, eps)
  recs = _records(path)
  edit(recs)
  _dump(path, recs)
  with pytest.raises(metrics.MetricsError) as err:
    metrics.score_trajectory_file(str(path), eps, index, arrays["dist"], nbr=arrays["nbr"],
                                  nbr_mask=arrays["nbr_mask"])
  msg = str(err.value)
  assert str(path) in msg
  for s in expect:
    assert s in msg, f"{case}: {s!r} not in {msg!r}"


@pytest.mark.parametrize("case,text,expect", [
    ("truncated", None, "malformed or truncated JSON"),
    ("not_json", "instr_id,trajectory\n", "malformed or truncated JSON"),
    ("not_a_list", '{"instr_id": "1_0"}', "expected a JSON list"),
])
def test_file_format_errors(tiny, tmp_path, case, text, expect):
  arrays, index, eps = tiny
  path = tmp_path / "traj.json"
  _tiny_file(path, eps)
  if text is None:
    text = path.read_text()[:-7]
  path.write_text(text)
  with pytest.raises(metrics.MetricsError, match=expect) as err:
    metrics.score_trajectory_file(str(path), eps, index, arrays["dist"], nbr=arrays["nbr"],
                                  nbr_mask=arrays["nbr_mask"])
  assert str(path) in str(err.value)


def test_missing_file(tiny, tmp_path):
  arrays, index, eps = tiny
  path = tmp_path / "nope.json"
  with pytest.raises(metrics.MetricsError, match="trajectory file missing") as err:
    metrics.score_trajectory_file(str(path), eps, index, arrays["dist"], nbr=arrays["nbr"],
                                  nbr_mask=arrays["nbr_mask"])
  assert str(path) in str(err.value)


def test_trajectories_from_rollout_round_trip(tiny, tmp_path):
  arrays, index, eps = tiny
  b = eps.take(np.arange(len(eps)))
  T1 = 8
  nodes = np.repeat(b.path[:, :1], T1, axis=1)  # stay at the start, then follow the gt path
  valid = np.zeros((len(eps), T1), bool)
  for e in range(len(eps)):
    L = int(b.path_len[e])
    nodes[e, 1:L + 1] = b.path[e, :L]
    nodes[e, L + 1:] = b.path[e, L - 1]
    valid[e, :L + 1] = True
  trajs = metrics.trajectories_from_rollout(index, b.scan, nodes, valid)
  assert [len(t) for t in trajs] == list(b.path_len + 1)
  path = tmp_path / "rollout.json"
  metrics.write_trajectories(str(path), eps.instr_ids, trajs)
  per, summ = metrics.score_trajectory_file(str(path), eps, index, arrays["dist"],
                                            nbr=arrays["nbr"], nbr_mask=arrays["nbr_mask"])
  assert summ["sr"] == 1.0 and summ["ndtw"] == pytest.approx(1.0)
  np.testing.assert_array_equal(per["steps"], b.path_len)  # one turn in place counts


def test_a_file_failing_the_format_check_is_never_written(tiny, tmp_path):
  # The submission path (experiments.eval --out on a split without goals): the check runs on
  # the written file before it takes its name.
  arrays, index, eps = tiny
  check = lambda p: metrics.check_trajectory_file(p, eps, index, nbr=arrays["nbr"],
                                                  nbr_mask=arrays["nbr_mask"])
  good = [[[index.viewpoints[int(eps.scan[e])][int(eps.start[e])], 0.0, 0.0]]
          for e in range(len(eps))]
  path = tmp_path / "submit.json"
  metrics.write_trajectories(str(path), eps.instr_ids, good, check=check)
  assert len(json.loads(path.read_text())) == len(eps)
  path.unlink()
  bad = [list(t) for t in good]
  bad[0] = bad[0] + [["L3", 0.0, 0.0]]  # L0 -> L3 is not an edge
  with pytest.raises(metrics.MetricsError, match=r"record 0 .*not an edge"):
    metrics.write_trajectories(str(path), eps.instr_ids, bad, check=check)
  assert not path.exists() and not list(tmp_path.iterdir())  # no temporary file left either


# ---------------------------------------------------------------------------------------------
# Real R2R.


def _gt_batch(eps, idx, T1=8):
  b = eps.take(idx)
  P = b.path.shape[1]
  nodes = np.concatenate([b.path, np.repeat(b.path[:, -1:], T1 - P, 1)], 1)
  valid = np.arange(T1)[None] < b.path_len[:, None]
  return b, nodes, valid


def _metrics_of(dist, b, nodes, valid):
  out = jax.jit(metrics.navigation_metrics)(dist, b.scan, nodes, valid, b.start, b.goal,
                                            b.path, b.path_len)
  return {k: np.asarray(v) for k, v in out.items()}


@pytest.mark.parametrize("split", ["val_seen", "val_unseen"])
def test_real_ground_truth_paths(r2r_graphs, r2r_episodes, split):
  arrays, _ = r2r_graphs
  eps = r2r_episodes(split)
  b, nodes, valid = _gt_batch(eps, np.arange(len(eps)))
  per = _metrics_of(arrays["dist"], b, nodes, valid)
  summ = metrics.summarize(per)
  assert summ["n"] == len(eps) and summ["sr"] == 1.0 and summ["osr"] == 1.0
  assert np.all(per["ne"] == 0.0)
  assert np.all(per["ndtw"] == 1.0) and np.allclose(per["cls"], 1.0, atol=1e-6)
  path_id = np.array([int(i.split("_")[0]) for i in eps.instr_ids])
  bad = set(path_id[per["spl"] < 1 - 1e-5])
  if split == "val_seen":
    assert bad == set() and summ["spl"] == pytest.approx(1.0, abs=1e-6)
  else:
    # SPL uses Dijkstra: exactly the 8 longer-than-shortest GT paths score below 1.
    assert bad == NON_SHORTEST


def test_real_teacher_shortest_paths(r2r_graphs, r2r_episodes):
  """Following next_hop to the goal: sr = spl = 1, ne = 0; nDTW = 1 except the 8 paths."""
  arrays, _ = r2r_graphs
  eps = r2r_episodes("val_unseen")
  paths = [r2r.shortest_path(arrays, int(s), int(a), int(g))
           for s, a, g in zip(eps.scan, eps.start, eps.goal)]
  T1 = max(len(p) for p in paths)
  nodes = np.array([p + [p[-1]] * (T1 - len(p)) for p in paths], np.int32)
  valid = np.arange(T1)[None] < np.array([len(p) for p in paths])[:, None]
  per = _metrics_of(arrays["dist"], eps.take(np.arange(len(eps))), nodes, valid)
  assert np.all(per["success"] == 1) and np.all(per["ne"] == 0)
  np.testing.assert_allclose(per["spl"], 1.0, atol=1e-5)
  path_id = np.array([int(i.split("_")[0]) for i in eps.instr_ids])
  assert set(path_id[per["ndtw"] < 1 - 1e-6]) == NON_SHORTEST
  assert np.all(per["ndtw"][~np.isin(path_id, list(NON_SHORTEST))] == 1.0)


# Plain-Python reference: its own reading of the JSON files, networkx Dijkstra, textbook DTW.

def _nx_graph(path):
  import networkx as nx
  with open(path) as f:
    recs = json.load(f)
  g = nx.Graph()
  for i, r in enumerate(recs):
    if not r["included"]:
      continue
    g.add_node(r["image_id"])
    for j, u in enumerate(r["unobstructed"]):
      if u and recs[j]["included"]:
        p, q = r["pose"], recs[j]["pose"]
        w = math.dist((p[3], p[7], p[11]), (q[3], q[7], q[11]))
        g.add_edge(r["image_id"], recs[j]["image_id"], weight=w)
  return dict(nx.all_pairs_dijkstra_path_length(g))


def _reference(d, traj, ref, radius=3.0):
  """Every metric of one episode from viewpoint ids; d = {a: {b: metres}}."""
  goal = ref[-1]
  ne = d[traj[-1]][goal]
  success = float(ne < radius)
  oracle = float(min(d[v][goal] for v in traj) < radius)
  tl = sum(d[a][b] for a, b in zip(traj[:-1], traj[1:]))
  l = d[ref[0]][goal]
  spl = success * l / max(l, tl, 0.01)
  q = [v for k, v in enumerate(traj) if k == 0 or v != traj[k - 1]]
  dtw = [[math.inf] * (len(ref) + 1) for _ in range(len(q) + 1)]
  dtw[0][0] = 0.0
  for i in range(1, len(q) + 1):
    for j in range(1, len(ref) + 1):
      dtw[i][j] = d[q[i - 1]][ref[j - 1]] + min(dtw[i - 1][j], dtw[i][j - 1], dtw[i - 1][j - 1])
  ndtw = math.exp(-dtw[len(q)][len(ref)] / (len(ref) * radius))
  pc = sum(math.exp(-min(d[r][v] for v in q) / radius) for r in ref) / len(ref)
  epl = pc * sum(d[a][b] for a, b in zip(ref[:-1], ref[1:]))
  pl = sum(d[a][b] for a, b in zip(q[:-1], q[1:]))
  denom = epl + abs(epl - pl)
  ls = epl / denom if denom > 0 else 1.0
  return dict(ne=ne, success=success, oracle_success=oracle, tl=tl, spl=spl,
              steps=len(traj) - 1, ndtw=ndtw, sdtw=success * ndtw, cls=pc * ls)


def _random_trajectories(arrays, eps, seed=0):
  """Random walks over graph edges with turns in place; a third then head for the goal (so
  successes happen), a few stop at the start at once."""
  rng = np.random.default_rng(seed)
  nbr, mask = arrays["nbr"], arrays["nbr_mask"]
  out = []
  for e in range(len(eps)):
    s, cur, goal = int(eps.scan[e]), int(eps.start[e]), int(eps.goal[e])
    seq = [cur]
    for _ in range(int(rng.integers(0, 16))):
      if rng.random() < 0.25:
        seq.append(cur)  # a turn in place
      else:
        cur = int(rng.choice(nbr[s, cur][mask[s, cur]]))
        seq.append(cur)
    if e % 3 == 0:
      seq += r2r.shortest_path(arrays, s, cur, goal)[1:]
    out.append(seq)
  return out


def test_real_random_walks_three_ways(r2r_dir, r2r_graphs, r2r_episodes, tmp_path):
  arrays, index = r2r_graphs
  eps = r2r_episodes("val_unseen")
  walks = _random_trajectories(arrays, eps)
  assert any(len(w) == 1 for w in walks)
  assert sum(any(a == b for a, b in zip(w[:-1], w[1:])) for w in walks) > len(walks) // 2

  # (a) arrays under jit.
  T1 = max(len(w) for w in walks)
  nodes = np.array([w + [w[-1]] * (T1 - len(w)) for w in walks], np.int32)
  valid = np.arange(T1)[None] < np.array([len(w) for w in walks])[:, None]
  a = _metrics_of(arrays["dist"], eps.take(np.arange(len(eps))), nodes, valid)

  # (b) the file, through the official format.
  path = tmp_path / "val_unseen_traj.json"
  rng = np.random.default_rng(1)
  vps = [[index.viewpoint(int(eps.scan[e]), n) for n in w] for e, w in enumerate(walks)]
  trajs = [[[v, float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(-0.5, 0.5))] for v in t]
           for t in vps]
  metrics.write_trajectories(str(path), eps.instr_ids, trajs)
  b, summ = metrics.score_trajectory_file(str(path), eps, index, arrays["dist"],
                                          nbr=arrays["nbr"], nbr_mask=arrays["nbr_mask"])

  # (c) plain Python on an independent reading of the connectivity and split JSONs.
  with open(os.path.join(r2r_dir, "annotations", "R2R_val_unseen.json")) as f:
    items = {str(it["path_id"]): it for it in json.load(f)}
  with open(path) as f:
    written = {r["instr_id"]: [v for v, _, _ in r["trajectory"]] for r in json.load(f)}
  dists = {}
  c = {k: [] for k in KEYS}
  for iid in eps.instr_ids:
    item = items[iid.split("_")[-2]]
    if item["scan"] not in dists:
      dists[item["scan"]] = _nx_graph(
          os.path.join(r2r_dir, "connectivity", f"{item['scan']}_connectivity.json"))
    ref = _reference(dists[item["scan"]], written[iid], item["path"])
    for k in KEYS:
      c[k].append(ref[k])
  c = {k: np.array(v) for k, v in c.items()}

  for k in KEYS:
    np.testing.assert_allclose(a[k], c[k], rtol=RTOL, atol=1e-7, err_msg=f"jit vs python: {k}")
    np.testing.assert_allclose(b[k], c[k], rtol=RTOL, atol=1e-7, err_msg=f"file vs python: {k}")
    np.testing.assert_allclose(a[k], b[k], rtol=RTOL, atol=1e-7, err_msg=f"jit vs file: {k}")
  # The sample is not degenerate: some successes, some failures, spread-out nDTW.
  assert 0.2 < summ["sr"] < 0.8 and summ["osr"] >= summ["sr"] >= summ["spl"]
  assert c["ndtw"].min() < 0.2 and c["ndtw"].max() == pytest.approx(1.0)
  assert summ["n"] == len(eps) == 2349
