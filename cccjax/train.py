"""TrainState and the single train_step that updates follower, speaker, creator and discriminator.

`make_train_step(cfg, agents, method)` builds one jitted function; the `Method` decides at trace
time which terms exist. The task and cycle terms run the models once on the factual and the
counterfactual environment folded into one batch; their per-episode losses are vmapped over the
environments (and the cycle terms over the batch, `losses.batched_cycle_term`).
"""

from __future__ import annotations

import ctypes
import dataclasses
import enum
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cccjax import losses, parallel, rollout, sim, xla
from cccjax.config import BASE, Config, Method
from cccjax.constants import PAD
from cccjax.models import (Creator, Discriminator, Follower, PathSampler, Speaker, make_creator,
                           make_discriminator, make_follower, make_sampler, make_speaker,
                           model_config)

# The agents a state can hold, in the order their initial keys are folded in.
AGENTS = ("follower", "speaker", "creator", "discriminator", "sampler")


class Key(enum.IntEnum):
  """The random streams of one loss evaluation: key i is fold_in(step key, i). The values are
  the stored runs' (renumbering one changes every run's draws)."""
  ENV_TERMS = 1  # the task and cycle terms (`EnvKey` streams under it)
  REF_PERM = 10  # which episode's panorama is each one's reference scene
  CREATOR = 11
  DISCRIMINATOR = 12
  ENV_DROPOUT = 20  # BT/APS: the environmental dropout mask
  AUG_TEACHER = 21  # BT/APS: the follower's teacher forcing on the labelled paths
  AUG_SAMPLE = 22  # BT/APS with RL: the follower's sampled rollout on them
  AUG_FILE = 23  # --aug: the follower's teacher forcing on the file's instructions
  APS_PATHS = 30  # π_APS's paths


class EnvKey(enum.IntEnum):
  """The streams of `env_terms`, folded into its key (Key.ENV_TERMS)."""
  TEACHER = 0  # the follower's teacher forcing (X, X̂, the unlabeled samples)
  SPEAKER_ENCODE = 1
  SPEAKER_DECODE = 2  # the samples' draws and the teacher-forced pass's dropout (the same masks)
  SAMPLE = 3  # the follower's sampled rollout (RL, Δ^X)


class Scores(NamedTuple):
  """One step's per-episode rewards for the running baselines (`_update_baselines`); None where
  the method has no such term."""
  a: jax.Array | None = None  # (E, B) Δ^A: log P(A | X̂) per step, per environment
  x: jax.Array | None = None  # (E, B) Δ^X: log P(X | Â) per word
  u: jax.Array | None = None  # (Bu,) Δ^{A'} on the unlabeled paths
  p: jax.Array | None = None  # (Bu,) APS: the follower's loss on π_APS's paths


def agents_of(cfg: Config) -> tuple[str, ...]:
  """The agents a preset's state holds, the same in every phase, so that one layout serves its
  phases and checkpoints (a phase's unused agents get zero gradients). π_APS only where the
  preset is APS: at the paper scale and 2048-d features its 11.3 M parameters and their Adam
  moments take 136 MB, and the other presets' checkpoints keep their layout."""
  return AGENTS if cfg.method.aps else tuple(a for a in AGENTS if a != "sampler")


@dataclasses.dataclass(frozen=True)
class Agents:
  follower: Follower
  speaker: Speaker
  creator: Creator
  discriminator: Discriminator
  sampler: PathSampler  # π_APS (method aps)


def make_agents(cfg: Config, vocab_size: int, feat_dim: int) -> Agents:
  mc = model_config(cfg.scale, vocab_size)
  kind = "envdrop" if cfg.follower == "rcm" else cfg.follower  # RCM: the EnvDrop architecture
  return Agents(follower=make_follower(kind, mc, feat_dim), speaker=make_speaker(mc, feat_dim),
                creator=make_creator(mc, feat_dim, cfg.method.use_reference, cfg.creator_logit,
                                     cfg.creator_mix),
                discriminator=make_discriminator(mc, feat_dim), sampler=make_sampler(mc, feat_dim))


