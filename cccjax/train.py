"""TrainState and the single train_step that updates follower, speaker, creator and discriminator.

`make_train_step(cfg, agents, method)` builds one jitted function over the loss of `terms`: the
`Method` decides at trace time which terms exist (`terms.terms_of`).
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cccjax import parallel, sim, terms, xla
from cccjax.config import BASE, Config, Method
from cccjax.data.r2r import Batch
from cccjax.models import (Creator, Discriminator, Follower, PathSampler, Speaker, make_creator,
                           make_discriminator, make_follower, make_sampler, make_speaker)

# The agents a state can hold, in the order their initial keys are folded in.
AGENTS = ("follower", "speaker", "creator", "discriminator", "sampler")


def agents_of(cfg: Config) -> tuple[str, ...]:
  """The agents a preset's state holds: those some phase of it trains (the base phase trains the
  follower and the speaker), the same in every phase, so that one layout serves its phases and
  checkpoints (a phase's unused agents get zero gradients). The creator and its discriminator
  only where the method makes counterfactual scenes, π_APS only where it is APS: at the paper
  scale and 2048-d features, creator and discriminator take 91 MB of parameters and 182 MB of
  Adam moments, π_APS 136 MB in all, and every step would update them with zero gradients."""
  m = cfg.method
  uses = dict(creator=m.counterfactual, discriminator=m.counterfactual and m.creator_adv,
              sampler=m.aps)
  return tuple(a for a in AGENTS if uses.get(a, True))


@dataclasses.dataclass(frozen=True)
class Agents:
  follower: Follower
  speaker: Speaker
  creator: Creator
  discriminator: Discriminator
  sampler: PathSampler  # π_APS (method aps)


def make_agents(cfg: Config, vocab_size: int, feat_dim: int) -> Agents:
  mc = cfg.model_config(vocab_size)
  kind = "envdrop" if cfg.follower == "rcm" else cfg.follower  # RCM: the EnvDrop architecture
  return Agents(follower=make_follower(kind, mc, feat_dim), speaker=make_speaker(mc, feat_dim),
                creator=make_creator(mc, feat_dim, cfg.method.use_reference, cfg.creator_logit,
                                     cfg.creator_mix),
                discriminator=make_discriminator(mc, feat_dim), sampler=make_sampler(mc, feat_dim))


@struct.dataclass
class TrainState:
  step: jax.Array  # () int32 updates done
  params: dict  # {follower, speaker}, + creator, discriminator, sampler (agents_of)
  opt_state: Any
  baselines: terms.Baselines  # running means of the score-function terms' rewards
  key: jax.Array  # typed base key; step keys are fold_in(key, step)


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
  """Per-agent optimizers through one transform (REFERENCE B1/B2: RMSprop for the follower, Adam
  for the speaker; gradient norm clip 40). Choice (paper silent): Adam for creator, d and π_APS."""
  lr = cfg.lr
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
  return TrainState(step=jnp.zeros((), jnp.int32), params=params,
                    opt_state=make_optimizer(cfg).init(params),
                    baselines=terms.Baselines.zeros(cfg.method.aps), key=key)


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
  loss = terms.make_loss(cfg, agents, method)
  opt = make_optimizer(cfg)
  frozen = ("speaker",) if terms.speaker_frozen(cfg, method) else ()

  def train_step(world: sim.World, state: TrainState, labeled: Batch, unlabeled: Batch):
    key = jax.random.fold_in(state.key, state.step)
    grads, (aux, scores) = jax.grad(loss, has_aux=True)(state.params, world, state.baselines,
                                                        labeled, unlabeled, key)
    updates, opt_state = opt.update(grads, state.opt_state, state.params)
    for a in frozen:  # a frozen agent keeps its parameters exactly (no optimizer momentum)
      updates[a] = jax.tree.map(jnp.zeros_like, updates[a])
    params = optax.apply_updates(state.params, updates)
    baselines = state.baselines.update(scores, cfg.baseline_momentum)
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
