"""Compiler options for cccjax's large programs (train steps, evaluation rollouts), and the
persistent cache that lets a later process load them instead of compiling them again.

XLA:CPU hands every fused kernel to LLVM at -O3 (`xla_backend_optimization_level=3`), and a
train step is thousands of kernels: most of its compile is LLVM's. At -O1 the sf_ccc step
compiles 6-14% faster and runs as fast, at the smoke, cpu and paper scales (docs/performance.md).
Other backends, and a level set in XLA_FLAGS, keep XLA's own choice.
"""

from __future__ import annotations

import hashlib
import os
import platform
import warnings

import jax

CPU_LLVM_LEVEL = 1


def compiler_options() -> dict | None:
  """Per-program options for `jax.jit(..., compiler_options=...)`; reads the default backend."""
  if "xla_backend_optimization_level" in os.environ.get("XLA_FLAGS", ""):
    return None
  if jax.default_backend() != "cpu":
    return None
  return {"xla_backend_optimization_level": CPU_LLVM_LEVEL}


def use_compilation_cache(cache_dir: str) -> str | None:
  """Keeps compiled programs in `cache_dir`/xla, so that a resumed run, another seed of a
  preset, or `experiments.eval` of a run loads its programs instead of compiling them: the same
  executables, so the same floats (docs/performance.md). A directory already chosen
  (JAX_COMPILATION_CACHE_DIR, or by the caller) is kept; CCCJAX_COMPILE_CACHE=0 turns it off.
  Call before the first compile. Returns the directory in use, None when off. It has no size
  limit (JAX's needs the `filelock` package): a cpu-scale sf_ccc run's programs take about 5 MB,
  and the directory can be deleted at any time."""
  if os.environ.get("CCCJAX_COMPILE_CACHE", "1") == "0":
    return None
  if jax.config.jax_compilation_cache_dir:
    return jax.config.jax_compilation_cache_dir
  # One directory per CPU model and instruction set: a home directory shared by machines of
  # other CPUs never hands one a program built for another's instructions.
  path = os.path.join(cache_dir, "xla", cpu_target())
  try:
    os.makedirs(path, exist_ok=True)
  except OSError as e:  # an optimisation only: the run goes on compiling
    warnings.warn(f"compiled programs will not be kept in {path} ({e})", stacklevel=2)
    return None
  jax.config.update("jax_compilation_cache_dir", path)
  return path


def cpu_info() -> dict:
  """The CPU's model name, family/model and instruction-set flags (Linux's /proc/cpuinfo, its
  first processor; elsewhere the processor's name): the code LLVM emits depends on them."""
  fields = {}
  try:
    with open("/proc/cpuinfo") as f:
      first = f.read().split("\n\n")[0]
    pairs = [line.split(":", 1) for line in first.splitlines() if ":" in line]
    fields = {k.strip(): v.strip() for k, v in pairs}
  except OSError:
    pass
  return dict(model=fields.get("model name") or platform.processor() or platform.machine(),
              family_model=f"{fields.get('cpu family', '?')}/{fields.get('model', '?')}",
              flags=fields.get("flags", ""))


def cpu_target() -> str:
  """A short digest of this machine's CPU (architecture, model, family/model, flags)."""
  c = cpu_info()
  key = "\n".join([platform.machine(), c["model"], c["family_model"], c["flags"]])
  return f"{platform.machine()}-{hashlib.sha256(key.encode()).hexdigest()[:12]}"
