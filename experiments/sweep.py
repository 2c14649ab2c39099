"""Seeds and presets in one table: `python -m experiments.sweep --preset sf_ccc --seeds 0 1 2`.

Each (preset, seed) is an ordinary run directory under --out (so an interrupted sweep resumes
run by run, and a finished run is not trained again). The sweep writes `sweep.csv` (one row per
run) and `sweep.md` (mean ± std per preset and metric). `--check-repeat` trains the first
(preset, seed) a second time in a fresh directory and fails unless every metric is identical.
`--presets table4` (or a list) runs a paper table. `--collect` trains nothing: it tabulates the
runs under --out that have finished and names the ones that have not.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys

import numpy as np

from experiments.cli import (DEFAULT_CACHE, UsageError, build_config, exit_code, int_at_least,
                             parse_overrides)

FOLLOWER = ("sr", "spl", "ne", "osr", "tl", "ndtw")
SPEAKER = ("bleu1", "bleu4", "cider", "meteor", "rouge_l")


def parse_args(argv):
  p = argparse.ArgumentParser(prog="python -m experiments.sweep", description=__doc__)
  p.add_argument("--preset", default="sf_ccc")
  p.add_argument("--presets", nargs="*", help="several presets, or 'table1' / 'table4'")
  p.add_argument("--seeds", nargs="+", type=int_at_least(0), default=[0, 1, 2])
  p.add_argument("--scale", default="cpu")
  p.add_argument("--steps", type=int_at_least(1))
  p.add_argument("--set", nargs="*", default=[], metavar="[PRESET:]FIELD=VALUE",
                 help="config overrides for every run, as in run, or for one preset's runs with"
                      " PRESET: before the field (a run directory trained with other values is"
                      " refused)")
  p.add_argument("--split", default="val_unseen")
  p.add_argument("--checkpoint", choices=("final", "best"), default="final",
                 help="final: the last step's agents; best: the checkpoint of best val_unseen SR"
                      " (scored on val_unseen or test; needs a world with a test split)")
  p.add_argument("--out", default=os.path.join("runs", "sweep"))
  p.add_argument("--baseline", nargs="+", default=[],
                 help="presets of the sweep: each other preset's paired difference to the"
                 " baseline of its follower (or to the one baseline given) on the same seeds,"
                 " with a bootstrap 95%% interval")
  p.add_argument("--baseline_dir",
                 help="where the --baseline presets' runs are (default: --out), so that a sweep of"
                 " variants in a directory of their own pairs with an existing baseline's runs")
  p.add_argument("--check-repeat", dest="check_repeat", action="store_true")
  p.add_argument("--collect", action="store_true",
                 help="tabulate the finished runs under --out; train nothing")
  p.add_argument("--data", choices=("synthetic", "r2r"), default="synthetic")
  p.add_argument("--data_dir")
  p.add_argument("--features", default="auto",
                 help="feature store path, 'none' (angle features only) or 'auto', as in run")
  p.add_argument("--cache_dir", default=DEFAULT_CACHE)
  return p.parse_args(argv)


def presets_of(args) -> list[str]:
  from cccjax import config
  if not args.presets:
    return [args.preset]
  named = {"table1": list(config.TABLE1), "table4": list(config.TABLE4)}
  out = []
  for p in args.presets:
    out += named.get(p, [p])
  return out


def _split_set(item: str) -> tuple[str | None, str]:
  """A --set item as (the preset its PRESET: prefix names or None, FIELD=VALUE)."""
  name, sep, value = item.partition("=")
  target, colon, field = name.rpartition(":")
  return (target, f"{field}{sep}{value}") if colon else (None, item)


def sets_of(items, preset: str) -> list[str]:
  """The --set items that apply to `preset`'s runs: the plain ones and those prefixed with it.
  (A prefix lets one sweep hold, say, BT with its speaker trained on beside the baseline.)"""
  return [field for target, field in map(_split_set, items) if target in (None, preset)]


def _record_of(workdir: str) -> dict:
  """A run directory's config.json; a malformed one exits 2 naming it."""
  from cccjax.data.jsonio import read_json
  try:
    return read_json(os.path.join(workdir, "config.json"), ValueError, "no config.json")
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    raise SystemExit(2) from None


