"""Evaluate navigation agents on an R2R-layout split, or score a trajectory file.

  python -m experiments.eval --agent {stop,shortest,random} --data_dir DIR --split SPLIT \
      --out TRAJ.json --metrics-out M.json [--seed S]
  python -m experiments.eval --score TRAJ.json --data_dir DIR --split SPLIT --metrics-out M.json
  python -m experiments.eval --run RUN_DIR [--split SPLIT] [--checkpoint best|latest] \
      [--decode greedy|beam|pragmatic] [--beam W] [--alpha A] [--episodes N] \
      [--out TRAJ.json] [--traversal-out TRAJ.json] [--captions-out CAPTIONS.json] \
      [--metrics-out M.json]

The metrics file is one JSON object: ne, sr, osr, spl, tl, ndtw, sdtw, cls, n (rates as fractions);
with --run it also holds the speaker's scores under "speaker". --run rebuilds every agent from the
run directory alone (its config.json and checkpoints) and evaluates them jitted.

--decode beam runs a beam search of width W and takes the follower's best finished route;
pragmatic rescores the candidates with the speaker, (1 - A) log P_f + A log P_s (both normalised);
without --alpha, A is chosen on val_seen. --out holds the chosen routes, --traversal-out every
viewpoint the search visited in order (the R2R leaderboard's rule for beam search: submit that
one), whose length is reported as tl_traversal / spl_traversal. On a split without goals (R2R
test) only the trajectory files are written, checked by the R2R format check first.

  python -m experiments.eval --run RUN_DIR --label-paths N --out aug.json [--seed S]

writes an augmentation file in the R2R annotation format: N shortest paths of 4-6 edges between
training viewpoints (the run's unlabeled sampler), each with the speaker's greedy instruction;
`experiments.run --aug aug.json` trains on it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import numpy as np

from cccjax import decoding, evaluate, experiment, metrics, models, sim, walkers, xla
from cccjax.data import dataset as dataset_lib
from cccjax.data.jsonio import write_json
from experiments.cli import DEFAULT_CACHE, UsageError, int_at_least, unit_float

METRIC_KEYS = ("ne", "sr", "osr", "spl", "tl", "ndtw", "sdtw", "cls", "n")
RUN_KEYS = ("decode", "beam", "alpha", "tl_traversal", "spl_traversal", "candidates", "oracle_sr",
            "beam_sr", "val_seen_sr_by_alpha", "compile_s", "episodes_per_s")


def parse_args(argv):
  p = argparse.ArgumentParser(prog="python -m experiments.eval", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  what = p.add_mutually_exclusive_group(required=True)
  what.add_argument("--agent", choices=walkers.AGENTS, help="a baseline agent to run")
  what.add_argument("--score", metavar="TRAJ.json", help="score an R2R trajectory file")
  what.add_argument("--run", metavar="RUN_DIR", help="evaluate the agents of a training run")
  p.add_argument("--data_dir", help="directory in the R2R layout (with --run: the run's own)")
  p.add_argument("--features", help="with --run: override the run's feature store ('none' or a path)")
  p.add_argument("--checkpoint", choices=("best", "latest"), default="best")
  p.add_argument("--captions-out", dest="captions_out", help="speaker outputs, COCO-caption JSON")
  p.add_argument("--split", default="val_unseen")
  p.add_argument("--decode", choices=("greedy", "beam", "pragmatic"), default="greedy",
                 help="with --run: how the follower chooses its route")
  p.add_argument("--beam", type=int_at_least(1), default=1, help="beam width W")
  p.add_argument("--alpha", type=unit_float, help="speaker weight (pragmatic; default: chosen"
                 " on val_seen)")
  p.add_argument("--episodes", type=int_at_least(1), help="with --run: only the split's first N")
  p.add_argument("--label-paths", dest="label_paths", type=int_at_least(1), metavar="N",
                 help="with --run and --out: write N speaker-labelled training paths")
  p.add_argument("--traversal-out", dest="traversal_out",
                 help="with --run: the search's physical traversal, R2R trajectory JSON")
  p.add_argument("--out", help="trajectory file to write (with --agent)")
  p.add_argument("--metrics-out", dest="metrics_out", help="metrics JSON to write")
  p.add_argument("--seed", type=int_at_least(0), default=0)
  p.add_argument("--cache_dir", default=DEFAULT_CACHE)
  return p.parse_args(argv)


def per_episode_metrics(ds: dataset_lib.Dataset, split: str, nodes, valid) -> dict:
  e = ds.splits[split]
  return jax.device_get(jax.jit(metrics.navigation_metrics)(
      ds.arrays["dist"], e.scan, nodes, valid, e.start, e.goal, e.path, e.path_len))


def write_metrics(path: str | None, summary: dict, extra=()) -> None:
  out = {k: summary[k] for k in METRIC_KEYS + tuple(extra) if k in summary}
  print(json.dumps(out))
  if path:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
      json.dump(out, f, indent=1)


def run_agent(ds: dataset_lib.Dataset, split: str, agent: str, seed: int, out: str | None):
  e = ds.splits[split]
  world = sim.make_world(ds.graphs(), None)  # baselines do not look
  walk = jax.device_get(walkers.run_baseline_jit(
      world, e.take(np.arange(len(e))), agent, jax.random.key(seed)))
  if out:
    heading, elevation = evaluate.view_angles(walk.views)
    metrics.write_trajectories(out, e.instr_ids, metrics.trajectories_from_rollout(
        ds.index, e.scan, walk.nodes, walk.valid, heading, elevation))
  return metrics.summarize(per_episode_metrics(ds, split, walk.nodes, walk.valid))


def label_paths(args) -> None:
  """The augmentation file of --label-paths, checked as `run --aug` reads it before it is written."""
  from cccjax.data import r2r
  if not args.out:
    raise UsageError("--label-paths needs --out FILE")
  cfg, ds, agents, state, _ = experiment.restore_run(args.run, [], args.checkpoint,
                                                     args.data_dir, args.features, args.cache_dir)
  world = sim.make_world(ds.graphs(), ds.features)
  paths = r2r.sample_paths(ds.arrays, ds.index, ds.augmentation_scans(), args.label_paths,
                           seed=args.seed, min_edges=cfg.path_min_edges,
                           max_edges=cfg.path_max_edges)
  # Choice: greedy instructions (deterministic; EnvDrop's file came from its speaker's decoding).
  run = evaluate.make_speaker_eval(agents.speaker, models.decode_limit(ds.splits["train"].tokens))
  records = []
  for idx, real in evaluate.chunks(len(paths), cfg.eval_batch):
    toks = jax.device_get(run(state.params["speaker"], world, paths.take(idx)))
    for j in range(real):
      e = int(idx[j])
      s, n = int(paths.scan[e]), int(paths.path_len[e])
      nodes = [int(v) for v in paths.path[e, :n]]
      records.append(dict(
          scan=ds.index.scans[s], path_id=e, heading=float(paths.heading[e]),
          path=[ds.index.viewpoints[s][v] for v in nodes],
          distance=float(sum(ds.arrays["dist"][s, u, v] for u, v in zip(nodes, nodes[1:]))),
          instructions=[ds.vocab.decode(toks[j])]))
  write_json(args.out, records, indent=1, check=lambda tmp: r2r.check_path_edges(
      r2r.load_episodes(tmp, ds.index, ds.vocab), ds.arrays, tmp))
  print(f"{cfg.preset} step {int(state.step)}: {len(records)} labelled paths -> {args.out}")


def evaluate_run(args) -> dict | None:
  """`decoding.evaluate_run` on the command line's run and split, with its files written."""
  r = decoding.evaluate_run(args.run, args.split, args.checkpoint, args.decode, args.beam,
                            args.alpha, args.episodes, args.data_dir, args.features,
                            args.cache_dir)
  ds, eps = r.dataset, r.episodes
  # The R2R format check (the test server's) before a file takes its name.
  check = lambda path: metrics.check_trajectory_file(path, eps, ds.index, nbr=ds.arrays["nbr"],
                                                     nbr_mask=ds.arrays["nbr_mask"])
  for path, t in ((args.out, r.trajectories), (args.traversal_out, r.traversals)):
    if path:
      metrics.write_trajectories(path, eps.instr_ids, t, check=check)
  if r.summary is None:
    print(f"{r.cfg.preset} step {r.step} on {args.split} ({len(eps)} episodes, no goals):"
          f" trajectories written; score them on the R2R test server")
    return None
  if args.captions_out:
    with open(args.captions_out, "w") as f:
      json.dump({p: [{"caption": h}] for p, h in sorted(r.captions.items())}, f, indent=1)
  print(f"{r.cfg.preset} step {r.step} on {args.split}: speaker " +
        ", ".join(f"{k} {v:.3f}" for k, v in r.summary["speaker"].items() if v is not None))
  return r.summary


