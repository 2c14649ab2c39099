"""The machine and its clocks: CPU, matmul rate, peak RSS, XLA memory, timing, compile counts."""

from __future__ import annotations

import os
import platform
import resource
import time

import numpy as np

from cccjax import hostmem


def machine() -> dict:
  import flax
  import jax
  import jaxlib
  from cccjax import xla
  c = xla.cpu_info()
  info = dict(cpu=c["model"], cores=os.cpu_count(), cpu_family_model=c["family_model"],
              avx512="avx512f" in c["flags"].split())
  try:
    info["loadavg_1m"] = os.getloadavg()[0]
  except OSError:
    pass
  d = jax.devices()[0]
  return dict(info, platform=d.platform, device=d.device_kind, device_count=jax.device_count(),
              jax=jax.__version__, jaxlib=jaxlib.__version__, flax=flax.__version__,
              xla_flags=os.environ.get("XLA_FLAGS", ""), python=platform.python_version(),
              huge_pages=hostmem.huge_pages_on(),
              # set (JAX_COMPILATION_CACHE_DIR): compiles found there are loads, not compiles
              compilation_cache=jax.config.jax_compilation_cache_dir)


def peak_rss_mb() -> float:
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes


def matmul_rate(n: int = 2048, repeats: int = 7) -> float:
  """FLOP/s of a jitted n x n float32 matmul, the best of repeats: the rate the machine attains
  (on a shared machine the median moves with the other jobs)."""
  import jax
  import jax.numpy as jnp
  a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
  b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
  mm = jax.jit(jnp.matmul)
  jax.block_until_ready(mm(a, b))
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(mm(a, b))
    times.append(time.perf_counter() - t)
  return 2.0 * n ** 3 / float(np.min(times))


def memory_mb(compiled) -> dict:
  """XLA's buffer sizes of a compiled program: temporaries (live at the peak), arguments, outputs."""
  try:
    m = compiled.memory_analysis()
  except Exception:  # not every backend reports it
    return {}
  if m is None:
    return {}
  return dict(temp_mb=m.temp_size_in_bytes / 2 ** 20, argument_mb=m.argument_size_in_bytes / 2 ** 20,
              output_mb=m.output_size_in_bytes / 2 ** 20)


def xla_flops(compiled) -> float | None:
  """FLOPs from XLA's cost analysis (a dict, or a list of dicts in older jax)."""
  cost = compiled.cost_analysis()
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else None
  return None if not cost or "flops" not in cost else float(cost["flops"])


def _sync_time(fn, *args) -> float:
  import jax
  t = time.perf_counter()
  jax.block_until_ready(fn(*args))
  return time.perf_counter() - t


def _median_time(fn, *args, repeats: int) -> float:
  return float(np.median([_sync_time(fn, *args) for _ in range(repeats)]))


class CompileCounter:
  """Counts jaxpr traces and backend compiles (jax.monitoring events) while active."""

  def __init__(self):
    import jax
    self.traces = self.compiles = 0
    self.active = False
    jax.monitoring.register_event_duration_secs_listener(self._on_event)

  def _on_event(self, name, _duration, **_):
    if not self.active:
      return
    if name == "/jax/core/compile/jaxpr_trace_duration":
      self.traces += 1
    elif name == "/jax/core/compile/backend_compile_duration":
      self.compiles += 1
