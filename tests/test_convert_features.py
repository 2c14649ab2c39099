"""tools/convert_features.py: official TSV -> feature store, validation, atomic output, streaming."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from cccjax.data.features import FeatureStoreError, StoreWriter, open_store
from tools import convert_features as cf

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# --- helpers: files in exactly the official formats ------------------------------------------

def features_field(values: np.ndarray) -> str:
  return base64.b64encode(np.asarray(values, "<f4").tobytes()).decode("ascii")


def tsv_line(scan: str, vp: str, values: np.ndarray, w: str = "640", h: str = "480",
             vfov: str = "60", feats: str | None = None) -> str:
  return "\t".join([scan, vp, w, h, vfov, features_field(values) if feats is None else feats])


def write_tsv(path, lines: list[str]) -> str:
  with open(path, "w") as f:
    f.write("".join(line + "\n" for line in lines))
  return str(path)


def random_rows(keys: list[tuple[str, str]], dim: int, seed: int = 0) -> list[np.ndarray]:
  rng = np.random.default_rng(seed)
  return [rng.standard_normal((36, dim)).astype(np.float32) for _ in keys]


def write_graph(directory, scan: str, included: list[str], excluded: list[str] = ()) -> None:
  """A real-format `<scan>_connectivity.json`: a chain of included viewpoints 2 m apart."""
  ids = list(included) + list(excluded)
  n = len(ids)
  records = []
  for i, vp in enumerate(ids):
    pose = np.eye(4)
    pose[0, 3] = 2.0 * i
    linked = [vp in included and ids[j] in included and abs(i - j) == 1 for j in range(n)]
    records.append(dict(image_id=vp, pose=[float(x) for x in pose.ravel()],
                        included=vp in included, visible=linked, unobstructed=linked,
                        height=1.5))
  os.makedirs(directory, exist_ok=True)
  with open(os.path.join(directory, f"{scan}_connectivity.json"), "w") as f:
    json.dump(records, f)


def convert(capsys, *argv: str) -> tuple[int, str, str]:
  rc = cf.main(["--no-progress", *argv])
  captured = capsys.readouterr()
  return rc, captured.out, captured.err


KEYS = [("scanB", "b0"), ("scanA", "a0"), ("scanB", "b1"), ("scanA", "a1")]  # TSV order, unsorted


@pytest.fixture
def small(tmp_path):
  """Four rows, two scans, dim 8: (tsv path, values, store path)."""
  rows = random_rows(KEYS, 8)
  tsv = write_tsv(tmp_path / "feats.tsv", [tsv_line(s, v, x) for (s, v), x in zip(KEYS, rows)])
  return tsv, rows, str(tmp_path / "store")


def leftovers(parent) -> list[str]:
  """Anything in the output's parent besides the inputs: temp dirs or a partial store."""
  return sorted(f for f in os.listdir(parent) if not f.endswith(".tsv") and f != "graphs")


# --- round trips ------------------------------------------------------------------------------

def test_round_trip_dim2048_float32_is_exact(tmp_path, capsys):
  keys = [("17DRP5sb8fy", "0" * 31 + str(i)) for i in range(3)] + [("gZ6f7yhEvPG", "f" * 32)]
  rows = random_rows(keys, 2048, seed=1)
  tsv = write_tsv(tmp_path / "r.tsv", [tsv_line(s, v, x) for (s, v), x in zip(keys, rows)])
  out = str(tmp_path / "store")
  rc, stdout, err = convert(capsys, "--tsv", tsv, "--out", out, "--dtype", "float32")
  assert rc == 0, err
  store = open_store(out)
  assert store.features.dtype == np.float32 and store.features.shape == (4, 36, 2048)
  assert list(store.row) == [f"{s}/{v}" for s, v in keys]
  for (s, v), x in zip(keys, rows):
    np.testing.assert_array_equal(store.features[store.lookup(s, v)], x)
  for field in ("rows read:    4", "rows written: 4", "dtype:        float32", "dim:          2048",
                "size on disk", "seconds", "rows/s"):
    assert field in stdout
  assert leftovers(tmp_path) == ["store"]


