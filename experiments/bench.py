"""Benchmarks (not tests): simulator throughput and train_step time, compile apart from steady state.

  python -m experiments.bench --sim [--data_dir ../shared/data/r2r] [--feature_dim 2048]
  python -m experiments.bench --train sf_base sf_ccc [--scale cpu] [--batch 32]

Writes one JSON object per measurement to --out (default runs/bench.jsonl) and prints a markdown
table with the machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import numpy as np

from experiments import run as run_cli


def _machine() -> dict:
  import jax
  cpu = platform.processor() or platform.machine()
  try:
    with open("/proc/cpuinfo") as f:
      cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
  except (OSError, StopIteration):
    pass
  return dict(cpu=cpu, cores=os.cpu_count(), device=jax.devices()[0].device_kind,
              jax=jax.__version__)


def _timed(fn, *args, repeats: int = 10):
  import jax
  t = time.perf_counter()
  jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t)
  return first, float(np.median(times))


def bench_sim(data_dir: str, feature_dim: int, batch: int, steps: int, cache_dir: str) -> dict:
  """Teacher-driven panoramic episodes over real graphs: observe + teacher + step per step."""
  import jax
  import jax.numpy as jnp
  from cccjax import sim
  from cccjax.data import dataset
  t = time.perf_counter()
  ds = dataset.load_dataset(data_dir, splits=["val_unseen"], features="none", cache_dir=cache_dir)
  load_s = time.perf_counter() - t
  R = int(ds.arrays["node_mask"].sum())
  feats = None
  if feature_dim:
    feats = jax.block_until_ready(  # drawn before timing: async dispatch would bill it to compile
        jax.random.normal(jax.random.key(0), (R, 36, feature_dim), jnp.float16))
    mask = ds.arrays["node_mask"]
    rows = (np.cumsum(mask.ravel()) - 1).reshape(mask.shape)
    ds = dataclasses.replace(ds, feat_row=np.where(mask, rows, 0).astype(np.int32))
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

  first, steady = _timed(episode, world, b)
  return dict(kind="sim", batch=batch, steps=steps, feature_dim=feature_dim,
              graph_load_s=load_s, compile_s=first - steady, step_time_ms=1e3 * steady / steps,
              env_steps_per_s=batch * steps / steady)


def bench_train(preset: str, scale: str, batch: int | None, cache_dir: str) -> dict:
  import jax
  from cccjax import config, sim, train
  from cccjax.data import dataset, r2r, synthetic
  cfg = config.make_config(preset, scale, batch=batch)
  root = synthetic.ensure_world(os.path.join(cache_dir, "worlds"), cfg.s.world, 0)
  ds = dataset.load_dataset(root, splits=["train"], cache_dir=cache_dir)
  world = sim.make_world(ds.graphs(), ds.features)
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  state = train.init_state(cfg, agents)
  unl = r2r.sample_paths(ds.arrays, ds.index, ds.split_scans("train"), 256, seed=0)
  tr = ds.splits["train"]
  lab, u = tr.take(np.arange(cfg.batch_size)), unl.take(np.arange(cfg.s.unlabeled_batch))
  step = train.make_train_step(cfg, agents)
  t = time.perf_counter()
  compiled = step.lower(world, state, lab, u).compile()
  compile_s = time.perf_counter() - t
  flops = (compiled.cost_analysis() or {}).get("flops")
  times = []
  for i in range(8):
    t = time.perf_counter()
    state, m = step(world, state, lab, u)
    jax.block_until_ready(state)
    times.append(time.perf_counter() - t)
  steady = float(np.median(times[2:]))
  return dict(kind="train", preset=preset, scale=scale, batch=cfg.batch_size, compile_s=compile_s,
              step_s=steady, episodes_per_s=cfg.batch_size / steady,
              gflop_per_step=None if flops is None else flops / 1e9)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__)
  p.add_argument("--sim", action="store_true")
  p.add_argument("--train", nargs="*", default=[])
  p.add_argument("--data_dir", default=os.path.join("..", "shared", "data", "r2r"))
  p.add_argument("--feature_dim", type=int, default=0)
  p.add_argument("--batch", type=int)
  p.add_argument("--scale", default="cpu")
  p.add_argument("--out", default=os.path.join("runs", "bench.jsonl"))
  p.add_argument("--cache_dir", default=run_cli.DEFAULT_CACHE)
  args = p.parse_args(argv)
  rows = []
  if args.sim:
    rows.append(bench_sim(args.data_dir, args.feature_dim, args.batch or 64, 35, args.cache_dir))
  for preset in args.train:
    rows.append(bench_train(preset, args.scale, args.batch, args.cache_dir))
  machine = _machine()
  os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
  with open(args.out, "a") as f:
    for r in rows:
      f.write(json.dumps({**r, **machine}) + "\n")
  print(f"machine: {machine}")
  for r in rows:
    print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
