"""Benchmarks (not tests): train_step, greedy eval and simulator throughput; where a step's time goes.

  python -m experiments.bench                    # the full grid (below), then eval and simulator
  python -m experiments.bench --presets sf_ccc --scales cpu --batches 32 --only train
  python -m experiments.bench --only eval sim [--data_dir ../shared/data/r2r]
  python -m experiments.bench --profile [--profile_config sf_ccc:cpu:32]
  python -m experiments.bench --data r2r --presets rcm_base --scales paper --batches 64 \
      --feature_dims 2048 768 512 --only train --fresh_batches   # what users train
  python -m experiments.bench --compare REV --presets sf_ccc --scales cpu --batches 32 --only train

Train grid: --presets (sf_base rcm_base sf_ccc seq2seq_ccc) x --scales (cpu paper) x --batches
(8 32 64). Each configuration runs in its own subprocess, so its peak RSS is its own, and reports:
world build (generate or read the cache; never step time), lower + compile of `train_step`, the
median of --steps timed steps after --warmup (fewer where a step is slow: --step_budget_s), labeled
episodes/s, peak RSS, and FLOP utilisation = step FLOPs / step time / the matmul rate measured in the
same process just before (a jitted 2048 x 2048 float32 matmul, median of repeats).

FLOPs: XLA's `cost_analysis()` counts the body of a while loop once, whatever its trip count, so
for programs made of `lax.scan`s it undercounts by about the scan length. The utilisation uses a
count over the step's jaxpr instead (dot_general 2MNK, elementwise ops and reductions one per
element, scan bodies times their length), traced with jax.checkpoint as the identity so that the
recomputation of rematerialised loop bodies is not counted as useful work; both are reported.

--data r2r: train rows on the real R2R train episodes and graphs (--data_dir), with random
float16 features of each --feature_dims size for all 10,567 viewpoints (2048: the official
ResNet-152 store; 512/768: CLIP/ViT sizes). --fresh_batches draws a new batch at every timed step,
as a run does (the rollouts stop early when every episode has, so the step time depends on the
batch). --compare REV times git revision REV's cccjax (extracted from git into a temporary
folder, imported by the child in place of the working tree's) and the working tree's, one after
the other for every train row, and writes compare.md with the ratios: a speedup is always a ratio
taken in one sitting on one machine.

Eval: greedy follower rollouts (random parameters: the cost does not depend on them) on the real
val_unseen graphs, with random float16 features of --eval_feature_dim dims. Simulator: the teacher
walking panoramic episodes (observe + teacher + step) on the same graphs.

--profile writes a `jax.profiler` trace of a few steps of one configuration and a plain-text
breakdown of its step: each piece of the loss (routes, creator, rollouts, speaker teacher forcing
and decoding, ...) jitted alone, forward and forward + backward, at the shapes the step uses, plus
the optimizer; and, with --profile_parts ... methods, the full step with the method's terms one
at a time.

Writes bench.json (every row, with the machine) and bench.md (the tables) to --out.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

from cccjax import hostmem
from experiments.cli import DEFAULT_CACHE

PRESETS = ("sf_base", "rcm_base", "sf_ccc", "seq2seq_ccc")
SCALES = ("cpu", "paper")
BATCHES = (8, 32, 64)
RESULT = "BENCH_RESULT "


# ---------------------------------------------------------------------------------------------
# Machine, clocks, FLOPs


def machine() -> dict:
  import flax
  import jax
  import jaxlib
  info = dict(cpu=platform.processor() or platform.machine(), cores=os.cpu_count())
  try:
    with open("/proc/cpuinfo") as f:
      fields = dict(l.split(":", 1) for l in f.read().split("\n\n")[0].splitlines() if ":" in l)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    info["cpu"] = fields.get("model name", info["cpu"])
    info["cpu_family_model"] = f"{fields.get('cpu family')}/{fields.get('model')}"
    info["avx512"] = "avx512f" in fields.get("flags", "").split()
  except OSError:
    pass
  try:
    info["loadavg_1m"] = os.getloadavg()[0]
  except OSError:
    pass
  d = jax.devices()[0]
  return dict(info, platform=d.platform, device=d.device_kind, device_count=jax.device_count(),
              jax=jax.__version__, jaxlib=jaxlib.__version__, flax=flax.__version__,
              xla_flags=os.environ.get("XLA_FLAGS", ""), python=platform.python_version(),
              huge_pages=hostmem.huge_pages_on())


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


_ELEMENTWISE = {
    "add", "sub", "mul", "div", "max", "min", "neg", "exp", "exp2", "log", "log1p", "tanh",
    "logistic", "sqrt", "rsqrt", "pow", "integer_pow", "sin", "cos", "abs", "sign", "select_n",
    "square", "expm1", "erf", "atan2", "rem", "add_any", "floor", "round", "clamp"}
_REDUCTIONS = {"reduce_sum", "reduce_max", "reduce_min", "argmax", "argmin", "cumsum", "reduce_prod",
               "cumlogsumexp", "cummax"}


def jaxpr_flops(closed_jaxpr) -> dict:
  """FLOPs of a jaxpr with scan bodies counted `length` times: dict(total, matmul, while_loops).

  A while loop's trip count is unknown here: its body counts once and `while_loops` says so."""
  from jax.extend import core as jax_core
  out = dict(total=0.0, matmul=0.0, while_loops=0)

  def size(aval):
    return float(np.prod(aval.shape)) if hasattr(aval, "shape") else 1.0

  def walk(jaxpr, mult):
    for eqn in jaxpr.eqns:
      name = eqn.primitive.name
      if name == "dot_general":
        (lc, _), _ = eqn.params["dimension_numbers"]
        lhs = eqn.invars[0].aval
        k = float(np.prod([lhs.shape[d] for d in lc])) if lc else 1.0
        f = 2.0 * size(eqn.outvars[0].aval) * k * mult
        out["total"] += f
        out["matmul"] += f
        continue
      if name in _ELEMENTWISE:
        out["total"] += size(eqn.outvars[0].aval) * mult
        continue
      if name in _REDUCTIONS:
        out["total"] += size(eqn.invars[0].aval) * mult
        continue
      if name == "scan":
        walk(eqn.params["jaxpr"].jaxpr, mult * eqn.params["length"])
        continue
      if name == "while":
        out["while_loops"] += 1
      if name == "cond":
        # The most expensive branch.
        best = max((jaxpr_flops(b) for b in eqn.params["branches"]), key=lambda d: d["total"])
        out["total"] += best["total"] * mult
        out["matmul"] += best["matmul"] * mult
        continue
      for sub in jax_core.jaxprs_in_params(eqn.params):
        walk(sub, mult)

  walk(closed_jaxpr.jaxpr, 1.0)
  return out


@contextlib.contextmanager
def without_remat():
  """Traces with jax.checkpoint as the identity: the FLOPs counted are then the model's, not the
  recomputation that the rematerialised loop bodies (models.layers, rollout) add."""
  import jax
  real = jax.checkpoint
  jax.checkpoint = lambda fun=None, **_: fun
  try:
    yield
  finally:
    jax.checkpoint = real


def traced(fn, *args):
  """The closed jaxpr of fn(*args). A jitted fn is traced by its own `.trace`: inside make_jaxpr
  it would be a nested jit, and JAX refuses compiler_options there (cccjax/xla.py)."""
  import jax
  if hasattr(fn, "trace"):
    return fn.trace(*args).jaxpr
  return jax.make_jaxpr(fn)(*args)


def model_flops(make_fn, *args) -> dict:
  """jaxpr_flops of a function built and traced without remat. Built afresh: jax caches traces of
  the transformed closures inside a function it has traced before, remat included."""
  with without_remat():
    return jaxpr_flops(traced(make_fn(), *args))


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


# ---------------------------------------------------------------------------------------------
# One configuration (run inside a child process)