def foreign_run(workdir: str, preset: str, seed: int, args) -> str | None:
  """Why the run directory `workdir` holds another sweep's run (protocol, steps or code
  version), or None when it is this sweep's (or empty)."""
  import cccjax
  from cccjax import rundir
  if not os.path.exists(os.path.join(workdir, "config.json")):
    return None
  record = _record_of(workdir)
  ver = record["versions"]
  want = dict(preset=preset, seed=seed, scale=args.scale, steps=args.steps,
              **parse_overrides(sets_of(args.set, preset)))
  from cccjax import config as config_lib
  # Every setting, defaults and the scale's values included: a run from before a default
  # changed is not this sweep's.
  ours = config_lib.make_config(**want).to_json()
  cfg = rundir.recorded_config(record, os.path.join(workdir, "config.json")).to_json()
  changed = rundir.changed_fields(cfg, ours)
  if changed:  # a value this sweep asks for as it was typed; the others as this code resolves them
    shown = lambda k: want[k] if want.get(k) is not None else ours.get(k)
    return ", ".join(f"{k} {cfg.get(k)!r} (this {'sweep' if k in want else 'code'}: {shown(k)!r})"
                     for k in changed)
  if (ver.get("cccjax"), ver.get("format")) != (cccjax.__version__, rundir.FORMAT_VERSION):
    return (f"cccjax {ver.get('cccjax')} format {ver.get('format')} (this code:"
            f" {cccjax.__version__} format {rundir.FORMAT_VERSION})")
  return None


def train_one(args, preset: str, seed: int, workdir: str) -> dict:
  path = os.path.join(workdir, "results.json")
  why = foreign_run(workdir, preset, seed, args)
  if why:
    print(f"error: {workdir} holds a run of another protocol or code version: {why}; nothing"
          " was overwritten (use another --out)", file=sys.stderr)
    raise SystemExit(2)
  if not os.path.exists(path):
    from cccjax import experiment, xla
    xla.use_compilation_cache(args.cache_dir)  # a preset's programs compile for its first seed only

    def train():
      cfg = build_config(preset, args.scale, seed, args.steps, sets_of(args.set, preset))
      data = experiment.resolve_data(args.data, args.data_dir, args.features, 0, cfg.world,
                                     args.cache_dir)
      experiment.train_and_evaluate(cfg, data, workdir, cache_dir=args.cache_dir, progress=False)

    rc = exit_code(train)
    if rc != 0:
      raise SystemExit(rc)
  with open(path) as f:
    return json.load(f)


def row_of(results: dict, split: str, checkpoint: str = "final") -> dict:
  if checkpoint == "best":
    if not results.get("selected") or split not in results["selected"]:
      raise SystemExit(f"error: {results['preset']} seed {results['seed']}: no best-checkpoint"
                       f" scores on {split} (they exist for val_unseen and test, in a world with"
                       " a test split)")
    r = results["selected"][split]
  else:
    r = results["splits"][split]
  creator = results.get("creator") or {}  # λ against the landmark views (synthetic world)
  return {**{k: r["follower"][k] for k in FOLLOWER},
          **{f"speaker_{k}": r["speaker"][k] for k in SPEAKER},
          "creator_auc": creator.get("auc")}


# The creator's target (issue: keep-weights that neither saturate nor drift to all-keep): mean λ
# below 0.5 on the views that show no named landmark, and λ's landmark AUC at least 0.7.
CREATOR_TARGET = dict(keep_other_below=0.5, auc_at_least=0.7)
D_WINDOW = 200  # d on E and on Ē: the mean over the train records of a run's last 200 steps


def creator_row(results: dict, workdir: str) -> dict | None:
  """A counterfactual run's creator at its last step: d on E / on Ē (metrics.jsonl), λ on the
  landmark and on the other views, AUC (results.json) and whether the target is met; None
  without a creator record (no creator, or no landmark truth: real data)."""
  c = results.get("creator") or {}
  if c.get("auc") is None:
    return None
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    raise SystemExit(f"error: {path}: missing (a finished run with a creator writes it)")
  last = results["steps"] - D_WINDOW
  d_real, d_cf = [], []
  with open(path) as f:
    for i, line in enumerate(f, 1):
      try:
        r = json.loads(line)
      except json.JSONDecodeError as e:
        raise SystemExit(f"error: {path} line {i}: not JSON ({e.msg})") from None
      if r.get("kind") == "train" and r["step"] > last and "d_cf" in r:
        d_real.append(r["d_real"])
        d_cf.append(r["d_cf"])
  t = CREATOR_TARGET
  return dict(d_real=float(np.mean(d_real)) if d_real else None,
              d_cf=float(np.mean(d_cf)) if d_cf else None,
              keep_landmark=c["keep_landmark"], keep_other=c["keep_other"], auc=c["auc"],
              target=c["keep_other"] < t["keep_other_below"] and c["auc"] >= t["auc_at_least"])


