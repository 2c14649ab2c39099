"""The loss of one train step as named terms over one context.

Each term is a function `term(ctx) -> Out`: its weighted losses (added to the total in the
order they are listed), its metrics and the rewards it feeds the running baselines. `TERMS`
names them in the order the total sums them; `terms_of(cfg, method)` picks a method's, and
`make_loss` adds up the ones it is given (the profiler times them one at a time).

The task and cycle terms share one forward pass of the models (`Context.env`, `env_pass`), on
the factual and the counterfactual environment folded into one batch; their per-episode losses
are vmapped over the environments (and the cycle terms over the batch,
`losses.batched_cycle_term`). Which parts that pass computes follows from the terms asked for,
so a term that is not computed costs nothing.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from typing import TYPE_CHECKING, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from cccjax import losses, rollout, sim
from cccjax.config import Config, Method
from cccjax.constants import PAD
from cccjax.data.r2r import Batch
from cccjax.models.speaker import decode_limit

if TYPE_CHECKING:
  from cccjax.train import Agents


class Key(enum.IntEnum):
  """The random streams of one loss evaluation: key i is fold_in(step key, i). The values are
  the stored runs' (renumbering one changes every run's draws)."""
  ENV_TERMS = 1  # the shared pass of the task and cycle terms (`EnvKey` streams under it)
  REF_PERM = 10  # which episode's panorama is each one's reference scene
  CREATOR = 11
  DISCRIMINATOR = 12
  ENV_DROPOUT = 20  # BT/APS: the environmental dropout mask
  AUG_TEACHER = 21  # BT/APS: the follower's teacher forcing on the labelled paths
  AUG_SAMPLE = 22  # BT/APS with RL: the follower's sampled rollout on them
  AUG_FILE = 23  # --aug: the follower's teacher forcing on the file's instructions
  APS_PATHS = 30  # π_APS's paths


class EnvKey(enum.IntEnum):
  """The streams of `env_pass`, folded into its key (Key.ENV_TERMS)."""
  TEACHER = 0  # the follower's teacher forcing (X, X̂, the unlabeled samples)
  SPEAKER_ENCODE = 1
  SPEAKER_DECODE = 2  # the samples' draws and the teacher-forced pass's dropout (the same masks)
  SAMPLE = 3  # the follower's sampled rollout (RL, Δ^X)
  SPEAKER_ENCODE_SAMPLED = 4  # the speaker's encoding of the sampled routes (Δ^X)


class Scores(NamedTuple):
  """One step's per-episode rewards for the running baselines (`Baselines.update`), one field
  per score-function term; None where the method has no such term."""
  cycle_a: jax.Array | None = None  # (E, B) Δ^A: log P(A | X̂) per step, per environment
  cycle_x: jax.Array | None = None  # (E, B) Δ^X: log P(X | Â) per word
  cycle_u: jax.Array | None = None  # (Bu,) Δ^{A'} on the unlabeled paths
  aps: jax.Array | None = None  # (Bu,) APS: the follower's loss on π_APS's paths

  def merge(self, other: "Scores") -> "Scores":
    return self._replace(**{k: v for k, v in other._asdict().items() if v is not None})


@struct.dataclass
class Baseline:
  """The running mean b of a term's rewards (losses.update_baseline) and the batches it has seen."""
  mean: jax.Array  # () or (E,): one per environment
  count: jax.Array  # like mean


