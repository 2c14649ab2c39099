"""CLI: generate a synthetic world, compare its statistics with real R2R, draw one episode.

  python -m cccjax.data.synthetic --size small --seed 0 --out DIR [--feature-dim F]
      [--real ../shared/data/r2r] [--png PATH] [--set FIELD=VALUE ...]

Exit code 2 (with the message) for settings that cannot work.
"""

from __future__ import annotations

import argparse
import ast
import os
import sys
import time
from pathlib import Path

from cccjax.data.synthetic.config import SIZES
from cccjax.data.synthetic.stats import table, world_stats
from cccjax.data.synthetic.world import generate_world

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_REAL = REPO_ROOT.parent / "shared" / "data" / "r2r"


def _parse_set(items: list[str]) -> dict:
  out = {}
  for item in items:
    if "=" not in item:
      raise ValueError(f"--set {item!r}: expected FIELD=VALUE")
    k, v = item.split("=", 1)
    try:
      out[k.strip()] = ast.literal_eval(v.strip())
    except (ValueError, SyntaxError):
      raise ValueError(f"--set {item!r}: VALUE must be a Python literal (number, tuple, ...)") \
          from None
  return out


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m cccjax.data.synthetic", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--size", default="small", help=f"one of {sorted(SIZES)} (default small)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", required=True, help="output directory (R2R layout)")
  p.add_argument("--feature-dim", type=int, default=None,
                 help="view feature dim F (default: per size, 64 / 64 / 128)")
  p.add_argument("--real", default=None,
                 help=f"real R2R directory to compare with (default {DEFAULT_REAL} if present)")
  p.add_argument("--png", default=None, help="example picture (default OUT/example.png)")
  p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                 help="change one generator setting, e.g. --set train_houses=8")
  args = p.parse_args(argv)
  try:
    overrides = _parse_set(args.overrides)
    t0 = time.perf_counter()
    stats = generate_world(args.out, args.size, args.seed, args.feature_dim, overrides)
    seconds = time.perf_counter() - t0
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2

  real_dir = Path(args.real) if args.real else DEFAULT_REAL
  notes = []
  real = None
  if (real_dir / "connectivity").is_dir():
    real = world_stats(str(real_dir))
    notes.append(f"real R2R: {real_dir} (its test split has start viewpoints only, no distance)")
  else:
    notes.append(f"real R2R column skipped: no R2R data at {real_dir} (pass --real DIR)")
  notes.append("synthetic test split keeps full paths and goals, so it can be scored locally")
  name = f"synthetic {args.size} seed {args.seed}"
  print(table({name: stats, "real R2R": real}, notes))
  png = args.png or os.path.join(args.out, "example.png")
  from cccjax.data.synthetic.plot import render_example  # matplotlib only when drawing
  ex = render_example(args.out, png)
  print(f"\nwrote {args.out} in {seconds:.1f} s; example {png}: {ex['scan']} path {ex['path_id']}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
