"""Greedy, beam and pragmatic decoding of trained runs, side by side, at several beam widths.

  python -m experiments.beam_table --runs RUN_DIR [RUN_DIR ...] [--split val_unseen] \
      [--widths 1 5 10 20 40] [--episodes N] [--out table.md] [--json-out rows.json]

For each run: greedy decoding, then at each width W a beam search whose candidates are chosen by
the follower alone (beam) and rescored by the speaker (pragmatic, α chosen on val_seen). Each
row has SR, SPL, TL of the chosen routes, the physical traversal's TL and SPL (what the R2R
leaderboard scores for a beam search), the oracle SR over the candidates, and the steady
episodes/s (compile timed apart).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from cccjax import decoding, experiment, xla
from experiments.cli import DEFAULT_CACHE, UsageError, int_at_least


def parse_args(argv):
  p = argparse.ArgumentParser(prog="python -m experiments.beam_table", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--runs", nargs="+", required=True, metavar="RUN_DIR")
  p.add_argument("--split", default="val_unseen")
  p.add_argument("--widths", nargs="+", type=int_at_least(1), default=[1, 5, 10, 20, 40])
  p.add_argument("--episodes", type=int_at_least(1), help="only the splits' first N episodes")
  p.add_argument("--checkpoint", choices=("best", "latest"), default="best")
  p.add_argument("--out", help="markdown table to write")
  p.add_argument("--json-out", dest="json_out", help="the rows as JSON")
  p.add_argument("--cache_dir", default=DEFAULT_CACHE)
  return p.parse_args(argv)


def rows_of_run(run: str, args) -> list[dict]:
  cfg, ds, agents, state, _ = experiment.restore_run(run, [args.split, "val_seen"],
                                                     args.checkpoint, cache_dir=args.cache_dir)
  from cccjax import sim
  world = sim.make_world(ds.graphs(), ds.features)
  eps = decoding.first(ds.splits[args.split], args.episodes)
  if not eps.has_goal:
    raise UsageError(f"split {args.split!r} has no goals: nothing to score")
  name = os.path.basename(os.path.normpath(run))
  out = []
  for decode, widths in (("greedy", [1]), ("beam", args.widths), ("pragmatic", args.widths)):
    for w in widths:
      summary, _, _ = decoding.decode_follower(cfg, ds, agents, state, world, eps, decode, w,
                                               alpha_episodes=args.episodes)
      row = dict(run=run, preset=name, decode=decode, beam=w if decode != "greedy" else None,
                 **{k: summary.get(k) for k in ("sr", "spl", "tl", "tl_traversal",
                                                "spl_traversal", "oracle_sr", "alpha",
                                                "compile_s", "episodes_per_s", "n")})
      print(json.dumps(row), flush=True)
      out.append(row)
  return out


def markdown(rows: list[dict]) -> str:
  fmt = lambda x, d=3: "" if x is None else f"{x:.{d}f}"
  lines = ["| run | decoding | W | α | SR | SPL | TL | traversal TL | traversal SPL | oracle SR |"
           " episodes/s | compile s |", "|" + "---|" * 12]
  for r in rows:
    lines.append(f"| {r['preset']} | {r['decode']} | {r['beam'] or ''} | "
                 f"{fmt(r['alpha'], 1) if r['decode'] == 'pragmatic' else ''} | {fmt(r['sr'])} |"
                 f" {fmt(r['spl'])} | {fmt(r['tl'], 2)} | {fmt(r['tl_traversal'], 1)} |"
                 f" {fmt(r['spl_traversal'])} | {fmt(r['oracle_sr'])} |"
                 f" {fmt(r['episodes_per_s'], 0)} | {fmt(r['compile_s'], 1)} |")
  return "\n".join(lines) + "\n"


def main(argv=None) -> int:
  args = parse_args(argv)
  xla.use_compilation_cache(args.cache_dir)
  try:
    rows = [r for run in args.runs for r in rows_of_run(run, args)]
  except (UsageError, ValueError, FileNotFoundError) as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  table = markdown(rows)
  print(table)
  if args.out:
    with open(args.out, "w") as f:
      f.write(table)
  if args.json_out:
    with open(args.json_out, "w") as f:
      json.dump(rows, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