@struct.dataclass
class Baselines:
  """The train state's reward baselines, one per score-function term (the fields of `Scores`)."""
  cycle_a: Baseline  # (2,) Δ^A's b_f: the factual, then the counterfactual environment
  cycle_x: Baseline  # (2,) Δ^X's b_s
  cycle_u: Baseline  # () Δ^{A'}'s b_u
  aps: Baseline | None = None  # () π_APS's (method aps only)

  @staticmethod
  def zeros(aps: bool) -> "Baselines":
    zero = lambda *shape: Baseline(jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.float32))
    return Baselines(zero(2), zero(2), zero(), zero() if aps else None)

  def update(self, scores: Scores, momentum: float) -> "Baselines":
    """Each baseline moved towards its term's scores of this step (those not None)."""
    new = {}
    for name, got in scores._asdict().items():
      if got is None:
        continue
      b = getattr(self, name)
      if b.mean.ndim:  # one per environment: got is (E, B), E at most the baseline's
        mean, count = b.mean, b.count
        for e in range(got.shape[0]):
          m, n = losses.update_baseline(mean[e], count[e], got[e], momentum)
          mean, count = mean.at[e].set(m), count.at[e].set(n)
        new[name] = Baseline(mean, count)
      else:
        new[name] = Baseline(*losses.update_baseline(b.mean, b.count, got, momentum))
    return self.replace(**new)


class Out(NamedTuple):
  """What a term returns."""
  losses: dict[str, jax.Array]  # weighted scalars, added to the total in this order
  metrics: dict[str, jax.Array]  # scalars, logged as they are
  scores: Scores = Scores()


class Creation(NamedTuple):
  """The creator's counterfactual environment Ē of the labelled batch."""
  pano: jax.Array  # (B, P, 36, F + angles) the mixed panoramas along each route
  lam: jax.Array  # (B, P, 36) the keep-weights λ
  scene: rollout.Scene  # the factual copy of the batch (empty scene rows), then Ē


class EnvPass(NamedTuple):
  """The forward passes shared by the task and cycle terms, over E environments folded into
  the batch (rows e·B .. (e+1)·B - 1 are environment e; N = E·B). Log-probs come with their
  masks; rollouts are time-major (T, N). None where no term asked for it."""
  E: int
  follower_x: rollout.Rollout  # the follower teacher-forced on X along the ground truth
  sampled: rollout.Rollout | None  # its sampled rollout Â on X (RL, Δ^X)
  speaker_x: tuple | None  # (N, L) the speaker teacher-forced on X along the ground truth (NLL)
  speaker_x_sampled: tuple | None  # (N, L) the same along the sampled routes Â (Δ^X's scorer)
  follower_xhat: rollout.Rollout | None  # teacher-forced on the speaker's X̂ (Δ^A's scorer)
  xhat: tuple | None  # (N, L') X̂'s log-probs under the speaker (Δ^A's sampler)
  follower_u: rollout.Rollout | None  # on the unlabeled paths, forced on their samples (Δ^{A'})
  xhat_u: tuple | None  # (Bu, L') those samples' log-probs


@dataclasses.dataclass(frozen=True)
class Context:
  """What the terms of one loss evaluation read: the run's static choices (`method`, not
  cfg.method: the step may be pretraining's) and the step's traced inputs, with the passes
  several terms share computed once, on first use."""
  cfg: Config
  agents: Agents
  method: Method
  terms: tuple[str, ...]  # the terms being computed: the shared pass computes what they need
  params: dict
  world: sim.World
  baselines: Baselines
  lab: Batch  # the labelled batch
  unl: Batch  # the unlabeled paths (cycle_u, BT, APS) or the augmentation file's (--aug)
  key: jax.Array

  def rng(self, stream: Key) -> jax.Array:
    return jax.random.fold_in(self.key, stream)

  @property
  def instructions(self) -> tuple[jax.Array, jax.Array]:
    """(B, L) the labelled batch's tokens X and their mask."""
    return self.lab.tokens, self.lab.tokens != PAD

  @property
  def teacher_horizon(self) -> int | None:
    """The low-level follower's teacher needs turns: the scale's longer limit (None: the path's)."""
    return self.cfg.low_teacher_horizon if self.agents.follower.low_level else None

  @functools.cached_property
  def route(self) -> rollout.Route:
    """The labelled batch's ground-truth routes in the factual environment."""
    return rollout.route_of_batch(self.world, self.lab)

  @functools.cached_property
  def route_pano(self) -> jax.Array:
    """(B, P, 36, D) the ground-truth routes' panoramas as an array (the creator's input)."""
    return self.route.pano.dense()

  @functools.cached_property
  def creation(self) -> Creation | None:
    """Ē, where the method has a creator (None: factual only, no scene to look up)."""
    if not self.method.counterfactual:
      return None
    with jax.named_scope("creation"):
      route = self.route
      B, P, F = route.mask.shape[0], route.mask.shape[1], self.world.feature_dim
      X, Xm = self.instructions
      ref = (self.route_pano[jax.random.permutation(self.rng(Key.REF_PERM), B)]
             if self.method.use_reference else None)
      pano, lam = self.agents.creator.create(self.params["creator"], self.route_pano, route.act,
                                             route.mask, ref, X, Xm, self.rng(Key.CREATOR), True)
      scene = _cat([rollout.empty_scene(B, P, F),
                    rollout.Scene(route.nodes, pano[..., :F], route.mask)])
      return Creation(pano, lam, scene)

  @functools.cached_property
  def env(self) -> EnvPass:
    with jax.named_scope("env_pass"):
      return env_pass(self)


