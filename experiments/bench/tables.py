"""bench.md: the rows as Markdown tables, with the machine."""

from __future__ import annotations


# The grid, in the order the tables list it.
PRESETS = ("sf_base", "rcm_base", "sf_ccc", "seq2seq_ccc")
SCALES = ("cpu", "paper")
BATCHES = (8, 32, 64)


def _row_key(r: dict) -> tuple:
  kind = r.get("kind") or r.get("what")
  return (kind, r.get("preset") or r.get("follower"), r.get("scale"), r.get("batch"),
          r.get("feature_dim"), r.get("seeds"))


def _row_order(r: dict) -> tuple:
  kind = r.get("kind") or r.get("what")
  scale = SCALES.index(r["scale"]) if r.get("scale") in SCALES else -1
  name = r.get("preset") or r.get("follower") or ""
  order = PRESETS.index(name) if name in PRESETS else 99
  return (("matmul", "train", "seeds", "eval", "sim").index(kind), scale, order, name,
          r.get("batch") or 0, r.get("feature_dim") or 0)


def machine_line(m: dict) -> str:
  return (f"{m['cpu']} (family/model {m.get('cpu_family_model', '?')}"
          f"{', AVX-512' if m.get('avx512') else ''}), {m['cores']} cores, {m['device']};"
          f" jax {m['jax']}, jaxlib {m['jaxlib']}, flax {m['flax']}"
          f"{'; huge pages' if m.get('huge_pages') else ''}"
          + (f"; compilation cache {m['compilation_cache']}" if m.get("compilation_cache") else ""))


def _f(v, fmt="{:.2f}"):
  return "n/a" if v is None else fmt.format(v)


def _section(rows, kind, header, cells, names, footnote) -> list[str]:
  """A markdown table of the rows of one kind (an error row keeps its names and the error)."""
  sel = [r for r in rows if (r.get("kind") or r.get("what")) == kind]
  if not sel:
    return []
  out = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
  for r in sel:
    row = names(r) + [f"error: {r['error'][:120]}"] if "error" in r else cells(r)
    row += [""] * (len(header) - len(row))
    out.append("| " + " | ".join(map(str, row)) + " |")
  return out + ([""] + [footnote] if footnote else []) + [""]


