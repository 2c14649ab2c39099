"""Where one step's time goes: the loss's pieces jitted alone, the methods, a trace's breakdown."""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np

from experiments.bench.flops import jaxpr_flops, traced
from experiments.bench.machine import _median_time, memory_mb, peak_rss_mb
from experiments.bench.tables import machine_line
from experiments.bench.train import build_setup


def _timed_piece(name: str, fn, args, grad_argnums, repeats: int) -> dict:
  """fn(*args) -> scalar; forward alone and forward + backward (w.r.t. grad_argnums), each jitted."""
  import jax
  row = dict(piece=name)
  fwd = jax.jit(fn)
  t = time.perf_counter()
  c = fwd.lower(*args).compile()
  row["compile_fwd_s"] = time.perf_counter() - t
  jax.block_until_ready(c(*args))
  row["fwd_ms"] = 1e3 * _median_time(c, *args, repeats=repeats)
  row["gflop_fwd"] = jaxpr_flops(traced(fn, *args))["total"] / 1e9
  if grad_argnums:
    both = jax.jit(jax.value_and_grad(fn, argnums=grad_argnums))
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
  cats, kinds, dirs, ops = (collections.Counter() for _ in range(4))
  label = lambda n: n[5:] if n.startswith("end: ") else n

  def bill(name, ms, overhead=False):
    op = names.get(name)
    cat = "unnamed" if op is None else _category(op)
    cats[cat] += ms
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
  return dict(categories=dict(cats.most_common()), kinds=dict(kinds.most_common()),
              directions=dict(dirs.most_common()),
              top_ops=[dict(op=n, op_name=o, ms=t) for (n, o), t in ops.most_common(25)],
              busy_ms=sum(cats.values()), ops_per_step=sum(
                  1 for e in by_thread_all if not e["name"].startswith(("end: ", "Thunk"))) / steps)


