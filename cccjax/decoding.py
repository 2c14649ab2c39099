"""Decoding a restored follower over a split: greedy rollouts, beam search and pragmatic
(speaker-rescored) search, each with its summary and its R2R trajectories (experiments.eval,
experiments.beam_table)."""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import jax
import numpy as np

from cccjax import beam, evaluate, experiment, metrics, models, sim
from cccjax.data.r2r import Episodes


ALPHAS = tuple(round(a / 10, 1) for a in range(11))  # the grid α is chosen on


def first(eps: Episodes, n: int | None) -> Episodes:
  """The split's first `n` episodes (all of them for None)."""
  return eps if n is None or n >= len(eps) else eps.subset(np.arange(n))


def timed_chunks(run, args, episodes, batch: int):
  """`evaluate.collect` over the split, and (compile s, steady episodes/s): the first batch is
  run once before the timed pass."""
  import time
  idx0, _ = next(evaluate.chunks(len(episodes), batch))
  t = time.perf_counter()
  jax.block_until_ready(run(*args, episodes.take(idx0)))
  compile_s = time.perf_counter() - t
  t = time.perf_counter()
  out = evaluate.collect(run, episodes, batch, *args)
  return out, compile_s, len(episodes) / (time.perf_counter() - t)


def search_split(cfg, agents, state, world, eps, width: int, speaker: bool):
  run = beam.make_beam_eval(agents.follower, agents.speaker, width, cfg.horizon)
  sp = state.params["speaker"] if speaker else None
  # Choice: the same number of rows per call at every width (the eval batch), one episode at least.
  return timed_chunks(run, (state.params["follower"], sp, world), eps,
                      max(1, cfg.eval_batch // width))


def pick_rows(tree, pick):
  r = np.arange(len(pick))
  return jax.tree.map(lambda x: x[r, pick], tree)


def choose_alpha(cfg, agents, state, world, seen, width: int) -> tuple[float, dict]:
  """α of the best val_seen SR on the grid (the smallest on ties), and each α's SR."""
  (c, per, f, s), _, _ = search_split(cfg, agents, state, world, seen, width, True)
  srs = {a: float(pick_rows(per["success"], beam.choose(f, s, c.ok, a)).mean()) for a in ALPHAS}
  return max(ALPHAS, key=lambda a: (srs[a], -a)), srs


def traversals(ds, eps, c, pick):
  """Each episode's physical traversal (node lists) and its length in metres."""
  a = ds.arrays
  nodes, lengths = [], []
  for e in range(len(eps)):
    s = int(eps.scan[e])
    end = c.nodes[e, pick[e]][c.valid[e, pick[e]]][-1]
    path, length = beam.traversal(a["dist"][s], a["next_hop"][s], a["nbr"][s], eps.start[e],
                                  c.visited[e], c.visited_ok[e], end)
    nodes.append(path)
    lengths.append(length)
  return nodes, np.asarray(lengths)


def decode_follower(cfg, ds, agents, state, world, eps, decode: str = "greedy", width: int = 1,
                    alpha: float | None = None, alpha_episodes: int | None = None):
  """(summary, or None without goals; the chosen routes; their physical traversals) as R2R
  trajectories. decode: "greedy"; "beam" (width `width`, the follower's best finished route);
  "pragmatic" (the same candidates rescored with the speaker, (1 - α) log P_f + α log P_s; with
  α None, chosen on val_seen's first `alpha_episodes` episodes, which `ds` must hold)."""
  has_goal = eps.has_goal
  if decode == "greedy":
    run = evaluate.make_follower_eval(agents.follower, cfg.horizon)
    (per, nodes, views, valid), compile_s, rate = timed_chunks(
        run, (state.params["follower"], world), eps, cfg.eval_batch)
    h, e = evaluate.view_angles(views)
    trajs = metrics.trajectories_from_rollout(ds.index, eps.scan, nodes, valid, h, e)
    if not has_goal:
      return None, trajs, trajs
    summary = metrics.summarize(per)
    summary.update(decode="greedy", tl_traversal=summary["tl"], spl_traversal=summary["spl"],
                   compile_s=compile_s, episodes_per_s=rate)  # a greedy route is its traversal
    return summary, trajs, trajs
  pragmatic = decode == "pragmatic"
  alpha, srs = (alpha if pragmatic else 0.0), None
  if pragmatic and alpha is None:
    alpha, srs = choose_alpha(cfg, agents, state, world, first(ds.splits["val_seen"],
                                                                 alpha_episodes), width)
  (c, per, f, s), compile_s, rate = search_split(cfg, agents, state, world, eps, width,
                                                 pragmatic)
  pick = beam.choose(f, s, c.ok, alpha)
  h, e = evaluate.view_angles(pick_rows(c.views, pick))
  trajs = metrics.trajectories_from_rollout(ds.index, eps.scan, pick_rows(c.nodes, pick),
                                            pick_rows(c.valid, pick), h, e)
  walks, walk_len = traversals(ds, eps, c, pick)
  vps = lambda e_, nodes: [[ds.index.viewpoints[int(eps.scan[e_])][n], 0.0, 0.0] for n in nodes]
  walk_trajs = [vps(i, w) for i, w in enumerate(walks)]
  if not has_goal:
    return None, trajs, walk_trajs
  chosen = pick_rows(per, pick)
  summary = metrics.summarize(chosen)
  d = ds.arrays["dist"][eps.scan, eps.start, eps.goal]
  summary.update(
      decode=decode, beam=width, alpha=alpha, compile_s=compile_s, episodes_per_s=rate,
      tl_traversal=float(walk_len.mean()),
      spl_traversal=float((chosen["success"] * d
                           / np.maximum(np.maximum(walk_len, d), 1e-9)).mean()),
      candidates=float(c.ok.sum(1).mean()),
      oracle_sr=float(np.where(c.ok, per["success"], 0).max(1).mean()))
  if pragmatic:  # the same search's follower-only choice, for comparison
    summary["beam_sr"] = float(pick_rows(per["success"], beam.choose(f, s, c.ok, 0.0)).mean())
  if srs is not None:
    summary["val_seen_sr_by_alpha"] = {str(a): v for a, v in srs.items()}
  return summary, trajs, walk_trajs


class RunEvaluation(NamedTuple):
  """`evaluate_run`'s result."""
  cfg: Any  # the run's Config
  step: int  # the restored checkpoint's step
  dataset: Any  # the run's data (data.dataset.Dataset)
  episodes: Episodes  # what was evaluated
  summary: dict | None  # R2R metrics and the speaker's scores ("speaker"); None without goals
  trajectories: list  # the chosen routes as R2R trajectories
  traversals: list  # every viewpoint the decoding visited, in order (beam search's rule)
  captions: dict | None  # path_id -> the speaker's greedy instruction (None without goals)


def evaluate_run(workdir: str, split: str = "val_unseen", checkpoint: str = "best",
                 decode: str = "greedy", width: int = 1, alpha: float | None = None,
                 episodes: int | None = None, data_dir: str | None = None,
                 features: str | None = None,
                 cache_dir: str = experiment.DEFAULT_CACHE) -> RunEvaluation:
  """The agents of a run directory, rebuilt from it alone, on the first `episodes` of `split`:
  the follower decoded as `decode_follower` does, and (with goals) the speaker's greedy
  instructions scored against the split's."""
  splits = [split] + (["val_seen"] if decode == "pragmatic" and alpha is None else [])
  cfg, ds, agents, state, root = experiment.restore_run(workdir, splits, checkpoint, data_dir,
                                                        features, cache_dir)
  world = sim.make_world(ds.graphs(), ds.features)
  eps = first(ds.splits[split], episodes)
  summary, trajs, walks = decode_follower(cfg, ds, agents, state, world, eps, decode, width, alpha,
                                          episodes)
  captions = None
  if summary is not None:
    texts = evaluate.split_texts(os.path.join(root, "annotations", f"R2R_{split}.json"))
    spk_eval = evaluate.make_speaker_eval(agents.speaker,
                                          models.decode_limit(ds.splits["train"].tokens))
    summary["speaker"], captions = evaluate.evaluate_speaker(
        spk_eval, state.params["speaker"], world, eps, ds.vocab, cfg.eval_batch, texts)
  return RunEvaluation(cfg, int(state.step), ds, eps, summary, trajs, walks, captions)
