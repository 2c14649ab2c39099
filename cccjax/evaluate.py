"""Jitted evaluation: greedy follower rollouts and greedy speaker decoding over whole splits.

Splits are cut into fixed-size batches (the last one padded and masked), so each evaluator
compiles once and serves every split.
"""

from __future__ import annotations

import collections
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cccjax import losses, metrics, rollout, sim, text_metrics, walkers, xla
from cccjax.constants import LEVEL_ROW, NUM_HEADINGS, PAD, VIEW_STEP
from cccjax.data.r2r import Batch, Episodes
from cccjax.data.vocab import Vocab


def chunks(n: int, batch: int):
  """(indices padded to `batch`, number of real ones) over range(n)."""
  for start in range(0, n, batch):
    idx = np.arange(start, min(start + batch, n))
    real = len(idx)
    yield np.concatenate([idx, np.zeros(batch - real, idx.dtype)]), real


def view_angles(views):
  views = np.asarray(views)
  return (views % NUM_HEADINGS) * VIEW_STEP, (views // NUM_HEADINGS - LEVEL_ROW) * VIEW_STEP


def make_follower_eval(follower, horizon: int) -> Callable:
  """(params, world, batch) -> (per-episode metrics, nodes, views, valid), jitted."""

  @functools.partial(jax.jit, compiler_options=xla.compiler_options())
  def run(params, world: sim.World, batch: Batch):
    tokens = batch.tokens
    ro = rollout.follow(follower, params, world, batch, tokens, tokens != PAD, jax.random.key(0),
                        "greedy", horizon, train=False)
    per = metrics.navigation_metrics(world.graphs.dist, batch.scan, ro.nodes.T, ro.valid.T,
                                     batch.start, batch.goal, batch.path,
                                     batch.path_len)
    return per, ro.nodes.T, ro.views.T, ro.valid.T

  return run


def collect(run, episodes: Episodes, batch: int, *args):
  """`run(*args, batch)` over the whole split in fixed-size batches: its outputs (any pytree of
  arrays with a leading batch axis) for the real episodes, concatenated, on the host."""
  outs = [jax.tree.map(lambda x: x[:real], jax.device_get(run(*args, episodes.take(idx))))
          for idx, real in chunks(len(episodes), batch)]
  return jax.tree.map(lambda *x: np.concatenate(x), *outs)


def evaluate_follower(run, params, world, episodes: Episodes, batch: int, index=None):
  """Summary, per-episode metrics and (if `index` is given) R2R-format trajectories."""
  per, nodes, views, valid = collect(run, episodes, batch, params, world)
  trajs = None
  if index is not None:
    h, e = view_angles(views)
    trajs = metrics.trajectories_from_rollout(index, episodes.scan, nodes, valid, h, e)
  return metrics.summarize(per), per, trajs


def evaluate_baseline(world, episodes: Episodes, agent: str, seed: int) -> dict:
  """A baseline agent (REFERENCE D2) over the whole split in one batch (they are cheap)."""
  b = episodes.take(np.arange(len(episodes)))
  w = jax.device_get(walkers.run_baseline_jit(world, b, agent, jax.random.key(seed)))
  per = jax.jit(metrics.navigation_metrics)(world.graphs.dist, b.scan, w.nodes, w.valid,
                                            b.start, b.goal, b.path, b.path_len)
  return metrics.summarize(jax.device_get(per))


# ---------------------------------------------------------------------------------------------
# Speaker


def path_groups(episodes: Episodes) -> dict[str, list[int]]:
  """path_id -> episode indices (one path, several instructions)."""
  groups = collections.defaultdict(list)
  for i, iid in enumerate(episodes.instr_ids):
    groups[iid.rsplit("_", 1)[0]].append(i)
  return dict(groups)


def make_speaker_eval(speaker, max_len: int) -> Callable:
  @functools.partial(jax.jit, compiler_options=xla.compiler_options())
  def run(params, world: sim.World, batch: Batch):
    route = rollout.route_of_batch(world, batch)
    mem, mask = speaker.encode(params, route.pano, route.act, route.mask)
    return speaker.greedy(params, mem, mask, max_len).tokens
  return run


def evaluate_speaker(run, params, world, episodes: Episodes, vocab: Vocab, batch: int,
                     texts: dict[str, list[str]]):
  """Greedy instructions for each path of the split, scored against its human instructions.

  texts: path_id -> human instructions (raw strings, from the split file).
  """
  groups = path_groups(episodes)
  pids = sorted(groups)
  order = np.array([groups[p][0] for p in pids])
  hyps = {}
  for idx, real in chunks(len(order), batch):
    toks = jax.device_get(run(params, world, episodes.take(order[idx])))
    for j in range(real):
      hyps[pids[idx[j]]] = vocab.decode(toks[j])
  scores = text_metrics.caption_metrics({p: texts[p] for p in pids}, hyps)
  return scores, hyps


def split_texts(path: str) -> dict[str, list[str]]:
  """path_id -> the human instructions of a split file."""
  from cccjax.data.r2r import read_split
  return {str(item["path_id"]): list(item["instructions"]) for item in read_split(path)}


def most_frequent_instruction(texts: dict[str, list[str]]) -> str:
  """The trivial speaker: the most frequent training instruction (after tokenisation)."""
  from cccjax.data.vocab import split_sentence
  counts = collections.Counter(" ".join(split_sentence(t)) for ts in texts.values() for t in ts)
  return counts.most_common(1)[0][0]


# ---------------------------------------------------------------------------------------------
# Creator


def make_creator_eval(creator, use_reference: bool) -> Callable:
  """(params, world, batch, key) -> (λ (B, T, 36), route mask (B, T)); the reference scene of
  each episode is another episode's route at the same step (a fixed permutation per key)."""

  @functools.partial(jax.jit, compiler_options=xla.compiler_options())
  def run(params, world: sim.World, batch: Batch, key):
    route = rollout.route_of_batch(world, batch)
    B = route.mask.shape[0]
    pano = route.pano.dense()
    ref = pano[jax.random.permutation(key, B)] if use_reference else None
    tokens = batch.tokens
    _, lam = creator.create(params, pano, route.act, route.mask, ref, tokens,
                            tokens != PAD)
    return lam, route.mask

  return run


def keep_scores(lam: np.ndarray, mask: np.ndarray, truth: list[list[list[int]]]) -> dict:
  """How λ keeps the views that show a named landmark (truth: per episode, per step, views)
  and replaces the rest: mean λ on each group and the AUC of λ as a landmark detector."""
  pos, neg = [], []
  for b in range(lam.shape[0]):
    for t in range(int(mask[b].sum())):
      views = set(truth[b][t]) if t < len(truth[b]) else set()
      for v in range(lam.shape[2]):
        (pos if v in views else neg).append(float(lam[b, t, v]))
  pos, neg = np.array(pos), np.array(neg)
  if len(pos) == 0 or len(neg) == 0:
    return dict(keep_landmark=None, keep_other=None, auc=None, n_landmark_views=len(pos))
  # AUC = P(λ of a landmark view > λ of another view), ties counted half.
  order = np.argsort(np.concatenate([pos, neg]), kind="stable")
  ranks = np.empty(len(order))
  ranks[order] = np.arange(1, len(order) + 1)
  allv = np.concatenate([pos, neg])
  for v in np.unique(allv):  # average ranks of ties
    tie = allv == v
    ranks[tie] = ranks[tie].mean()
  auc = (ranks[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg))
  return dict(keep_landmark=float(pos.mean()), keep_other=float(neg.mean()), auc=float(auc),
              n_landmark_views=int(len(pos)))


# ---------------------------------------------------------------------------------------------
# Path sampler (APS)


def make_aps_check(agents, low_teacher_horizon: int) -> Callable:
  """(params, world, batch, key) -> dict of (B,) arrays: the follower's loss (teacher-forced CE
  summed over steps) on π_APS's path from each episode's start (`sampled`) and on the episode's
  own shortest path of the same length (`shortest`), both labelled by the speaker's greedy
  decoding, and the sampled paths' moves and target moves. Evaluation mode: no dropout, so
  only the sampler's draw (`key`) is random. An adversarial sampler has sampled > shortest.
  The teacher runs for the paths' width, or `low_teacher_horizon` for a low-level follower (as
  in training: its turns take steps)."""
  fol, spk = agents.follower, agents.speaker

  @functools.partial(jax.jit, compiler_options=xla.compiler_options())
  def run(params, world: sim.World, batch: Batch, key):
    paths = rollout.sample_paths(agents.sampler, params["sampler"], world, batch, key, False)
    both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), batch,
                        rollout.path_episodes(batch, paths))
    route = rollout.route_of_batch(world, both)
    mem, mask = spk.encode(params["speaker"], route.pano, route.act, route.mask)
    dec = spk.greedy(params["speaker"], mem, mask, both.tokens.shape[1])
    horizon = low_teacher_horizon if fol.low_level else both.path.shape[1]
    ro = rollout.follow(fol, params["follower"], world, both, dec.tokens, dec.tok_mask,
                        jax.random.key(0), "teacher", horizon, train=False)
    loss = losses.il_per_episode(ro)
    B = batch.scan.shape[0]
    return dict(shortest=loss[:B], sampled=loss[B:], moves=paths.length - 1,
                target=jnp.asarray(batch.path_len) - 1)

  return run


def aps_summary(out: dict) -> dict:
  """Means of `make_aps_check`'s output; `gap` = sampled - shortest over the pairs whose
  sampled path reached its target length (same start, same number of edges)."""
  full = out["moves"] == out["target"]
  gap = out["sampled"][full] - out["shortest"][full]
  return dict(sampled=float(out["sampled"].mean()), shortest=float(out["shortest"].mean()),
              full_length=float(full.mean()), gap=float(gap.mean()) if full.any() else None,
              moves=float(out["moves"].mean()))