def tables(rows: list[dict], mach: dict, note: str) -> str:
  out = [f"Machine: {machine_line(mach)}." + (f" {note}" if note else ""), ""]
  mm = [r for r in rows if r.get("kind") == "matmul" and "error" not in r]
  if mm:
    out.append("Matmul rate (jitted 2048 x 2048 float32, best of 7): " +
               ", ".join(f"{r['matmul_gflops']:.0f}" for r in mm) + " GFLOP/s"
               " (at the start and end of each bench invocation; each train row divides by the"
               " rate measured in its own process).")
    out.append("")
  train_rows = [r for r in rows if r.get("kind") == "train" or r.get("what") == "train"]
  if train_rows:
    out += ["| preset | scale | batch | world | F | world build s | compile s | step s | CPU s/step |"
            " timed steps | episodes/s | GFLOP/step (XLA) | GFLOP/step | FLOP util | retraces |"
            " peak RSS MB |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in train_rows:
      names = f"| {r['preset']} | {r['scale']} | {r['batch']} | {r.get('world', '')} |" \
              f" {r.get('feature_dim', '')} |"
      if "error" in r:
        out.append(f"{names} error: {r['error'][:120]} |" + " |" * 10)
        continue
      world = f"{r['world_build_s'] + r['load_s']:.1f}" + ("" if r["world_cached"] else " (generated)")
      out.append(
          f"{names} {world} | {r['lower_compile_s']:.1f} |"
          f" {r['step_s']:.3f} | {_f(r.get('step_cpu_s'), '{:.3f}')} | {r['timed_steps']} |"
          f" {r['episodes_per_s']:.1f} |"
          f" {_f(r['gflop_xla'])} | {r['gflop']:.2f} | {100 * r['flop_util']:.1f}% |"
          f" {r['recompiles_warmup']} / {r['recompiles']} | {r['peak_rss_mb']:.0f} |")
    out += ["", "world build: generate or read the cached synthetic world, load it and put it on the"
            " device (never part of step time). compile: lower + compile of train_step, apart from"
            " the first run. step: median of the timed steps after 2 warm-up steps (fewer timed"
            " steps where a step is slow). episodes/s: labeled episodes (the ccc step also runs the"
            " unlabeled batch and the counterfactual environment). GFLOP (XLA): cost_analysis(),"
            " which counts each loop body once; GFLOP: the model's FLOPs counted on the jaxpr, scan"
            " bodies times their length, without the recomputation of rematerialised loop bodies;"
            " FLOP util = GFLOP / step / matmul rate measured in the same process."
            " retraces: compiles of train_step after its lower + compile (jax.monitoring), during the"
            " warm-up steps / during the timed steps.", ""]
  pairs = [r for r in rows if r.get("kind") == "compare"]
  if pairs:
    rev = pairs[0]["revision"]
    out += [f"Side by side: revision {rev[:10]} (base) against the working tree, one after the"
            " other in this invocation, same machine.", "",
            "| preset | scale | batch | world | F | step s base / tree | speedup |"
            " compile s base / tree | peak RSS MB base / tree |", "|---|---|---|---|---|---|---|---|---|"]
    for r in pairs:
      b, w = r["base"], r["tree"]
      names = f"| {r['preset']} | {r['scale']} | {r['batch']} | {r['world']} | {r['feature_dim']} |"
      if "error" in b or "error" in w:
        out.append(f"{names} error: {(b.get('error') or w.get('error'))[:120]} | | | |")
        continue
      speedup = r.get("speedup") or b["step_s"] / w["step_s"]
      spread = ""
      if len(r.get("ratios", [])) > 1:
        spread = f" ({min(r['ratios']):.2f}-{max(r['ratios']):.2f} over {len(r['ratios'])} rounds)"
      out.append(f"{names} {b['step_s']:.3f} / {w['step_s']:.3f} | {speedup:.2f}x{spread} |"
                 f" {b['lower_compile_s']:.1f} / {w['lower_compile_s']:.1f} |"
                 f" {b['peak_rss_mb']:.0f} / {w['peak_rss_mb']:.0f} |")
    out += [""]
  out += _section(
      rows, "seeds", ["seeds vmapped", "scale", "batch", "seeds", "compile s (one / vmapped)",
                      "step s (one)", "step s (vmapped)", "speedup over one after another"],
      lambda r: [r["preset"], r["scale"], r["batch"], r["seeds"],
                 f"{r['compile_one_s']:.1f} / {r['compile_vmapped_s']:.1f}",
                 f"{r['step_one_s']:.3f}", f"{r['step_vmapped_s']:.3f}", f"{r['speedup']:.2f}x"],
      lambda r: [r["preset"], r["scale"]],
      "speedup: seeds x (one seed's step) / (the vmapped step of all seeds); above 1, a sweep"
      " would gain from vmapping its seeds.")
  out += _section(
      rows, "eval", ["greedy eval", "scale", "batch", "horizon", "features", "compile s",
                     "episodes/s", "val_unseen s", "peak RSS MB"],
      lambda r: [r["follower"], r["scale"], r["batch"], r["horizon"], r["feature_dim"] or "none",
                 f"{r['compile_s']:.1f}", f"{r['episodes_per_s']:.0f}", f"{r['split_s']:.1f}",
                 f"{r['peak_rss_mb']:.0f}"],
      lambda r: [r["follower"], r["scale"]],
      "Real R2R val_unseen graphs, random parameters, random float16 features (val_unseen scans"
      " only).")
  out += _section(
      rows, "sim", ["simulator", "batch", "steps", "features", "compile s", "ms/step",
                    "env steps/s", "peak RSS MB"],
      lambda r: ["teacher walk", r["batch"], r["steps"], r["feature_dim"] or "none",
                 f"{r['compile_s']:.2f}", f"{r['step_time_ms']:.3f}",
                 f"{r['env_steps_per_s']:,.0f}", f"{r['peak_rss_mb']:.0f}"],
      lambda r: ["teacher walk"], "")
  return "\n".join(out)