def test_round_trip_float16_default_keeps_tsv_order(small, capsys):
  tsv, rows, out = small
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8")
  assert rc == 0, err
  store = open_store(out)
  assert store.features.dtype == np.float16
  assert list(store.row) == ["scanB/b0", "scanA/a0", "scanB/b1", "scanA/a1"]
  np.testing.assert_allclose(np.asarray(store.features, np.float32), np.stack(rows),
                             rtol=1e-3, atol=1e-4)
  with open(os.path.join(out, "index.json")) as f:
    index = json.load(f)
  assert index["dtype"] == "float16" and index["dim"] == 8 and index["views"] == 36


def test_progress_bar_reports_rows_per_second(small, capsys):
  tsv, _, out = small
  assert cf.main(["--tsv", tsv, "--out", out, "--dim", "8"]) == 0
  assert "row/s" in capsys.readouterr().err


def test_blank_lines_and_crlf_are_tolerated(tmp_path, capsys):
  rows = random_rows(KEYS[:2], 4)
  path = tmp_path / "crlf.tsv"
  path.write_bytes(b"".join(tsv_line(s, v, x).encode() + b"\r\n" for (s, v), x in zip(KEYS, rows))
                   + b"\n\n")
  rc, _, err = convert(capsys, "--tsv", str(path), "--out", str(tmp_path / "s"), "--dim", "4",
                       "--dtype", "float32")
  assert rc == 0, err
  np.testing.assert_array_equal(open_store(str(tmp_path / "s")).features[1], rows[1])


# --- hard errors: exit 2, a message naming the line and field, no store left ------------------

def _bad_cases():
  x = np.ones((36, 8), np.float32)
  nan, inf, big = x.copy(), x.copy(), x.copy()
  nan[3, 5] = np.nan
  inf[0, 1] = -np.inf
  big[2, 7] = 70000.0
  good = features_field(x)
  return {
      "too few fields": (tsv_line("scanA", "a9", x).rsplit("\t", 1)[0], ["fields", "found 5"]),
      "too many fields": (tsv_line("scanA", "a9", x) + "\textra", ["fields", "found 7"]),
      "float image_w": (tsv_line("scanA", "a9", x, w="640.0"), ["'image_w'", "integer"]),
      "zero image_h": (tsv_line("scanA", "a9", x, h="0"), ["'image_h'", "implausible"]),
      "text vfov": (tsv_line("scanA", "a9", x, vfov="sixty"), ["'vfov'", "integer"]),
      "huge vfov": (tsv_line("scanA", "a9", x, vfov="400"), ["'vfov'", "implausible"]),
      "bad id": (tsv_line("scan/A", "a9", x), ["'scanId'", "valid id"]),
      "bad base64 chars": (tsv_line("scanA", "a9", x, feats="!" + good[1:]),
                           ["'features'", "base64"]),
      "bad base64 padding": (tsv_line("scanA", "a9", x, feats=good[:-4] + "AA=A"),
                             ["'features'", "base64"]),
      "wrong size": (tsv_line("scanA", "a9", np.ones((36, 4))), ["'features'", "bytes", "dim 4"]),
      "truncated": (tsv_line("scanA", "a9", x, feats=good[:-7]), ["'features'", "multiple of 4"]),
      "nan": (tsv_line("scanA", "a9", nan), ["'features'", "non-finite", "view 3, index 5"]),
      "inf": (tsv_line("scanA", "a9", inf), ["'features'", "non-finite", "view 0, index 1"]),
      "float16 overflow": (tsv_line("scanA", "a9", big), ["'features'", "float16", "view 2"]),
      "duplicate": (tsv_line("scanA", "a0", x), ["duplicate", "scanA/a0", "first at line 2"]),
  }


