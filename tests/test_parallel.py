"""Data parallelism: a train step over 2 devices (forced host devices, in a subprocess) equals the
one-device step; two CPU processes share one mesh through jax.distributed; the run's
multi-process pieces. With CCCJAX_MULTIPROCESS=1, also a 2-process run end to end (minutes).

Run as a script, this file is the subprocess: `python tests/test_parallel.py sharded ...` or
`python tests/test_parallel.py processes ...` (XLA_FLAGS must be set before jax is imported).
"""

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import xla_env

from cccjax import checkpoint, config, parallel, sim, train
from cccjax.data import dataset, r2r

pytestmark = pytest.mark.slow  # train steps compile here: deselect with -m 'not slow'

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# sf_ccc holds every term of sf_base (IL, NLL, the factual-only path of the unlabeled batch) besides
# the creator, discriminator, cycle and counterfactual ones: one 2-device compile for all of them.
PRESETS = ("sf_ccc",)
# Two forced host devices: they are threads of one process whose collectives block XLA:CPU's
# worker threads (one per core); with 4 devices on 2 cores, two devices waiting in a collective
# could hold both threads while the others never ran (an abort after 40 s, seen under load).
DEVICES = 2
STEPS = 2  # the second step's losses are computed from the first step's parameters
# One worker computes the steps once: the worker of test_run's end-to-end run and of test_train's
# sf_ccc steps, which all use sf_ccc's one-device smoke step (built once per worker).
SHARES_THE_STEPS = pytest.mark.xdist_group("sf-ccc-smoke")


def _setup(ds):  # as test_train's fixtures build them
  world = sim.make_world(ds.graphs(), ds.features)
  unl = r2r.sample_paths(ds.arrays, ds.index, ds.split_scans("train"), 32, seed=0)
  return world, unl


def _batches(ds, unl, cfg, step):
  tr = ds.splits["train"]
  rng = np.random.default_rng(step)
  return (tr.take(rng.choice(len(tr), cfg.batch, replace=False)),
          unl.take(rng.choice(len(unl), cfg.unlabeled_batch, replace=False)))


def _flat(prefix, tree):
  leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))[0]
  return {prefix + jax.tree_util.keystr(p): np.asarray(x) for p, x in leaves}


def train_steps(preset, ds, world, unl, mesh, built=None, state=None) -> dict:
  """STEPS train steps over `mesh` from the preset's initial state (`state`, or init_state's):
  metrics of every step, and the final parameters, optimizer state and baselines, as flat
  name -> array. `built`: the preset's (cfg, agents, step) over `mesh`, where the caller has
  them."""
  if built is None:
    cfg = config.make_config(preset, "smoke")
    agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
    built = cfg, agents, train.make_train_step(cfg, agents, mesh=mesh)
  cfg, agents, step = built
  state = train.init_state(cfg, agents, mesh=mesh) if state is None else state
  world = parallel.replicate(mesh, world)
  out = {}
  for i in range(STEPS):
    lab, u = (parallel.shard_batch(mesh, b) for b in _batches(ds, unl, cfg, i))
    state, m = step(world, state, lab, u)
    out.update(_flat(f"metrics{i}", m))
  out.update(_flat("params", state.params))
  out.update(_flat("opt_state", state.opt_state))
  out.update(_flat("baselines", state.baselines))
  out["devices"] = np.array(len(jax.tree.leaves(state.params)[0].sharding.device_set))
  return out


