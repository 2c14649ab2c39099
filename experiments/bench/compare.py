"""Child processes (one per row) and `--compare REV`: a git revision against the working tree."""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time

from experiments.bench.evalsim import bench_eval, bench_sim
from experiments.bench.machine import matmul_rate, peak_rss_mb
from experiments.bench.tables import tables
from experiments.bench.train import bench_seeds, bench_train


RESULT = "BENCH_RESULT "  # a child's one line of output: this prefix, then the row as JSON


def export_revision(rev: str, dest: str) -> str:
  """The tree of git revision `rev` (cccjax and experiments) extracted into `dest`: its cccjax is
  what a --compare child imports. Returns the full commit hash."""
  root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                        check=True).stdout.strip()
  commit = subprocess.run(["git", "-C", root, "rev-parse", "--verify", rev + "^{commit}"],
                          capture_output=True, text=True)
  if commit.returncode:
    raise SystemExit(f"--compare {rev}: not a git revision of {root}")
  archive = subprocess.run(["git", "-C", root, "archive", "--format=tar", rev, "cccjax"],
                           capture_output=True, check=True).stdout
  subprocess.run(["tar", "-x", "-C", dest], input=archive, check=True)
  return commit.stdout.strip()


def run_child(spec: dict, timeout: float) -> dict:
  cmd = [sys.executable, "-m", "experiments.bench", "--_child", json.dumps(spec)]
  t = time.perf_counter()
  try:
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
  except subprocess.TimeoutExpired:
    return dict(spec, error=f"timed out after {timeout:.0f} s")
  for line in p.stdout.splitlines():
    if line.startswith(RESULT):
      return dict(json.loads(line[len(RESULT):]), wall_s=time.perf_counter() - t)
  tail = (p.stderr or p.stdout).strip().splitlines()[-5:]
  return dict(spec, error=f"exit {p.returncode}: " + " | ".join(tail))


def import_cccjax_from(source: str) -> str:
  """Makes `import cccjax` load the package under `source` (a --compare child's revision) and
  returns where it loaded from. `experiments/__init__` has already imported the working tree's
  package (for huge pages): it is dropped first, or every later submodule import would come from
  the working tree too, and the "base" would be the tree."""
  for name in [m for m in sys.modules if m == "cccjax" or m.startswith("cccjax.")]:
    del sys.modules[name]
  sys.path.insert(0, source)
  import cccjax
  got = os.path.dirname(os.path.dirname(os.path.abspath(cccjax.__file__)))
  if os.path.realpath(got) != os.path.realpath(source):
    raise RuntimeError(f"--compare: cccjax was imported from {got}, not from {source}")
  return got


def child_main(spec: dict) -> int:
  what = spec.pop("what")
  source = spec.pop("source_dir", None)
  if source:  # --compare: import cccjax from a checkout of another revision
    import_cccjax_from(source)
  cache = spec.pop("compilation_cache", None)
  if cache:  # --compare --rounds: later rounds load the program round 1 compiled
    import jax
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  fn = dict(train=bench_train, eval=bench_eval, sim=bench_sim, seeds=bench_seeds,
            matmul=None)[what]
  if what == "matmul":
    row = dict(kind="matmul", matmul_gflops=matmul_rate() / 1e9, peak_rss_mb=peak_rss_mb())
  else:
    row = fn(**spec)
  row["loadavg_1m"] = os.getloadavg()[0]
  print(RESULT + json.dumps(row), flush=True)
  return 0


def compare(args, mach: dict, specs: list[dict]) -> int:
  """--compare REV: every train spec measured with REV's cccjax, then with the working tree's,
  --rounds times in alternation (base, tree, base, tree, ...): a machine whose speed drifts
  between runs (shared hosts) moves both sides alike, and the speedup is the median of the
  rounds' ratios. Rounds after the first load both programs from a compilation cache."""
  import tempfile
  rows = [run_child(dict(what="matmul"), args.timeout_s)]
  with tempfile.TemporaryDirectory() as tmp, tempfile.TemporaryDirectory() as cache:
    rev = export_revision(args.compare, tmp)
    for spec in specs:
      label = " ".join(f"{k}={v}" for k, v in spec.items() if k not in ("cache_dir", "data_dir"))
      rounds = {"base": [], "tree": []}
      for r in range(args.rounds):
        for side, source in (("base", tmp), ("tree", None)):
          print(f"[bench] round {r + 1}/{args.rounds} {side}"
                f" ({rev[:10] if source else 'working tree'}) {label} ...", flush=True)
          child = dict(spec, source_dir=source) if source else dict(spec)
          if args.rounds > 1:  # the compile of round 1 is the one reported
            child["compilation_cache"] = os.path.join(cache, side)
          row = run_child(child, args.timeout_s)
          if "error" not in row and (row.get("source") == tmp) != (side == "base"):
            row = dict(spec, error=f"the {side} ran the cccjax in {row.get('source')}")
          rounds[side].append(row)
          print("[bench]   " + json.dumps({k: (round(v, 4) if isinstance(v, float) else v)
                                           for k, v in rounds[side][-1].items()
                                           if k != "step_times_s"}), flush=True)
      pair = {side: _merge_rounds(runs) for side, runs in rounds.items()}
      ok = [(b["step_s"], t["step_s"]) for b, t in zip(rounds["base"], rounds["tree"])
            if "error" not in b and "error" not in t]
      rows.append(dict(kind="compare", revision=rev, preset=spec["preset"], scale=spec["scale"],
                       batch=spec["batch"], world="r2r" if spec.get("data_dir") else "synthetic",
                       feature_dim=pair["tree"].get("feature_dim", spec.get("feature_dim")),
                       rounds=args.rounds, ratios=[b / t for b, t in ok],
                       speedup=statistics.median([b / t for b, t in ok]) if ok else None, **pair))
  rows.append(run_child(dict(what="matmul"), args.timeout_s))
  text = tables(rows, mach, args.note)
  with open(os.path.join(args.out, "compare.json"), "w") as f:
    json.dump(dict(machine=mach, note=args.note, rows=rows), f, indent=1)
  with open(os.path.join(args.out, "compare.md"), "w") as f:
    f.write(text + "\n")
  print(text)
  return 0


def _merge_rounds(runs: list[dict]) -> dict:
  """One side of a --compare row over its rounds: round 1's record (its compile is a real one),
  the step time the median of every round's, each round's step time kept."""
  first = dict(runs[0])
  good = [r for r in runs if "error" not in r]
  if "error" in first or not good:
    return first
  first["step_s"] = statistics.median([r["step_s"] for r in good])
  first["step_s_rounds"] = [r["step_s"] for r in good]
  first["peak_rss_mb"] = max(r["peak_rss_mb"] for r in good)
  return first