@pytest.mark.parametrize("case", sorted(_bad_cases()))
def test_hard_error_exits_2_names_line_and_field(tmp_path, capsys, case):
  bad, expected = _bad_cases()[case]
  x = np.zeros((36, 8), np.float32)
  # The bad row is line 3, after a blank line 1 and a good line 2, so the count must be exact.
  tsv = write_tsv(tmp_path / "bad.tsv", ["", tsv_line("scanA", "a0", x), bad,
                                         tsv_line("scanB", "b0", x)])
  out = str(tmp_path / "store")
  rc, stdout, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8")
  assert rc == 2
  assert f"{tsv}: line 3" in err
  for text in expected:
    assert text in err
  assert stdout == ""
  assert leftovers(tmp_path) == []


def test_float16_overflow_converts_as_float32(tmp_path, capsys):
  x = np.ones((36, 8), np.float32)
  x[1, 1] = 70000.0
  tsv = write_tsv(tmp_path / "big.tsv", [tsv_line("scanA", "a0", x)])
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", str(tmp_path / "s"), "--dim", "8",
                       "--dtype", "float32")
  assert rc == 0, err
  assert open_store(str(tmp_path / "s")).features[0, 1, 1] == 70000.0


def test_header_line_gets_a_hint(tmp_path, capsys):
  x = np.zeros((36, 8), np.float32)
  tsv = write_tsv(tmp_path / "h.tsv", ["\t".join(cf.FIELDS), tsv_line("scanA", "a0", x)])
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", str(tmp_path / "s"), "--dim", "8")
  assert rc == 2 and "line 1, field 'image_w'" in err and "no header" in err


def test_missing_tsv_and_bad_dim_exit_2(tmp_path, capsys, small):
  tsv, _, out = small
  rc, _, err = convert(capsys, "--tsv", str(tmp_path / "missing.tsv"), "--out", out)
  assert rc == 2 and "missing.tsv: TSV file not found" in err
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "0")
  assert rc == 2 and "argument --dim: expected an integer >= 1, got 0" in err
  assert not os.path.exists(out)


def test_empty_tsv_and_usage_errors_exit_2(tmp_path, capsys):
  empty = write_tsv(tmp_path / "empty.tsv", [])
  rc, _, err = convert(capsys, "--tsv", empty, "--out", str(tmp_path / "s"))
  assert rc == 2 and "no rows" in err
  assert convert(capsys, "--out", str(tmp_path / "s"))[0] == 2  # --tsv missing
  assert convert(capsys, "--tsv", empty, "--out", "x", "--dtype", "bfloat16")[0] == 2
  assert leftovers(tmp_path) == []


# --- coverage against the navigation graphs ---------------------------------------------------

@pytest.fixture
def graphs(tmp_path):
  """scanA: a0, a1 included, ax excluded; scanB: b0, b1 included."""
  d = tmp_path / "graphs"
  write_graph(d, "scanA", ["a0", "a1"], excluded=["ax"])
  write_graph(d, "scanB", ["b0", "b1"])
  return str(d)


def _coverage_tsv(tmp_path, keys):
  rows = random_rows(keys, 8, seed=3)
  return write_tsv(tmp_path / "c.tsv", [tsv_line(s, v, x) for (s, v), x in zip(keys, rows)]), rows


def test_full_coverage_passes(tmp_path, capsys, graphs):
  tsv, _ = _coverage_tsv(tmp_path, KEYS)  # the excluded viewpoint ax needs no row
  rc, stdout, err = convert(capsys, "--tsv", tsv, "--out", str(tmp_path / "s"), "--dim", "8",
                            "--connectivity", graphs)
  assert rc == 0, err
  assert "warnings:     0" in stdout and "warning" not in err


@pytest.mark.parametrize("extra,expected", [
    (("scanC", "c0"), "line 5 scanC/c0 (scan has no navigation graph)"),
    (("scanA", "ax"), "line 5 scanA/ax (not an included viewpoint of the scan)"),
    (("scanA", "a7"), "line 5 scanA/a7 (not an included viewpoint of the scan)"),
])
def test_unknown_viewpoint_is_an_error_or_skipped(tmp_path, capsys, graphs, extra, expected):
  tsv, rows = _coverage_tsv(tmp_path, KEYS + [extra])
  out = str(tmp_path / "s")
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8", "--connectivity", graphs)
  assert rc == 2 and expected in err and "--allow-missing" in err
  assert leftovers(tmp_path) == []
  rc, stdout, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8", "--connectivity",
                            graphs, "--allow-missing", "--dtype", "float32")
  assert rc == 0, err
  assert "warning: 1 row(s)" in err and "(skipped)" in err and expected in err
  assert "rows read:    5" in stdout and "rows written: 4" in stdout and "warnings:     1" in stdout
  store = open_store(out)
  assert list(store.row) == [f"{s}/{v}" for s, v in KEYS]
  np.testing.assert_array_equal(store.features[3], rows[3])


