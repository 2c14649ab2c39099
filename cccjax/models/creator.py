"""The creator c: (E, X, A) -> Ē (paper Eq. 10-11) and the discriminator d(V, X, A) (Eq. 12).

Creator, per route step t and view k (only the visual F dims are mixed; the angle dims stay):
  u = h^c_T,  h^c_t = LSTM^c([V_t, a_t, X_t], h^c_{t-1})              (Eq. 10)
  q_k = softmax_j(v^r_j . v_k),  g_k = sum_j q_kj v^r_j                (Eq. 11, j over V^r_t's 36 views)
  λ_k = sigmoid(u^T W3 v_k),  v̄_k = λ_k v_k + (1 - λ_k) g_k
  (by default λ_k = sigmoid(b + u^T W3 (v_k - mean_j v_j)) on the visual dims: `lambda_logits`;
  "words" adds m_k - mean_j m_j, m_k = max_l x_l^T W4 (v_k - mean_j v_j): the view's best match
  among the instruction's words x_l, relative to the panorama's mean match)
V^r_t is the panorama of another episode at the same step t, chosen by the caller (REFERENCE A6).
λ and cf_pano are computed at every step; losses must mask them with route_mask.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from cccjax.constants import (ANGLE_DIM, ANGLE_FEAT_DIM, CREATOR_MIXES, EOS, LAMBDA_LOGITS,
                              NUM_VIEWS, PAD)
from cccjax.models.layers import (Dense, Dropout, LSTM, LSTMState, ModelConfig, SeqEncoder,
                                  SoftDotAttention, check_view_dim, masked_max, rngs_for)


class _RouteStep(nn.Module):
  """One co-attention step along the route: instruction attention (and view attention) with query
  h_{t-1}, then a masked LSTM step. Scanned over t by `_RouteLSTM`."""
  hidden: int
  view_attention: bool  # False: the views enter max-pooled (paper Eq. 10-11: V = max-pool(v_k))
  feat_dim: int  # F: the views' angle values start there
  act_angles: bool  # the action input is a view feature (angle values at F) or an embedding

  @nn.compact
  def __call__(self, state: LSTMState, step: tuple, ctx: jax.Array,
               ctx_mask: jax.Array) -> tuple[LSTMState, jax.Array]:
    # step: (views (B, 36, D), act (B, A), mask (B,) bool); ctx: (B, L, H); ctx_mask: (B, L)
    views, act, mask = step
    x = SoftDotAttention(name="text_att")(state.h, ctx, ctx_mask).context
    F = self.feat_dim
    if self.view_attention:
      v = SoftDotAttention(angles=(F,), name="view_att")(state.h, views).context
    else:
      v = views.max(axis=1)  # max-pooling commutes with tiling: stored angles stay valid
    angles = (F, views.shape[-1] + F) if self.act_angles else (F,)
    return LSTM(self.hidden, angles, name="lstm")(state, jnp.concatenate([v, act, x], -1), mask)


_RouteLSTM = nn.scan(_RouteStep, variable_broadcast="params", split_rngs={"params": False},
                     in_axes=(1, nn.broadcast, nn.broadcast), out_axes=1)


class _Instruction(nn.Module):
  """Embedding, dropout, bi-LSTM: the instruction context and a summary to start the route LSTM."""
  cfg: ModelConfig

  @nn.compact
  def __call__(self, tokens: jax.Array, tok_mask: jax.Array,
               deterministic: bool) -> tuple[jax.Array, LSTMState]:
    # tokens: (B, L) int32; tok_mask: (B, L) bool
    drop = Dropout(self.cfg.dropout)
    x = drop(nn.Embed(self.cfg.vocab_size, self.cfg.wemb)(tokens), deterministic=deterministic)
    enc = SeqEncoder(self.cfg.hidden, bidirectional=True)(x, tok_mask)
    h0 = jnp.tanh(nn.Dense(self.cfg.hidden, name="h0_proj")(masked_max(enc.outputs, tok_mask)))
    return drop(enc.outputs, deterministic=deterministic), LSTMState(enc.final.c, h0)


def mix(pano: jax.Array, ref_pano: jax.Array | None, lam: jax.Array, feat_dim: int,
        form: str = "convex") -> jax.Array:
  """v̄_k = λ_k v_k + (1-λ_k) g_k on the visual dims (Eq. 11); g = 0 when ref_pano is None.

  form "norm" rescales each mixed view to λ_k |v_k| + (1-λ_k) |g_k|: a convex mix of two
  different views is shorter than either (|v̄|/|v| about 0.87 at λ = 0.67 on the synthetic
  features), a cue by which the discriminator tells Ē from E without judging (X, A)."""
  # pano, ref_pano: (B, T, 36, D) float32; lam: (B, T, 36) float32
  vis, ang = pano[..., :feat_dim], pano[..., feat_dim:]
  if ref_pano is None:
    # Choice (paper silent): without V^r, g_k = 0, i.e. replaced views are masked out ("randomly masking
    # a part of the original scene", Table 4), with λ still learned; no norm to keep.
    g = jnp.zeros_like(vis)
  else:
    ref = ref_pano[..., :feat_dim]
    # Choice (paper silent): the correlation uses the visual dims only, unscaled as in Eq. 11.
    q = jax.nn.softmax(jnp.einsum("btkf,btjf->btkj", vis, ref), axis=-1)
    g = jnp.einsum("btkj,btjf->btkf", q, ref)
  lam = lam[..., None]
  out = lam * vis + (1.0 - lam) * g
  if form == "norm" and ref_pano is not None:
    norm = lambda x: jnp.sqrt(jnp.sum(x * x, axis=-1, keepdims=True) + 1e-12)
    out = out * ((lam * norm(vis) + (1.0 - lam) * norm(g)) / norm(out))
  return jnp.concatenate([out, ang], axis=-1)


def rebuild_action(cf_pano: jax.Array, act: jax.Array, act_view: jax.Array,
                   feat_dim: int) -> jax.Array:
  """The chosen-action features on a counterfactual panorama: visual part = cf_pano[view], angle
  part kept from act. All zeros at STOP and padding steps (act all zeros) whatever act_view holds
  there, and where act_view is outside 0..35 (REFERENCE A6 item 4: no `candidate[-1]` leak)."""
  # cf_pano: (B, T, 36, D); act: (B, T, D) zeros at STOP; act_view: (B, T) int32 view of each action
  is_move = jnp.any(act[..., feat_dim:] != 0, axis=-1) & (act_view >= 0) & (act_view < NUM_VIEWS)
  view = jnp.clip(act_view, 0, NUM_VIEWS - 1)  # clamp before the gather, then mask
  vis = jnp.take_along_axis(cf_pano[..., :feat_dim], view[..., None, None], axis=2)[:, :, 0]
  feat = jnp.concatenate([vis, act[..., feat_dim:]], axis=-1)
  return jnp.where(is_move[..., None], feat, 0.0)


class CreatorModule(nn.Module):
  cfg: ModelConfig
  feat_dim: int  # F, visual dims per view
  use_reference: bool = True  # False: Table 4 "w/o reference environment"
  # "paper": λ_k = sigmoid(u^T W3 v_k) as Eq. 11 writes it. "centred" (default): sigmoid(b + u^T W3
  # (v_k - mean_j v_j)), so W3 only sees how views differ within a panorama; see `lambda_logits`.
  # "words": the centred logit plus each view's best match among the instruction's words.
  lambda_logit: str = "centred"
  mix_form: str = "convex"  # or "norm": see `mix`

  def setup(self):
    if self.lambda_logit not in LAMBDA_LOGITS:
      raise ValueError(f"unknown lambda_logit {self.lambda_logit!r}; expected {LAMBDA_LOGITS}")
    if self.mix_form not in CREATOR_MIXES:
      raise ValueError(f"unknown mix form {self.mix_form!r}; expected {CREATOR_MIXES}")
    c = self.cfg
    self.text = _Instruction(c)
    self.drop = Dropout(c.dropout)
    # Choice (paper silent): the descriptor LSTM starts from the instruction summary and reads the
    # max-pooled panorama, the full action feature and an attended instruction vector at each step.
    self.route = _RouteLSTM(c.hidden, view_attention=False, feat_dim=self.feat_dim,
                            act_angles=True)
    # Choice: the centred λ reads the visual dims of v_k only (Eq. 11's "embedding of a visual
    # element"); with the angle dims too, it learned to replace every downward view whatever it
    # showed. W3 starts at variance 1/(H·D), so λ starts near 0.5 on 2048-d features.
    paper = self.lambda_logit == "paper"
    d = self.feat_dim + (ANGLE_FEAT_DIM if paper else 0)  # the init's scale: EnvDrop's tiled size
    init = nn.initializers.normal((1.0 / (c.hidden * max(d, 1))) ** 0.5)
    self.w3 = Dense(self.feat_dim + (ANGLE_DIM if paper else 0),
                    angles_out=(self.feat_dim,) if paper else (), use_bias=False, kernel_init=init)
    if not paper:
      self.lam_bias = self.param("lam_bias", nn.initializers.zeros, ())
    if self.lambda_logit == "words":
      # Choice (paper: c "adopts cross-modal co-attention"; Eq. 11 reads one u for all views): a
      # view is kept when it matches a word, as a named landmark matches its noun. Same init as W3.
      self.w4 = Dense(self.feat_dim, use_bias=False, kernel_init=init)

  def lambda_logits(self, pano: jax.Array, u: jax.Array, ctx: jax.Array | None = None,
                    tok_mask: jax.Array | None = None) -> jax.Array:
    """Deviation from Eq. 11 by default (README, Choices: the literal form saturates): centring
    the views per panorama makes W3's gradient vanish for a push on every λ at once, which a
    scalar bias takes instead, so W3 learns only which views to keep."""
    # pano: (B, T, 36, D); u: (B, H); ctx: (B, L, H); tok_mask: (B, L) -> (B, T, 36) logits
    w = self.w3(u)
    if self.lambda_logit == "paper":
      return jnp.einsum("btkd,bd->btk", pano, w)
    vis = pano[..., :self.feat_dim]
    centred = vis - vis.mean(axis=2, keepdims=True)
    logits = self.lam_bias + jnp.einsum("btkd,bd->btk", centred, w)
    if self.lambda_logit == "words":
      match = jnp.einsum("btkf,blf->btkl", centred, self.w4(ctx))
      best = jnp.max(jnp.where(tok_mask[:, None, None, :], match, -jnp.inf), axis=-1)
      # Centred over the panorama as well: a max over words is positive on every view, so uncentred
      # a push to keep every view grew W4 and took λ to 0.98 by step 750 (measured, lowres3).
      logits += best - best.mean(axis=2, keepdims=True)
    return logits

  def descriptor(self, pano: jax.Array, act: jax.Array, route_mask: jax.Array, tokens: jax.Array,
                 tok_mask: jax.Array, train: bool = False) -> tuple[jax.Array, jax.Array]:
    # -> u (B, H): the route LSTM's state at each route's last valid step (Eq. 10); ctx (B, L, H)
    det = not train
    ctx, state = self.text(tokens, tok_mask, det)
    state, _ = self.route(state, (pano, act, route_mask), ctx, tok_mask)
    return self.drop(state.h, deterministic=det), ctx

  def create(self, pano: jax.Array, act: jax.Array, route_mask: jax.Array,
             ref_pano: jax.Array | None, tokens: jax.Array, tok_mask: jax.Array,
             train: bool = False) -> tuple[jax.Array, jax.Array]:
    # pano, ref_pano: (B, T, 36, D); act: (B, T, D); route_mask: (B, T) bool -> cf_pano, lam (B, T, 36)
    check_view_dim(pano, self.feat_dim, "pano")
    u, ctx = self.descriptor(pano, act, route_mask, tokens, tok_mask, train)
    lam = jax.nn.sigmoid(self.lambda_logits(pano, u, ctx, tok_mask))
    ref = ref_pano if self.use_reference else None
    return mix(pano, ref, lam, self.feat_dim, self.mix_form), lam


class DiscriminatorModule(nn.Module):
  """Choice (paper silent): d = an EnvDrop-like co-attention route LSTM (instruction and view attention
  with query h_{t-1}) over geometric action embeddings, its final state read by an MLP."""
  cfg: ModelConfig
  feat_dim: int

  def setup(self):
    c = self.cfg
    self.text = _Instruction(c)
    self.drop = Dropout(c.dropout)
    self.act_embed = Dense(c.aemb, angles_in=(0,))
    self.route = _RouteLSTM(c.hidden, view_attention=True, feat_dim=self.feat_dim,
                            act_angles=False)
    self.head_hidden = nn.Dense(c.hidden)
    self.head_out = nn.Dense(1)

  def instruction(self, tokens: jax.Array, tok_mask: jax.Array,
                  train: bool = False) -> "DiscriminatorText":
    """The instruction's encoding, which every route scored against it shares."""
    ctx, state = self.text(tokens, tok_mask, not train)
    return DiscriminatorText(ctx, tok_mask, state)

  def route_logits(self, pano: jax.Array, act: jax.Array, route_mask: jax.Array,
                   text: "DiscriminatorText", train: bool = False) -> jax.Array:
    # pano: (B, T, 36, D); act: (B, T, D); route_mask: (B, T) bool -> (B,) float32 logits
    det = not train
    check_view_dim(pano, self.feat_dim, "pano")
    # Geometric action embedding only (paper §4): the visual dims of act are never read.
    a = self.drop(jnp.tanh(self.act_embed(act[..., self.feat_dim:])), deterministic=det)
    state, _ = self.route(text.state, (pano, a, route_mask), text.ctx, text.tok_mask)
    x = self.drop(nn.relu(self.head_hidden(state.h)), deterministic=det)
    return self.head_out(x)[..., 0]

  def logits(self, pano: jax.Array, act: jax.Array, route_mask: jax.Array, tokens: jax.Array,
             tok_mask: jax.Array, train: bool = False) -> jax.Array:
    return self.route_logits(pano, act, route_mask, self.instruction(tokens, tok_mask, train),
                             train)