def _world_root(scale: str, cache_dir: str) -> tuple[str, float, bool]:
  """The scale's synthetic world (generated and cached on first use) and the time that took."""
  from cccjax import config
  from cccjax.data import synthetic
  size = config.SCALE_SETTINGS[scale].world
  worlds = os.path.join(cache_dir, "worlds")
  t = time.perf_counter()
  path = os.path.join(worlds, f"{size}-seed0-v{synthetic.GENERATOR_VERSION}")
  cached = synthetic.is_complete(path) if os.path.isdir(path) else False
  root = synthetic.ensure_world(worlds, size, 0)
  return root, time.perf_counter() - t, cached


def random_feature_store(ds, feature_dim: int, seed: int = 0):
  """`ds` with random float16 features of `feature_dim` dims for every included viewpoint (the
  size of the official ResNet store at 2048), drawn in chunks: host memory is the store's."""
  rows = np.cumsum(ds.arrays["node_mask"].astype(bool).ravel()) - 1
  n = int(rows[-1]) + 1
  feats = np.empty((n, 36, feature_dim), np.float16)
  rng = np.random.default_rng(seed)
  for i in range(0, n, 512):
    feats[i:i + 512] = rng.standard_normal((min(512, n - i), 36, feature_dim), np.float32)
  mask = ds.arrays["node_mask"].astype(bool)
  feat_row = np.where(mask, rows.reshape(mask.shape), 0).astype(np.int32)
  return dataclasses.replace(ds, feat_row=feat_row, features=feats)


def build_setup(preset: str, scale: str, batch: int, cache_dir: str, data_dir: str | None = None,
                feature_dim: int | None = None) -> dict:
  """World, agents, initial state and one fixed labeled/unlabeled batch, as experiments.run has
  them (numpy batches from Episodes.take, transferred at each call). With `data_dir`: the real
  R2R train split and graphs, with random float16 features of `feature_dim` dims (0: none)."""
  import jax
  from cccjax import config, sim, train
  from cccjax.data import dataset, r2r
  cfg = config.make_config(preset, scale, batch=batch)
  t = time.perf_counter()
  if data_dir is None:
    root, world_s, cached = _world_root(scale, cache_dir)
    t = time.perf_counter()
    ds = dataset.load_dataset(root, splits=["train"], cache_dir=cache_dir)
  else:
    ds = dataset.load_dataset(data_dir, splits=["train"], features="none", cache_dir=cache_dir)
    if feature_dim:
      ds = random_feature_store(ds, feature_dim)
    world_s, cached = time.perf_counter() - t, True
    t = time.perf_counter()
  world = jax.block_until_ready(sim.make_world(ds.graphs(), ds.features))
  load_s = time.perf_counter() - t
  t = time.perf_counter()
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  state = jax.block_until_ready(train.init_state(cfg, agents))
  init_s = time.perf_counter() - t
  tr = ds.splits["train"]
  unl = r2r.sample_paths(ds.arrays, ds.index, ds.augmentation_scans(), 1000, seed=0)
  rng = np.random.default_rng(0)
  lab = tr.take(rng.choice(len(tr), cfg.batch_size, replace=False))
  u = unl.take(rng.choice(len(unl), cfg.s.unlabeled_batch, replace=False))
  return dict(cfg=cfg, ds=ds, world=world, agents=agents, state=state, lab=lab, unl=u, tr=tr,
              unl_all=unl,
              world_s=world_s, world_cached=cached, load_s=load_s, init_s=init_s)


