"""Where the creator's keep-weights are pushed from: `python -m experiments.creator_probe --run DIR`.

The creator learns only through the loss terms computed on the counterfactual scene (the task and
cycle terms on Ē, L_ℓ2, L_adv). For each of them this takes, at the run's checkpoint, the push
-∂(weighted term)/∂λ_k on every view of fresh training batches (positive: the term wants the view
kept), and reports its mean on the views that show a landmark the instruction names (synthetic
world), on the others, and its AUC as a landmark detector. The weighted terms must add up to the
whole loss's push; the residual is printed as a check.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from cccjax import xla
from experiments.cli import DEFAULT_CACHE, UsageError

BATCH_STREAM = 7  # batch draws of their own, apart from the training streams 0 and 1


@dataclasses.dataclass(frozen=True)
class NudgedCreator:
  """The run's creator with `delta` added to every λ: ∂loss/∂delta at 0 is ∂loss/∂λ."""
  base: object
  delta: jax.Array

  def create(self, params, pano, act, route_mask, ref_pano, tokens, tok_mask, rng=None,
             train=False):
    from cccjax.models.creator import mix
    _, lam = self.base.create(params, pano, act, route_mask, ref_pano, tokens, tok_mask, rng,
                              train)
    lam = lam + self.delta
    m = self.base.module
    return mix(pano, ref_pano if m.use_reference else None, lam, m.feat_dim, m.mix_form), lam

  def __getattr__(self, name):
    return getattr(self.base, name)


def term_weights(cfg) -> dict[str, float]:
  """aux name -> its weight in the loss, for the terms that depend on the counterfactual scene
  (mirrors `terms.make_loss`; `pushes` checks that these add up to the whole loss)."""
  m = cfg.method
  w_cyc = cfg.w_cycle * cfg.w_cf_task * float(m.cf_cycle)
  return {"cf_il": cfg.w_cf_task * cfg.il_weight, "cf_nll": cfg.w_cf_task, "cf_rl": cfg.w_cf_task,
          "cf_cyc_x_speaker": w_cyc, "cf_cyc_x_follower": w_cyc,
          "cf_cyc_a_follower": w_cyc, "cf_cyc_a_speaker": w_cyc,
          "creator_l2": cfg.w_l2, "creator_adv": cfg.w_adv}


def make_pushes(cfg, agents, world, route_len: int, batch_size: int):
  """-> (names_for(params, baselines, lab, unl, key) -> the weighted terms this method has,
  fn(params, baselines, lab, unl, key, names) -> (values (N,), pushes (N+1, B, T, 36))): the push
  of each term in `names`, then of the whole loss as the last row; `fn` is jitted once."""
  from cccjax import terms
  if not cfg.method.counterfactual:
    raise UsageError(f"preset {cfg.preset!r} has no creator (method {cfg.method.name!r})")
  weights = term_weights(cfg)
  zero = jnp.zeros((batch_size, route_len, 36), jnp.float32)

  def aux_of(delta, params, baselines, lab, unl, key):
    ag = dataclasses.replace(agents, creator=NudgedCreator(agents.creator, delta))
    loss, (aux, _) = terms.make_loss(cfg, ag, cfg.method)(params, world, baselines, lab, unl, key)
    return loss, aux

  def names_for(params, baselines, lab, unl, key):
    _, aux = jax.eval_shape(aux_of, zero, params, baselines, lab, unl, key)
    return [n for n in weights if n in aux]

  def fn(params, baselines, lab, unl, key, names):
    def terms(delta):
      loss, aux = aux_of(delta, params, baselines, lab, unl, key)
      return jnp.stack([aux[n] * weights[n] for n in names] + [loss])
    out, vjp = jax.vjp(terms, zero)
    (g,) = jax.vmap(vjp)(jnp.eye(len(names) + 1))
    return out[:-1], -g

  return names_for, jax.jit(fn, static_argnames="names", compiler_options=xla.compiler_options())