def env_pass(ctx: Context) -> EnvPass:
  """The shared pass of the task and cycle terms on E environments at once: the labelled batch
  repeated E times along its batch axis, each copy's views overridden by its scene (the factual
  copy's rows are empty). Every model runs once on the folded batch.

  Folded rather than vmapped over E: the rollouts' early exit (a cond in each loop step) stays a
  cond, where under vmap its batched operands made every branch's gradients batched. Calls that
  share a model are batched together too: one speaker encode of the ground-truth and the
  unlabeled routes (the follower's sampled routes, which depend on X̂ through the follower's
  encoding, in a second); one decode of the speaker's samples on the ground-truth and the
  unlabeled routes; one teacher-forced speaker pass; one encoding of X, X̂ and the unlabeled
  samples for the follower, which its teacher forcing on all of them and its sampled rollout on
  X share. Each loop then runs once per step, not once per term (a loop's steps cost per-op
  dispatch whatever its batch).
  """
  cfg, method, terms = ctx.cfg, ctx.method, ctx.terms
  fol, spk = ctx.agents.follower, ctx.agents.speaker
  params, world = ctx.params, ctx.world
  cycle_x, cycle_a, cycle_u = "cycle_x" in terms, "cycle_a" in terms, "cycle_u" in terms
  scene, E = (None, 1) if ctx.creation is None else (ctx.creation.scene, 2)
  lab = _cat([ctx.lab] * E)
  unl = ctx.unl if cycle_u else None
  X, Xm = lab.tokens, lab.tokens != PAD
  N = X.shape[0]  # E * B
  Bu = 0 if unl is None else unl.tokens.shape[0]
  k = lambda stream: jax.random.fold_in(ctx.rng(Key.ENV_TERMS), stream)

  def encode_routes(routes, stream):
    T = max(r.mask.shape[1] for r in routes)
    r = rollout.cat_routes([rollout.pad_route(r, T) for r in routes])
    return spk.encode(params["speaker"], r.pano, r.act, r.mask, k(stream), True)

  frozen = speaker_frozen(cfg, method)
  n = 1 + cycle_x if not frozen or cycle_x else 0  # routes the speaker scores X on (frozen: none)
  # The ground-truth routes, then the unlabeled ones.
  mem_all, mm_all = encode_routes([rollout.route_of_batch(world, lab, scene)] + (
      [rollout.route_of_batch(world, unl)] if Bu else []), EnvKey.SPEAKER_ENCODE)
  # The speaker's samples X̂ (no gradient) on the ground-truth routes (Δ^A) and the unlabeled
  # ones (Δ^{A'}), decoded with the dropout of their rows in the teacher-forced pass below.
  sampled = ([slice(0, N)] if cycle_a else []) + ([slice(N, N + Bu)] if Bu else [])
  dec = None
  if sampled:
    mem = _cat([mem_all[r] for r in sampled])
    mem_mask = _cat([mm_all[r] for r in sampled])
    limit = max(decode_limit(X), decode_limit(unl.tokens) if Bu else 0)
    dec = _sample(spk, params["speaker"], mem, mem_mask, k(EnvKey.SPEAKER_DECODE), limit, n * N)
  # The follower's instructions: X on the batch, then the samples on their own episodes.
  texts = [(X, Xm)] + ([(dec.tokens, dec.tok_mask)] if sampled else [])
  L = max(x.shape[1] for x, _ in texts)
  toks = _cat([_pad_steps(x, L) for x, _ in texts])
  tmask = _cat([_pad_steps(m, L) for _, m in texts])
  # Choice (paper silent): the sampled rollout on X reads X's rows of this one encoding (README).
  with jax.named_scope("follow_teacher"):  # profiles bill it where it was: the teacher forcing
    encoded = rollout.encode_instructions(fol, params["follower"], toks, tmask, k(EnvKey.TEACHER))
  ro_s, mem_x = None, [(mem_all[:N], mm_all[:N])]
  if cfg.rl or cycle_x:
    ro_s = rollout.follow(fol, params["follower"], world, lab, None, None, k(EnvKey.SAMPLE),
                          "sample", cfg.horizon, scene,
                          encoded=jax.tree.map(lambda x: x[:N], encoded))
    if cycle_x:
      mem_x.append(encode_routes([rollout.rollout_route(world, lab, ro_s, cfg.route_len, scene)],
                                 EnvKey.SPEAKER_ENCODE_SAMPLED))
  # One teacher-forced pass of the speaker scores every instruction it is trained on here: X on
  # each route (NLL; Δ^X's scorer) and its own samples.
  tf = [(m, mm, X, Xm) for m, mm in mem_x[:n]]
  if sampled:
    tf.append((mem, mem_mask, dec.tokens, dec.tok_mask))
  lp = lm = dec_logp = None
  if tf:
    L = max(t[2].shape[1] for t in tf)
    T = max(t[0].shape[1] for t in tf)
    policy = jnp.arange(sum(t[2].shape[0] for t in tf)) >= n * N  # the samples' rows
    lp, lm = spk.teacher_force(params["speaker"], _cat([_pad_steps(t[0], T) for t in tf]),
                               _cat([_pad_steps(t[1], T) for t in tf]),
                               _cat([_pad_steps(t[2], L) for t in tf]),
                               _cat([_pad_steps(t[3], L) for t in tf]),
                               k(EnvKey.SPEAKER_DECODE), True, decoding_policy=policy)
    if sampled:
      dec_logp = jnp.where(dec.mask, lp[n * N:, :dec.mask.shape[1]], 0.0)
  n_lab = 2 if cycle_a else 1  # copies of the labeled batch: X, then X̂
  eps = [lab] * n_lab + ([unl] if Bu else [])
  scenes = None if scene is None else [scene] * n_lab + (
      [rollout.empty_scene(Bu, scene.nodes.shape[1], scene.visual.shape[-1])] if Bu else [])
  th = ctx.teacher_horizon or max(b.path.shape[1] for b in eps)
  ro_t = rollout.follow(fol, params["follower"], world, _cat_episodes(eps), None, None,
                        k(EnvKey.TEACHER), "teacher", th,
                        None if scenes is None else _cat(scenes), encoded=encoded)
  return EnvPass(
      E=E, follower_x=rollout.batch_slice(ro_t, 0, N), sampled=ro_s,
      speaker_x=None if frozen else (lp[:N], lm[:N]),
      speaker_x_sampled=(lp[N:n * N], lm[N:n * N]) if cycle_x else None,
      follower_xhat=rollout.batch_slice(ro_t, N, 2 * N) if cycle_a else None,
      xhat=(dec_logp[:N], dec.mask[:N]) if cycle_a else None,
      follower_u=rollout.batch_slice(ro_t, n_lab * N, n_lab * N + Bu) if Bu else None,
      xhat_u=(dec_logp[-Bu:], dec.mask[-Bu:]) if Bu else None)