def profile_pieces(s: dict, repeats: int) -> list[dict]:
  """The step's pieces at the shapes `train.make_loss` uses (per-environment pieces vmapped over
  the E environments and their keys, where `train.make_loss` now folds the environments into one
  batch: under the vmap the rollouts' early exit runs as a select), each jitted and timed alone.
  They are re-built here from the same library calls: their sum approximates, but is not, the
  fused step; the trace of the full step (`--profile_parts trace`) is the measurement."""
  import jax
  import jax.numpy as jnp
  import optax
  from cccjax import losses, rollout, train
  from cccjax.constants import PAD
  cfg, world, agents, state = s["cfg"], s["world"], s["agents"], s["state"]
  fol, spk, cre, dis = agents.follower, agents.speaker, agents.creator, agents.discriminator
  method, sc = cfg.method, cfg.s
  lab = {k: jnp.asarray(v) for k, v in s["lab"].items()}
  unl = {k: jnp.asarray(v) for k, v in s["unl"].items()}
  params = state.params
  X, Xm = lab["tokens"], lab["tokens"] != PAD
  B, F = X.shape[0], world.feature_dim
  key = jax.random.key(1, impl=cfg.prng_impl)
  th = sc.low_teacher_horizon if fol.low_level else None
  route = jax.jit(rollout.route_of_batch)(world, lab)
  P = route.mask.shape[1]
  E = 2 if method.counterfactual else 1
  # A counterfactual scene of the right shape (the creator's own output is not needed for timing).
  scenes = [rollout.empty_scene(B, P, F)]
  if E == 2:
    scenes.append(rollout.Scene(route.nodes, route.pano[..., :F][::-1], route.mask))
  scenes = jax.tree.map(lambda *x: jnp.stack(x), *scenes)
  keys = jax.random.split(key, E)
  per_env = lambda f: jax.vmap(f, in_axes=(None, 0, 0))  # f(params, scene, key), over envs
  rows = []
  add = lambda name, fn, args, argnums=(0,): rows.append(
      _timed_piece(name, fn, args, argnums, repeats))

  add("ground-truth route (observe along the path)",
      lambda w: _scalar(rollout.route_of_batch(w, lab)), (world,), ())
  if method.counterfactual:
    def creator(pc, pd):
      ref = route.pano[jax.random.permutation(key, B)] if method.use_reference else None
      cf_pano, lam = cre.create(pc, route.pano, route.act, route.mask, ref, X, Xm, key, True)
      cf_act = cre.rebuild_action(cf_pano, route.act, route.act_view)
      d = lambda p, v, a: dis.logits(p, v, a, route.mask, X, Xm, key, True).sum()
      sg = jax.lax.stop_gradient
      return (losses.creator_l2(lam, route.mask).sum() + d(pd, route.pano, route.act)
              + d(pd, sg(cf_pano), sg(cf_act)) + d(sg(pd), cf_pano, cf_act))
    add("creator + discriminator x3", creator, (params["creator"], params["discriminator"]),
        (0, 1))
  add("[E] route in the environment's scene",
      lambda sc_: _scalar(jax.vmap(lambda x: rollout.route_of_batch(world, lab, x))(sc_)),
      (scenes,), ())

  def sample(p, sc_, k):
    return rollout.follow(fol, p, world, lab, X, Xm, k, "sample", sc.horizon, sc_)
  if cfg.rl or method.cycle_x:
    add(f"[E] follower sampled rollout (B={B}, {sc.horizon} steps)",
        lambda p, sc_: jnp.sum(per_env(sample)(p, sc_, keys).logp), (params["follower"], scenes))
  routes_n = 1
  if method.cycle_x:
    routes_n = 2
    ro_s = jax.jit(per_env(sample))(params["follower"], scenes, keys)
    add("[E] sampled path -> route", lambda r: _scalar(jax.vmap(
        lambda ro, x: rollout.rollout_route(world, lab, ro, sc.route_len, x))(r, scenes)),
        (ro_s,), ())
  T = max(P, sc.route_len if method.cycle_x else 0)
  r2 = train._cat([rollout.pad_route(route, T)] * routes_n)
  Xn, Xmn = train._cat([X] * routes_n), train._cat([Xm] * routes_n)

  def speaker_tf(p, k):
    mem, mm = spk.encode(p, r2.pano, r2.act, r2.mask, k, True)
    lp, lm = spk.teacher_force(p, mem, mm, Xn, Xmn, jax.random.fold_in(k, 1), True)
    return losses.speaker_nll(lp, lm)
  add(f"[E] speaker encode + teacher forcing (B={routes_n * B}, L={X.shape[1]})",
      lambda p: jax.vmap(speaker_tf, in_axes=(None, 0))(p, keys).sum(), (params["speaker"],))
  if method.cycle_a:
    mem, mm = jax.jit(lambda p: spk.encode(p, route.pano, route.act, route.mask, key, True))(
        params["speaker"])

    def decode(p, k):  # the sample (no gradient) and its teacher-forced score
      dec = train._sample(spk, p, mem, mm, k, train.decode_limit(X))
      return jnp.sum(spk.score(p, mem, mm, dec, k, train=True))
    add(f"[E] speaker sampled decoding + scoring (B={B}, {train.decode_limit(X) - 1} steps)",
        lambda p: jax.vmap(decode, in_axes=(None, 0))(p, keys).sum(), (params["speaker"],))
  nt = 2 if method.cycle_a else 1
  toks = train._cat([X] * nt)
  labn = train._cat([lab] * nt)
  horizon = th or P

  def teacher(p, sc_, k):
    ro = rollout.follow(fol, p, world, labn, toks, toks != PAD, k, "teacher", horizon,
                        train._cat([sc_] * nt))
    return losses.il_loss(ro)
  add(f"[E] follower teacher-forced rollout (B={nt * B}, {horizon} steps, L={toks.shape[1]})",
      lambda p, sc_: per_env(teacher)(p, sc_, keys).sum(), (params["follower"], scenes))
  if method.cycle_u:  # alone here; make_loss runs these rows inside the [E] passes above
    Bu = unl["tokens"].shape[0]
    add(f"unlabeled route (B={Bu})", lambda w: _scalar(rollout.route_of_batch(w, unl)), (world,),
        ())
    ur = jax.jit(rollout.route_of_batch)(world, unl)
    lu = train.decode_limit(unl["tokens"])

    def u_speaker(p):
      mu, mmu = spk.encode(p, ur.pano, ur.act, ur.mask, key, True)
      return jnp.sum(spk.score(p, mu, mmu, train._sample(spk, p, mu, mmu, key, lu), key, True))
    add(f"unlabeled speaker encode + sampled decoding + scoring (B={Bu}, {lu - 1} steps)",
        u_speaker, (params["speaker"],))
    dec = jax.jit(lambda p: spk.sample(p, *spk.encode(p, ur.pano, ur.act, ur.mask, key, True),
                                       key, lu, train=True))(params["speaker"])
    add(f"unlabeled follower teacher-forced rollout (B={Bu}, {th or P} steps, "
        f"L={dec.tokens.shape[1]})",
        lambda p: losses.il_loss(rollout.follow(fol, p, world, unl, dec.tokens, dec.tok_mask, key,
                                                "teacher", th or P)), (params["follower"],))
  opt = train.make_optimizer(cfg)
  grads = jax.tree.map(jnp.ones_like, params)

  def update(p, o):
    u, o = opt.update(grads, o, p)
    return _scalar(optax.apply_updates(p, u)) + _scalar(o)
  add("optimizer update (every agent)", update, (params, state.opt_state), ())
  return rows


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


