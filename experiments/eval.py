"""Evaluate navigation agents on an R2R-layout split, or score a trajectory file.

  python -m experiments.eval --agent {stop,shortest,random} --data_dir DIR --split SPLIT \
      --out TRAJ.json --metrics-out M.json [--seed S]
  python -m experiments.eval --score TRAJ.json --data_dir DIR --split SPLIT --metrics-out M.json
  python -m experiments.eval --run RUN_DIR [--split SPLIT] [--checkpoint best|latest] \
      [--out TRAJ.json] [--captions-out CAPTIONS.json] [--metrics-out M.json]

The metrics file is one JSON object: ne, sr, osr, spl, tl, ndtw, sdtw, cls, n (rates as fractions);
with --run it also holds the speaker's scores under "speaker". --run rebuilds every agent from the
run directory alone (its config.json and checkpoints) and evaluates them jitted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import numpy as np

from cccjax import baselines, evaluate, metrics, sim, train
from cccjax.data import dataset as dataset_lib
from experiments.cli import DEFAULT_CACHE, UsageError, int_at_least

METRIC_KEYS = ("ne", "sr", "osr", "spl", "tl", "ndtw", "sdtw", "cls", "n")


def parse_args(argv):
  p = argparse.ArgumentParser(prog="python -m experiments.eval", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  what = p.add_mutually_exclusive_group(required=True)
  what.add_argument("--agent", choices=baselines.AGENTS, help="a baseline agent to run")
  what.add_argument("--score", metavar="TRAJ.json", help="score an R2R trajectory file")
  what.add_argument("--run", metavar="RUN_DIR", help="evaluate the agents of a training run")
  p.add_argument("--data_dir", help="directory in the R2R layout (with --run: the run's own)")
  p.add_argument("--features", help="with --run: override the run's feature store ('none' or a path)")
  p.add_argument("--checkpoint", choices=("best", "latest"), default="best")
  p.add_argument("--captions-out", dest="captions_out", help="speaker outputs, COCO-caption JSON")
  p.add_argument("--split", default="val_unseen")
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
  out = {k: summary[k] for k in METRIC_KEYS + tuple(extra)}
  print(json.dumps(out))
  if path:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
      json.dump(out, f, indent=1)


def run_agent(ds: dataset_lib.Dataset, split: str, agent: str, seed: int, out: str | None):
  e = ds.splits[split]
  world = sim.make_world(ds.graphs(), None)  # baselines do not look
  walk = jax.device_get(baselines.run_baseline_jit(
      world, e.take(np.arange(len(e))), agent, jax.random.key(seed)))
  if out:
    heading, elevation = evaluate.view_angles(walk.views)
    metrics.write_trajectories(out, e.instr_ids, metrics.trajectories_from_rollout(
        ds.index, e.scan, walk.nodes, walk.valid, heading, elevation))
  return metrics.summarize(per_episode_metrics(ds, split, walk.nodes, walk.valid))


def restore_run(run: str, splits, which: str = "best", data_dir: str | None = None,
                features: str | None = None, cache_dir: str = DEFAULT_CACHE):
  """(cfg, ds, agents, state, root) rebuilt from a run directory alone: its config.json and
  the `which` checkpoint ("best" falls back to "latest" when no best was saved)."""
  from cccjax import checkpoint, config as config_lib
  path = os.path.join(run, "config.json")
  if not os.path.exists(path):
    raise UsageError(f"--run {run}: not a run directory (no config.json)")
  with open(path) as f:
    record = json.load(f)
  cfg = config_lib.Config.from_json(record["config"])
  root = data_dir or record["data"]["root"]
  features = features or record["data"]["features"]
  ds = dataset_lib.load_dataset(root, splits=list(dict.fromkeys(["train", *splits])),
                                features=features, cache_dir=cache_dir)
  if ds.feature_dim != record["feature_dim"]:
    raise UsageError(f"features of dimension {ds.feature_dim}, but the run was trained with"
                     f" {record['feature_dim']} (--features {features})")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  like = train.state_template(cfg, agents)  # shapes only: the checkpoint holds the values
  state = None
  for name in ((which, "latest") if which == "best" else ("latest",)):
    d = os.path.join(run, "ckpt_best" if name == "best" else "ckpt")
    if os.path.isdir(d):
      state = checkpoint.Checkpoints(d).restore(like)
    if state is not None:
      break
  if state is None:
    raise UsageError(f"--run {run}: no restorable checkpoint")
  return cfg, ds, agents, state, root


def evaluate_run(args) -> dict:
  """Rebuilds the agents of a run directory and evaluates them on one split."""
  cfg, ds, agents, state, root = restore_run(args.run, [args.split], args.checkpoint,
                                             args.data_dir, args.features, args.cache_dir)
  world = sim.make_world(ds.graphs(), ds.features)
  eps = ds.splits[args.split]
  s = cfg.s
  summary, _, trajs = evaluate.evaluate_follower(
      evaluate.make_follower_eval(agents.follower, s.horizon), state.params["follower"], world,
      eps, s.eval_batch, ds.index)
  if args.out:
    metrics.write_trajectories(args.out, eps.instr_ids, trajs)
  texts = evaluate.split_texts(os.path.join(root, "annotations", f"R2R_{args.split}.json"))
  scores, hyps = evaluate.evaluate_speaker(
      evaluate.make_speaker_eval(agents.speaker, train.decode_limit(ds.splits["train"].tokens)),
      state.params["speaker"], world,
      eps, ds.vocab, s.eval_batch, texts)
  if args.captions_out:
    with open(args.captions_out, "w") as f:
      json.dump({p: [{"caption": h}] for p, h in sorted(hyps.items())}, f, indent=1)
  print(f"{cfg.preset} step {int(state.step)} on {args.split}: speaker " +
        ", ".join(f"{k} {v:.3f}" for k, v in scores.items() if v is not None))
  summary["speaker"] = scores
  return summary


def main(argv=None) -> int:
  args = parse_args(argv)
  try:
    if args.run:
      from cccjax import text_metrics
      text_metrics.start_meteor()  # its tables load while the agents are rebuilt and compiled
      summary = evaluate_run(args)
      write_metrics(args.metrics_out, summary, extra=("speaker",))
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