# --- the terms --------------------------------------------------------------------------------

def creator(ctx: Context) -> Out:
  """The creator's loss (Eq. 12: L_ℓ2 and L_adv, as the method has them) and its
  discriminator's (Eq. 10-11; with cfg.w_disc_mismatch, mismatched instructions as negatives)."""
  cfg, method, dis = ctx.cfg, ctx.method, ctx.agents.discriminator
  route, cf = ctx.route, ctx.creation
  X, Xm = ctx.instructions
  metrics = {"lambda": jnp.sum(cf.lam.mean(-1) * route.mask) / jnp.maximum(route.mask.sum(), 1)}
  parts, creator_loss = {}, 0.0
  if method.creator_l2:
    metrics["creator_l2"] = losses.creator_l2(cf.lam, route.mask, cfg.l2_form).mean()
    creator_loss += cfg.w_l2 * metrics["creator_l2"]
  if method.creator_adv:
    cf_act = ctx.agents.creator.rebuild_action(cf.pano, route.act, route.act_view)
    sg = jax.lax.stop_gradient
    pd, rng = ctx.params["discriminator"], ctx.rng(Key.DISCRIMINATOR)
    # The instruction is encoded once for every route scored against it (its bi-LSTM was most of
    # d's ops, docs/performance.md); the same dropout as one `logits` call per route.
    text = dis.instruction(pd, X, Xm, rng, True)
    d = lambda p, v, a, t=text: dis.route_logits(p, v, a, route.mask, t, rng, True)
    d_real = d(pd, ctx.route_pano, route.act)
    d_cf = d(pd, sg(cf.pano), sg(cf_act))  # d's loss: not the creator's
    d_fool = d(sg(pd), cf.pano, cf_act, sg(text))  # a logit; not d's loss
    metrics.update(d_real=jax.nn.sigmoid(d_real).mean(), d_cf=jax.nn.sigmoid(d_cf).mean())
    metrics["disc"] = losses.discriminator_loss(d_cf, d_real, cfg.disc_loss)
    metrics["creator_adv"] = losses.creator_adv(d_fool, cfg.adv_form).mean()
    creator_loss += cfg.w_adv * metrics["creator_adv"]
    parts["disc"] = cfg.w_disc * metrics["disc"]
    if cfg.w_disc_mismatch:  # the real route, the next episode's instruction (B > 1: never its own)
      d_mis = d(pd, ctx.route_pano, route.act, jax.tree.map(lambda t: jnp.roll(t, 1, 0), text))
      metrics["d_mismatch"] = jax.nn.sigmoid(d_mis).mean()
      metrics["disc_mismatch"] = losses.discriminator_negative(d_mis, cfg.disc_loss)
      parts["disc_mismatch"] = cfg.w_disc * cfg.w_disc_mismatch * metrics["disc_mismatch"]
  parts["creator"] = creator_loss
  return Out(parts, metrics)