def bench_train(preset: str, scale: str, batch: int, steps: int, warmup: int,
                step_budget_s: float, cache_dir: str, data_dir: str | None = None,
                feature_dim: int | None = None, fresh_batches: bool = False) -> dict:
  """One train row. fresh_batches: a new random batch at every step (as a run sees them: the
  rollouts' early exit depends on the batch), else one fixed batch."""
  import jax
  from cccjax import train
  counter = CompileCounter()
  s = build_setup(preset, scale, batch, cache_dir, data_dir, feature_dim)
  cfg, world, state, lab, unl = s["cfg"], s["world"], s["state"], s["lab"], s["unl"]
  step = train.make_train_step(cfg, s["agents"])
  args = (world, state, lab, unl)
  t = time.perf_counter()
  lowered = step.lower(*args)
  lower_s = time.perf_counter() - t
  t = time.perf_counter()
  compiled = lowered.compile()
  compile_s = time.perf_counter() - t
  rss_compile = peak_rss_mb()
  flops_xla = xla_flops(compiled)
  mem = memory_mb(compiled)
  counts = model_flops(lambda: train.make_train_step(cfg, s["agents"]), *args)
  executed = jaxpr_flops(traced(step, *args))
  rate = matmul_rate()
  train.release_host_memory()  # as the run's step does after compiling

  counter.active = True  # every call below should reuse the program compiled above
  batches = _batches(s, fresh_batches)
  times = []
  for i in range(warmup):
    lab, unl = next(batches)
    t = time.perf_counter()
    state, m = step(world, state, lab, unl)
    jax.block_until_ready((state, m))
    times.append(time.perf_counter() - t)
  warm_traces, warm_compiles = counter.traces, counter.compiles
  counter.traces = counter.compiles = 0
  first_s = times[0] if times else None
  per = float(np.median(times[1:] or times)) if times else None
  timed = steps if not per else int(max(3, min(steps, step_budget_s // per)))
  times, cpu = [], []
  for _ in range(timed):
    lab, unl = next(batches)
    t, c = time.perf_counter(), time.process_time()
    state, m = step(world, state, lab, unl)
    jax.block_until_ready((state, m))
    times.append(time.perf_counter() - t)
    cpu.append(time.process_time() - c)
  counter.active = False
  rate = max(rate, matmul_rate())  # before and after the steps: the better of the two
  step_s = float(np.median(times))
  loss = float(m["loss"])
  import cccjax
  return dict(kind="train", preset=preset, scale=scale, batch=cfg.batch_size,
              unlabeled_batch=cfg.s.unlabeled_batch,
              world="r2r" if data_dir else cfg.s.world, feature_dim=s["world"].feature_dim,
              fresh_batches=fresh_batches, source=os.path.dirname(os.path.dirname(cccjax.__file__)),
              world_build_s=s["world_s"], world_cached=s["world_cached"], load_s=s["load_s"],
              init_s=s["init_s"], lower_s=lower_s, compile_s=compile_s,
              lower_compile_s=lower_s + compile_s, first_step_s=first_s, timed_steps=timed,
              warmup_steps=warmup, step_s=step_s, step_min_s=float(np.min(times)),
              step_times_s=times, step_cpu_s=float(np.median(cpu)),
              episodes_per_s=cfg.batch_size / step_s,
              gflop_xla=None if flops_xla is None else flops_xla / 1e9,
              gflop=counts["total"] / 1e9, gflop_matmul=counts["matmul"] / 1e9,
              gflop_executed=executed["total"] / 1e9,
              while_loops=counts["while_loops"], matmul_gflops=rate / 1e9,
              achieved_gflops=counts["total"] / step_s / 1e9,
              flop_util=counts["total"] / step_s / rate,
              matmul_util=counts["matmul"] / step_s / rate,
              retraces_warmup=warm_traces, recompiles_warmup=warm_compiles,
              retraces=counter.traces, recompiles=counter.compiles,
              cache_size=step._cache_size(), loss=loss, peak_rss_after_compile_mb=rss_compile,
              peak_rss_mb=peak_rss_mb(), **mem)


def _batches(s: dict, fresh: bool):
  """Endless (labeled, unlabeled) batches: the setup's fixed pair, or fresh random ones."""
  if not fresh:
    while True:
      yield s["lab"], s["unl"]
  tr, unl, cfg = s["tr"], s["unl_all"], s["cfg"]
  rng = np.random.default_rng(1)
  while True:
    yield (tr.take(rng.choice(len(tr), cfg.batch_size, replace=False)),
           unl.take(rng.choice(len(unl), cfg.s.unlabeled_batch, replace=False)))


def bench_seeds(preset: str, scale: str, batch: int, seeds: int, steps: int,
                cache_dir: str) -> dict:
  """Is vmapping a sweep's seeds faster than running them one after another? One step of
  `seeds` stacked states (jax.vmap of train_step, the world shared) against one plain step."""
  import jax
  import jax.numpy as jnp
  from cccjax import train, xla
  s = build_setup(preset, scale, batch, cache_dir)
  cfg, world, agents = s["cfg"], s["world"], s["agents"]
  step = train.make_train_step(cfg, agents)
  states = [train.init_state(dataclasses.replace(cfg, seed=i), agents) for i in range(seeds)]
  stacked = jax.tree.map(lambda *x: jnp.stack(x), *states)
  rows = lambda b: jax.tree.map(lambda x: np.stack([x] * seeds), b)
  # The step's own function under vmap (a jit with compiler_options cannot be nested), compiled
  # with the same options.
  many = jax.jit(jax.vmap(step.__wrapped__, in_axes=(None, 0, 0, 0)), donate_argnums=(1,),
                 compiler_options=xla.compiler_options())
  out = dict(kind="seeds", preset=preset, scale=scale, batch=cfg.batch_size, seeds=seeds)
  for name, fn, state, lab, unl in (("one", step, s["state"], s["lab"], s["unl"]),
                                    ("vmapped", many, stacked, rows(s["lab"]), rows(s["unl"]))):
    t = time.perf_counter()
    compiled = fn.lower(world, state, lab, unl).compile()
    out[f"compile_{name}_s"] = time.perf_counter() - t
    times = []
    for _ in range(steps + 2):  # the first two are warm-up
      t = time.perf_counter()
      state, m = compiled(world, state, lab, unl)
      jax.block_until_ready((state, m))
      times.append(time.perf_counter() - t)
    out[f"step_{name}_s"] = float(np.median(times[2:]))
  out["speedup"] = seeds * out["step_one_s"] / out["step_vmapped_s"]
  out["peak_rss_mb"] = peak_rss_mb()
  return out


def _eval_dataset(data_dir: str, feature_dim: int, cache_dir: str):
  """The real graphs and val_unseen, with random float16 features for the val_unseen scans only
  (drawn before any timing)."""
  import jax
  import jax.numpy as jnp
  from cccjax.data import dataset
  t = time.perf_counter()
  ds = dataset.load_dataset(data_dir, splits=["val_unseen"], features="none", cache_dir=cache_dir)
  load_s = time.perf_counter() - t
  feats = None
  if feature_dim:
    scans = np.unique(ds.splits["val_unseen"].scan)
    mask = np.zeros_like(ds.arrays["node_mask"])
    mask[scans] = ds.arrays["node_mask"][scans]
    rows = (np.cumsum(mask.ravel()) - 1).reshape(mask.shape)
    feats = jax.block_until_ready(jax.random.normal(
        jax.random.key(0), (int(mask.sum()), 36, feature_dim), jnp.float16))
    ds = dataclasses.replace(ds, feat_row=np.where(mask, rows, 0).astype(np.int32))
  return ds, feats, load_s


def bench_eval(follower: str, scale: str, data_dir: str, feature_dim: int, repeats: int,
               cache_dir: str) -> dict:
  import jax
  from cccjax import config, evaluate, sim
  from cccjax.models import make_follower, model_config
  ds, feats, load_s = _eval_dataset(data_dir, feature_dim, cache_dir)
  world = sim.make_world(ds.graphs(), feats)
  s = config.SCALE_SETTINGS[scale]
  fol = make_follower(follower, model_config(scale, len(ds.vocab)), feature_dim)
  params = jax.jit(fol.init)(jax.random.key(0))
  run = evaluate.make_follower_eval(fol, s.horizon)
  e = ds.splits["val_unseen"]
  b = e.take(np.arange(s.eval_batch) % len(e))
  t = time.perf_counter()
  compiled = run.lower(params, world, b).compile()
  compile_s = time.perf_counter() - t
  jax.block_until_ready(compiled(params, world, b))
  steady = _median_time(compiled, params, world, b, repeats=repeats)
  return dict(kind="eval", follower=follower, scale=scale, batch=s.eval_batch, horizon=s.horizon,
              feature_dim=feature_dim, graph_load_s=load_s, compile_s=compile_s,
              batch_s=steady, episodes_per_s=s.eval_batch / steady,
              split_s=len(e) / (s.eval_batch / steady), split_episodes=len(e),
              peak_rss_mb=peak_rss_mb())


def bench_sim(data_dir: str, feature_dim: int, batch: int, steps: int, cache_dir: str) -> dict:
  """Teacher-driven panoramic episodes over real graphs: observe + teacher + step per step."""
  import jax
  from cccjax import sim
  ds, feats, load_s = _eval_dataset(data_dir, feature_dim, cache_dir)
  world = sim.make_world(ds.graphs(), feats)
  e = ds.splits["val_unseen"]
  b = e.take(np.random.default_rng(0).choice(len(e), batch, replace=False))

  @jax.jit
  def episode(world, b):
    st = sim.reset(world, b["scan"], b["start"], b["heading"], b["goal"])

    def body(st, _):
      obs = sim.observe(world, st)
      return sim.step(world, st, sim.teacher_action(world, st)), obs.cand.sum() + obs.pano.sum()
    return jax.lax.scan(body, st, None, length=steps)

  t = time.perf_counter()
  compiled = episode.lower(world, b).compile()
  compile_s = time.perf_counter() - t
  jax.block_until_ready(compiled(world, b))
  steady = _median_time(compiled, world, b, repeats=10)
  return dict(kind="sim", batch=batch, steps=steps, feature_dim=feature_dim, graph_load_s=load_s,
              compile_s=compile_s, step_time_ms=1e3 * steady / steps,
              env_steps_per_s=batch * steps / steady, peak_rss_mb=peak_rss_mb())


# ---------------------------------------------------------------------------------------------
# Profile: where one step's time goes


def _timed_piece(name: str, fn, args, grad_argnums, repeats: int) -> dict:
  """fn(*args) -> scalar; forward alone and forward + backward (w.r.t. grad_argnums), each jitted."""
  import jax
  row = dict(piece=name)
  fwd = jax.jit(fn)
  t = time.perf_counter()
  c = fwd.lower(*args).compile()
  row["compile_fwd_s"] = time.perf_counter() - t
  jax.block_until_ready(c(*args))
  row["fwd_ms"] = 1e3 * _median_time(c, *args, repeats=repeats)
  row["gflop_fwd"] = jaxpr_flops(traced(fn, *args))["total"] / 1e9
  if grad_argnums:
    both = jax.jit(jax.value_and_grad(fn, argnums=grad_argnums))
    t = time.perf_counter()
    c = both.lower(*args).compile()
    row["compile_fwdbwd_s"] = time.perf_counter() - t
    row["temp_mb_fwdbwd"] = memory_mb(c).get("temp_mb")
    jax.block_until_ready(c(*args))
    row["fwdbwd_ms"] = 1e3 * _median_time(c, *args, repeats=repeats)
    row["gflop_fwdbwd"] = jaxpr_flops(traced(both, *args))["total"] / 1e9
  else:
    row["fwdbwd_ms"], row["gflop_fwdbwd"] = row["fwd_ms"], row["gflop_fwd"]
  return row


def _scalar(tree) -> "jax.Array":
  import jax
  import jax.numpy as jnp
  leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
  return sum(jnp.sum(x) for x in leaves)


def _hlo_op_names(hlo_text: str) -> dict[str, str]:
  """HLO instruction name -> the JAX op_name of its metadata (the name stack: transforms, modules)."""
  import re
  pat = re.compile(r'^\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{[^}]*op_name="([^"]*)"')
  out = {}
  for line in hlo_text.splitlines():
    m = pat.match(line)
    if m:
      out[m.group(1)] = m.group(2)
  return out


# Where an op's time is billed, from its JAX name stack (modules and the named scopes of
# rollout.py / speaker.py): first match wins.
CATEGORIES = (
    ("optimizer", ("scale_by_", "clip_by_global_norm", "apply_updates", "rmsprop", "adam")),
    ("creator", ("CreatorModule",)),
    ("discriminator", ("DiscriminatorModule",)),
    ("speaker decoding", ("speaker_decode", "SpeakerModule.decode_step")),
    ("speaker teacher forcing", ("SpeakerModule.teacher_force",)),
    ("speaker encoder", ("SpeakerModule.encode",)),
    ("follower teacher-forced rollout", ("follow_teacher",)),
    ("follower sampled rollout", ("follow_sample",)),
    ("follower greedy rollout", ("follow_greedy",)),
    ("routes (simulator)", ("(route)", "/route/", "route_from_nodes")),
)
# What kind of work an op is, from its HLO name and its name stack.
KINDS = (
    ("rng: threefry (fold_in, split)", lambda h, o: "threefry" in o),
    ("rng: random bits (dropout, sampling)", lambda h, o: "rng_bit_generator" in o or "_uniform" in o
     or "_bernoulli" in o or "_gumbel" in o),
    ("matmul", lambda h, o: h.startswith(("ynn_fusion", "dot", "convolution")) or "_dot" in h),
    ("gather / scatter", lambda h, o: "gather" in h or "scatter" in h),
    ("copies, slices, concatenation, broadcasts", lambda h, o: any(
        k in h for k in ("copy", "concatenate", "slice", "broadcast", "transpose", "pad", "bitcast",
                         "iota"))),
    ("reductions", lambda h, o: "reduce" in h),
    ("loops, calls, conditionals", lambda h, o: h.startswith(("while", "call", "conditional"))),
)


def _category(op_name: str) -> str:
  for name, keys in CATEGORIES:
    if any(k in op_name for k in keys):
      return name
  return "other"


def _kind(hlo_name: str, op_name: str) -> str:
  for name, test in KINDS:
    if test(hlo_name, op_name):
      return name
  return "elementwise"


def trace_breakdown(trace_dir: str, hlo_text: str, steps: int) -> dict:
  """Self time of every XLA op in a jax.profiler trace (nested events subtracted), per step,
  grouped by category and by direction (forward, backward = transpose(...) in the name stack)."""
  import collections
  import glob
  import gzip
  files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True))
  if not files:
    return {}
  with gzip.open(files[-1]) as f:
    events = [e for e in json.load(f)["traceEvents"] if e.get("ph") == "X"]
  names = _hlo_op_names(hlo_text)
  by_thread = collections.defaultdict(list)
  by_thread_all = []
  for e in events:
    if "wait for completion" in e["name"]:
      continue  # a thread waiting, not working
    if e["name"].startswith("ThunkExecutor") or e["name"].removeprefix("end: ") in names:
      by_thread[e["tid"]].append(e)
      by_thread_all.append(e)
  # Self time per event (children subtracted). An executor's own time (dispatching the ops of a
  # loop body or a program) is shared among the ops it ran, by count: it is per-op overhead.
  cats, kinds, dirs, ops = (collections.Counter() for _ in range(4))
  label = lambda n: n[5:] if n.startswith("end: ") else n

  def bill(name, ms, overhead=False):
    op = names.get(name)
    cat = "unnamed" if op is None else _category(op)
    cats[cat] += ms
    kinds["dispatch overhead" if overhead else _kind(name, op or "")] += ms
    dirs["dispatch overhead" if overhead else
         "backward" if op and "transpose(" in op else "forward"] += ms
    ops[(("overhead in " if overhead else "") + name, op or "")] += ms

  for evs in by_thread.values():
    evs.sort(key=lambda e: (e["ts"], -e["dur"]))
    parent = [-1] * len(evs)
    stack = []  # (end, index) of the enclosing events
    for i, e in enumerate(evs):
      while stack and stack[-1][0] <= e["ts"]:
        stack.pop()
      parent[i] = stack[-1][1] if stack else -1
      stack.append((e["ts"] + e["dur"], i))
    own = [e["dur"] for e in evs]
    kids = collections.defaultdict(list)
    for i, p in enumerate(parent):
      if p >= 0:
        own[p] -= evs[i]["dur"]
        kids[p].append(i)
    for i, e in enumerate(evs):
      ms = own[i] / steps / 1e3
      name = label(e["name"])
      if name in names:
        bill(name, ms)
        continue
      children = [label(evs[k]["name"]) for k in kids[i]]
      children = [c for c in children if c in names] or ["(none)"]
      for c in children:
        bill(c, ms / len(children), overhead=True)
  return dict(categories=dict(cats.most_common()), kinds=dict(kinds.most_common()),
              directions=dict(dirs.most_common()),
              top_ops=[dict(op=n, op_name=o, ms=t) for (n, o), t in ops.most_common(25)],
              busy_ms=sum(cats.values()), ops_per_step=sum(
                  1 for e in by_thread_all if not e["name"].startswith(("end: ", "Thunk"))) / steps)


def profile_pieces(s: dict, repeats: int) -> list[dict]:
  """The step's pieces at the shapes `train.make_loss` uses (per-environment pieces vmapped over
  the E environments and their keys, where `train.make_loss` now folds the environments into one
  batch: under the vmap the rollouts' early exit runs as a select), each jitted and timed alone.
  They are re-built here from the same library calls: their sum approximates, but is not, the
  fused step; the trace of the full step (`--profile_parts trace`) is the measurement."""
  import jax
  import jax.numpy as jnp
  import optax
  from cccjax import losses, rollout, train
  from cccjax.constants import PAD
  cfg, world, agents, state = s["cfg"], s["world"], s["agents"], s["state"]
  fol, spk, cre, dis = agents.follower, agents.speaker, agents.creator, agents.discriminator
  method, sc = cfg.method, cfg.s
  lab = {k: jnp.asarray(v) for k, v in s["lab"].items()}
  unl = {k: jnp.asarray(v) for k, v in s["unl"].items()}
  params = state.params
  X, Xm = lab["tokens"], lab["tokens"] != PAD
  B, F = X.shape[0], world.feature_dim
  key = jax.random.key(1, impl=cfg.prng_impl)
  th = sc.low_teacher_horizon if fol.low_level else None
  route = jax.jit(rollout.route_of_batch)(world, lab)
  P = route.mask.shape[1]
  E = 2 if method.counterfactual else 1
  # A counterfactual scene of the right shape (the creator's own output is not needed for timing).
  scenes = [rollout.empty_scene(B, P, F)]
  if E == 2:
    scenes.append(rollout.Scene(route.nodes, route.pano[..., :F][::-1], route.mask))
  scenes = jax.tree.map(lambda *x: jnp.stack(x), *scenes)
  keys = jax.random.split(key, E)
  per_env = lambda f: jax.vmap(f, in_axes=(None, 0, 0))  # f(params, scene, key), over envs
  rows = []
  add = lambda name, fn, args, argnums=(0,): rows.append(
      _timed_piece(name, fn, args, argnums, repeats))

  add("ground-truth route (observe along the path)",
      lambda w: _scalar(rollout.route_of_batch(w, lab)), (world,), ())
  if method.counterfactual:
    def creator(pc, pd):
      ref = route.pano[jax.random.permutation(key, B)] if method.use_reference else None
      cf_pano, lam = cre.create(pc, route.pano, route.act, route.mask, ref, X, Xm, key, True)
      cf_act = cre.rebuild_action(cf_pano, route.act, route.act_view)
      d = lambda p, v, a: dis.logits(p, v, a, route.mask, X, Xm, key, True).sum()
      sg = jax.lax.stop_gradient
      return (losses.creator_l2(lam, route.mask).sum() + d(pd, route.pano, route.act)
              + d(pd, sg(cf_pano), sg(cf_act)) + d(sg(pd), cf_pano, cf_act))
    add("creator + discriminator x3", creator, (params["creator"], params["discriminator"]),
        (0, 1))
  add("[E] route in the environment's scene",
      lambda sc_: _scalar(jax.vmap(lambda x: rollout.route_of_batch(world, lab, x))(sc_)),
      (scenes,), ())

  def sample(p, sc_, k):
    return rollout.follow(fol, p, world, lab, X, Xm, k, "sample", sc.horizon, sc_)
  if cfg.rl or method.cycle_x:
    add(f"[E] follower sampled rollout (B={B}, {sc.horizon} steps)",
        lambda p, sc_: jnp.sum(per_env(sample)(p, sc_, keys).logp), (params["follower"], scenes))
  routes_n = 1
  if method.cycle_x:
    routes_n = 2
    ro_s = jax.jit(per_env(sample))(params["follower"], scenes, keys)
    add("[E] sampled path -> route", lambda r: _scalar(jax.vmap(
        lambda ro, x: rollout.rollout_route(world, lab, ro, sc.route_len, x))(r, scenes)),
        (ro_s,), ())
  T = max(P, sc.route_len if method.cycle_x else 0)
  r2 = train._cat([rollout.pad_route(route, T)] * routes_n)
  Xn, Xmn = train._cat([X] * routes_n), train._cat([Xm] * routes_n)

  def speaker_tf(p, k):
    mem, mm = spk.encode(p, r2.pano, r2.act, r2.mask, k, True)
    lp, lm = spk.teacher_force(p, mem, mm, Xn, Xmn, jax.random.fold_in(k, 1), True)
    return losses.speaker_nll(lp, lm)
  add(f"[E] speaker encode + teacher forcing (B={routes_n * B}, L={X.shape[1]})",
      lambda p: jax.vmap(speaker_tf, in_axes=(None, 0))(p, keys).sum(), (params["speaker"],))
  if method.cycle_a:
    mem, mm = jax.jit(lambda p: spk.encode(p, route.pano, route.act, route.mask, key, True))(
        params["speaker"])

    def decode(p, k):  # the sample (no gradient) and its teacher-forced score
      dec = train._sample(spk, p, mem, mm, k, train.decode_limit(X))
      return jnp.sum(spk.score(p, mem, mm, dec, k, train=True))
    add(f"[E] speaker sampled decoding + scoring (B={B}, {train.decode_limit(X) - 1} steps)",
        lambda p: jax.vmap(decode, in_axes=(None, 0))(p, keys).sum(), (params["speaker"],))
  nt = 2 if method.cycle_a else 1
  toks = train._cat([X] * nt)
  labn = train._cat([lab] * nt)
  horizon = th or P

  def teacher(p, sc_, k):
    ro = rollout.follow(fol, p, world, labn, toks, toks != PAD, k, "teacher", horizon,
                        train._cat([sc_] * nt))
    return losses.il_loss(ro)
  add(f"[E] follower teacher-forced rollout (B={nt * B}, {horizon} steps, L={toks.shape[1]})",
      lambda p, sc_: per_env(teacher)(p, sc_, keys).sum(), (params["follower"], scenes))
  if method.cycle_u:  # alone here; make_loss runs these rows inside the [E] passes above
    Bu = unl["tokens"].shape[0]
    add(f"unlabeled route (B={Bu})", lambda w: _scalar(rollout.route_of_batch(w, unl)), (world,),
        ())
    ur = jax.jit(rollout.route_of_batch)(world, unl)
    lu = train.decode_limit(unl["tokens"])

    def u_speaker(p):
      mu, mmu = spk.encode(p, ur.pano, ur.act, ur.mask, key, True)
      return jnp.sum(spk.score(p, mu, mmu, train._sample(spk, p, mu, mmu, key, lu), key, True))
    add(f"unlabeled speaker encode + sampled decoding + scoring (B={Bu}, {lu - 1} steps)",
        u_speaker, (params["speaker"],))
    dec = jax.jit(lambda p: spk.sample(p, *spk.encode(p, ur.pano, ur.act, ur.mask, key, True),
                                       key, lu, train=True))(params["speaker"])
    add(f"unlabeled follower teacher-forced rollout (B={Bu}, {th or P} steps, "
        f"L={dec.tokens.shape[1]})",
        lambda p: losses.il_loss(rollout.follow(fol, p, world, unl, dec.tokens, dec.tok_mask, key,
                                                "teacher", th or P)), (params["follower"],))
  opt = train.make_optimizer(cfg)
  grads = jax.tree.map(jnp.ones_like, params)

  def update(p, o):
    u, o = opt.update(grads, o, p)
    return _scalar(optax.apply_updates(p, u)) + _scalar(o)
  add("optimizer update (every agent)", update, (params, state.opt_state), ())
  return rows


def profile_methods(s: dict, repeats: int) -> list[dict]:
  """The full step of the preset's method with its terms switched on one at a time."""
  import jax
  from cccjax import config, train
  cfg = s["cfg"]
  m = cfg.method
  variants = [config.BASE]
  if m.name != "base":
    for flag in ("cycle_a", "cycle_x", "cycle_u", "counterfactual"):
      if getattr(m, flag):
        variants.append(dataclasses.replace(config.BASE, name=f"base+{flag}", **{flag: True}))
    variants.append(m)
  rows = []
  for v in variants:
    step = train.make_train_step(cfg, s["agents"], v)
    state = s["state"]
    args = (s["world"], state, s["lab"], s["unl"])
    t = time.perf_counter()
    c = step.lower(*args).compile()
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats + 1):
      state = jax.tree.map(lambda x: x.copy(), s["state"])  # donated below
      t = time.perf_counter()
      jax.block_until_ready(c(s["world"], state, s["lab"], s["unl"]))
      times.append(time.perf_counter() - t)
    rows.append(dict(method=v.name, compile_s=compile_s, step_ms=1e3 * float(np.median(times[1:]))))
  return rows


