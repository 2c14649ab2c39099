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


def test_a_second_process_loads_its_programs_from_the_compilation_cache(tmp_path):
  """`use_compilation_cache` writes programs under cache_dir/xla; a second process loads them
  (a logged cache hit, no compile) and computes the same bits; a directory already chosen is
  kept, and CCCJAX_COMPILE_CACHE=0 leaves caching off."""
  import json
  import os
  import subprocess
  import sys
  script = (
      "import json, sys, jax, jax.numpy as jnp\n"
      "from cccjax import xla\n"
      "used = xla.use_compilation_cache(sys.argv[1])\n"
      "jax.config.update('jax_log_compiles', True)  # logs each persistent-cache hit\n"
      "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)\n"
      "jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)  # a tiny program\n"
      "f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum(), compiler_options=xla.compiler_options())\n"
      "y = float(f(jnp.arange(64.0).reshape(8, 8) / 64))\n"
      "print(json.dumps(dict(used=used, y=y.hex())))\n")
  env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}

  def run(**more):
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path)], env={**env, **more},
                         capture_output=True, text=True, check=True)
    hit = "Persistent compilation cache hit" in out.stderr
    return json.loads(out.stdout.splitlines()[-1]), hit

  (first, hit1), (second, hit2) = run(), run()
  assert os.path.dirname(first["used"]) == str(tmp_path / "xla")  # one directory per CPU
  assert os.listdir(first["used"])  # the programs
  assert not hit1 and hit2  # compiled, then loaded
  assert second == first  # the same bits
  assert run(CCCJAX_COMPILE_CACHE="0")[0]["used"] is None
  assert run(JAX_COMPILATION_CACHE_DIR=str(tmp_path / "mine"))[0]["used"] == str(tmp_path / "mine")
  (tmp_path / "file").write_text("")  # a cache_dir that cannot hold a directory: warned, off
  script_under_file = script.replace("sys.argv[1]", repr(str(tmp_path / "file")))
  out = subprocess.run([sys.executable, "-c", script_under_file], env=env, capture_output=True,
                       text=True, check=True)
  assert json.loads(out.stdout.splitlines()[-1])["used"] is None
  assert "compiled programs will not be kept" in out.stderr