def task(ctx: Context) -> Out:
  """The agents' supervised terms in each environment (on Ē weighted cfg.w_cf_task): the
  follower's IL (and A2C for RCM), the speaker's NLL (none while BT/APS keep it frozen)."""
  cfg, env = ctx.cfg, ctx.env
  E = env.E
  per_env = dict(il=jax.vmap(losses.il_loss)(rollout.split_envs(env.follower_x, E)))
  total = cfg.il_weight * per_env["il"]
  if env.speaker_x is not None:
    lp, lm = env.speaker_x
    per_env["nll"] = jax.vmap(losses.speaker_nll)(_by_env(lp, E), _by_env(lm, E))
    total = total + per_env["nll"]
  if cfg.rl:
    per_env["rl"], rl_metrics = jax.vmap(losses.a2c_loss)(rollout.split_envs(env.sampled, E))
    total = total + per_env["rl"]
    per_env.update(rl_metrics)
  weight = jnp.array([1.0, cfg.w_cf_task][:E])
  return Out(dict(task=jnp.sum(weight * total)), _env_metrics(per_env))


def cycle_x(ctx: Context) -> Out:
  """Δ^X_E (Eq. 8-9): the follower samples Â for X, the speaker scores log P(X | Â); the
  speaker trains as the scorer, the follower by the score function with baseline b_s."""
  env = ctx.env
  E = env.E
  lp, lm = env.speaker_x_sampled
  t = jax.vmap(functools.partial(losses.batched_cycle_term, follower_scores=False))(
      _by_env(lp, E), _by_env(lm, E), _by_env(env.sampled.logp.T, E),
      _by_env(env.sampled.mask.T, E), ctx.baselines.cycle_x.mean[:E])
  per_env = dict(cyc_x_speaker=t.scorer.mean(-1), cyc_x_follower=t.sampler.mean(-1))
  return _cycle_out(ctx, per_env, Scores(cycle_x=t.score))