class DiscriminatorText(NamedTuple):
  ctx: jax.Array  # (B, L, H) the instruction's bi-LSTM outputs (dropped out)
  tok_mask: jax.Array  # (B, L) bool
  state: LSTMState  # the route LSTM's start


def _dummy_route(feat_dim: int, vocab_size: int):
  d = feat_dim + ANGLE_DIM
  tokens = jnp.array([[vocab_size - 1, EOS]], jnp.int32)
  return (jnp.zeros((1, 1, NUM_VIEWS, d)), jnp.zeros((1, 1, d)), jnp.ones((1, 1), bool), tokens,
          tokens != PAD)


@dataclasses.dataclass(frozen=True)
class Creator:
  """Pure interface of the creator; `module` is the underlying Flax module."""
  module: CreatorModule

  def init(self, rng: jax.Array):
    pano, act, rm, tokens, tm = _dummy_route(self.module.feat_dim, self.module.cfg.vocab_size)
    return self.module.init(rng, pano, act, rm, pano, tokens, tm, method="create")

  def create(self, params, pano: jax.Array, act: jax.Array, route_mask: jax.Array,
             ref_pano: jax.Array | None, tokens: jax.Array, tok_mask: jax.Array,
             rng: jax.Array | None = None, train: bool = False) -> tuple[jax.Array, jax.Array]:
    # -> cf_pano (B, T, 36, D) float32, lam (B, T, 36) float32 in (0, 1)
    if self.module.use_reference and ref_pano is None:
      raise ValueError("this creator uses a reference scene: pass ref_pano")
    return self.module.apply(params, pano, act, route_mask, ref_pano, tokens, tok_mask, train,
                             method="create", rngs=rngs_for(rng, train))

  def rebuild_action(self, cf_pano: jax.Array, act: jax.Array, act_view: jax.Array) -> jax.Array:
    return rebuild_action(cf_pano, act, act_view, self.module.feat_dim)


