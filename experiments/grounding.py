"""Does the world reward grounding in both modalities? Three runs of one preset on val_unseen:

  normal                        the preset as it is
  vision zeroed                 trained and tested with no visual features (angle features only)
  unrelated instruction         trained and tested with another episode's instruction

  python -m experiments.grounding [--preset sf_base] [--scale cpu] [--steps 4000] [--out runs/grounding]

The follower must beat both ablations by a clear margin; the table goes to grounding.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from experiments.cli import DEFAULT_CACHE, build_config, exit_code

# (name, feature store, --set items)
VARIANTS = (("normal", "auto", []), ("vision zeroed", "none", []),
            ("unrelated instruction", "auto", ["instructions=unrelated"]))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.grounding", description=__doc__)
  p.add_argument("--preset", default="sf_base")
  p.add_argument("--scale", default="cpu")
  # Choice: longer than Table 4's 1200 steps; grounding words in what the follower sees is
  # learned after the turn words are, and at 1200 steps the two followers had not yet parted.
  p.add_argument("--steps", type=int, default=4000)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default=os.path.join("runs", "grounding"))
  p.add_argument("--cache_dir", default=DEFAULT_CACHE)
  p.add_argument("--margin", type=float, default=0.05, help="required SR margin")
  args = p.parse_args(argv)
  rows = []
  for name, features, sets in VARIANTS:
    workdir = os.path.join(args.out, name.replace(" ", "_"))
    path = os.path.join(workdir, "results.json")
    if not os.path.exists(path):
      from cccjax import experiment

      def train():
        cfg = build_config(args.preset, args.scale, args.seed, args.steps or None, sets)
        data = experiment.resolve_data("synthetic", None, features, 0, cfg.world,
                                       args.cache_dir)
        experiment.train_and_evaluate(cfg, data, workdir, cache_dir=args.cache_dir,
                                      progress=False)

      rc = exit_code(train)
      if rc:
        return rc
    with open(path) as f:
      r = json.load(f)["splits"]["val_unseen"]
    rows.append((name, r["follower"]["sr"], r["random"]["sr"]))
  lines = [f"{args.preset}, {args.scale} scale, seed {args.seed}: val_unseen SR", "",
           "| follower | SR | random agent SR |", "|---|---|---|"]
  lines += [f"| {n} | {sr:.3f} | {rnd:.3f} |" for n, sr, rnd in rows]
  ok = all(rows[0][1] >= sr + args.margin for _, sr, _ in rows[1:])
  lines += ["", f"normal beats both ablations by at least {args.margin}: {'yes' if ok else 'NO'}"]
  table = "\n".join(lines)
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, "grounding.md"), "w") as f:
    f.write(table + "\n")
  print(table)
  return 0 if ok else 1


if __name__ == "__main__":
  sys.exit(main())
