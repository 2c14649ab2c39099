"""Benchmarks (not tests), by concern: `machine` (CPU, clocks, memory, compile counts), `flops`
(a FLOP count over jaxprs), `train` and `evalsim` (one configuration, run in a child process),
`profile` (where a step's time goes), `compare` (children and `--compare REV`), `tables`
(bench.md), `cli` (`python -m experiments.bench`; its docstring is the usage)."""

from experiments.bench.compare import export_revision, import_cccjax_from, run_child
from experiments.bench.machine import machine, matmul_rate, peak_rss_mb
from experiments.bench.tables import tables

__all__ = ["export_revision", "import_cccjax_from", "machine", "matmul_rate", "peak_rss_mb",
           "run_child", "tables"]