def cycle_a(ctx: Context) -> Out:
  """Δ^A_E (Eq. 6-7): the speaker samples X̂ for the route A, the follower scores
  log P(A | X̂); the follower trains as the scorer, the speaker by the score function (b_f)."""
  env = ctx.env
  E = env.E
  ro, (logp, mask) = env.follower_xhat, env.xhat
  t = jax.vmap(functools.partial(losses.batched_cycle_term, follower_scores=True))(
      _by_env(ro.logp.T, E), _by_env(ro.mask.T, E), _by_env(logp, E), _by_env(mask, E),
      ctx.baselines.cycle_a.mean[:E])
  per_env = dict(cyc_a_follower=t.scorer.mean(-1), cyc_a_speaker=t.sampler.mean(-1))
  return _cycle_out(ctx, per_env, Scores(cycle_a=t.score))


def cycle_u(ctx: Context) -> Out:
  """Δ^{A'}_E: Δ^A on the unlabeled paths A' (factual environment, baseline b_u)."""
  ro, (logp, mask) = ctx.env.follower_u, ctx.env.xhat_u
  t = losses.batched_cycle_term(ro.logp.T, ro.mask.T, logp, mask, ctx.baselines.cycle_u.mean,
                                 True)
  metrics = dict(cyc_u_follower=t.scorer.mean(), cyc_u_speaker=t.sampler.mean())
  loss = ctx.cfg.w_cycle * (metrics["cyc_u_follower"] + metrics["cyc_u_speaker"])
  return Out(dict(cyc_u=loss), metrics, Scores(cycle_u=t.score))


def bt(ctx: Context) -> Out:
  """Back-translation (REFERENCE B3): the follower's IL on the unlabeled paths as the speaker
  labels them under environmental dropout."""
  _, metrics = _augmented(ctx, ctx.unl)
  return Out(_augmentation_losses(ctx.cfg, metrics), metrics)


def aps(ctx: Context) -> Out:
  """Adversarial path sampling (REFERENCE B6): π_APS draws a path from each unlabeled episode's
  start, as long as that episode's path; the frozen speaker labels it and the follower trains on
  it (as BT). The sampler's reward is the follower's loss on its path."""
  cfg, unl = ctx.cfg, ctx.unl
  paths = rollout.sample_paths(ctx.agents.sampler, ctx.params["sampler"], ctx.world, unl,
                               ctx.rng(Key.APS_PATHS), True)
  ro, metrics = _augmented(ctx, rollout.path_episodes(unl, paths))
  reward = jax.lax.stop_gradient(losses.il_per_episode(ro))
  # Choice: before any history the batch mean is the baseline (the cycle terms start at 0).
  b = ctx.baselines.aps
  base = jnp.where(b.count == 0, reward.mean(), b.mean)
  metrics["aps"] = losses.aps_loss(paths.logp, paths.mask, reward, base)
  metrics.update(aps_reward=reward.mean(), aps_moves=paths.mask.sum(0).mean())
  parts = dict(aps=cfg.w_aps * metrics["aps"], **_augmentation_losses(cfg, metrics))
  return Out(parts, metrics, Scores(aps=reward))