@struct.dataclass
class TrainState:
  step: jax.Array  # () int32 updates done
  params: dict  # {follower, speaker, creator, discriminator}, + sampler for APS (agents_of)
  opt_state: Any
  baselines: dict  # running means of the rewards: cycles f (2,), s (2,), u (), APS p (); counts n*
  key: jax.Array  # typed base key; step keys are fold_in(key, step)


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
  """Per-agent optimizers through one transform (REFERENCE B1/B2: RMSprop for the follower, Adam
  for the speaker; gradient norm clip 40). Choice (paper silent): Adam for creator, d and π_APS."""
  lr = cfg.learning_rate
  clip = lambda t: optax.chain(optax.clip_by_global_norm(cfg.clip_norm), t)
  transforms = dict(
      follower=clip(optax.rmsprop(lr, decay=0.99, eps=1e-8, eps_in_sqrt=False)),
      speaker=clip(optax.adam(lr)), creator=clip(optax.adam(lr)),
      discriminator=clip(optax.adam(lr)), sampler=clip(optax.adam(lr)))
  agents = agents_of(cfg)
  return optax.multi_transform({a: transforms[a] for a in agents}, {a: a for a in agents})


def init_state(cfg: Config, agents: Agents, key: jax.Array | None = None,
               mesh: jax.sharding.Mesh | None = None) -> TrainState:
  """Initial parameters, optimizer state and baselines, from `cfg.seed`, replicated over `mesh`
  (default: every device) as the train step returns them, so its first call and every later one
  share one compiled entry. Each agent's init is its own program (eager init of the LSTMs is slow
  on CPU): presets that share a speaker, creator or discriminator compile it once."""
  mesh = parallel.make_mesh() if mesh is None else mesh
  key = jax.random.key(cfg.seed, impl=cfg.prng_impl) if key is None else key
  replicated = parallel.replicated(mesh)
  init_key, base_key = jax.random.split(parallel.replicate(mesh, key))
  params = {a: _init_agent(getattr(agents, a), jax.random.fold_in(init_key, i), replicated)
            for i, a in enumerate(AGENTS) if a in agents_of(cfg)}
  return jax.jit(_init_rest, static_argnums=0, out_shardings=replicated)(cfg, params, base_key)


def state_template(cfg: Config, agents: Agents) -> TrainState:
  """Zeros shaped, typed and placed as `init_state`'s result, without running (or compiling)
  the initialisers: the target of a checkpoint restore (experiments.eval)."""
  mesh = parallel.make_mesh()
  key = jax.random.key(0, impl=cfg.prng_impl)
  params = {a: jax.eval_shape(getattr(agents, a).init, key) for a in agents_of(cfg)}
  abstract = jax.eval_shape(functools.partial(_init_rest, cfg), params, key).replace(key=None)
  zeros = jax.jit(lambda: jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), abstract),
                  out_shardings=parallel.replicated(mesh))()
  return zeros.replace(key=parallel.replicate(mesh, key))


def _init_agent(agent, key: jax.Array, sharding) -> Any:
  # At the train step's LLVM level: the same values bit for bit as XLA's default level (every
  # agent of the smoke, cpu and paper presets checked), with 10-45% less compile on XLA:CPU.
  return jax.jit(_agent_init, static_argnums=0, out_shardings=sharding,
                 compiler_options=xla.compiler_options())(agent, key)


def _agent_init(agent, key: jax.Array) -> Any:
  return agent.init(key)


def _init_rest(cfg: Config, params: dict, key: jax.Array) -> TrainState:
  zeros = lambda *s: jnp.zeros(s, jnp.float32)
  baselines = dict(f=zeros(2), s=zeros(2), u=zeros(), nf=zeros(2), ns=zeros(2), nu=zeros())
  if cfg.method.aps:  # π_APS's reward baseline
    baselines.update(p=zeros(), np=zeros())
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    opt_state=make_optimizer(cfg).init(params), baselines=baselines, key=key)


