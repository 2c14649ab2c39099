"""Compiler options for cccjax's large programs (train steps, evaluation rollouts).

XLA:CPU hands every fused kernel to LLVM at -O3 (`xla_backend_optimization_level=3`), and a
train step is thousands of kernels: most of its compile is LLVM's. At -O1 the sf_ccc step
compiles 6-14% faster and runs as fast, at the smoke, cpu and paper scales (docs/performance.md).
Other backends, and a level set in XLA_FLAGS, keep XLA's own choice.
"""

from __future__ import annotations

import os

import jax

CPU_LLVM_LEVEL = 1


def compiler_options() -> dict | None:
  """Per-program options for `jax.jit(..., compiler_options=...)`; reads the default backend."""
  if "xla_backend_optimization_level" in os.environ.get("XLA_FLAGS", ""):
    return None
  if jax.default_backend() != "cpu":
    return None
  return {"xla_backend_optimization_level": CPU_LLVM_LEVEL}