def profile(preset: str, scale: str, batch: int, out: str, repeats: int, parts, cache_dir: str) -> dict:
  import jax
  from cccjax import train
  s = build_setup(preset, scale, batch, cache_dir)
  result = dict(kind="profile", preset=preset, scale=scale, batch=batch, pieces=[], methods=[])
  if "trace" in parts:
    result.update(_profile_trace(s, out, repeats))
  if "pieces" in parts:
    s["state"] = jax.block_until_ready(train.init_state(s["cfg"], s["agents"]))
    result["pieces"] = profile_pieces(s, repeats)
  if "methods" in parts:
    result["methods"] = profile_methods(s, repeats)
  result["peak_rss_mb"] = peak_rss_mb()
  return result


def _profile_trace(s: dict, out: str, repeats: int) -> dict:
  """The full step: compile, median time, and a jax.profiler trace of 3 steps read back."""
  import jax
  from cccjax import train
  step = train.make_train_step(s["cfg"], s["agents"])
  state = s["state"]
  args = lambda st: (s["world"], st, s["lab"], s["unl"])
  t = time.perf_counter()
  compiled = step.lower(*args(state)).compile()
  compile_s = time.perf_counter() - t
  for _ in range(2):
    state, _ = compiled(*args(state))
  jax.block_until_ready(state)
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    state, m = compiled(*args(state))
    jax.block_until_ready(state)
    times.append(time.perf_counter() - t)
  step_ms = 1e3 * float(np.median(times))
  trace_dir = os.path.join(out, "trace")
  jax.profiler.start_trace(trace_dir)
  for _ in range(3):
    state, m = compiled(*args(state))
    jax.block_until_ready(state)
  jax.profiler.stop_trace()
  hlo = compiled.as_text()
  with open(os.path.join(out, "train_step.hlo.txt"), "w") as f:
    f.write(hlo)
  breakdown = trace_breakdown(trace_dir, hlo, steps=3)
  return dict(compile_s=compile_s, step_ms=step_ms, trace_dir=trace_dir, trace=breakdown,
              **memory_mb(compiled))


