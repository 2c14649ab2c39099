"""Where one step's time goes: the loss's terms added one at a time, the methods, a trace's breakdown."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time

import numpy as np

from experiments.bench.flops import jaxpr_flops, traced
from experiments.bench.machine import _median_time, memory_mb, peak_rss_mb
from experiments.bench.tables import machine_line
from experiments.bench.train import build_setup


def _timed_piece(name: str, fn, args, grad_argnums, repeats: int) -> dict:
  """fn(*args) -> scalar; forward alone and forward + backward (w.r.t. grad_argnums), each jitted
  as the train step is (its compiler options)."""
  import jax
  from cccjax import xla
  jit = lambda f: jax.jit(f, compiler_options=xla.compiler_options())
  row = dict(piece=name)
  fwd = jit(fn)
  t = time.perf_counter()
  c = fwd.lower(*args).compile()
  row["compile_fwd_s"] = time.perf_counter() - t
  jax.block_until_ready(c(*args))
  row["fwd_ms"] = 1e3 * _median_time(c, *args, repeats=repeats)
  row["gflop_fwd"] = jaxpr_flops(traced(fn, *args))["total"] / 1e9
  if grad_argnums:
    both = jit(jax.value_and_grad(fn, argnums=grad_argnums))
    t = time.perf_counter()
    c = both.lower(*args).compile()
    row["compile_fwdbwd_s"] = time.perf_counter() - t
    row["temp_mb_fwdbwd"] = memory_mb(c).get("temp_mb")
    jax.block_until_ready(c(*args))
    row["fwdbwd_ms"] = 1e3 * _median_time(c, *args, repeats=repeats)
    row["gflop_fwdbwd"] = jaxpr_flops(traced(both, *args))["total"] / 1e9
  else:
    row["fwdbwd_ms"], row["gflop_fwdbwd"] = row["fwd_ms"], row["gflop_fwd"]
  return row


def _scalar(tree) -> "jax.Array":
  import jax
  import jax.numpy as jnp
  leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
  return sum(jnp.sum(x) for x in leaves)


def _hlo_op_names(hlo_text: str) -> dict[str, str]:
  """HLO instruction name -> the JAX op_name of its metadata (the name stack: transforms, modules)."""
  import re
  pat = re.compile(r'^\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{[^}]*op_name="([^"]*)"')
  out = {}
  for line in hlo_text.splitlines():
    m = pat.match(line)
    if m:
      out[m.group(1)] = m.group(2)
  return out


# Where an op's time is billed, from its JAX name stack (modules and the named scopes of
# rollout.py / speaker.py): first match wins.
CATEGORIES = (
    ("optimizer", ("scale_by_", "clip_by_global_norm", "apply_updates", "rmsprop", "adam")),
    ("creator", ("CreatorModule",)),
    ("discriminator", ("DiscriminatorModule",)),
    ("speaker decoding", ("speaker_decode", "SpeakerModule.decode_step")),
    ("speaker teacher forcing", ("SpeakerModule.teacher_force",)),
    ("speaker encoder", ("SpeakerModule.encode",)),
    ("follower teacher-forced rollout", ("follow_teacher",)),
    ("follower sampled rollout", ("follow_sample",)),
    ("follower greedy rollout", ("follow_greedy",)),
    ("routes (simulator)", ("(route)", "/route/", "route_from_nodes")),
)
# What kind of work an op is, from its HLO name and its name stack.
KINDS = (
    ("rng: threefry (fold_in, split)", lambda h, o: "threefry" in o),
    ("rng: random bits (dropout, sampling)", lambda h, o: "rng_bit_generator" in o or "_uniform" in o
     or "_bernoulli" in o or "_gumbel" in o),
    ("matmul", lambda h, o: h.startswith(("ynn_fusion", "dot", "convolution")) or "_dot" in h),
    ("gather / scatter", lambda h, o: "gather" in h or "scatter" in h),
    ("copies, slices, concatenation, broadcasts", lambda h, o: any(
        k in h for k in ("copy", "concatenate", "slice", "broadcast", "transpose", "pad", "bitcast",
                         "iota"))),
    ("reductions", lambda h, o: "reduce" in h),
    ("loops, calls, conditionals", lambda h, o: h.startswith(("while", "call", "conditional"))),
)


@functools.cache
def _term_pattern():
  import re
  from cccjax import terms
  return re.compile(r"(?:^|[/(])(" + "|".join(terms.TERMS) + r")(?=[/)]|$)")


def _term(op_name: str) -> str:
  """The loss term whose scope (terms.make_loss) holds an op, or the rest of the step."""
  m = _term_pattern().search(op_name)
  return m.group(1) if m else "outside the terms (optimizer, baselines)"


def _category(op_name: str) -> str:
  for name, keys in CATEGORIES:
    if any(k in op_name for k in keys):
      return name
  return "other"


def _kind(hlo_name: str, op_name: str) -> str:
  for name, test in KINDS:
    if test(hlo_name, op_name):
      return name
  return "elementwise"


def trace_breakdown(trace_dir: str, hlo_text: str, steps: int) -> dict:
  """Self time of every XLA op in a jax.profiler trace (nested events subtracted), per step,
  grouped by category and by direction (forward, backward = transpose(...) in the name stack)."""
  import collections
  import glob
  import gzip
  files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True))
  if not files:
    return {}
  with gzip.open(files[-1]) as f:
    events = [e for e in json.load(f)["traceEvents"] if e.get("ph") == "X"]
  names = _hlo_op_names(hlo_text)
  by_thread = collections.defaultdict(list)
  by_thread_all = []
  for e in events:
    if "wait for completion" in e["name"]:
      continue  # a thread waiting, not working
    if e["name"].startswith("ThunkExecutor") or e["name"].removeprefix("end: ") in names:
      by_thread[e["tid"]].append(e)
      by_thread_all.append(e)
  # Self time per event (children subtracted). An executor's own time (dispatching the ops of a
  # loop body or a program) is shared among the ops it ran, by count: it is per-op overhead.
  cats, kinds, dirs, ops, by_term = (collections.Counter() for _ in range(5))
  label = lambda n: n[5:] if n.startswith("end: ") else n

  def bill(name, ms, overhead=False):
    op = names.get(name)
    cat = "unnamed" if op is None else _category(op)
    cats[cat] += ms
    by_term["unnamed" if op is None else _term(op)] += ms
    kinds["dispatch overhead" if overhead else _kind(name, op or "")] += ms
    dirs["dispatch overhead" if overhead else
         "backward" if op and "transpose(" in op else "forward"] += ms
    ops[(("overhead in " if overhead else "") + name, op or "")] += ms

  for evs in by_thread.values():
    evs.sort(key=lambda e: (e["ts"], -e["dur"]))
    parent = [-1] * len(evs)
    stack = []  # (end, index) of the enclosing events
    for i, e in enumerate(evs):
      while stack and stack[-1][0] <= e["ts"]:
        stack.pop()
      parent[i] = stack[-1][1] if stack else -1
      stack.append((e["ts"] + e["dur"], i))
    own = [e["dur"] for e in evs]
    kids = collections.defaultdict(list)
    for i, p in enumerate(parent):
      if p >= 0:
        own[p] -= evs[i]["dur"]
        kids[p].append(i)
    for i, e in enumerate(evs):
      ms = own[i] / steps / 1e3
      name = label(e["name"])
      if name in names:
        bill(name, ms)
        continue
      children = [label(evs[k]["name"]) for k in kids[i]]
      children = [c for c in children if c in names] or ["(none)"]
      for c in children:
        bill(c, ms / len(children), overhead=True)
  return dict(categories=dict(cats.most_common()), terms=dict(by_term.most_common()),
              kinds=dict(kinds.most_common()),
              directions=dict(dirs.most_common()),
              top_ops=[dict(op=n, op_name=o, ms=t) for (n, o), t in ops.most_common(25)],
              busy_ms=sum(cats.values()), ops_per_step=sum(
                  1 for e in by_thread_all if not e["name"].startswith(("end: ", "Thunk"))) / steps)


def profile_terms(s: dict, repeats: int) -> list[dict]:
  """The loss of the preset's method with its terms (`terms.terms_of`) added one at a time, each
  prefix the library's own loss (`terms.make_loss(..., terms=prefix)`) jitted alone at the step's
  shapes: a term's cost is its row's increment over the row above (a pass that several terms
  share is billed to the first that needs it). Then the optimizer update of every agent."""
  import jax
  import jax.numpy as jnp
  import optax
  from cccjax import terms, train
  cfg, world, agents, state = s["cfg"], s["world"], s["agents"], s["state"]
  lab = jax.tree.map(jnp.asarray, s["lab"])
  unl = jax.tree.map(jnp.asarray, s["unl"])
  key = jax.random.key(1, impl=cfg.prng_impl)
  names = terms.terms_of(cfg, cfg.method)
  rows = []
  for i, name in enumerate(names):
    loss = terms.make_loss(cfg, agents, cfg.method, names[:i + 1])
    fn = lambda p, w, b, lb, ub, loss=loss: loss(p, w, b, lb, ub, key)[0]
    rows.append(dict(term=name, **_timed_piece(
        f"+ {name}", fn, (state.params, world, state.baselines, lab, unl), (0,), repeats)))
  opt = train.make_optimizer(cfg)
  grads = jax.tree.map(jnp.ones_like, state.params)

  def update(p, o):
    u, o = opt.update(grads, o, p)
    return _scalar(optax.apply_updates(p, u)) + _scalar(o)
  optimizer = dict(term="optimizer", **_timed_piece(
      "optimizer update (every agent)", update, (state.params, state.opt_state), (), repeats))
  zero = dict(fwd_ms=0.0, fwdbwd_ms=0.0, gflop_fwdbwd=0.0)
  for row, prev in zip(rows + [optimizer], [zero] + rows[:-1] + [zero]):  # the optimizer: alone
    row.update({f"{k}_increment": row[k] - prev[k] for k in zero})
  return rows + [optimizer]


def profile_methods(s: dict, repeats: int) -> list[dict]:
  """The full step of the preset's method with its terms switched on one at a time."""
  import jax
  from cccjax import config, train
  cfg = s["cfg"]
  m = cfg.method
  variants = [config.BASE]
  if m.name != "base":
    for flag in ("cycle_a", "cycle_x", "cycle_u", "counterfactual"):
      if getattr(m, flag):
        variants.append(dataclasses.replace(config.BASE, name=f"base+{flag}", **{flag: True}))
    variants.append(m)
  rows = []
  for v in variants:
    step = train.make_train_step(cfg, s["agents"], v)
    state = s["state"]
    args = (s["world"], state, s["lab"], s["unl"])
    t = time.perf_counter()
    c = step.lower(*args).compile()
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats + 1):
      state = jax.tree.map(lambda x: x.copy(), s["state"])  # donated below
      t = time.perf_counter()
      jax.block_until_ready(c(s["world"], state, s["lab"], s["unl"]))
      times.append(time.perf_counter() - t)
    rows.append(dict(method=v.name, compile_s=compile_s, step_ms=1e3 * float(np.median(times[1:]))))
  return rows