def creator_table(runs: list[tuple[str, int, dict]]) -> str:
  """One line per run with a creator (preset, seed, creator_row), then per preset how many of
  its seeds meet the target."""
  f = lambda v: "n/a" if v is None else f"{v:.3f}"
  t = CREATOR_TARGET
  lines = [f"Creator at the last step (d: mean over the last {D_WINDOW} steps; target: λ on the"
           f" other views below {t['keep_other_below']} and AUC at least {t['auc_at_least']})", "",
           "| preset | seed | d on E / on Ē | λ on landmark views | λ on other views | AUC |"
           " target met |", "|---|---|---|---|---|---|---|"]
  for preset, seed, c in runs:
    lines.append(f"| {preset} | {seed} | {f(c['d_real'])} / {f(c['d_cf'])} |"
                 f" {f(c['keep_landmark'])} | {f(c['keep_other'])} | {f(c['auc'])} |"
                 f" {'yes' if c['target'] else 'no'} |")
  lines.append("")
  for preset in dict.fromkeys(p for p, _, _ in runs):
    met = [c["target"] for p, _, c in runs if p == preset]
    lines.append(f"- {preset}: target met in {sum(met)} of {len(met)} seeds")
  return "\n".join(lines)


def summary_table(rows: list[dict], split: str) -> str:
  keys = list(FOLLOWER) + [f"speaker_{k}" for k in SPEAKER] + ["creator_auc"]
  lines = [f"{split}, mean ± std over seeds", "",
           "| preset | seeds | " + " | ".join(keys) + " |", "|---" * (len(keys) + 2) + "|"]
  for preset in dict.fromkeys(r["preset"] for r in rows):
    sel = [r for r in rows if r["preset"] == preset]
    cells = []
    for k in keys:
      v = np.array([r[k] for r in sel if r[k] is not None], float)
      cells.append("n/a" if not len(v) else f"{v[0]:.3f}" if len(v) == 1 else
                   f"{v.mean():.3f} ± {v.std():.3f}")
    lines.append(f"| {preset} | {len(sel)} | " + " | ".join(cells) + " |")
  return "\n".join(lines)


def paired_table(rows: list[dict], baseline: str | list[str],
                 keys=("sr", "spl", "speaker_bleu4", "speaker_cider", "speaker_meteor"),
                 resamples: int = 10_000) -> str:
  """Each preset minus its baseline on the same seeds: the mean paired difference, a bootstrap
  95% interval over seeds (percentile, fixed generator: the table is reproducible) and how many
  seeds are positive. With several baselines (Table 1) a preset is paired with the one of its
  follower, and presets of a follower with none are left out."""
  from cccjax.config import PRESETS
  baselines = [baseline] if isinstance(baseline, str) else list(baseline)
  by = {(r["preset"], r["seed"]): r for r in rows}
  several = len(baselines) > 1
  lines = [f"Paired differences to {', '.join(baselines)} (same seeds"
           + (", same follower" if several else "") + "): mean [bootstrap 95% interval],"
           " seeds above zero", "", "| preset | " + ("baseline | " if several else "")
           + "seeds | " + " | ".join(keys) + " |", "|---" * (len(keys) + 2 + several) + "|"]
  for preset in dict.fromkeys(r["preset"] for r in rows):
    base = baselines[0] if not several else next(
        (b for b in baselines if PRESETS[b][0] == PRESETS[preset][0]), None)
    if base is None or preset in baselines:
      continue
    seeds = sorted(s for p, s in by if p == preset and (base, s) in by)
    if not seeds:
      continue
    cells = []
    for k in keys:
      pairs = [(by[preset, s][k], by[base, s][k]) for s in seeds]
      d = np.array([a - b for a, b in pairs if a is not None and b is not None], float)
      if not len(d):
        cells.append("n/a")
        continue
      boot = np.random.default_rng(0).choice(d, (resamples, len(d))).mean(1)
      lo, hi = np.percentile(boot, [2.5, 97.5])
      cells.append(f"{d.mean():+.3f} [{lo:+.3f}, {hi:+.3f}] {int((d > 0).sum())}/{len(d)}")
    lines.append(f"| {preset} | " + (f"{base} | " if several else "") + f"{len(seeds)} | "
                 + " | ".join(cells) + " |")
  return "\n".join(lines)