def aug_file(ctx: Context) -> Out:
  """An augmentation file's paths with its own instructions (run --aug, EnvDrop's --aug): the
  follower's IL on them. Choice: IL only, no A2C on them for RCM (README)."""
  unl = ctx.unl
  th = ctx.teacher_horizon or unl.path.shape[1]
  ro = rollout.follow(ctx.agents.follower, ctx.params["follower"], ctx.world, unl, unl.tokens,
                      unl.tokens != PAD, ctx.rng(Key.AUG_FILE), "teacher", th)
  metrics = dict(il_aug=losses.il_loss(ro))
  return Out(dict(il_aug=ctx.cfg.il_weight_aug * metrics["il_aug"]), metrics)


# Every term, in the order the total adds them up (the stored runs' loss values depend on it).
TERMS: dict[str, Callable[[Context], Out]] = dict(
    creator=creator, task=task, cycle_x=cycle_x, cycle_a=cycle_a, bt=bt, aps=aps,
    aug_file=aug_file, cycle_u=cycle_u)


def terms_of(cfg: Config, method: Method) -> tuple[str, ...]:
  """The terms of `method` (and of cfg's augmentation file), in TERMS' order."""
  on = dict(creator=method.counterfactual, task=True, cycle_x=method.cycle_x,
            cycle_a=method.cycle_a, bt=method.bt, aps=method.aps, aug_file=cfg.aug_labels,
            cycle_u=method.cycle_u)
  return tuple(name for name in TERMS if on[name])


def make_loss(cfg: Config, agents: Agents, method: Method,
              terms: tuple[str, ...] | None = None) -> Callable:
  """loss(params, world, baselines, labeled, unlabeled, key) -> (scalar, (metrics, Scores)):
  the sum of `terms` (default: the method's, terms_of), each under its name's scope (profiles
  bill its ops to it), the metrics of every term and the total as "loss"."""
  terms = terms_of(cfg, method) if terms is None else tuple(terms)
  unknown = [t for t in terms if t not in TERMS]
  if unknown:
    raise ValueError(f"unknown loss terms {unknown}; the terms are {', '.join(TERMS)}")

  def loss(params, world, baselines, lab, unl, key):
    ctx = Context(cfg, agents, method, terms, params, world, baselines, lab, unl, key)
    total, metrics, scores = 0.0, {}, Scores()
    for name in terms:
      with jax.named_scope(name):
        out = TERMS[name](ctx)
      for part in out.losses.values():
        total += part
      metrics.update(out.metrics)
      scores = scores.merge(out.scores)
    metrics["loss"] = total
    return total, (metrics, scores)

  return loss


def speaker_frozen(cfg: Config, method: Method) -> bool:
  """BT's and APS's speaker keeps its parameters (no NLL) under `method` (cfg.bt_speaker)."""
  return (method.bt or method.aps) and cfg.bt_speaker == "frozen"


# --- helpers ----------------------------------------------------------------------------------

def _cycle_out(ctx: Context, per_env: dict, scores: Scores) -> Out:
  """A cycle term's losses, each summed over the environments (on Ē weighted cfg.w_cf_task
  where the method has cycles there, else 0: computed, not trained) and weighted w_cycle."""
  cfg = ctx.cfg
  weight = jnp.array([1.0, cfg.w_cf_task * float(ctx.method.cf_cycle)][:ctx.env.E]) * cfg.w_cycle
  return Out({n: jnp.sum(weight * v) for n, v in per_env.items()}, _env_metrics(per_env), scores)


def _env_metrics(per_env: dict) -> dict:
  """(E,) values per name -> the factual one as `name`, the counterfactual one as `cf_name`."""
  metrics = {}
  for name, v in per_env.items():
    metrics[name] = v[0]
    if v.shape[0] > 1:
      metrics[f"cf_{name}"] = v[1]
  return metrics