def profile_text(p: dict, mach: dict) -> str:
  lines = [f"Profile of {p['preset']}, {p['scale']} scale, batch {p['batch']} on {machine_line(mach)}"
           f" (load average {mach.get('loadavg_1m', 0):.1f} at the start)"]
  if "step_ms" in p:
    lines.append(f"full train_step: {p['step_ms']:.1f} ms (median), compile {p['compile_s']:.1f} s,"
                 f" XLA temporaries {p.get('temp_mb', 0):.0f} MB; trace in {p['trace_dir']}")
  lines += ["", "Pieces, each jitted alone at the step's shapes ([E]: vmapped over the environments,",
           "factual and counterfactual; train.make_loss folds them into one batch). fwd+bwd:",
           "value_and_grad w.r.t.",
           "the parameters the piece trains.", "",
           f"{'piece':<78} {'fwd ms':>8} {'fwd+bwd':>8} {'share':>6} {'GFLOP*':>7} {'GFLOP/s':>8}"
           f" {'temp MB':>8}"]
  total = sum(r["fwdbwd_ms"] for r in p["pieces"]) or 1.0
  for r in p["pieces"]:
    lines.append(f"{r['piece']:<78} {r['fwd_ms']:>8.1f} {r['fwdbwd_ms']:>8.1f}"
                 f" {100 * r['fwdbwd_ms'] / total:>5.1f}% {r['gflop_fwdbwd']:>7.2f}"
                 f" {1e3 * r['gflop_fwdbwd'] / max(r['fwdbwd_ms'], 1e-9):>8.1f}"
                 f" {r.get('temp_mb_fwdbwd') or 0:>8.0f}")
  lines.append(f"{'sum of pieces':<78} {'':>8} {total:>8.1f}")
  lines.append("* executed FLOPs of fwd+bwd, the recomputation of rematerialised loop bodies included")
  if "step_ms" in p:
    lines.append(f"{'full step (one fused program)':<78} {'':>8} {p['step_ms']:>8.1f}")
  tr = p.get("trace")
  if tr:
    lines += ["", "The full step in the jax.profiler trace: self time of each XLA op (CPU time over all",
              f"threads, per step; {tr['busy_ms']:.0f} ms busy per {p['step_ms']:.0f} ms step), grouped"
              " by the JAX name stack:", ""]
    for name, ms in tr["categories"].items():
      lines.append(f"  {name:<40} {ms:>8.1f} ms  {100 * ms / tr['busy_ms']:>5.1f}%")
    lines += ["", "  by kind of work:"]
    for name, ms in tr["kinds"].items():
      lines.append(f"  {name:<40} {ms:>8.1f} ms  {100 * ms / tr['busy_ms']:>5.1f}%")
    lines += ["", "  by direction:"]
    for name, ms in tr["directions"].items():
      lines.append(f"  {name:<40} {ms:>8.1f} ms  {100 * ms / tr['busy_ms']:>5.1f}%")
    lines += ["", f"  ops run per step: {tr['ops_per_step']:.0f}; top ops:"]
    for r in tr["top_ops"][:15]:
      lines.append(f"  {r['ms']:>8.2f} ms  {r['op']:<28} {r['op_name'][-110:]}")
  if p["methods"]:
    lines += ["", "Full step with the method's terms switched on one at a time:", ""]
    base = p["methods"][0]["step_ms"]
    for r in p["methods"]:
      lines.append(f"{r['method']:<30} {r['step_ms']:>9.1f} ms  (+{r['step_ms'] - base:7.1f} ms"
                   f" over base)  compile {r['compile_s']:.1f} s")
  return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# Parent: subprocesses, tables