def test_missing_rows_are_an_error_or_a_warning(tmp_path, capsys, graphs):
  tsv, _ = _coverage_tsv(tmp_path, KEYS[:2])  # scanA/a1 and scanB/b1 have no row
  out = str(tmp_path / "s")
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8", "--connectivity", graphs)
  assert rc == 2 and "2 included viewpoint(s) of the graphs have no row" in err
  assert "scanA/a1" in err and "scanB/b1" in err and not os.path.exists(out)
  rc, stdout, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8", "--connectivity",
                            graphs, "--allow-missing")
  assert rc == 0 and "warning: 2 included viewpoint(s)" in err and "warnings:     1" in stdout
  assert len(open_store(out).row) == 2


def test_bad_connectivity_dir_exits_2(tmp_path, capsys, small):
  tsv, _, out = small
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8", "--connectivity",
                       str(tmp_path / "nope"))
  assert rc == 2 and "--connectivity" in err and "does not exist" in err


def test_real_graph_of_one_scan(tmp_path, capsys, r2r_dir):
  # The smallest real scan that has an excluded viewpoint, copied alone into a graph dir
  # (r2r_dir skips, naming the path, when the real data is absent).
  real = os.path.join(r2r_dir, "connectivity")
  files = sorted((os.path.getsize(os.path.join(real, f)), f)
                 for f in os.listdir(real) if f.endswith("_connectivity.json"))
  for _, name in files:
    with open(os.path.join(real, name)) as f:
      records = json.load(f)
    if not all(r["included"] for r in records):
      break
  else:
    pytest.skip("no real scan has an excluded viewpoint")
  scan = name[:-len("_connectivity.json")]
  d = tmp_path / "graphs"
  d.mkdir()
  shutil.copy(os.path.join(real, name), d / name)
  included = [(scan, r["image_id"]) for r in records if r["included"]]
  excluded = next(r["image_id"] for r in records if not r["included"])
  tsv, _ = _coverage_tsv(tmp_path, included)
  out = str(tmp_path / "s")
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8", "--connectivity", str(d))
  assert rc == 0, err
  assert list(open_store(out).row) == [f"{s}/{v}" for s, v in included]
  tsv, _ = _coverage_tsv(tmp_path, included + [(scan, excluded)])
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", str(tmp_path / "s2"), "--dim", "8",
                       "--connectivity", str(d))
  assert rc == 2 and f"{scan}/{excluded} (not an included viewpoint" in err