@dataclasses.dataclass(frozen=True)
class Discriminator:
  """Pure interface of d(V, X, A) in (0, 1); use `logits` for numerically stable BCE."""
  module: DiscriminatorModule

  def init(self, rng: jax.Array):
    pano, act, rm, tokens, tm = _dummy_route(self.module.feat_dim, self.module.cfg.vocab_size)
    return self.module.init(rng, pano, act, rm, tokens, tm, method="logits")

  def logits(self, params, pano: jax.Array, act: jax.Array, route_mask: jax.Array,
             tokens: jax.Array, tok_mask: jax.Array, rng: jax.Array | None = None,
             train: bool = False) -> jax.Array:
    return self.module.apply(params, pano, act, route_mask, tokens, tok_mask, train,
                             method="logits", rngs=rngs_for(rng, train))

  def instruction(self, params, tokens: jax.Array, tok_mask: jax.Array,
                  rng: jax.Array | None = None, train: bool = False) -> DiscriminatorText:
    """`logits` in two parts, so that routes scored against one instruction encode it once:
    logits(p, pano, act, m, X, Xm, rng) == route_logits(p, pano, act, m, instruction(p, X, Xm,
    rng), rng), dropout included."""
    return self.module.apply(params, tokens, tok_mask, train, method="instruction",
                             rngs=rngs_for(rng, train))

  def route_logits(self, params, pano: jax.Array, act: jax.Array, route_mask: jax.Array,
                   text: DiscriminatorText, rng: jax.Array | None = None,
                   train: bool = False) -> jax.Array:
    return self.module.apply(params, pano, act, route_mask, text, train, method="route_logits",
                             rngs=rngs_for(rng, train))

  def __call__(self, params, pano, act, route_mask, tokens, tok_mask, rng=None,
               train: bool = False) -> jax.Array:
    # -> (B,) float32 in (0, 1)
    return jax.nn.sigmoid(self.logits(params, pano, act, route_mask, tokens, tok_mask, rng, train))


def make_creator(cfg: ModelConfig, feat_dim: int, use_reference: bool = True,
                 lambda_logit: str = "centred", mix_form: str = "convex") -> Creator:
  return Creator(CreatorModule(cfg, feat_dim, use_reference, lambda_logit, mix_form))


def make_discriminator(cfg: ModelConfig, feat_dim: int) -> Discriminator:
  return Discriminator(DiscriminatorModule(cfg, feat_dim))
