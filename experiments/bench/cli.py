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
breakdown of its step: the trace's time by model, by loss term and by kind of op; the library's
loss with its terms added one at a time (`cccjax.terms`), forward and forward + backward, at the
shapes the step uses, plus the optimizer; and, with --profile_parts ... methods, the full step of
each method that switches on one more of the preset's flags.

Writes bench.json (every row, with the machine) and bench.md (the tables) to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from experiments.cli import DEFAULT_CACHE
from experiments.bench.compare import child_main, compare, run_child
from experiments.bench.machine import machine
from experiments.bench.profile import profile, profile_text
from experiments.bench.tables import BATCHES, PRESETS, SCALES, _row_key, _row_order, tables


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
  p.add_argument("--profile_parts", nargs="+", choices=("trace", "terms", "methods"),
                 default=["trace", "terms"],
                 help="trace: the full step under jax.profiler, read back; terms: the loss with its"
                      " terms added one at a time, jitted alone; methods: the full step with the"
                      " method's flags one at a time")
  p.add_argument("--repeats", type=int, default=5, help="timed repeats of each profiled program")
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
  have_data = os.path.isdir(os.path.join(args.data_dir, "connectivity"))
  if args.data == "r2r" and not have_data:
    raise SystemExit(f"--data r2r: real R2R data not found at {args.data_dir} (pass --data_dir)")
  if args.profile:
    preset, scale, batch = args.profile_config.split(":")
    real = dict(data_dir=os.path.abspath(args.data_dir), feature_dim=args.feature_dims[0]) \
        if args.data == "r2r" else {}
    p = profile(preset, scale, int(batch), args.out, args.repeats, args.profile_parts,
                args.cache_dir, **real)
    text = profile_text(p, mach)
    name = f"profile_{preset}_{scale}_{batch}" + (f"_r2r{args.feature_dims[0]}" if real else "")
    with open(os.path.join(args.out, name + ".txt"), "w") as f:
      f.write(text)
    with open(os.path.join(args.out, name + ".json"), "w") as f:
      json.dump(dict(p, machine=mach), f, indent=1)
    print(text)
    return 0

  specs = [dict(what="matmul")]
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