def profile(preset: str, scale: str, batch: int, out: str, repeats: int, parts, cache_dir: str) -> dict:
  import jax
  from cccjax import train
  s = build_setup(preset, scale, batch, cache_dir)
  result = dict(kind="profile", preset=preset, scale=scale, batch=batch, pieces=[], methods=[])
  if "trace" in parts:
    result.update(_profile_trace(s, out, repeats))
  if "pieces" in parts:
    s["state"] = jax.block_until_ready(train.init_state(s["cfg"], s["agents"]))
    result["pieces"] = profile_pieces(s, repeats)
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
  lines = [f"Profile of {p['preset']}, {p['scale']} scale, batch {p['batch']} on {machine_line(mach)}"
           f" (load average {mach.get('loadavg_1m', 0):.1f} at the start)"]
  if "step_ms" in p:
    lines.append(f"full train_step: {p['step_ms']:.1f} ms (median), compile {p['compile_s']:.1f} s,"
                 f" XLA temporaries {p.get('temp_mb', 0):.0f} MB; trace in {p['trace_dir']}")
  lines += ["", "Pieces, each jitted alone at the step's shapes ([E]: vmapped over the environments,",
           "factual and counterfactual; train.make_loss folds them into one batch). fwd+bwd:",
           "value_and_grad w.r.t.",
           "the parameters the piece trains.", "",
           f"{'piece':<78} {'fwd ms':>8} {'fwd+bwd':>8} {'share':>6} {'GFLOP*':>7} {'GFLOP/s':>8}"
           f" {'temp MB':>8}"]
  total = sum(r["fwdbwd_ms"] for r in p["pieces"]) or 1.0
  for r in p["pieces"]:
    lines.append(f"{r['piece']:<78} {r['fwd_ms']:>8.1f} {r['fwdbwd_ms']:>8.1f}"
                 f" {100 * r['fwdbwd_ms'] / total:>5.1f}% {r['gflop_fwdbwd']:>7.2f}"
                 f" {1e3 * r['gflop_fwdbwd'] / max(r['fwdbwd_ms'], 1e-9):>8.1f}"
                 f" {r.get('temp_mb_fwdbwd') or 0:>8.0f}")
  lines.append(f"{'sum of pieces':<78} {'':>8} {total:>8.1f}")
  lines.append("* executed FLOPs of fwd+bwd, the recomputation of rematerialised loop bodies included")
  if "step_ms" in p:
    lines.append(f"{'full step (one fused program)':<78} {'':>8} {p['step_ms']:>8.1f}")
  tr = p.get("trace")
  if tr:
    lines += ["", "The full step in the jax.profiler trace: self time of each XLA op (CPU time over all",
              f"threads, per step; {tr['busy_ms']:.0f} ms busy per {p['step_ms']:.0f} ms step), grouped"
              " by the JAX name stack:", ""]
    for name, ms in tr["categories"].items():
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
