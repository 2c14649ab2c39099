"""cccjax's compiler options: LLVM -O1 for its CPU programs, unless XLA_FLAGS sets a level."""

import jax
import jax.numpy as jnp
import numpy as np

from cccjax import xla


def test_cpu_programs_take_llvm_o1_unless_xla_flags_set_a_level(monkeypatch):
  monkeypatch.delenv("XLA_FLAGS", raising=False)
  opts = xla.compiler_options()
  if jax.default_backend() != "cpu":  # other backends keep XLA's own level
    assert opts is None
    return
  assert opts == {"xla_backend_optimization_level": xla.CPU_LLVM_LEVEL} and xla.CPU_LLVM_LEVEL == 1
  f = jax.jit(lambda x: jnp.tanh(x) @ x.T, compiler_options=opts)
  x = jnp.arange(12.0).reshape(3, 4) / 10
  np.testing.assert_allclose(np.asarray(f(x)), np.tanh(np.asarray(x)) @ np.asarray(x).T, rtol=1e-5)
  monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=1 "
                                  "--xla_backend_optimization_level=3")
  assert xla.compiler_options() is None  # the user's level is kept
