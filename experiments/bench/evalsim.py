"""Greedy follower evaluation and simulator throughput on the real graphs."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from experiments.bench.machine import _median_time, peak_rss_mb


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
  from cccjax.models import ModelConfig, make_follower
  ds, feats, load_s = _eval_dataset(data_dir, feature_dim, cache_dir)
  world = sim.make_world(ds.graphs(), feats)
  s = config.SCALE_SETTINGS[scale]
  fol = make_follower(follower, ModelConfig(vocab_size=len(ds.vocab), **s.model), feature_dim)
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
    st = sim.reset(world, b.scan, b.start, b.heading, b.goal)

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
