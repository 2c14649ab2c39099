"""Followers f: (E, X) -> A, as pure functions of a parameter pytree.

Three architectures share one interface (the `Follower` facade below):
  encode(params, tokens, tok_mask, rng, train) -> (ctx, ctx_mask, state)
  step(params, state, obs, ctx, ctx_mask, rng, train, env_mask=None) -> (state, logits, value)
  record_action(state, cand, action) -> state  (after choosing; feeds the SF previous action)

- 'envdrop' / 'rcm': the EnvDrop follower (REFERENCE A2), panoramic action space.
- 'sf': the Speaker-Follower follower (A4), panoramic action space.
- 'seq2seq': the R2R Seq2Seq baseline (A5), low-level visuomotor actions.

Panoramic logits are over the K+1 candidate slots (slot K is STOP) and are -inf where cand_mask is
False; low-level logits are over the 6 actions (no masking: the observation carries no action mask).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from cccjax.constants import ANGLE_DIM, NUM_LOW_ACTIONS, NUM_VIEWS
from cccjax.models.layers import (Critic, Dense, Dropout, FeatureDropout, LSTM, LSTMState, ModelConfig,
                                  SeqEncoder, SoftDotAttention, check_view_dim, env_drop,
                                  masked_max, prepare, reverse_valid, rngs_for)

# Low-level input actions: the 6 real ones, then START and IGNORE (inputs only, A5).
LOW_START = NUM_LOW_ACTIONS
LOW_IGNORE = NUM_LOW_ACTIONS + 1
NUM_LOW_INPUT_ACTIONS = NUM_LOW_ACTIONS + 2

KINDS = ("envdrop", "rcm", "sf", "seq2seq")


class PanoInput(NamedTuple):
  """What a panoramic follower reads (any object with these attributes works)."""
  pano: jax.Array  # (B, 36, D) float32, D = F + 4 (visual dims, then the 4 angle values)
  cand: jax.Array  # (B, K+1, D) float32, slot K is STOP (all zeros)
  cand_mask: jax.Array  # (B, K+1) bool, STOP slot always True
  heading_feat: jax.Array  # (B, 4) float32 angle feature of the absolute heading/elevation


class LowInput(NamedTuple):
  """What the Seq2Seq follower reads."""
  front: jax.Array  # (B, D) float32 current single view
  prev_action: jax.Array  # (B,) int32 in 0..7 (6 actions, START, IGNORE)


class FollowerState(NamedTuple):
  """Recurrent state carried between steps (the same type for every follower)."""
  lstm: LSTMState  # (B, H) each; EnvDrop: h is the previous h_tilde (A2 step 4)
  act_feat: jax.Array  # (B, D) float32 feature of the previous action (SF input; zeros at start)


def mask_logits(logits: jax.Array, mask: jax.Array) -> jax.Array:
  # logits: (B, K+1); mask: (B, K+1) bool
  return jnp.where(mask, logits, -jnp.inf)


def record_action(state: FollowerState, cand: jax.Array, action: jax.Array) -> FollowerState:
  """Stores the chosen candidate's feature (zeros for STOP) as the next step's previous action."""
  # cand: (B, K+1, D) float32; action: (B,) int32 slot index
  feat = jnp.take_along_axis(cand, action[:, None, None].astype(jnp.int32), axis=1)[:, 0]
  return state._replace(act_feat=feat)


# --------------------------------------------------------------------------------------------------
# Modules


class _TextEncoder(nn.Module):
  """Embedding, dropout, (bi-)LSTM; optionally reads the instruction backwards (A4, A5)."""
  cfg: ModelConfig
  bidirectional: bool
  reverse: bool

  @nn.compact
  def __call__(self, tokens: jax.Array, tok_mask: jax.Array,
               deterministic: bool) -> tuple[jax.Array, LSTMState]:
    # tokens: (B, L) int32; tok_mask: (B, L) bool
    if self.reverse:
      tokens = reverse_valid(tokens, tok_mask)
    # Choice (paper silent): learned word embeddings with dropout instead of SF's fixed GloVe.
    x = nn.Embed(self.cfg.vocab_size, self.cfg.wemb)(tokens)
    x = Dropout(self.cfg.dropout)(x, deterministic=deterministic)
    enc = SeqEncoder(self.cfg.hidden, self.bidirectional)(x, tok_mask)
    init = nn.Dense(self.cfg.hidden, name="h0_proj")
    if self.bidirectional:
      # EnvDrop --subout max. Choice (paper silent): padding is left out of the max (A2 quirk dropped).
      h0 = jnp.tanh(init(masked_max(enc.outputs, tok_mask)))
    else:
      h0 = jnp.tanh(init(enc.final.h))  # SF / Seq2Seq: tanh(Linear(h_T))
    ctx = Dropout(self.cfg.dropout)(enc.outputs, deterministic=deterministic)
    return ctx, LSTMState(enc.final.c, h0)


class _FollowerBase(nn.Module):
  cfg: ModelConfig
  feat_dim: int  # F, visual dims per view (0: angle features only)

  @property
  def view_dim(self) -> int:
    return self.feat_dim + ANGLE_DIM

  def encode(self, tokens: jax.Array, tok_mask: jax.Array, train: bool = False):
    # tokens: (B, L) int32; tok_mask: (B, L) bool -> ctx (B, L, H), ctx_mask (B, L), state
    ctx, state = self.text(tokens, tok_mask, not train)
    return ctx, tok_mask, self._start(ctx, state)

  def _start(self, ctx: jax.Array, state: LSTMState) -> FollowerState:
    return FollowerState(state, jnp.zeros((ctx.shape[0], self.view_dim), jnp.float32))


class EnvDropFollower(_FollowerBase):
  """REFERENCE A2: bi-LSTM encoder, h_tilde feedback, panorama attention, dot-product candidates."""

  def setup(self):
    c = self.cfg
    self.text = _TextEncoder(c, bidirectional=True, reverse=False)
    self.drop = Dropout(c.dropout)
    self.feat_drop = FeatureDropout(self.feat_dim, c.feat_dropout)
    F = self.feat_dim  # where the angle values sit in a view feature (layers.Dense)
    self.act_embed = Dense(c.aemb, angles_in=(0,))
    self.pano_att = SoftDotAttention(angles=(F,))
    self.lstm = LSTM(c.hidden, angles_in=(c.aemb + F,))  # reads [heading embedding; view]
    self.text_att = SoftDotAttention(tilde=True)
    self.cand_att = SoftDotAttention(angles=(F,))
    self.critic = Critic(c.hidden, c.dropout)

  def step(self, state: FollowerState, obs: Any, ctx: jax.Array, ctx_mask: jax.Array,
           train: bool = False, env_mask: jax.Array | None = None):
    # ctx: (B, L, H); ctx_mask: (B, L) bool; env_mask: (B, F) or None
    det = not train
    check_view_dim(obs.pano, self.feat_dim, "pano")
    a = self.drop(jnp.tanh(self.act_embed(obs.heading_feat)), deterministic=det)
    pano = self.feat_drop(obs.pano, det, env_mask)
    prev_h = state.lstm.h  # previous h_tilde
    v = self.pano_att(self.drop(prev_h, deterministic=det), pano).context
    lstm, h1 = self.lstm(state.lstm, jnp.concatenate([a, v], -1))
    h_tilde = self.text_att(self.drop(h1, deterministic=det), ctx, ctx_mask).h_tilde
    cand = self.feat_drop(obs.cand, det, env_mask)
    scores = self.cand_att(self.drop(h_tilde, deterministic=det), cand).scores
    value = self.critic(h1, det)  # critic reads the raw LSTM hidden
    new = state._replace(lstm=LSTMState(lstm.c, h_tilde))  # h_tilde is fed back, not h1
    return new, mask_logits(scores, obs.cand_mask), value


class SpeakerFollowerFollower(_FollowerBase):
  """REFERENCE A4: uni-LSTM encoder, visual attention fed the previous action, eltwise scoring."""

  def setup(self):
    c = self.cfg
    self.text = _TextEncoder(c, bidirectional=False, reverse=True)
    self.drop = Dropout(c.dropout)
    # Choice (paper silent): SF had no feature dropout; it gets EnvDrop's (cfg.feat_dropout) so env-drop
    # baselines compare alike across followers; set feat_dropout=0 for the reference.
    self.feat_drop = FeatureDropout(self.feat_dim, c.feat_dropout)
    F, D = self.feat_dim, self.view_dim
    self.vis_att = SoftDotAttention(key_dim=c.dot_dim, angles=(F,))
    self.lstm = LSTM(c.hidden, angles_in=(F, D + F))  # reads [previous action; view]
    self.text_att = SoftDotAttention(tilde=True)
    self.score_h = nn.Dense(c.dot_dim)
    self.score_a = Dense(c.dot_dim, angles_in=(F,))
    self.score_out = nn.Dense(1)
    # Choice (paper silent): SF has no critic; an EnvDrop-style one on h1 serves A2C presets.
    self.critic = Critic(c.hidden, c.dropout)

  def step(self, state: FollowerState, obs: Any, ctx: jax.Array, ctx_mask: jax.Array,
           train: bool = False, env_mask: jax.Array | None = None):
    det = not train
    check_view_dim(obs.pano, self.feat_dim, "pano")
    pano = self.feat_drop(obs.pano, det, env_mask)
    u_prev = self.feat_drop(state.act_feat, det, env_mask)
    v = self.vis_att(state.lstm.h, pano).context
    x = self.drop(jnp.concatenate([u_prev, v], -1), deterministic=det)
    lstm, h1 = self.lstm(state.lstm, x)
    h_tilde = self.text_att(self.drop(h1, deterministic=det), ctx, ctx_mask).h_tilde
    cand = self.feat_drop(obs.cand, det, env_mask)
    # EltwiseProdScoring: w . (W_h h_tilde * W_a u_a) for each candidate.
    joint = self.score_h(h_tilde)[:, None, :] * self.score_a(cand)
    scores = self.score_out(joint)[..., 0]
    value = self.critic(h1, det)
    return state._replace(lstm=lstm), mask_logits(scores, obs.cand_mask), value


class Seq2SeqFollower(_FollowerBase):
  """REFERENCE A5: low-level actions from the front view and the previous action."""

  def setup(self):
    c = self.cfg
    self.text = _TextEncoder(c, bidirectional=False, reverse=True)
    self.drop = Dropout(c.dropout)
    self.act_embed = nn.Embed(NUM_LOW_INPUT_ACTIONS, c.low_aemb)
    self.lstm = LSTM(c.hidden, angles_in=(c.low_aemb + self.feat_dim,))  # [action; view]
    self.text_att = SoftDotAttention(tilde=True)
    self.out = nn.Dense(NUM_LOW_ACTIONS)
    self.critic = Critic(c.hidden, c.dropout)

  def step(self, state: FollowerState, obs: Any, ctx: jax.Array, ctx_mask: jax.Array,
           train: bool = False, env_mask: jax.Array | None = None):
    det = not train
    check_view_dim(obs.front, self.feat_dim, "front")
    front = obs.front if env_mask is None else env_drop(obs.front, self.feat_dim, env_mask)
    # Choice (paper silent): the front view keeps its angle dims (A5 read the 2048 visual dims).
    # A5: plain dropout on [action embedding; view]; no separate feature dropout.
    x = jnp.concatenate([self.act_embed(obs.prev_action), front], -1)
    lstm, h1 = self.lstm(state.lstm, self.drop(x, deterministic=det))
    h_tilde = self.text_att(self.drop(h1, deterministic=det), ctx, ctx_mask).h_tilde
    value = self.critic(h1, det)
    return state._replace(lstm=lstm), self.out(h_tilde), value


_MODULES = {"envdrop": EnvDropFollower, "rcm": EnvDropFollower, "sf": SpeakerFollowerFollower,
            "seq2seq": Seq2SeqFollower}


def _init_all(module: _FollowerBase, tokens, tok_mask, obs):
  ctx, ctx_mask, state = module.encode(tokens, tok_mask)
  return module.step(state, obs, ctx, ctx_mask)


# --------------------------------------------------------------------------------------------------
# Pure-function facade


@dataclasses.dataclass(frozen=True)
class Follower:
  """The pure interface of one follower; `module` is the underlying Flax module."""
  kind: str
  module: _FollowerBase

  @property
  def low_level(self) -> bool:
    return self.kind == "seq2seq"

  def dummy_obs(self, batch: int = 1, num_cand: int = 2) -> PanoInput | LowInput:
    d = self.module.view_dim
    if self.low_level:
      return LowInput(jnp.zeros((batch, d)), jnp.full((batch,), LOW_START, jnp.int32))
    return PanoInput(jnp.zeros((batch, NUM_VIEWS, d)), jnp.zeros((batch, num_cand, d)),
                   jnp.ones((batch, num_cand), bool), jnp.zeros((batch, ANGLE_DIM)))

  def _dummy_inputs(self) -> tuple:
    """Inputs of `_init_all` of the right sizes (one instruction of two tokens)."""
    tokens = jnp.zeros((1, 2), jnp.int32)
    return tokens, tokens == 0, self.dummy_obs()

  def init(self, rng: jax.Array):
    return self.module.init(rng, *self._dummy_inputs(), method=_init_all)

  def prepare(self, params):
    """params with the step's weights computed once (layers.prepare), for a loop of steps."""
    return prepare(self.module, params, _init_all, *self._dummy_inputs())

  def encode(self, params, tokens: jax.Array, tok_mask: jax.Array, rng: jax.Array | None = None,
             train: bool = False) -> tuple[jax.Array, jax.Array, FollowerState]:
    # tokens: (B, L) int32; tok_mask: (B, L) bool -> ctx (B, L, H), ctx_mask (B, L), state
    return self.module.apply(params, tokens, tok_mask, train, method="encode",
                             rngs=rngs_for(rng, train))

  def step(self, params, state: FollowerState, obs: Any, ctx: jax.Array, ctx_mask: jax.Array,
           rng: jax.Array | None = None, train: bool = False,
           env_mask: jax.Array | None = None) -> tuple[FollowerState, jax.Array, jax.Array]:
    # -> state, logits (B, K+1) or (B, 6) float32, value (B,) float32
    return self.module.apply(params, state, obs, ctx, ctx_mask, train, env_mask, method="step",
                             rngs=rngs_for(rng, train))

  record_action = staticmethod(record_action)


def make_follower(kind: str, cfg: ModelConfig, feat_dim: int) -> Follower:
  if kind not in _MODULES:
    raise ValueError(f"unknown follower {kind!r}; expected one of {KINDS}")
  return Follower(kind, _MODULES[kind](cfg, feat_dim))