def _sharded_main(world_dir, cache_dir, state_dir, out_dir):
  """The subprocess: the train steps on a 2-device mesh from the parent's initial state of
  PRESETS[0] (a checkpoint, restored replicated: initialisers replicated over 2 devices would be
  programs of their own to compile), and how batches are split."""
  assert jax.device_count() == DEVICES, jax.devices()
  mesh = parallel.make_mesh()
  ds = dataset.load_dataset(world_dir, cache_dir=cache_dir)
  world, unl = _setup(ds)
  rows = np.arange(8)[:, None] * np.ones((1, 3))
  batch = parallel.shard_batch(mesh, dict(x=rows))["x"]
  info = dict(process_rows=list(parallel.process_rows(mesh, 8).indices(8)),
              shards={str(s.device.id): np.asarray(s.data)[:, 0].tolist()
                      for s in batch.addressable_shards})
  # The refusal below (before any tracing) uses the step the comparison then runs: one preset.
  cfg = config.make_config(PRESETS[0], "smoke")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  step = train.make_train_step(cfg, agents, mesh=mesh)
  state = checkpoint.Checkpoints(state_dir).restore(train.state_template(cfg, agents))
  assert state is not None, f"no initial state in {state_dir}"
  _, u = _batches(ds, unl, cfg, 0)
  odd = ds.splits["train"].take(np.arange(5))
  for name, call in (("shard_batch", lambda: parallel.shard_batch(mesh, odd)),
                     ("step", lambda: step(world, state, odd, u))):
    try:  # before any compilation
      call()
    except ValueError as err:
      info[f"refused_by_{name}"] = str(err)
  with open(os.path.join(out_dir, "info.json"), "w") as f:
    json.dump(info, f)
  for preset in PRESETS:
    first = preset == PRESETS[0]
    np.savez(os.path.join(out_dir, f"{preset}.npz"),
             **train_steps(preset, ds, world, unl, mesh, (cfg, agents, step) if first else None,
                           state if first else None))


def _run(cmd, env=None, **kw):
  return subprocess.Popen(cmd, cwd=REPO, env=env, text=True,  # None: this process's environment
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw)


def _wait(proc, timeout=900):
  out, _ = proc.communicate(timeout=timeout)
  assert proc.returncode == 0, out[-4000:]
  return out


@pytest.fixture(scope="module")
def sharded_and_reference(tiny_world, tiny_world_dir, tmp_path_factory, smoke_step):
  """The 2-device subprocess runs while this process computes the one-device reference (with the
  session's steps: this process has one device), both from this process's initial state."""
  out_dir = tmp_path_factory.mktemp("sharded")
  assert jax.device_count() == 1
  one = parallel.make_mesh()
  cfg, agents, _ = smoke_step(PRESETS[0])
  initial = train.init_state(cfg, agents, mesh=one)
  store = checkpoint.Checkpoints(str(out_dir / "initial"))
  store.save(initial)
  store.close()
  proc = _run([sys.executable, __file__, "sharded", tiny_world_dir,
               str(tmp_path_factory.mktemp("cache")), str(out_dir / "initial"), str(out_dir)],
              env=xla_env(f"--xla_force_host_platform_device_count={DEVICES}"))
  try:
    world, unl = _setup(tiny_world)
    reference = {p: train_steps(p, tiny_world, world, unl, one, smoke_step(p),
                                state=initial if p == PRESETS[0] else None) for p in PRESETS}
    _wait(proc)
  finally:
    proc.kill()
  with open(out_dir / "info.json") as f:
    info = json.load(f)
  sharded = {p: dict(np.load(out_dir / f"{p}.npz")) for p in PRESETS}
  return info, sharded, reference


@SHARES_THE_STEPS
def test_batches_split_in_order_over_the_devices(sharded_and_reference):
  info, _, _ = sharded_and_reference
  assert info["process_rows"] == [0, 8, 1]  # one process: all the rows
  assert sorted(info["shards"].values()) == [[0, 1, 2, 3], [4, 5, 6, 7]]
  assert "batch size 5 does not divide over the 2 devices" in info["refused_by_shard_batch"]
  assert "should evenly divide the shape" in info["refused_by_step"]  # jit's own check