def main(argv=None) -> int:
  args = parse_args(argv)
  xla.use_compilation_cache(args.cache_dir)  # the run's programs, where it compiled them here
  try:
    if args.run:
      from cccjax import text_metrics
      if args.label_paths:
        label_paths(args)
        return 0
      text_metrics.start_meteor()  # its tables load while the agents are rebuilt and compiled
      summary = evaluate_run(args)
      if summary is not None:
        write_metrics(args.metrics_out, summary, extra=RUN_KEYS + ("speaker",))
      return 0
    if not args.data_dir:
      raise UsageError("--data_dir is required with --agent and --score")
    if not os.path.isdir(args.data_dir):
      raise UsageError(f"--data_dir {args.data_dir}: directory not found")
    if args.score and not os.path.exists(args.score):
      raise UsageError(f"--score {args.score}: file not found")
    ds = dataset_lib.load_dataset(args.data_dir, splits=[args.split], features="none",
                                  cache_dir=args.cache_dir)
    if not ds.splits[args.split].has_goal:
      raise UsageError(f"split {args.split!r} has no goals (R2R test): score it on the server")
    if args.agent:
      summary = run_agent(ds, args.split, args.agent, args.seed, args.out)
    else:
      _, summary = metrics.score_trajectory_file(
          args.score, ds.splits[args.split], ds.index, ds.arrays["dist"],
          nbr=ds.arrays["nbr"], nbr_mask=ds.arrays["nbr_mask"])
  except (UsageError, ValueError, FileNotFoundError) as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  write_metrics(args.metrics_out, summary)
  return 0


if __name__ == "__main__":
  sys.exit(main())