def profile(preset: str, scale: str, batch: int, out: str, repeats: int, parts, cache_dir: str,
            data_dir: str | None = None, feature_dim: int | None = None) -> dict:
  import jax
  from cccjax import train
  s = build_setup(preset, scale, batch, cache_dir, data_dir, feature_dim)
  result = dict(kind="profile", preset=preset, scale=scale, batch=batch, terms=[], methods=[],
                world="r2r" if data_dir else "synthetic", feature_dim=feature_dim)
  if "trace" in parts:
    result.update(_profile_trace(s, out, repeats))
  if "terms" in parts:
    s["state"] = jax.block_until_ready(train.init_state(s["cfg"], s["agents"]))
    result["terms"] = profile_terms(s, repeats)
  if "methods" in parts:
    result["methods"] = profile_methods(s, repeats)
  result["peak_rss_mb"] = peak_rss_mb()
  return result


def _profile_trace(s: dict, out: str, repeats: int) -> dict:
  """The full step: compile, median time, and a jax.profiler trace of 3 steps read back."""
  import jax
  from cccjax import train
  step = train.make_train_step(s["cfg"], s["agents"])
  state = s["state"]
  args = lambda st: (s["world"], st, s["lab"], s["unl"])
  t = time.perf_counter()
  compiled = step.lower(*args(state)).compile()
  compile_s = time.perf_counter() - t
  for _ in range(2):
    state, _ = compiled(*args(state))
  jax.block_until_ready(state)
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    state, m = compiled(*args(state))
    jax.block_until_ready(state)
    times.append(time.perf_counter() - t)
  step_ms = 1e3 * float(np.median(times))
  trace_dir = os.path.join(out, "trace")
  jax.profiler.start_trace(trace_dir)
  for _ in range(3):
    state, m = compiled(*args(state))
    jax.block_until_ready(state)
  jax.profiler.stop_trace()
  hlo = compiled.as_text()
  with open(os.path.join(out, "train_step.hlo.txt"), "w") as f:
    f.write(hlo)
  breakdown = trace_breakdown(trace_dir, hlo, steps=3)
  return dict(compile_s=compile_s, step_ms=step_ms, trace_dir=trace_dir, trace=breakdown,
              **memory_mb(compiled))


