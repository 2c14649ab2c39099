"""The benchmark's report: every kind of row lands in its table, error rows keep their names."""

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