def probe(run: str, batches: int = 4, which: str = "latest", cache_dir: str = DEFAULT_CACHE
          ) -> dict:
  from cccjax import evaluate, rollout, sim
  from cccjax import experiment
  from cccjax.experiment import batch_indices, unlabeled_paths
  if batches < 1:
    raise UsageError(f"--batches {batches}: expected at least 1")
  cfg, ds, agents, state, root = experiment.restore_run(run, [], which, cache_dir=cache_dir)
  world = sim.make_world(ds.graphs(), ds.features)
  eps = ds.splits["train"]
  unlabeled = unlabeled_paths(cfg, ds)  # the run's
  draw = lambda n, size, i: batch_indices(cfg.seed, i, n, size, BATCH_STREAM)
  idx = [draw(len(eps), cfg.batch, i) for i in range(batches)]
  labs = [eps.take(ix) for ix in idx]
  unls = [unlabeled.take(batch_indices(cfg.seed, i, len(unlabeled), cfg.unlabeled_batch,
                                       BATCH_STREAM + 1)) for i in range(batches)]
  route_len = rollout.route_of_batch(world, labs[0]).mask.shape[1]
  names_for, fn = make_pushes(cfg, agents, world, route_len, cfg.batch)
  keys = [jax.random.fold_in(jax.random.key(cfg.seed), 10_000 + i) for i in range(batches)]
  names = tuple(names_for(state.params, state.baselines, labs[0], unls[0], keys[0]))
  values, pushes, masks = [], [], []
  for lab, unl, key in zip(labs, unls, keys):
    v, p = jax.device_get(fn(state.params, state.baselines, lab, unl, key, names))
    values.append(v)
    pushes.append(p)
    masks.append(np.asarray(rollout.route_of_batch(world, lab).mask))
  push = np.concatenate(pushes, axis=1)  # (N+1, batches * B, T, 36)
  mask = np.concatenate(masks)
  valid = np.broadcast_to(mask[..., None], push.shape[1:])
  truth = None
  path = os.path.join(root, "landmarks.json")
  if os.path.exists(path):
    with open(path) as f:
      marks = json.load(f)
    truth = [marks[eps.instr_ids[j].rsplit("_", 1)[0]]["views"] for ix in idx for j in ix]
  rows, weights = {}, term_weights(cfg)
  for n, p in zip(names + ("loss",), push):
    row = dict(weight=weights.get(n, 1.0), mean=float(p[valid].mean()),
               mean_abs=float(np.abs(p[valid]).mean()))
    if truth is not None:
      s = evaluate.keep_scores(p, mask, truth)
      row.update(landmark=s["keep_landmark"], other=s["keep_other"], auc=s["auc"])
    rows[n] = row
  residual = float(np.abs(push[:-1].sum(0) - push[-1])[valid].max())
  return dict(run=run, preset=cfg.preset, step=int(state.step), batches=batches,
              values={n: float(np.mean([v[i] for v in values])) for i, n in enumerate(names)},
              pushes=rows, residual=residual, scale=float(np.abs(push[-1][valid]).max()))


def table(r: dict) -> str:
  f = lambda v: "n/a" if v is None else f"{v:+.2e}"
  a = lambda v: "n/a" if v is None else f"{v:.3f}"
  lines = [f"{r['preset']} at step {r['step']} ({r['batches']} training batches): push ="
           " -∂(weighted term)/∂λ per view; positive keeps the view", "",
           "| term | weight | value | mean push | on landmark views | on other views | AUC |",
           "|---|---|---|---|---|---|---|"]
  for n, p in r["pushes"].items():
    v = r["values"].get(n)
    lines.append(f"| {n} | {p['weight']:g} | {'' if v is None else f'{v:.3f}'} | {f(p['mean'])} |"
                 f" {f(p.get('landmark'))} | {f(p.get('other'))} | {a(p.get('auc'))} |")
  lines += ["", f"sum of the terms' pushes against the whole loss's: max |difference|"
            f" {r['residual']:.1e} (largest push {r['scale']:.1e})"]
  return "\n".join(lines)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m experiments.creator_probe", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--run", required=True, metavar="RUN_DIR")
  p.add_argument("--batches", type=int, default=4)
  p.add_argument("--checkpoint", choices=("best", "latest"), default="latest")
  p.add_argument("--out", help="JSON file to write")
  p.add_argument("--cache_dir", default=DEFAULT_CACHE)
  args = p.parse_args(argv)
  xla.use_compilation_cache(args.cache_dir)
  try:
    r = probe(args.run, args.batches, args.checkpoint, args.cache_dir)
  except (UsageError, FileNotFoundError) as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  print(table(r))
  if args.out:
    with open(args.out, "w") as f:
      json.dump(r, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
