"""One train configuration, run inside a child process: setup, train rows, vmapped seeds."""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from experiments.bench.flops import jaxpr_flops, model_flops, traced
from experiments.bench.machine import (CompileCounter, matmul_rate, memory_mb, peak_rss_mb,
                                      xla_flops)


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
  size of the official ResNet store at 2048), drawn in chunks: host memory is the store's.

  Read-only and 64-byte aligned, as a store opened from disk is (a memory map; .npy data starts
  at a multiple of 64): XLA:CPU then uses it in place, where it copies a writable or misaligned
  array (1.5 GB more at 2048-d; docs/performance.md, one copy of the store)."""
  rows = np.cumsum(ds.arrays["node_mask"].astype(bool).ravel()) - 1
  n = int(rows[-1]) + 1
  feats = _aligned_empty((n, 36, feature_dim), np.float16)
  rng = np.random.default_rng(seed)
  for i in range(0, n, 512):
    feats[i:i + 512] = rng.standard_normal((min(512, n - i), 36, feature_dim), np.float32)
  feats.flags.writeable = False
  mask = ds.arrays["node_mask"].astype(bool)
  feat_row = np.where(mask, rows.reshape(mask.shape), 0).astype(np.int32)
  return dataclasses.replace(ds, feat_row=feat_row, features=feats)


def _aligned_empty(shape: tuple[int, ...], dtype, align: int = 64) -> np.ndarray:
  """np.empty whose data starts at a multiple of `align` bytes (malloc's large blocks start 16
  bytes past a page)."""
  size = int(np.prod(shape)) * np.dtype(dtype).itemsize
  raw = np.empty(size + align, np.uint8)
  start = -raw.ctypes.data % align
  return raw[start:start + size].view(dtype).reshape(shape)


def build_setup(preset: str, scale: str, batch: int, cache_dir: str, data_dir: str | None = None,
                feature_dim: int | None = None) -> dict:
  """World, agents, initial state and one fixed labeled/unlabeled batch, as experiments.run has
  them (numpy batches from Episodes.take, transferred at each call). With `data_dir`: the real
  R2R train split and graphs, with random float16 features of `feature_dim` dims (0: none)."""
  import jax
  from cccjax import config, sim, train
  from cccjax.data import dataset, r2r
  cfg = config.make_config(preset, scale, batch=batch)
  # Read from the scale table, not the Config: `--compare REV` runs this code over older
  # revisions' package, whose Config left the scale's values unresolved.
  sizes = config.SCALE_SETTINGS[scale]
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
  # Revisions before unlabeled houses sample from the train scans (the same where a world has none).
  scans = ds.augmentation_scans() if hasattr(ds, "augmentation_scans") else ds.split_scans("train")
  unl = r2r.sample_paths(ds.arrays, ds.index, scans, 1000, seed=0)
  rng = np.random.default_rng(0)
  lab = tr.take(rng.choice(len(tr), cfg.batch, replace=False))
  u = unl.take(rng.choice(len(unl), sizes.unlabeled_batch, replace=False))
  return dict(cfg=cfg, sizes=sizes, ds=ds, world=world, agents=agents, state=state, lab=lab,
              unl=u, tr=tr, unl_all=unl,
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
  return dict(kind="train", preset=preset, scale=scale, batch=cfg.batch,
              unlabeled_batch=s["sizes"].unlabeled_batch,
              world="r2r" if data_dir else s["sizes"].world, feature_dim=s["world"].feature_dim,
              fresh_batches=fresh_batches, source=os.path.dirname(os.path.dirname(cccjax.__file__)),
              world_build_s=s["world_s"], world_cached=s["world_cached"], load_s=s["load_s"],
              init_s=s["init_s"], lower_s=lower_s, compile_s=compile_s,
              lower_compile_s=lower_s + compile_s, first_step_s=first_s, timed_steps=timed,
              warmup_steps=warmup, step_s=step_s, step_min_s=float(np.min(times)),
              step_times_s=times, step_cpu_s=float(np.median(cpu)),
              episodes_per_s=cfg.batch / step_s,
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
    yield (tr.take(rng.choice(len(tr), cfg.batch, replace=False)),
           unl.take(rng.choice(len(unl), s["sizes"].unlabeled_batch, replace=False)))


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
  out = dict(kind="seeds", preset=preset, scale=scale, batch=cfg.batch, seeds=seeds)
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