@pytest.mark.slow
def test_converted_store_of_every_real_scan_trains_a_run(tmp_path, capsys, r2r_dir):
  # The paper setting in small: a TSV for every included viewpoint of the 90 real scans (dim 8
  # instead of 2048), converted, then a smoke-scale run on the real R2R splits that reads it
  # with --features, checkpoints, and is rebuilt from its directory by the eval script.
  from experiments import eval as eval_cli
  from experiments import run as run_cli
  real = os.path.join(r2r_dir, "connectivity")
  keys = []
  for name in sorted(os.listdir(real)):
    if name.endswith("_connectivity.json"):
      with open(os.path.join(real, name)) as f:
        scan = name[:-len("_connectivity.json")]
        keys += [(scan, r["image_id"]) for r in json.load(f) if r["included"]]
  tsv, _ = _coverage_tsv(tmp_path, keys)
  store = str(tmp_path / "features")
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", store, "--dim", "8", "--connectivity", real)
  assert rc == 0, err
  run = tmp_path / "run"
  rc = run_cli.main(["--preset", "sf_base", "--scale", "smoke", "--steps", "4", "--data", "r2r",
                     "--data_dir", r2r_dir, "--features", store, "--workdir", str(run),
                     "--cache_dir", str(tmp_path / "cache"), "--no-progress",
                     "--set", "eval_batch=256"])
  assert rc == 0
  record = json.loads((run / "config.json").read_text())
  assert record["feature_dim"] == 8 and record["data"]["features"] == store
  assert sorted(int(p.name) for p in (run / "ckpt").iterdir() if p.name.isdigit()) == [3, 4]
  results = json.loads((run / "results.json").read_text())
  assert results["splits"]["val_unseen"]["follower"]["n"] == 2349  # R2R val_unseen instructions
  rc = eval_cli.main(["--run", str(run), "--checkpoint", "latest", "--split", "val_seen",
                      "--metrics-out", str(tmp_path / "m.json"), "--cache_dir",
                      str(tmp_path / "cache")])
  assert rc == 0
  # The restored final checkpoint, its features read from the recorded store, scores as the run did.
  rebuilt = json.loads((tmp_path / "m.json").read_text())
  final = results["splits"]["val_seen"]["follower"]
  for k in ("sr", "spl", "ne", "tl"):
    assert rebuilt[k] == pytest.approx(final[k]), k
  # A leaderboard submission for R2R test (no goals): every instruction, in the server's format
  # (the eval script's format check ran before the file was written); with beam search, the
  # physical traversal.
  for extra in ([], ["--decode", "beam", "--beam", "2"]):
    sub = tmp_path / "submit.json"
    rc = eval_cli.main(["--run", str(run), "--checkpoint", "latest", "--split", "test",
                        "--traversal-out" if extra else "--out", str(sub), *extra,
                        "--cache_dir", str(tmp_path / "cache")])
    assert rc == 0
    records = json.loads(sub.read_text())
    assert len(records) == 4173 and len({r["instr_id"] for r in records}) == 4173
    assert all(set(r) == {"instr_id", "trajectory"} and r["trajectory"] for r in records)
    assert all(isinstance(v, str) and isinstance(h, float) and isinstance(e, float)
               for r in records for v, h, e in r["trajectory"])


# --- output safety ----------------------------------------------------------------------------

def test_existing_store_needs_overwrite(small, capsys):
  tsv, rows, out = small
  assert convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8", "--dtype", "float32")[0] == 0
  newer = write_tsv(os.path.join(os.path.dirname(out), "newer.tsv"),
                    [tsv_line("scanZ", "z0", np.full((36, 8), 7.0))])
  rc, _, err = convert(capsys, "--tsv", newer, "--out", out, "--dim", "8")
  assert rc == 2 and "already exists" in err and "--overwrite" in err
  np.testing.assert_array_equal(open_store(out).features[0], rows[0])  # untouched
  rc, _, err = convert(capsys, "--tsv", newer, "--out", out, "--dim", "8", "--overwrite")
  assert rc == 0, err
  store = open_store(out)
  assert list(store.row) == ["scanZ/z0"] and float(store.features[0, 0, 0]) == 7.0
  assert leftovers(os.path.dirname(out)) == ["store"]  # the old store's backup is gone


def test_failed_overwrite_keeps_the_old_store(small, capsys):
  tsv, rows, out = small
  assert convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8", "--dtype", "float32")[0] == 0
  x = np.ones((36, 8), np.float32)
  x[35, 7] = np.nan  # fails in pass 2, after the temporary store was created
  bad = write_tsv(os.path.join(os.path.dirname(out), "bad.tsv"),
                  [tsv_line("scanZ", "z0", np.ones((36, 8))), tsv_line("scanZ", "z1", x)])
  rc, _, err = convert(capsys, "--tsv", bad, "--out", out, "--dim", "8", "--overwrite")
  assert rc == 2 and "line 2, field 'features'" in err
  np.testing.assert_array_equal(open_store(out).features[0], rows[0])
  assert leftovers(os.path.dirname(out)) == ["store"]