def export_revision(rev: str, dest: str) -> str:
  """The tree of git revision `rev` (cccjax and experiments) extracted into `dest`: its cccjax is
  what a --compare child imports. Returns the full commit hash."""
  root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                        check=True).stdout.strip()
  commit = subprocess.run(["git", "-C", root, "rev-parse", "--verify", rev + "^{commit}"],
                          capture_output=True, text=True)
  if commit.returncode:
    raise SystemExit(f"--compare {rev}: not a git revision of {root}")
  archive = subprocess.run(["git", "-C", root, "archive", "--format=tar", rev, "cccjax"],
                           capture_output=True, check=True).stdout
  subprocess.run(["tar", "-x", "-C", dest], input=archive, check=True)
  return commit.stdout.strip()


def run_child(spec: dict, timeout: float) -> dict:
  cmd = [sys.executable, "-m", "experiments.bench", "--_child", json.dumps(spec)]
  t = time.perf_counter()
  try:
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
  except subprocess.TimeoutExpired:
    return dict(spec, error=f"timed out after {timeout:.0f} s")
  for line in p.stdout.splitlines():
    if line.startswith(RESULT):
      return dict(json.loads(line[len(RESULT):]), wall_s=time.perf_counter() - t)
  tail = (p.stderr or p.stdout).strip().splitlines()[-5:]
  return dict(spec, error=f"exit {p.returncode}: " + " | ".join(tail))


def import_cccjax_from(source: str) -> str:
  """Makes `import cccjax` load the package under `source` (a --compare child's revision) and
  returns where it loaded from. `experiments/__init__` has already imported the working tree's
  package (for huge pages): it is dropped first, or every later submodule import would come from
  the working tree too, and the "base" would be the tree."""
  for name in [m for m in sys.modules if m == "cccjax" or m.startswith("cccjax.")]:
    del sys.modules[name]
  sys.path.insert(0, source)
  import cccjax
  got = os.path.dirname(os.path.dirname(os.path.abspath(cccjax.__file__)))
  if os.path.realpath(got) != os.path.realpath(source):
    raise RuntimeError(f"--compare: cccjax was imported from {got}, not from {source}")
  return got


def child_main(spec: dict) -> int:
  what = spec.pop("what")
  source = spec.pop("source_dir", None)
  if source:  # --compare: import cccjax from a checkout of another revision
    import_cccjax_from(source)
  cache = spec.pop("compilation_cache", None)
  if cache:  # --compare --rounds: later rounds load the program round 1 compiled
    import jax
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  fn = dict(train=bench_train, eval=bench_eval, sim=bench_sim, seeds=bench_seeds,
            matmul=None)[what]
  if what == "matmul":
    row = dict(kind="matmul", matmul_gflops=matmul_rate() / 1e9, peak_rss_mb=peak_rss_mb())
  else:
    row = fn(**spec)
  row["loadavg_1m"] = os.getloadavg()[0]
  print(RESULT + json.dumps(row), flush=True)
  return 0


def _row_key(r: dict) -> tuple:
  kind = r.get("kind") or r.get("what")
  return (kind, r.get("preset") or r.get("follower"), r.get("scale"), r.get("batch"),
          r.get("feature_dim"), r.get("seeds"))


def _row_order(r: dict) -> tuple:
  kind = r.get("kind") or r.get("what")
  scale = SCALES.index(r["scale"]) if r.get("scale") in SCALES else -1
  name = r.get("preset") or r.get("follower") or ""
  order = PRESETS.index(name) if name in PRESETS else 99
  return (("matmul", "train", "seeds", "eval", "sim").index(kind), scale, order, name,
          r.get("batch") or 0, r.get("feature_dim") or 0)


def machine_line(m: dict) -> str:
  return (f"{m['cpu']} (family/model {m.get('cpu_family_model', '?')}"
          f"{', AVX-512' if m.get('avx512') else ''}), {m['cores']} cores, {m['device']};"
          f" jax {m['jax']}, jaxlib {m['jaxlib']}, flax {m['flax']}"
          f"{'; huge pages' if m.get('huge_pages') else ''}")


def _f(v, fmt="{:.2f}"):
  return "n/a" if v is None else fmt.format(v)


def _section(rows, kind, header, cells, names, footnote) -> list[str]:
  """A markdown table of the rows of one kind (an error row keeps its names and the error)."""
  sel = [r for r in rows if (r.get("kind") or r.get("what")) == kind]
  if not sel:
    return []
  out = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
  for r in sel:
    row = names(r) + [f"error: {r['error'][:120]}"] if "error" in r else cells(r)
    row += [""] * (len(header) - len(row))
    out.append("| " + " | ".join(map(str, row)) + " |")
  return out + ([""] + [footnote] if footnote else []) + [""]