def check_configs(args, presets) -> str | None:
  """Why some run of the sweep could not start (a preset, scale or --set value that does not
  exist, one line naming it), or None: checked before anything is written."""
  for item in args.set:
    target, _ = _split_set(item)
    if target is not None and target not in presets:
      return f"--set {item!r}: {target!r} is not a preset of this sweep ({', '.join(presets)})"
  from cccjax.config import PRESETS
  if args.baseline_dir and not args.baseline:
    return "--baseline_dir: names where the --baseline presets' runs are; give --baseline"
  for b in args.baseline:
    if b not in presets:
      return f"--baseline {b}: not a preset of this sweep ({', '.join(presets)})"
  followers = [PRESETS[b][0] for b in args.baseline if b in PRESETS]
  if len(args.baseline) > 1 and len(set(followers)) < len(followers):
    return f"--baseline {' '.join(args.baseline)}: two baselines of one follower"
  for preset in presets:
    try:
      build_config(preset, args.scale, 0, args.steps, sets_of(args.set, preset))
    except (UsageError, KeyError) as e:  # KeyError: a scale that does not exist
      return str(e.args[0])
  return None


def main(argv=None) -> int:
  args = parse_args(argv)
  why = check_configs(args, presets_of(args))
  if why:
    print(f"error: {why}", file=sys.stderr)
    return 2
  os.makedirs(args.out, exist_ok=True)
  rows, missing, creators = [], [], []
  for preset in presets_of(args):
    for seed in args.seeds:
      root = args.baseline_dir if args.baseline_dir and preset in args.baseline else args.out
      workdir = os.path.join(root, f"{preset}-seed{seed}")
      if args.collect and not os.path.exists(os.path.join(workdir, "results.json")):
        missing.append(f"{preset} seed {seed}")
        continue
      if args.collect and not rows:  # the first finished run names the protocol to collect
        first = _record_of(workdir)["config"]
        args.scale, args.steps = first["scale"], first["steps"]
      res = train_one(args, preset, seed, workdir)
      rows.append(dict(preset=preset, seed=seed, **row_of(res, args.split, args.checkpoint)))
      if (c := creator_row(res, workdir)) is not None:
        creators.append((preset, seed, c))
  if not rows:
    print(f"error: no finished run under {args.out}", file=sys.stderr)
    return 2
  with open(os.path.join(args.out, "sweep.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
  table = summary_table(rows, args.split + ("" if args.checkpoint == "final" else
                                            ", checkpoint of best val_unseen SR"))
  if args.baseline:
    table += "\n\n" + paired_table(rows, args.baseline)
  if creators:
    table += "\n\n" + creator_table(creators)
  if missing:
    table += "\n\nNot finished: " + ", ".join(missing) + "."
  if args.check_repeat and not args.collect:
    preset, seed = rows[0]["preset"], rows[0]["seed"]
    again_dir = os.path.join(args.out, f"{preset}-seed{seed}-repeat")
    shutil.rmtree(again_dir, ignore_errors=True)
    again = row_of(train_one(args, preset, seed, again_dir), args.split, args.checkpoint)
    same = all(again[k] == rows[0][k] for k in again)
    table += (f"\n\nReproducibility: {preset} seed {seed} trained twice gives "
              f"{'identical' if same else 'DIFFERENT'} metrics.")
    if not same:
      print(table)
      print("error: the same seed gave different metrics", file=sys.stderr)
      return 1
  with open(os.path.join(args.out, "sweep.md"), "w") as f:
    f.write(table + "\n")
  print(table)
  return 0


if __name__ == "__main__":
  sys.exit(main())
