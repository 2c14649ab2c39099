"""Train a preset: `python -m experiments.run --preset sf_ccc` (synthetic world, cpu scale).

A command line over `cccjax.experiment.train_and_evaluate`: the run directory holds
config.json, metrics.jsonl, checkpoints (latest, best val_unseen SR), plots and the final results
table; started again on the same directory, a run resumes from its latest checkpoint and ends
exactly as an uninterrupted run would.

Training is data parallel over every device. With --coordinator_address, --num_processes and
--process_id, one such process per machine trains over the devices of all of them: each builds
the same batches from the seed and feeds its own rows; process 0 writes the run directory's
files (orbax writes the checkpoints from every process, as it needs).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from experiments.cli import (DEFAULT_CACHE, UsageError, build_config, exit_code, int_at_least,
                             list_presets)


def parse_args(argv):
  from cccjax.config import SCALES
  p = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__)
  p.add_argument("--preset", default="sf_ccc")
  p.add_argument("--list", action="store_true", help="print every preset with its paper row")
  p.add_argument("--data", choices=("synthetic", "r2r"), default="synthetic")
  p.add_argument("--data_dir", help="R2R-layout directory (default: the synthetic world's cache)")
  p.add_argument("--features", default="auto",
                 help="feature store path, 'none' (angle features only) or 'auto'")
  p.add_argument("--scale", choices=SCALES, default="cpu")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--world_seed", type=int_at_least(0), default=0, help="seed of the synthetic world")
  p.add_argument("--workdir", help="run directory (default: runs/<preset>-<scale>-seed<seed>)")
  p.add_argument("--steps", type=int, help="training steps (default: the scale's)")
  p.add_argument("--ckpt_every", type=int_at_least(1), help="steps between checkpoints (default: min(eval, 200))")
  p.add_argument("--cache_dir", default=DEFAULT_CACHE,
                 help="synthetic worlds, parsed graphs and compiled programs (xla/; a later run"
                      " of the same programs loads them; CCCJAX_COMPILE_CACHE=0: off)")
  p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                 help="config overrides, e.g. --set lr=3e-4 w_cycle=0.5")
  p.add_argument("--aug", metavar="FILE", help="also train the follower on an augmentation file"
                 " (R2R annotation format, e.g. from experiments.eval --label-paths; base presets)")
  p.add_argument("--no-progress", dest="progress", action="store_false")
  p.add_argument("--no-tensorboard", dest="tensorboard", action="store_false",
                 help="do not write TensorBoard scalars (default: RUN_DIR/tensorboard)")
  g = p.add_argument_group("many machines (jax.distributed; one process per machine)")
  g.add_argument("--coordinator_address", help="host:port of process 0, e.g. 10.0.0.1:12355")
  g.add_argument("--num_processes", type=int_at_least(1), help="processes in all")
  g.add_argument("--process_id", type=int_at_least(0), help="this process, 0 .. num_processes - 1")
  return p.parse_args(argv)


def distributed_args(args) -> dict | None:
  """The jax.distributed.initialize arguments, or None for a single-process run."""
  given = [args.coordinator_address, args.num_processes, args.process_id]
  if all(v is None for v in given):
    return None
  if any(v is None for v in given):
    raise UsageError("--coordinator_address, --num_processes and --process_id go together")
  if args.num_processes < 1 or not 0 <= args.process_id < args.num_processes:
    raise UsageError(f"--process_id {args.process_id}: expected 0 .. {args.num_processes - 1}")
  return dict(coordinator_address=args.coordinator_address, num_processes=args.num_processes,
              process_id=args.process_id)


def train(args) -> None:
  from cccjax import experiment, xla
  dist = distributed_args(args)
  if dist is not None:  # before anything asks jax for its devices
    import jax
    jax.distributed.initialize(**dist)
  cfg = build_config(args.preset, args.scale, args.seed, args.steps, args.set)
  xla.use_compilation_cache(args.cache_dir)
  data = experiment.resolve_data(args.data, args.data_dir, args.features, args.world_seed,
                                 cfg.world, args.cache_dir)
  if args.aug:
    if not os.path.isfile(args.aug):
      raise UsageError(f"--aug {args.aug}: file not found")
    from cccjax.config import ConfigError
    try:
      cfg = dataclasses.replace(cfg, aug_labels=True)
    except ConfigError as e:
      raise UsageError(f"--aug with preset {cfg.preset}: expected {e.expected}") from None
    data = dict(data, aug=os.path.abspath(args.aug))
  experiment.train_and_evaluate(cfg, data, args.workdir, cache_dir=args.cache_dir,
                                ckpt_every=args.ckpt_every, progress=args.progress,
                                tensorboard=args.tensorboard)


def main(argv=None) -> int:
  args = parse_args(argv)
  if args.list:
    print(list_presets())
    return 0
  return exit_code(lambda: train(args))


if __name__ == "__main__":
  sys.exit(main())