def _by_env(x, E: int):
  """(E * B, ...) -> (E, B, ...): a batch of E folded environments, split."""
  return x.reshape((E, x.shape[0] // E) + x.shape[1:])


def decode_limit(tokens) -> int:
  """The speaker's decoding limit (tokens, BOS and EOS included): the width of the data's
  instruction arrays, which the loader sets to the longest instruction it keeps (MAX_INSTR_LEN,
  R2R's cut), so that a sampled or greedy instruction can be as long as any training one."""
  return tokens.shape[-1]


def _cat(trees):
  return trees[0] if len(trees) == 1 else jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def _cat_episodes(batches):
  """Episode batches (`Episodes.take` dicts) stacked along the batch axis: paths padded with
  their last node and instructions with PAD to the widest."""
  if len(batches) == 1:
    return batches[0]
  P = max(b["path"].shape[1] for b in batches)
  L = max(b["tokens"].shape[1] for b in batches)
  edge = lambda x: jnp.pad(x, [(0, 0), (0, P - x.shape[1])], mode="edge")
  return _cat([dict(b, path=edge(b["path"]), tokens=_pad_tokens(b["tokens"], L)) for b in batches])


def _pad_tokens(x, length: int):
  return jnp.pad(x, [(0, 0), (0, length - x.shape[1])])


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


def speaker_frozen(cfg: Config, method: Method) -> bool:
  """BT's and APS's speaker keeps its parameters (no NLL) under `method` (cfg.bt_speaker)."""
  return (method.bt or method.aps) and cfg.bt_speaker == "frozen"


def make_loss(cfg: Config, agents: Agents, method: Method) -> Callable:
  """loss(params, world, baselines, labeled, unlabeled, key) -> (scalar, (metrics, Scores)):
  metrics by term name (weighted into the scalar as below), the rewards for the baselines."""
  fol, spk, cre, dis = agents.follower, agents.speaker, agents.creator, agents.discriminator
  smp = agents.sampler
  s = cfg.s
  teacher_horizon = s.low_teacher_horizon if fol.low_level else None
  w = cfg.w_cycle

  def env_terms(params, world, lab, scene, key, bl_f, bl_s, E, unl=None, bl_u=None):
    """Task and cycle terms of E environments at once: `lab` is the batch repeated E times
    along its batch axis and `scene` (None: factual only) overrides each copy's views (the
    factual copy's scene rows are empty). Every model runs once on the folded batch; only the
    cheap per-episode losses are vmapped over the environments (`_by_env`). Returns the terms,
    (E,) each, and with `unl` (unlabeled paths, factual env) the
    terms of Δ^{A'} on them (scalars, baseline `bl_u`; empty without), and the cycle terms'
    per-episode rewards (`Scores`).

    Folded rather than vmapped over E: the rollouts' early exit (a cond in each loop step)
    stays a cond, where under vmap its batched operands made every branch's gradients batched.
    Calls that share a model are batched together too: one speaker encode of the ground-truth,
    the follower's and the unlabeled routes; one decode of the speaker's samples on the
    ground-truth and the unlabeled routes; one teacher-forced speaker pass; one follower teacher
    forcing on X, X̂ and the unlabeled samples. Each loop then runs once per step, not once per
    term (a loop's steps cost per-op dispatch whatever its batch).
    """
    X, Xm = lab["tokens"], lab["tokens"] != PAD
    N = X.shape[0]  # E * B
    Bu = 0 if unl is None else unl["tokens"].shape[0]
    k = lambda i: jax.random.fold_in(key, i)
    by_env = lambda x: _by_env(x, E)
    out, out_u, scores = {}, {}, {}
    route = rollout.route_of_batch(world, lab, scene)
    routes = [route]
    if cfg.rl or method.cycle_x:
      ro_s = rollout.follow(fol, params["follower"], world, lab, X, Xm, k(EnvKey.SAMPLE), "sample",
                            s.horizon, scene)
      if cfg.rl:
        out["rl"], rl_metrics = jax.vmap(losses.a2c_loss)(rollout.split_envs(ro_s, E))
        out.update(rl_metrics)
      if method.cycle_x:
        routes.append(rollout.rollout_route(world, lab, ro_s, s.route_len, scene))
    bt_frozen = speaker_frozen(cfg, method)  # `method`, not cfg.method: it may be pretraining's
    n = len(routes) if not bt_frozen or method.cycle_x else 0  # a frozen speaker: no NLL
    if Bu:
      routes.append(rollout.route_of_batch(world, unl))
    T = max(r.mask.shape[1] for r in routes)
    r = _cat([rollout.pad_route(r, T) for r in routes])
    mem_all, mm_all = spk.encode(params["speaker"], r.pano, r.act, r.mask,
                                 k(EnvKey.SPEAKER_ENCODE), True)
    # One teacher-forced pass of the speaker scores every instruction it is trained on here: X on
    # each route (NLL; Δ^X's scorer) and its own samples (Δ^A's X̂ on the ground-truth routes,
    # Δ^{A'}'s on the unlabeled ones), decoded (no gradient) in one batch with the dropout of
    # their rows in that pass (Speaker.decode).
    tf = [(mem_all[:n * N], mm_all[:n * N], _cat([X] * n), _cat([Xm] * n))] if n else []
    sampled = ([slice(0, N)] if method.cycle_a else []) + (
        [slice(len(mem_all) - Bu, len(mem_all))] if Bu else [])
    if sampled:
      mem = _cat([mem_all[r] for r in sampled])
      mem_mask = _cat([mm_all[r] for r in sampled])
      limit = max(decode_limit(X), decode_limit(unl["tokens"]) if Bu else 0)
      dec = _sample(spk, params["speaker"], mem, mem_mask, k(EnvKey.SPEAKER_DECODE), limit, n * N)
      tf.append((mem, mem_mask, dec.tokens, dec.tok_mask))
    if tf:
      L = max(t[2].shape[1] for t in tf)
      policy = jnp.arange(sum(t[2].shape[0] for t in tf)) >= n * N  # the samples' rows
      lp, lm = spk.teacher_force(params["speaker"], _cat([t[0] for t in tf]),
                                 _cat([t[1] for t in tf]), _cat([_pad_tokens(t[2], L) for t in tf]),
                                 _cat([_pad_tokens(t[3], L) for t in tf]),
                                 k(EnvKey.SPEAKER_DECODE), True, decoding_policy=policy)
      if not bt_frozen:
        out["nll"] = jax.vmap(losses.speaker_nll)(by_env(lp[:N]), by_env(lm[:N]))
      if method.cycle_x:
        t = jax.vmap(functools.partial(losses.batched_cycle_term, follower_scores=False))(
            by_env(lp[N:n * N]), by_env(lm[N:n * N]), by_env(ro_s.logp.T), by_env(ro_s.mask.T),
            bl_s)
        out.update(cyc_x_speaker=t.scorer.mean(-1), cyc_x_follower=t.sampler.mean(-1))
        scores["x"] = t.score
      if sampled:
        dec_logp = jnp.where(dec.mask, lp[n * N:, :dec.mask.shape[1]], 0.0)
    # The follower's teacher forcing: X on the batch, then the samples on their own episodes.
    texts = [(X, Xm)] + ([(dec.tokens, dec.tok_mask)] if sampled else [])
    n_lab = 2 if method.cycle_a else 1  # copies of the labeled batch: X, then X̂
    eps = [lab] * n_lab + ([unl] if Bu else [])
    scenes = None if scene is None else [scene] * n_lab + (
        [rollout.empty_scene(Bu, scene.nodes.shape[1], scene.visual.shape[-1])] if Bu else [])
    L = max(x.shape[1] for x, _ in texts)
    toks = _cat([_pad_tokens(x, L) for x, _ in texts])
    tmask = _cat([_pad_tokens(m, L) for _, m in texts])
    th = teacher_horizon or max(b["path"].shape[1] for b in eps)
    ro_t = rollout.follow(fol, params["follower"], world, _cat_episodes(eps), toks, tmask,
                          k(EnvKey.TEACHER), "teacher", th,
                          None if scenes is None else _cat(scenes))
    out["il"] = jax.vmap(losses.il_loss)(rollout.split_envs(rollout.batch_slice(ro_t, 0, N), E))
    if method.cycle_a:
      ro_a = rollout.batch_slice(ro_t, N, 2 * N)
      t = jax.vmap(functools.partial(losses.batched_cycle_term, follower_scores=True))(
          by_env(ro_a.logp.T), by_env(ro_a.mask.T), by_env(dec_logp[:N]), by_env(dec.mask[:N]),
          bl_f)
      out.update(cyc_a_follower=t.scorer.mean(-1), cyc_a_speaker=t.sampler.mean(-1))
      scores["a"] = t.score
    if Bu:
      ro_u = rollout.batch_slice(ro_t, n_lab * N, n_lab * N + Bu)
      t = losses.batched_cycle_term(ro_u.logp.T, ro_u.mask.T, dec_logp[-Bu:], dec.mask[-Bu:],
                                    bl_u, True)
      out_u = dict(cyc_u_follower=t.scorer.mean(), cyc_u_speaker=t.sampler.mean())
      scores["u"] = t.score
    return out, out_u, Scores(**scores)

  def augmentation(params, world, eps, k):
    """The follower's teacher-forced rollout on paths `eps` labelled by the speaker (BT, APS;
    REFERENCE B3): greedy instructions under env dropout, the speaker without gradient (frozen,
    or trained on the labelled batch only, cfg.bt_speaker), the follower under the same mask;
    -> the rollout and the terms: il_aug, and with RL (rcm) rl_aug, A2C on sampled rollouts."""
    route = rollout.route_of_batch(world, eps)
    Bu, F = eps["tokens"].shape[0], world.feature_dim
    emask = _env_mask(k(Key.ENV_DROPOUT), Bu, F, cfg.env_dropout)
    sp = jax.lax.stop_gradient(params["speaker"])
    mem, mem_mask = spk.encode(sp, route.pano, route.act, route.mask, None, False, emask)
    dec = spk.greedy(sp, mem, mem_mask, decode_limit(eps["tokens"]))
    xa = jax.lax.stop_gradient(dec.tokens)
    th = teacher_horizon or eps["path"].shape[1]
    ro = rollout.follow(fol, params["follower"], world, eps, xa, dec.tok_mask, k(Key.AUG_TEACHER),
                        "teacher", th, env_mask=emask)
    terms = dict(il_aug=losses.il_loss(ro))
    if cfg.rl:
      ro_s = rollout.follow(fol, params["follower"], world, eps, xa, dec.tok_mask,
                            k(Key.AUG_SAMPLE), "sample", s.horizon, env_mask=emask)
      terms["rl_aug"], _ = losses.a2c_loss(ro_s)
    return ro, terms

  def loss(params, world, baselines, lab, unl, key):
    k = lambda i: jax.random.fold_in(key, i)
    X, Xm = lab["tokens"], lab["tokens"] != PAD
    B, F = X.shape[0], world.feature_dim
    aux, total = {}, 0.0
    # Environments: the factual one (empty scene) and, with a creator, the counterfactual one.
    route = rollout.route_of_batch(world, lab)
    P = route.mask.shape[1]
    scene, E = None, 1  # factual only: no scene to look up at every step
    if method.counterfactual:
      ref = route.pano[jax.random.permutation(k(Key.REF_PERM), B)] if method.use_reference else None
      cf_pano, lam = cre.create(params["creator"], route.pano, route.act, route.mask, ref, X, Xm,
                                k(Key.CREATOR), True)
      # The factual copy of the batch (empty scene rows), then the counterfactual one.
      scene, E = _cat([rollout.empty_scene(B, P, F),
                       rollout.Scene(route.nodes, cf_pano[..., :F], route.mask)]), 2
      lam_mean = jnp.sum(lam.mean(-1) * route.mask) / jnp.maximum(route.mask.sum(), 1)
      aux["lambda"] = lam_mean
      creator_loss = 0.0
      if method.creator_l2:
        aux["creator_l2"] = losses.creator_l2(lam, route.mask, cfg.l2_form).mean()
        creator_loss += cfg.w_l2 * aux["creator_l2"]
      if method.creator_adv:
        cf_act = cre.rebuild_action(cf_pano, route.act, route.act_view)
        d = lambda p, v, a, x=X, xm=Xm: dis.logits(p, v, a, route.mask, x, xm,
                                                   k(Key.DISCRIMINATOR), True)
        sg = jax.lax.stop_gradient
        d_real = d(params["discriminator"], route.pano, route.act)
        d_cf = d(params["discriminator"], sg(cf_pano), sg(cf_act))  # d's loss: not the creator's
        d_fool = d(sg(params["discriminator"]), cf_pano, cf_act)  # a logit; not d's loss
        aux.update(d_real=jax.nn.sigmoid(d_real).mean(), d_cf=jax.nn.sigmoid(d_cf).mean())
        aux["disc"] = losses.discriminator_loss(d_cf, d_real, cfg.disc_loss)
        aux["creator_adv"] = losses.creator_adv(d_fool, cfg.adv_form).mean()
        creator_loss += cfg.w_adv * aux["creator_adv"]
        total += cfg.w_disc * aux["disc"]
        if cfg.w_disc_mismatch:  # the real route, the next episode's instruction (B > 1: never its own)
          d_mis = d(params["discriminator"], route.pano, route.act, jnp.roll(X, 1, axis=0),
                    jnp.roll(Xm, 1, axis=0))
          aux["d_mismatch"] = jax.nn.sigmoid(d_mis).mean()
          aux["disc_mismatch"] = losses.discriminator_negative(d_mis, cfg.disc_loss)
          total += cfg.w_disc * cfg.w_disc_mismatch * aux["disc_mismatch"]
      total += creator_loss
    per_env, aux_u, scores = env_terms(params, world, _cat([lab] * E), scene, k(Key.ENV_TERMS),
                                       baselines["f"][:E],
                               baselines["s"][:E], E, unl if method.cycle_u else None,
                               baselines["u"])
    env_weight = jnp.array([1.0, cfg.w_cf_task][:E])
    cyc_weight = jnp.array([1.0, cfg.w_cf_task * float(method.cf_cycle)][:E]) * w
    task = (cfg.il_weight * per_env["il"] + per_env.get("nll", 0.0) + per_env.get("rl", 0.0))
    total += jnp.sum(env_weight * task)
    for name in ("cyc_x_speaker", "cyc_x_follower", "cyc_a_follower", "cyc_a_speaker"):
      if name in per_env:
        total += jnp.sum(cyc_weight * per_env[name])
    for name, v in per_env.items():
      aux[name] = v[0]
      if E > 1:
        aux[f"cf_{name}"] = v[1]

    if method.bt:
      aux.update(augmentation(params, world, unl, k)[1])
    if method.aps:
      # π_APS draws a path from each unlabeled episode's start, as long as that episode's path
      # (the unlabeled sampler's lengths, REFERENCE B6); the frozen speaker labels it and the
      # follower trains on it. The sampler's reward is the follower's loss on its path.
      paths = rollout.sample_paths(smp, params["sampler"], world, unl, k(Key.APS_PATHS), True)
      ro, terms = augmentation(params, world, rollout.path_episodes(unl, paths), k)
      aux.update(terms)
      reward = jax.lax.stop_gradient(losses.il_per_episode(ro))
      # Choice: before any history the batch mean is the baseline (the cycle terms start at 0).
      base = jnp.where(baselines["np"] == 0, reward.mean(), baselines["p"])
      aux["aps"] = losses.aps_loss(paths.logp, paths.mask, reward, base)
      aux.update(aps_reward=reward.mean(), aps_moves=paths.mask.sum(0).mean())
      scores = scores._replace(p=reward)
      total += cfg.w_aps * aux["aps"]
    if cfg.aug_labels:  # an augmentation file's paths with its own instructions (run --aug)
      th = teacher_horizon or unl["path"].shape[1]
      ro = rollout.follow(fol, params["follower"], world, unl, unl["tokens"],
                          unl["tokens"] != PAD, k(Key.AUG_FILE), "teacher", th)
      aux["il_aug"] = losses.il_loss(ro)
    if method.bt or method.aps or cfg.aug_labels:
      total += cfg.il_weight_aug * aux["il_aug"]
      if cfg.rl:
        total += aux["rl_aug"]
    if method.cycle_u:  # computed with the labeled terms (env_terms)
      aux.update(aux_u)
      total += w * (aux["cyc_u_follower"] + aux["cyc_u_speaker"])
    aux["loss"] = total
    return total, (aux, scores)

  return loss


def _update_baselines(cfg: Config, bl: dict, scores: Scores) -> dict:
  """The running means b (and counts n) of each term's rewards: Δ^A's f and Δ^X's s one per
  environment, Δ^{A'}'s u and APS's p."""
  bl = dict(bl)
  m = cfg.baseline_momentum
  for per_env, key in ((scores.a, "f"), (scores.x, "s")):
    if per_env is not None:  # (E, B)
      for e in range(per_env.shape[0]):
        b, n = losses.update_baseline(bl[key][e], bl["n" + key][e], per_env[e], m)
        bl[key] = bl[key].at[e].set(b)
        bl["n" + key] = bl["n" + key].at[e].set(n)
  for reward, key in ((scores.u, "u"), (scores.p, "p")):
    if reward is not None:
      bl[key], bl["n" + key] = losses.update_baseline(bl[key], bl["n" + key], reward, m)
  return bl


def make_train_step(cfg: Config, agents: Agents, method: Method | None = None,
                    mesh: jax.sharding.Mesh | None = None) -> Callable:
  """train_step(world, state, labeled, unlabeled) -> (state, metrics), jitted once.

  Data parallel over `mesh` (default: every device): the batches are split along its 'data'
  axis, world, state and metrics replicated; XLA inserts the gradient all-reduce. One device is
  a one-device mesh. The world is an argument, not a closure constant, so large feature tables
  are never baked into the compiled program; the state is donated.
  """
  method = cfg.method if method is None else method
  mesh = parallel.make_mesh() if mesh is None else mesh
  loss = make_loss(cfg, agents, method)
  opt = make_optimizer(cfg)
  frozen = ("speaker",) if speaker_frozen(cfg, method) else ()

  def train_step(world: sim.World, state: TrainState, labeled: dict, unlabeled: dict):
    key = jax.random.fold_in(state.key, state.step)
    grads, (aux, scores) = jax.grad(loss, has_aux=True)(state.params, world, state.baselines,
                                                        labeled, unlabeled, key)
    updates, opt_state = opt.update(grads, state.opt_state, state.params)
    for a in frozen:  # a frozen agent keeps its parameters exactly (no optimizer momentum)
      updates[a] = jax.tree.map(jnp.zeros_like, updates[a])
    params = optax.apply_updates(state.params, updates)
    baselines = _update_baselines(cfg, state.baselines, scores)
    aux.update({f"gnorm_{a}": optax.tree.norm(g) for a, g in grads.items()})
    new = state.replace(step=state.step + 1, params=params, opt_state=opt_state,
                        baselines=baselines)
    return new, aux

  # A batch that does not divide over the mesh is refused by jit, before tracing, with a
  # ValueError (parallel.shard_batch refuses it first, with the sizes to use).
  rep, data = parallel.replicated(mesh), parallel.batch_sharding(mesh)
  return jax.jit(train_step, donate_argnums=(1,), in_shardings=(rep, rep, data, data),
                 out_shardings=(rep, rep), compiler_options=xla.compiler_options())


def make_phased_step(cfg: Config, agents: Agents, mesh: jax.sharding.Mesh | None = None
                     ) -> Callable:
  """The run's step function: the base method for `cfg.pretrain_steps` (IL-pretrained agents),
  then the preset's method. Each phase compiles once."""
  mesh = parallel.make_mesh() if mesh is None else mesh
  steps = {m.name: make_train_step(cfg, agents, m, mesh) for m in {BASE, cfg.method}}
  compiled = set()

  def step(world, state, labeled, unlabeled, step_index: int):
    name = BASE.name if step_index < cfg.pretrain_steps else cfg.method.name
    if name not in compiled:  # compile first (jit's cache keeps it), then free the compiler's heap
      steps[name].lower(world, state, labeled, unlabeled).compile()
      release_host_memory()
      compiled.add(name)
    return steps[name](world, state, labeled, unlabeled)

  return step


def release_host_memory() -> None:
  """Returns freed heap pages to the OS (glibc; elsewhere a no-op): the compiler's freed heap,
  which glibc keeps, would add to the step's buffers (docs/performance.md, What changed)."""
  try:
    trim = ctypes.CDLL("libc.so.6").malloc_trim
  except (OSError, AttributeError):
    return
  trim(0)