@SHARES_THE_STEPS
@pytest.mark.parametrize("preset", PRESETS)
def test_sharded_step_equals_one_device_step(sharded_and_reference, preset):
  """Same state, batches and keys: the random draws do not depend on the partitioning (the RBG
  bits of a batch-sharded draw are those of the unsharded one), so the two differ only in the
  order of float32 sums (the gradient all-reduce adds partial sums) and in how XLA fuses the
  two programs: about 1e-6 relative, and up to about 1e-4 for small gradient elements, which
  are sums of many cancelling terms.

  Raw parameters are not compared: the exact gradient of a bias ahead of a softmax is zero,
  and Adam/RMSprop turn its rounding noise (~1e-9) into steps of about the learning rate that
  change no output. The optimizer's moments are elementwise functions of the gradients, so
  comparing them compares every gradient element; the second step's losses compare the
  updated parameters through every loss term."""
  _, sharded, reference = sharded_and_reference
  a, b = reference[preset], sharded[preset]
  assert sorted(a) == sorted(b)
  metrics = [k for k in a if k.startswith("metrics")]
  assert any("cyc_a_follower" in k for k in metrics) == (preset == "sf_ccc")
  for k in metrics + [k for k in a if k.startswith("baselines")]:
    np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-5, err_msg=k)
  for k in (k for k in a if k.startswith("opt_state")):
    # nu holds squared gradients: twice the gradient's relative rounding (1.4e-4 was seen).
    rtol = 3e-4 if ".nu[" in k else 1e-4
    # Small elements are sums of many cancelling terms: their error is the tensor's rounding,
    # relative to its largest element (one of 512 at 2.3e-3 of itself, 5.6e-5 of the largest).
    atol = max(1e-7, rtol * float(np.abs(a[k]).max(initial=0.0)))
    np.testing.assert_allclose(b[k], a[k], rtol=rtol, atol=atol, err_msg=k)
  assert int(a["devices"]) == 1 and int(b["devices"]) == DEVICES


# --- several processes ----------------------------------------------------------------------------

def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def _processes_main(port, process_id, out_dir):
  """One of two processes with 2 CPU devices each: a 4-device mesh across both."""
  jax.distributed.initialize(f"localhost:{port}", 2, int(process_id))
  mesh = parallel.make_mesh()
  rows = parallel.process_rows(mesh, 8)
  full = np.arange(8 * 3, dtype=np.float32).reshape(8, 3)
  x = parallel.shard_batch(mesh, dict(x=full))["x"]
  w = parallel.replicate(mesh, dict(w=np.float32(2.0), key=jax.random.key(0, impl="rbg")))
  rep, data = parallel.replicated(mesh), parallel.batch_sharding(mesh)
  # A sum over the batch (the gradient all-reduce) and a batch-shaped random draw.
  f = jax.jit(lambda w, x: ((w["w"] * x).sum(0), jax.random.uniform(w["key"], x.shape)),
              in_shardings=(rep, data), out_shardings=(rep, data))
  total, noise = f(w, x)
  local = {str(s.index[0].indices(8)[0]): np.asarray(s.data).tolist()
           for s in noise.addressable_shards}
  out = dict(rows=list(rows.indices(8)), total=np.asarray(total).tolist(), noise=local,
             primary=parallel.is_primary(), best=float(parallel.broadcast(1.5 + int(process_id))))
  parallel.sync("written")
  with open(os.path.join(out_dir, f"process{process_id}.json"), "w") as f:
    json.dump(out, f)


def test_two_processes_share_one_mesh(tmp_path):
  port = _free_port()
  env = xla_env("--xla_force_host_platform_device_count=2")
  procs = [_run([sys.executable, __file__, "processes", str(port), str(i), str(tmp_path)], env)
           for i in range(2)]
  try:
    for p in procs:
      _wait(p, timeout=300)
  finally:
    for p in procs:
      p.kill()
  out = [json.loads((tmp_path / f"process{i}.json").read_text()) for i in range(2)]
  assert out[0]["rows"] == [0, 4, 1] and out[1]["rows"] == [4, 8, 1]
  full = np.arange(8 * 3, dtype=np.float32).reshape(8, 3)
  noise = np.asarray(jax.random.uniform(jax.random.key(0, impl="rbg"), (8, 3)))
  for o in out:
    np.testing.assert_allclose(o["total"], 2 * full.sum(0), rtol=1e-6)
    assert o["best"] == 1.5  # process 0's value everywhere
    for start, shard in o["noise"].items():  # the draw, split, is the unsharded draw
      s = int(start)
      np.testing.assert_array_equal(shard, noise[s:s + len(shard)])
  assert [o["primary"] for o in out] == [True, False]