def test_overwrite_never_deletes_a_non_store_dir(small, capsys):
  tsv, _, out = small
  os.makedirs(out)
  with open(os.path.join(out, "notes.txt"), "w") as f:
    f.write("precious")
  rc, _, err = convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8", "--overwrite")
  assert rc == 2 and "not a feature store" in err
  assert os.listdir(out) == ["notes.txt"]


def test_empty_existing_dir_is_used(small, capsys):
  tsv, _, out = small
  os.makedirs(out)
  assert convert(capsys, "--tsv", tsv, "--out", out, "--dim", "8")[0] == 0
  assert len(open_store(out).row) == 4


def test_unfinished_writer_never_opens_as_a_store(tmp_path):
  out = str(tmp_path / "store")
  with pytest.raises(RuntimeError):
    with StoreWriter(out, ["s/a", "s/b"], dim=4, dtype="float32") as writer:
      writer.append(np.ones((36, 4)))
      (tmp,) = [f for f in os.listdir(tmp_path) if f.startswith(".store.tmp-")]
      # What a killed conversion leaves: the array, no index.json; it does not open.
      with pytest.raises(FeatureStoreError, match="index.json missing"):
        open_store(str(tmp_path / tmp))
      with pytest.raises(FeatureStoreError, match="1 of 2 rows"):
        writer.commit()
      raise RuntimeError("interrupted")
  assert os.listdir(tmp_path) == []


# --- streaming --------------------------------------------------------------------------------

def test_rows_are_parsed_lazily(tmp_path):
  x = np.arange(36 * 8, dtype=np.float32).reshape(36, 8)
  tsv = write_tsv(tmp_path / "lazy.tsv", [tsv_line("scanA", "a0", x), "garbage"])
  rows = cf.iter_rows(tsv, dim=8)
  header, values = next(rows)  # the broken line 2 has not been read yet
  assert (header.key, header.lineno, header.image_w, header.vfov) == ("scanA/a0", 1, 640, 60)
  np.testing.assert_array_equal(values, x)
  with pytest.raises(cf.ConversionError, match="line 2"):
    next(rows)


def test_memory_stays_constant(tmp_path, capsys):
  n, dim = 400, 256
  rng = np.random.default_rng(5)
  path = tmp_path / "many.tsv"
  with open(path, "w") as f:
    for i in range(n):
      f.write(tsv_line(f"scan{i % 7}", f"vp{i:04d}", rng.standard_normal((36, dim))) + "\n")
  size = os.path.getsize(path)
  tracemalloc.start()
  try:
    rc = cf.main(["--tsv", str(path), "--out", str(tmp_path / "s"), "--dim", str(dim)])
    _, peak = tracemalloc.get_traced_memory()
  finally:
    tracemalloc.stop()
  assert rc == 0, capsys.readouterr().err
  # A row is ~49 kB of text; holding all rows would need the file's ~20 MB.
  assert peak < size / 20, f"peak {peak} bytes for a {size}-byte file"
  assert len(open_store(str(tmp_path / "s")).row) == n


def test_module_entry_point(small):
  tsv, _, out = small
  proc = subprocess.run([sys.executable, "-m", "tools.convert_features", "--tsv", tsv, "--out",
                         out, "--dim", "8", "--no-progress"], cwd=ROOT, capture_output=True,
                        text=True, timeout=60)
  assert proc.returncode == 0, proc.stderr
  assert "rows written: 4" in proc.stdout
  proc = subprocess.run([sys.executable, "-m", "tools.convert_features", "--tsv", tsv, "--out",
                         out, "--dim", "8", "--no-progress"], cwd=ROOT, capture_output=True,
                        text=True, timeout=60)
  assert proc.returncode == 2 and "already exists" in proc.stderr


# --- HDF5 input (the HAMT/DUET layout) --------------------------------------------------------

def write_hdf5(path, items: dict[str, np.ndarray]) -> str:
  import h5py
  with h5py.File(path, "w") as f:
    for name, x in items.items():
      if x is None:
        f.create_group(name)
      else:
        f.create_dataset(name, data=x)
  return str(path)