def profile_text(p: dict, mach: dict) -> str:
  world = (f", the real R2R graphs with random {p['feature_dim']}-d features"
           if p.get("world") == "r2r" else "")
  lines = [f"Profile of {p['preset']}, {p['scale']} scale, batch {p['batch']}{world}"
           f" on {machine_line(mach)}"
           f" (load average {mach.get('loadavg_1m', 0):.1f} at the start)"]
  if "step_ms" in p:
    lines.append(f"full train_step: {p['step_ms']:.1f} ms (median), compile {p['compile_s']:.1f} s,"
                 f" XLA temporaries {p.get('temp_mb', 0):.0f} MB; trace in {p['trace_dir']}")
  lines += ["", "The loss with its terms added one at a time (terms.make_loss over each prefix of the",
            "method's terms), each jitted alone at the step's shapes; fwd+bwd: value_and_grad w.r.t.",
            "every agent's parameters; a term's cost is its increment (a shared pass is billed to",
            "the first term that needs it).", "",
            f"{'terms':<40} {'fwd ms':>8} {'fwd+bwd':>8} {'+ms':>8} {'share':>6} {'GFLOP*':>7}"
            f" {'GFLOP/s':>8} {'temp MB':>8}"]
  total = sum(r["fwdbwd_ms_increment"] for r in p["terms"]) or 1.0
  for r in p["terms"]:
    lines.append(f"{r['piece']:<40} {r['fwd_ms']:>8.1f} {r['fwdbwd_ms']:>8.1f}"
                 f" {r['fwdbwd_ms_increment']:>8.1f} {100 * r['fwdbwd_ms_increment'] / total:>5.1f}%"
                 f" {r['gflop_fwdbwd']:>7.2f}"
                 f" {1e3 * r['gflop_fwdbwd'] / max(r['fwdbwd_ms'], 1e-9):>8.1f}"
                 f" {r.get('temp_mb_fwdbwd') or 0:>8.0f}")
  lines.append(f"{'loss + optimizer, jitted apart':<40} {'':>8} {'':>8} {total:>8.1f}")
  lines.append("* executed FLOPs of fwd+bwd, the recomputation of rematerialised loop bodies included")
  if "step_ms" in p:
    lines.append(f"{'full step (one fused program)':<40} {'':>8} {'':>8} {p['step_ms']:>8.1f}")
  tr = p.get("trace")
  if tr:
    lines += ["", "The full step in the jax.profiler trace: self time of each XLA op (CPU time over all",
              f"threads, per step; {tr['busy_ms']:.0f} ms busy per {p['step_ms']:.0f} ms step), grouped"
              " by the JAX name stack:", ""]
    for name, ms in tr["categories"].items():
      lines.append(f"  {name:<40} {ms:>8.1f} ms  {100 * ms / tr['busy_ms']:>5.1f}%")
    lines += ["", "  by loss term (terms.make_loss's scopes; a shared pass under the first term that needs it):"]
    for name, ms in tr.get("terms", {}).items():
      lines.append(f"  {name:<40} {ms:>8.1f} ms  {100 * ms / tr['busy_ms']:>5.1f}%")
    lines += ["", "  by kind of work:"]
    for name, ms in tr["kinds"].items():
      lines.append(f"  {name:<40} {ms:>8.1f} ms  {100 * ms / tr['busy_ms']:>5.1f}%")
    lines += ["", "  by direction:"]
    for name, ms in tr["directions"].items():
      lines.append(f"  {name:<40} {ms:>8.1f} ms  {100 * ms / tr['busy_ms']:>5.1f}%")
    lines += ["", f"  ops run per step: {tr['ops_per_step']:.0f}; top ops:"]
    for r in tr["top_ops"][:15]:
      lines.append(f"  {r['ms']:>8.2f} ms  {r['op']:<28} {r['op_name'][-110:]}")
  if p["methods"]:
    lines += ["", "Full step with the method's terms switched on one at a time:", ""]
    base = p["methods"][0]["step_ms"]
    for r in p["methods"]:
      lines.append(f"{r['method']:<30} {r['step_ms']:>9.1f} ms  (+{r['step_ms'] - base:7.1f} ms"
                   f" over base)  compile {r['compile_s']:.1f} s")
  return "\n".join(lines) + "\n"