def test_distributed_flags_go_together():
  from experiments import run as run_cli
  args = run_cli.parse_args(["--coordinator_address", "localhost:1", "--num_processes", "2",
                             "--process_id", "1"])
  assert run_cli.distributed_args(args) == dict(coordinator_address="localhost:1",
                                                num_processes=2, process_id=1)
  assert run_cli.distributed_args(run_cli.parse_args([])) is None
  for bad in (["--num_processes", "2"], ["--coordinator_address", "a:1", "--num_processes", "2",
                                         "--process_id", "2"]):
    with pytest.raises(run_cli.UsageError):
      run_cli.distributed_args(run_cli.parse_args(bad))


def test_run_refuses_a_batch_that_does_not_divide(tiny_world_dir, tmp_path):
  out = subprocess.run(
      [sys.executable, "-m", "experiments.run", "--preset", "sf_base", "--scale", "smoke",
       "--set", "batch=6", "--workdir", str(tmp_path / "w"), "--data_dir", tiny_world_dir,
       "--cache_dir", str(tmp_path / "cache")], cwd=REPO, capture_output=True, text=True,
      env=xla_env("--xla_force_host_platform_device_count=4"))  # no step runs
  assert out.returncode == 2, out.stderr[-2000:]
  assert "batch size 6 does not divide over the 4 devices" in out.stderr
  assert not (tmp_path / "w").exists()


def test_only_the_writer_touches_metrics(tmp_path):
  from cccjax import rundir
  path = tmp_path / "metrics.jsonl"
  path.write_text(json.dumps(dict(step=1, kind="train", loss=1.0)) + "\n")
  other = rundir.MetricsLog(str(path), keep_until=0, writer=False)
  other.write(dict(step=2, kind="train", loss=2.0))
  assert other.rows == [dict(step=2, kind="train", loss=2.0)]
  assert path.read_text().count("\n") == 1  # untouched: the log it would have truncated
  writer = rundir.MetricsLog(str(path), keep_until=0)
  assert writer.rows == [] and path.read_text() == ""


def _numbers(tree, prefix=""):
  """Nested JSON -> {path: number}."""
  if isinstance(tree, dict):
    return {k: v for key, sub in tree.items() for k, v in _numbers(sub, f"{prefix}/{key}").items()}
  return {prefix: tree} if isinstance(tree, (int, float)) else {}


@pytest.mark.skipif(not os.environ.get("CCCJAX_MULTIPROCESS"),
                    reason="a 2-process run end to end takes minutes: set CCCJAX_MULTIPROCESS=1")
def test_two_process_run_equals_one_process_run(tiny_world_dir, tmp_path):
  cmd = lambda workdir, *extra: [
      sys.executable, "-m", "experiments.run", "--preset", "sf_base", "--scale", "smoke",
      "--steps", "3", "--workdir", str(tmp_path / workdir), "--data_dir", tiny_world_dir,
      "--cache_dir", str(tmp_path / "cache"), "--no-progress", *extra]
  port = _free_port()
  dist = lambda i: ["--coordinator_address", f"localhost:{port}", "--num_processes", "2",
                    "--process_id", str(i)]
  procs = [_run(cmd("one"))] + [_run(cmd("two", *dist(i))) for i in range(2)]
  try:
    outs = [_wait(p) for p in procs]
  finally:
    for p in procs:
      p.kill()
  assert "run directory" in outs[1] and "run directory" not in outs[2]  # process 0 reports
  one, two = tmp_path / "one", tmp_path / "two"
  assert sorted(os.listdir(one)) == sorted(os.listdir(two))
  rows = [[json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
          for d in (one, two)]
  # Every row once (process 1 wrote none), with the same numbers up to float32 sums.
  assert [(r["step"], r["kind"]) for r in rows[0]] == [(r["step"], r["kind"]) for r in rows[1]]
  for a, b in zip(*rows):
    assert _numbers(b) == pytest.approx(_numbers(a), rel=1e-4, abs=1e-5)
  ra, rb = (json.loads((d / "results.json").read_text()) for d in (one, two))
  assert _numbers(rb) == pytest.approx(_numbers(ra), rel=1e-4, abs=1e-5)
  assert json.loads((two / "config.json").read_text())["device"]["processes"] == 2


if __name__ == "__main__":
  {"sharded": _sharded_main, "processes": _processes_main}[sys.argv[1]](*sys.argv[2:])