def test_hdf5_round_trip_infers_the_dim(tmp_path, capsys):
  keys = [("17DRP5sb8fy", "0" * 31 + str(i)) for i in range(3)] + [("gZ6f7yhEvPG", "f" * 32)]
  rows = [x.astype(np.float16) for x in random_rows(keys, 512, seed=2)]
  h5 = write_hdf5(tmp_path / "vit.hdf5", {f"{s}_{v}": x for (s, v), x in zip(keys, rows)})
  out = str(tmp_path / "store")
  rc, stdout, err = convert(capsys, "--hdf5", h5, "--out", out)
  assert rc == 0, err
  store = open_store(out)
  assert store.features.dtype == np.float16 and store.features.shape == (4, 36, 512)
  for (s, v), x in zip(keys, rows):
    np.testing.assert_array_equal(store.features[store.lookup(s, v)], x)
  assert "dim:          512" in stdout and leftovers(tmp_path) == ["store", "vit.hdf5"]


@pytest.mark.parametrize("case, why", [
    ("name", "dataset 'scanAa0': the name is not '<scan>_<viewpoint>'"),
    ("shape", "dataset 'scanA_a1', field 'shape': (36, 7), expected (36, 8)"),
    ("views", "dataset 'scanA_a1', field 'shape': (35, 8), expected (36, 8)"),
    ("group", "dataset 'scanA_a1': a group"),
    ("dtype", "dataset 'scanA_a1', field 'dtype': int32"),
    ("nan", "dataset 'scanA_a1', field 'values' (scanA/a1): 36 non-finite value(s), first nan"
            " at view 0, index 3"),
    ("range", "dataset 'scanA_a1', field 'values' (scanA/a1): value 100000 at view 0, index 3"
              " exceeds the float16 range"),
    ("coverage", "1 included viewpoint(s) of the graphs have no row: scanB/b1"),
])
def test_bad_hdf5_exits_2_naming_file_dataset_and_field(tmp_path, capsys, case, why):
  x = random_rows([0], 8)[0]
  items = {"scanA_a0": x, "scanA_a1": x, "scanB_b0": x, "scanB_b1": x}
  if case == "name":
    items["scanAa0"] = items.pop("scanA_a0")
  bad = {"shape": x[:, :7], "views": x[:35], "group": None, "dtype": x.astype(np.int32),
         "nan": np.where(np.arange(8) == 3, np.nan, x), "range": np.where(np.arange(8) == 3, 1e5, x)}
  if case in bad:
    items["scanA_a1"] = bad[case]
  if case == "coverage":
    del items["scanB_b1"]
  graphs = tmp_path / "graphs"
  write_graph(graphs, "scanA", ["a0", "a1"])
  write_graph(graphs, "scanB", ["b0", "b1"])
  h5 = write_hdf5(tmp_path / "f.hdf5", items)
  rc, _, err = convert(capsys, "--hdf5", h5, "--out", str(tmp_path / "s"), "--connectivity",
                       str(graphs))
  assert rc == 2 and h5 in err and why in err, err
  assert not os.path.exists(tmp_path / "s") and leftovers(tmp_path) == ["f.hdf5"]


def hdf5_store_of_the_world(capsys, tmp_path, world_dir, dim: int = 768) -> str:
  """CLIP/ViT-size features of every viewpoint of a world, in HDF5, converted: the store path.
  test_sweep's runs train on it (the models take any feature dim)."""
  conn = os.path.join(world_dir, "connectivity")
  items = {}
  rng = np.random.default_rng(0)
  for name in sorted(n for n in os.listdir(conn) if n.endswith("_connectivity.json")):
    with open(os.path.join(conn, name)) as f:
      for r in json.load(f):
        if r["included"]:
          scan = name[:-len("_connectivity.json")]
          items[f"{scan}_{r['image_id']}"] = rng.standard_normal((36, dim)).astype(np.float16)
  h5 = write_hdf5(tmp_path / "clip.hdf5", items)
  store = str(tmp_path / "store")
  rc, _, err = convert(capsys, "--hdf5", h5, "--out", store, "--connectivity", conn)
  assert rc == 0, err
  return store
