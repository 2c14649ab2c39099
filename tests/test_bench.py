"""The benchmark's report: every kind of row lands in its table, error rows keep their names."""

import subprocess
import sys

import pytest

from experiments import bench

MACHINE = dict(cpu="Test CPU", cores=2, device="cpu", jax="0.0", jaxlib="0.0", flax="0.0")


def test_tables_has_each_kind_and_errors():
  rows = [
      dict(kind="matmul", matmul_gflops=100.0),
      dict(kind="seeds", preset="sf_ccc", scale="cpu", batch=32, seeds=3, compile_one_s=44.0,
           compile_vmapped_s=54.0, step_one_s=0.6, step_vmapped_s=1.9, speedup=0.95),
      dict(what="seeds", preset="sf_base", scale="cpu", error="exit 1: boom"),
      dict(kind="eval", follower="sf", scale="cpu", batch=128, horizon=10, feature_dim=0,
           compile_s=3.0, episodes_per_s=500.0, split_s=4.0, peak_rss_mb=900.0),
      dict(kind="sim", batch=64, steps=35, feature_dim=2048, compile_s=0.6, step_time_ms=0.3,
           env_steps_per_s=96000.0, peak_rss_mb=300.0),
  ]
  text = bench.tables(rows, MACHINE, "A note.")
  lines = text.splitlines()
  assert lines[0].startswith("Machine: Test CPU") and lines[0].endswith("A note.")
  assert "| sf_ccc | cpu | 32 | 3 | 44.0 / 54.0 | 0.600 | 1.900 | 0.95x |" in lines
  error = next(l for l in lines if "boom" in l)
  assert error.startswith("| sf_base | cpu | error: exit 1: boom |")
  assert error.count("|") == 9  # as many cells as the header
  assert "| sf | cpu | 128 | 10 | none | 3.0 | 500 | 4.0 | 900 |" in lines
  assert "| teacher walk | 64 | 35 | 2048 | 0.60 | 0.300 | 96,000 | 300 |" in lines
  assert "Matmul rate" in text and "100 GFLOP/s" in text


def test_compare_rows_give_the_ratio():
  base = dict(step_s=2.0, lower_compile_s=100.0, peak_rss_mb=3000.0)
  tree = dict(step_s=0.8, lower_compile_s=90.0, peak_rss_mb=2500.0)
  rows = [dict(kind="compare", revision="abcdef1234567", preset="sf_ccc", scale="cpu", batch=32,
               world="synthetic", feature_dim=64, base=base, tree=tree)]
  text = bench.tables(rows, MACHINE, "")
  assert ("| sf_ccc | cpu | 32 | synthetic | 64 | 2.000 / 0.800 | 2.50x | 100.0 / 90.0 |"
          " 3000 / 2500 |") in text.splitlines()
  assert "revision abcdef1234 (base)" in text


def test_export_revision_extracts_the_package(tmp_path):
  if subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True).returncode:
    pytest.skip("not a git checkout: --compare needs one")
  commit = bench.export_revision("HEAD", str(tmp_path))
  assert len(commit) == 40 and (tmp_path / "cccjax" / "train.py").exists()
  # A --compare child has imported the working tree's cccjax (experiments/__init__: huge pages)
  # before it learns its revision; the revision's package must still be what it runs.
  (tmp_path / "cccjax" / "marker.py").write_text("")
  probe = ("import sys; import cccjax.hostmem; from experiments import bench; "
           f"bench.import_cccjax_from({str(tmp_path)!r}); import cccjax.marker, cccjax.constants; "
           "print(cccjax.constants.__file__)")
  out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
  assert out.stdout.strip() == str(tmp_path / "cccjax" / "constants.py")
  with pytest.raises(SystemExit, match="not a git revision"):
    bench.export_revision("no-such-revision", str(tmp_path / "x"))