def tables(rows: list[dict], mach: dict, note: str) -> str:
  out = [f"Machine: {machine_line(mach)}." + (f" {note}" if note else ""), ""]
  mm = [r for r in rows if r.get("kind") == "matmul" and "error" not in r]
  if mm:
    out.append("Matmul rate (jitted 2048 x 2048 float32, best of 7): " +
               ", ".join(f"{r['matmul_gflops']:.0f}" for r in mm) + " GFLOP/s"
               " (at the start and end of each bench invocation; each train row divides by the"
               " rate measured in its own process).")
    out.append("")
  train_rows = [r for r in rows if r.get("kind") == "train" or r.get("what") == "train"]
  if train_rows:
    out += ["| preset | scale | batch | world | F | world build s | compile s | step s | CPU s/step |"
            " timed steps | episodes/s | GFLOP/step (XLA) | GFLOP/step | FLOP util | retraces |"
            " peak RSS MB |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in train_rows:
      names = f"| {r['preset']} | {r['scale']} | {r['batch']} | {r.get('world', '')} |" \
              f" {r.get('feature_dim', '')} |"
      if "error" in r:
        out.append(f"{names} error: {r['error'][:120]} |" + " |" * 10)
        continue
      world = f"{r['world_build_s'] + r['load_s']:.1f}" + ("" if r["world_cached"] else " (generated)")
      out.append(
          f"{names} {world} | {r['lower_compile_s']:.1f} |"
          f" {r['step_s']:.3f} | {_f(r.get('step_cpu_s'), '{:.3f}')} | {r['timed_steps']} |"
          f" {r['episodes_per_s']:.1f} |"
          f" {_f(r['gflop_xla'])} | {r['gflop']:.2f} | {100 * r['flop_util']:.1f}% |"
          f" {r['recompiles_warmup']} / {r['recompiles']} | {r['peak_rss_mb']:.0f} |")
    out += ["", "world build: generate or read the cached synthetic world, load it and put it on the"
            " device (never part of step time). compile: lower + compile of train_step, apart from"
            " the first run. step: median of the timed steps after 2 warm-up steps (fewer timed"
            " steps where a step is slow). episodes/s: labeled episodes (the ccc step also runs the"
            " unlabeled batch and the counterfactual environment). GFLOP (XLA): cost_analysis(),"
            " which counts each loop body once; GFLOP: the model's FLOPs counted on the jaxpr, scan"
            " bodies times their length, without the recomputation of rematerialised loop bodies;"
            " FLOP util = GFLOP / step / matmul rate measured in the same process."
            " retraces: compiles of train_step after its lower + compile (jax.monitoring), during the"
            " warm-up steps / during the timed steps.", ""]
  pairs = [r for r in rows if r.get("kind") == "compare"]
  if pairs:
    rev = pairs[0]["revision"]
    out += [f"Side by side: revision {rev[:10]} (base) against the working tree, one after the"
            " other in this invocation, same machine.", "",
            "| preset | scale | batch | world | F | step s base / tree | speedup |"
            " compile s base / tree | peak RSS MB base / tree |", "|---|---|---|---|---|---|---|---|---|"]
    for r in pairs:
      b, w = r["base"], r["tree"]
      names = f"| {r['preset']} | {r['scale']} | {r['batch']} | {r['world']} | {r['feature_dim']} |"
      if "error" in b or "error" in w:
        out.append(f"{names} error: {(b.get('error') or w.get('error'))[:120]} | | | |")
        continue
      speedup = r.get("speedup") or b["step_s"] / w["step_s"]
      spread = ""
      if len(r.get("ratios", [])) > 1:
        spread = f" ({min(r['ratios']):.2f}-{max(r['ratios']):.2f} over {len(r['ratios'])} rounds)"
      out.append(f"{names} {b['step_s']:.3f} / {w['step_s']:.3f} | {speedup:.2f}x{spread} |"
                 f" {b['lower_compile_s']:.1f} / {w['lower_compile_s']:.1f} |"
                 f" {b['peak_rss_mb']:.0f} / {w['peak_rss_mb']:.0f} |")
    out += [""]
  out += _section(
      rows, "seeds", ["seeds vmapped", "scale", "batch", "seeds", "compile s (one / vmapped)",
                      "step s (one)", "step s (vmapped)", "speedup over one after another"],
      lambda r: [r["preset"], r["scale"], r["batch"], r["seeds"],
                 f"{r['compile_one_s']:.1f} / {r['compile_vmapped_s']:.1f}",
                 f"{r['step_one_s']:.3f}", f"{r['step_vmapped_s']:.3f}", f"{r['speedup']:.2f}x"],
      lambda r: [r["preset"], r["scale"]],
      "speedup: seeds x (one seed's step) / (the vmapped step of all seeds); above 1, a sweep"
      " would gain from vmapping its seeds.")
  out += _section(
      rows, "eval", ["greedy eval", "scale", "batch", "horizon", "features", "compile s",
                     "episodes/s", "val_unseen s", "peak RSS MB"],
      lambda r: [r["follower"], r["scale"], r["batch"], r["horizon"], r["feature_dim"] or "none",
                 f"{r['compile_s']:.1f}", f"{r['episodes_per_s']:.0f}", f"{r['split_s']:.1f}",
                 f"{r['peak_rss_mb']:.0f}"],
      lambda r: [r["follower"], r["scale"]],
      "Real R2R val_unseen graphs, random parameters, random float16 features (val_unseen scans"
      " only).")
  out += _section(
      rows, "sim", ["simulator", "batch", "steps", "features", "compile s", "ms/step",
                    "env steps/s", "peak RSS MB"],
      lambda r: ["teacher walk", r["batch"], r["steps"], r["feature_dim"] or "none",
                 f"{r['compile_s']:.2f}", f"{r['step_time_ms']:.3f}",
                 f"{r['env_steps_per_s']:,.0f}", f"{r['peak_rss_mb']:.0f}"],
      lambda r: ["teacher walk"], "")
  return "\n".join(out)


def compare(args, mach: dict, specs: list[dict]) -> int:
  """--compare REV: every train spec measured with REV's cccjax, then with the working tree's,
  --rounds times in alternation (base, tree, base, tree, ...): a machine whose speed drifts
  between runs (shared hosts) moves both sides alike, and the speedup is the median of the
  rounds' ratios. Rounds after the first load both programs from a compilation cache."""
  import tempfile
  rows = [run_child(dict(what="matmul"), args.timeout_s)]
  with tempfile.TemporaryDirectory() as tmp, tempfile.TemporaryDirectory() as cache:
    rev = export_revision(args.compare, tmp)
    for spec in specs:
      label = " ".join(f"{k}={v}" for k, v in spec.items() if k not in ("cache_dir", "data_dir"))
      rounds = {"base": [], "tree": []}
      for r in range(args.rounds):
        for side, source in (("base", tmp), ("tree", None)):
          print(f"[bench] round {r + 1}/{args.rounds} {side}"
                f" ({rev[:10] if source else 'working tree'}) {label} ...", flush=True)
          child = dict(spec, source_dir=source) if source else dict(spec)
          if args.rounds > 1:  # the compile of round 1 is the one reported
            child["compilation_cache"] = os.path.join(cache, side)
          row = run_child(child, args.timeout_s)
          if "error" not in row and (row.get("source") == tmp) != (side == "base"):
            row = dict(spec, error=f"the {side} ran the cccjax in {row.get('source')}")
          rounds[side].append(row)
          print("[bench]   " + json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                                           for k, v in rounds[side][-1].items()
                                           if k != "step_times_s"}), flush=True)
      pair = {side: _merge_rounds(runs) for side, runs in rounds.items()}
      ok = [(b["step_s"], t["step_s"]) for b, t in zip(rounds["base"], rounds["tree"])
            if "error" not in b and "error" not in t]
      rows.append(dict(kind="compare", revision=rev, preset=spec["preset"], scale=spec["scale"],
                       batch=spec["batch"], world="r2r" if spec.get("data_dir") else "synthetic",
                       feature_dim=pair["tree"].get("feature_dim", spec.get("feature_dim")),
                       rounds=args.rounds, ratios=[b / t for b, t in ok],
                       speedup=statistics.median([b / t for b, t in ok]) if ok else None, **pair))
  rows.append(run_child(dict(what="matmul"), args.timeout_s))
  text = tables(rows, mach, args.note)
  with open(os.path.join(args.out, "compare.json"), "w") as f:
    json.dump(dict(machine=mach, note=args.note, rows=rows), f, indent=1)
  with open(os.path.join(args.out, "compare.md"), "w") as f:
    f.write(text + "\n")
  print(text)
  return 0