def _augmented(ctx: Context, eps: Batch) -> tuple[rollout.Rollout, dict]:
  """The follower's teacher-forced rollout on paths `eps` labelled by the speaker (BT, APS;
  REFERENCE B3): greedy instructions under env dropout, the speaker without gradient (frozen,
  or trained on the labelled batch only, cfg.bt_speaker), the follower under the same mask;
  -> the rollout and il_aug, with RL (rcm) also rl_aug, A2C on sampled rollouts."""
  cfg, fol, spk = ctx.cfg, ctx.agents.follower, ctx.agents.speaker
  route = rollout.route_of_batch(ctx.world, eps)
  Bu, F = eps.tokens.shape[0], ctx.world.feature_dim
  emask = _env_mask(ctx.rng(Key.ENV_DROPOUT), Bu, F, cfg.env_dropout)
  sp = jax.lax.stop_gradient(ctx.params["speaker"])
  mem, mem_mask = spk.encode(sp, route.pano, route.act, route.mask, None, False, emask)
  dec = spk.greedy(sp, mem, mem_mask, decode_limit(eps.tokens))
  labels = jax.lax.stop_gradient(dec.tokens)
  th = ctx.teacher_horizon or eps.path.shape[1]
  pf = ctx.params["follower"]
  ro = rollout.follow(fol, pf, ctx.world, eps, labels, dec.tok_mask, ctx.rng(Key.AUG_TEACHER),
                      "teacher", th, env_mask=emask)
  metrics = dict(il_aug=losses.il_loss(ro))
  if cfg.rl:
    ro_s = rollout.follow(fol, pf, ctx.world, eps, labels, dec.tok_mask, ctx.rng(Key.AUG_SAMPLE),
                          "sample", cfg.horizon, env_mask=emask)
    metrics["rl_aug"], _ = losses.a2c_loss(ro_s)
  return ro, metrics


def _augmentation_losses(cfg: Config, metrics: dict) -> dict:
  """The follower's terms on BT's and APS's paths: IL weighted il_weight_aug, A2C (RCM) 1."""
  parts = dict(il_aug=cfg.il_weight_aug * metrics["il_aug"])
  if cfg.rl:
    parts["rl_aug"] = metrics["rl_aug"]
  return parts


def _by_env(x, E: int):
  """(E * B, ...) -> (E, B, ...): a batch of E folded environments, split."""
  return x.reshape((E, x.shape[0] // E) + x.shape[1:])


def _cat(trees):
  return trees[0] if len(trees) == 1 else jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def _cat_episodes(batches):
  """Episode batches stacked along the batch axis: paths padded with
  their last node and instructions with PAD to the widest."""
  if len(batches) == 1:
    return batches[0]
  P = max(b.path.shape[1] for b in batches)
  L = max(b.tokens.shape[1] for b in batches)
  edge = lambda x: jnp.pad(x, [(0, 0), (0, P - x.shape[1])], mode="edge")
  return _cat([b._replace(path=edge(b.path), tokens=_pad_steps(b.tokens, L)) for b in batches])


def _pad_steps(x, length: int):
  """Pads axis 1 (tokens, or a memory's route steps) to `length` with zeros (PAD, masked)."""
  return jnp.pad(x, [(0, 0), (0, length - x.shape[1])] + [(0, 0)] * (x.ndim - 2))


def _env_mask(key, batch: int, feat_dim: int, p: float):
  """Environmental dropout (REFERENCE A2): one mask over the F visual dims, shared by every sample,
  view and step of the rollout (and by the speaker that labels it)."""
  keep = jax.random.bernoulli(key, 1.0 - p, (feat_dim,)).astype(jnp.float32) / (1.0 - p)
  return jnp.broadcast_to(keep, (batch, feat_dim))


def _sample(spk, params, memory, mem_mask, key, max_len: int, first_row: int = 0):
  """A speaker sample X̂ in training mode, with no gradient: the speaker trains on it through a
  teacher-forced score with the same rng (the same dropout masks; Speaker.decode, .score)."""
  sg = jax.lax.stop_gradient
  return spk.sample(sg(params), sg(memory), mem_mask, key, max_len, train=True,
                    first_row=first_row)