def _merge_rounds(runs: list[dict]) -> dict:
  """One side of a --compare row over its rounds: round 1's record (its compile is a real one),
  the step time the median of every round's, each round's step time kept."""
  first = dict(runs[0])
  good = [r for r in runs if "error" not in r]
  if "error" in first or not good:
    return first
  first["step_s"] = statistics.median([r["step_s"] for r in good])
  first["step_s_rounds"] = [r["step_s"] for r in good]
  first["peak_rss_mb"] = max(r["peak_rss_mb"] for r in good)
  return first


def parse_args(argv):
  p = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--presets", nargs="+", default=list(PRESETS))
  p.add_argument("--scales", nargs="+", default=list(SCALES), choices=("smoke", "cpu", "paper"))
  p.add_argument("--batches", nargs="+", type=int, default=list(BATCHES))
  p.add_argument("--only", nargs="+", choices=("train", "seeds", "eval", "sim"),
                 default=["train", "seeds", "eval", "sim"])
  p.add_argument("--seeds", type=int, default=3, help="seeds stacked in the 'seeds' rows")
  p.add_argument("--steps", type=int, default=10, help="timed train steps (after --warmup)")
  p.add_argument("--warmup", type=int, default=2)
  p.add_argument("--step_budget_s", type=float, default=60.0,
                 help="fewer timed steps (at least 3) where --steps would take longer")
  p.add_argument("--data", choices=("synthetic", "r2r"), default="synthetic",
                 help="train rows on the scale's synthetic world, or on the real R2R train split"
                      " and graphs (--data_dir) with random float16 features of --feature_dims")
  p.add_argument("--feature_dims", nargs="+", type=int, default=[2048],
                 help="with --data r2r: visual feature sizes (2048 ResNet; 512/768 CLIP/ViT; 0 none)")
  p.add_argument("--fresh_batches", action="store_true",
                 help="a new random batch at every timed step (as a run), not one fixed batch")
  p.add_argument("--rounds", type=int, default=1,
                 help="--compare: base and tree measured this many times in alternation; the"
                      " speedup is the median of the rounds' ratios")
  p.add_argument("--compare", metavar="REV",
                 help="time git revision REV's cccjax and the working tree's, one after the other,"
                      " for every train row, and tabulate the ratios")
  p.add_argument("--data_dir", default=os.path.join("..", "shared", "data", "r2r"))
  p.add_argument("--eval_feature_dim", type=int, default=2048)
  p.add_argument("--sim_feature_dims", nargs="+", type=int, default=[0, 2048])
  p.add_argument("--profile", action="store_true", help="profile one configuration instead")
  p.add_argument("--profile_config", default="sf_ccc:cpu:32", metavar="PRESET:SCALE:BATCH")
  p.add_argument("--profile_parts", nargs="+", choices=("trace", "pieces", "methods"),
                 default=["trace", "pieces"],
                 help="trace: the full step under jax.profiler, read back; pieces: each piece of the"
                      " loss jitted alone; methods: the full step with the method's terms one at a"
                      " time")
  p.add_argument("--repeats", type=int, default=5, help="timed repeats of each profiled piece")
  p.add_argument("--note", default="", help="a sentence for the tables, e.g. about machine load")
  p.add_argument("--append", action="store_true",
                 help="keep the rows of an earlier bench.json in --out (a re-measured configuration"
                      " replaces its old row), so a grid can be measured in parts")
  p.add_argument("--timeout_s", type=float, default=3600.0, help="per configuration")
  p.add_argument("--out", default=os.path.join("runs", "bench"))
  p.add_argument("--cache_dir", default=DEFAULT_CACHE)
  p.add_argument("--_child", help=argparse.SUPPRESS)
  return p.parse_args(argv)


def main(argv=None) -> int:
  args = parse_args(argv)
  if args._child:
    return child_main(json.loads(args._child))
  os.makedirs(args.out, exist_ok=True)
  mach = machine()
  if args.profile:
    preset, scale, batch = args.profile_config.split(":")
    p = profile(preset, scale, int(batch), args.out, args.repeats, args.profile_parts,
                args.cache_dir)
    text = profile_text(p, mach)
    name = f"profile_{preset}_{scale}_{batch}"
    with open(os.path.join(args.out, name + ".txt"), "w") as f:
      f.write(text)
    with open(os.path.join(args.out, name + ".json"), "w") as f:
      json.dump(dict(p, machine=mach), f, indent=1)
    print(text)
    return 0

  have_data = os.path.isdir(os.path.join(args.data_dir, "connectivity"))
  specs = [dict(what="matmul")]
  if args.data == "r2r" and not have_data:
    raise SystemExit(f"--data r2r: real R2R data not found at {args.data_dir} (pass --data_dir)")
  if "train" in args.only:
    extra = [dict()] if args.data == "synthetic" else [
        dict(data_dir=os.path.abspath(args.data_dir), feature_dim=d) for d in args.feature_dims]
    specs += [dict(what="train", preset=pr, scale=sc, batch=b, steps=args.steps,
                   warmup=args.warmup, step_budget_s=args.step_budget_s, cache_dir=args.cache_dir,
                   fresh_batches=args.fresh_batches, **e)
              for sc in args.scales for pr in args.presets for b in args.batches for e in extra]
  if args.compare:
    return compare(args, mach, [s for s in specs if s["what"] == "train"])
  if "seeds" in args.only:  # at the cpu scale, the sweeps' scale
    specs += [dict(what="seeds", preset=pr, scale="cpu", batch=32, seeds=args.seeds, steps=5,
                   cache_dir=args.cache_dir) for pr in args.presets if pr in ("sf_base", "sf_ccc")]
  followers = []
  for pr in args.presets:
    f = {"rcm": "envdrop"}.get(pr.split("_")[0], pr.split("_")[0])
    if f not in followers:
      followers.append(f)
  for what in ("eval", "sim"):
    if what in args.only and not have_data:
      print(f"skipping the {what} benchmark: real R2R graphs not found at {args.data_dir}"
            " (pass --data_dir)")
  if "eval" in args.only and have_data:
    specs += [dict(what="eval", follower=f, scale=sc, data_dir=args.data_dir,
                   feature_dim=args.eval_feature_dim, repeats=5, cache_dir=args.cache_dir)
              for sc in args.scales for f in followers]
  if "sim" in args.only and have_data:
    specs += [dict(what="sim", data_dir=args.data_dir, feature_dim=d, batch=64, steps=35,
                   cache_dir=args.cache_dir) for d in args.sim_feature_dims]
  specs.append(dict(what="matmul"))
  rows = []
  for spec in specs:
    label = " ".join(f"{k}={v}" for k, v in spec.items() if k not in ("cache_dir", "data_dir"))
    print(f"[bench] {label} ...", flush=True)
    row = run_child(spec, args.timeout_s)
    rows.append(row)
    print("[bench]   " + json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                                     for k, v in row.items() if k != "step_times_s"}), flush=True)
  path = os.path.join(args.out, "bench.json")
  if args.append and os.path.exists(path):
    with open(path) as f:
      old = json.load(f)["rows"]
    keys = {_row_key(r) for r in rows if r.get("kind") != "matmul"}
    rows = [r for r in old if _row_key(r) not in keys or r.get("kind") == "matmul"] + rows
    rows.sort(key=_row_order)
  text = tables(rows, mach, args.note)
  with open(path, "w") as f:
    json.dump(dict(machine=mach, note=args.note, rows=rows), f, indent=1)
  with open(os.path.join(args.out, "bench.md"), "w") as f:
    f.write(text + "\n")
  print(text)
  return 0


if __name__ == "__main__":
  sys.exit(main())
