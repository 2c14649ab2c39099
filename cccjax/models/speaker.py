"""The EnvDrop speaker s: (E, A) -> X (REFERENCE A3), as pure functions of a parameter pytree.

Token convention (the data layer's): [BOS] + words + [EOS] + PAD..., BOS = vocab_size - 1. Per-token
outputs of `teacher_force` and of `sample` / `greedy` are (B, L-1), aligned with tokens[:, 1:], so a
decoded instruction can be fed straight back to `teacher_force` or to a follower's `encode`.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from cccjax.constants import ANGLE_DIM, EOS, NUM_VIEWS, PAD, UNK
from cccjax.models.layers import (PREPARED, Dense, Dropout, FeatureDropout, LSTM, LSTMState,
                                  ModelConfig, SeqEncoder, SoftDotAttention, argmax, categorical,
                                  check_view_dim, map_valid_rows, prepare, rngs_for,
                                  rows_sequence_dropout, sequence_dropout, skip_scan, step_keys,
                                  zero_state)


class Decoded(NamedTuple):
  tokens: jax.Array  # (B, Lmax) int32: BOS, words, EOS, then PAD
  tok_mask: jax.Array  # (B, Lmax) bool: True from BOS up to and including the first EOS
  logp: jax.Array  # (B, Lmax-1) float32 log-prob of tokens[:, 1:], 0 where masked
  mask: jax.Array  # (B, Lmax-1) bool = tok_mask[:, 1:]
  entropy: jax.Array  # (B, Lmax-1) float32 entropy of each step's distribution, 0 where masked


class SpeakerModule(nn.Module):
  cfg: ModelConfig
  feat_dim: int  # F, visual dims per view

  def setup(self):
    c = self.cfg
    self.drop = Dropout(c.speaker_dropout)
    self.feat_drop = FeatureDropout(self.feat_dim, c.feat_dropout)
    F = self.feat_dim  # where the angle values sit in a view feature (layers.Dense)
    self.act_enc = SeqEncoder(c.hidden, bidirectional=True, angles_in=(F,))
    self.view_att = SoftDotAttention(tilde=True, angles=(F,))
    self.post_enc = SeqEncoder(c.hidden, bidirectional=True)
    self.embed = nn.Embed(c.vocab_size, c.wemb)
    self.dec_lstm = LSTM(c.hidden)
    self.mem_att = SoftDotAttention(tilde=True)
    self.proj = Dense(c.vocab_size)

  def encode(self, pano: jax.Array, act: jax.Array, route_mask: jax.Array, train: bool = False,
             env_mask: jax.Array | None = None):
    # pano: (B, T, 36, D); act: (B, T, D) zeros at STOP; route_mask: (B, T) bool; env_mask: (B, F)
    det = not train
    check_view_dim(pano, self.feat_dim, "pano")
    pano = self.feat_drop(pano, det, env_mask)
    act = self.feat_drop(act, det, env_mask)
    ctx = self.drop(self.act_enc(act, route_mask).outputs, deterministic=det)  # (B, T, H)
    # At each step, the action context attends over that step's 36 views.
    x = self.view_att(ctx, pano).h_tilde
    x = self.drop(x, deterministic=det)
    memory = self.drop(self.post_enc(x, route_mask).outputs, deterministic=det)
    return memory, route_mask

  def _drop(self, x: jax.Array, keys, i: int, position, row=0) -> jax.Array:
    # x: (B, T, d), rows row.. at positions position..position+T-1: each entry's mask is the same
    # whether it is decoded one step at a time or teacher-forced (layers.sequence_dropout).
    if keys is None:
      return x
    return sequence_dropout(x, keys[i], self.cfg.speaker_dropout, position, row)

  def _logits(self, x: jax.Array, keys, row: jax.Array, position: jax.Array) -> jax.Array:
    # x: (R, H) attended outputs at (row[r], position[r]) -> logits (R, V): the readout after
    # the memory attention, the same for a decoding step and for teacher forcing.
    if keys is not None:
      x = rows_sequence_dropout(x, keys[2], self.cfg.speaker_dropout, row, position)
    return self.proj(x)

  def decode_step(self, carry: LSTMState, prev_token: jax.Array, memory: jax.Array,
                  mem_mask: jax.Array, keys=None, position: jax.Array | int = 0,
                  first_row: int = 0):
    # prev_token: (B,) int32 at `position` (BOS at 0); memory: (B, T, H); mem_mask: (B, T);
    # keys: decoder_dropout_keys (None: no dropout), the masks of rows first_row..
    # -> carry, logits (B, V) at position + 1
    x = self._drop(self.embed(prev_token)[:, None], keys, 0, position, first_row)[:, 0]
    carry, h = self.dec_lstm(carry, x)
    b = h.shape[0]
    row, at = first_row + jnp.arange(b), jnp.broadcast_to(position, (b,))
    head = lambda tilde, c, q: self._logits(tilde(c, q)[:, 0], keys, row, at)
    h = self._drop(h[:, None], keys, 1, position, first_row)
    return carry, self.mem_att(h, memory, mem_mask, tilde_rows=head).h_tilde

  def teacher_force(self, memory: jax.Array, mem_mask: jax.Array, tokens: jax.Array,
                    tok_mask: jax.Array, keys=None, decoding_policy=False):
    # tokens: (B, L) int32; tok_mask: (B, L) bool -> logp (B, L-1), mask (B, L-1).
    # decoding_policy: bool or (B,) bool, the rows whose log-probs are decode's policy's (banned
    # tokens at -inf, the rest renormalised): samples scored beside ground-truth instructions.
    inp, target = tokens[:, :-1], tokens[:, 1:]
    x = self._drop(self.embed(inp), keys, 0, 0)
    b, t = target.shape
    # h0 = c0 = 0 (A3); masked steps keep the carry, and their outputs are masked out below.
    _, hs = self.dec_lstm.scan(zero_state(b, self.cfg.hidden), x, tok_mask[:, :-1])
    mask = tok_mask[:, 1:]
    policy = jnp.broadcast_to(jnp.asarray(decoding_policy), (b,))
    banned = banned_tokens(self.cfg.vocab_size, self.cfg.bos)

    def log_probs(tilde, c, q, row, position, token):  # (R,) rows of (row, position)
      logits = self._logits(tilde(c, q), keys, row, position)
      if decoding_policy is not False:
        logits = jnp.where(policy[row][:, None] & banned, -jnp.inf, logits)
      logp_all = jax.nn.log_softmax(logits, axis=-1)
      return jnp.take_along_axis(logp_all, token[:, None], axis=-1)[:, 0]

    def readout(tilde, c, q):
      # After the attention (cheap, over each row's route), the readout's products and softmax
      # run on the valid positions only: instructions fill about half of the token arrays.
      flat = lambda a: a.reshape((b * t,) + a.shape[2:])
      rows = (flat(c), flat(q), jnp.repeat(jnp.arange(b), t), jnp.tile(jnp.arange(t), b),
              flat(target))
      f = functools.partial(log_probs, tilde)
      if self.is_initializing() or self.is_mutable_collection(PREPARED):
        return f(*rows)  # parameters (or prepared weights) are made here, not inside a cond
      return map_valid_rows(f, flat(mask), rows)

    h = self._drop(hs, keys, 1, 0)
    logp = self.mem_att(h, memory, mem_mask, tilde_rows=readout).h_tilde.reshape(b, t)
    return jnp.where(mask, logp, 0.0), mask


def _init_all(module: SpeakerModule, pano, act, route_mask, tokens, tok_mask):
  memory, mem_mask = module.encode(pano, act, route_mask)
  module.decode_step(zero_state(tokens.shape[0], module.cfg.hidden), tokens[:, 0], memory, mem_mask)
  return module.teacher_force(memory, mem_mask, tokens, tok_mask)


def decode_limit(tokens) -> int:
  """The speaker's decoding limit (tokens, BOS and EOS included): the width of the data's
  instruction arrays, which the loader sets to the longest instruction it keeps (MAX_INSTR_LEN,
  R2R's cut), so that a sampled or greedy instruction can be as long as any training one."""
  return tokens.shape[-1]


def banned_tokens(vocab: int, bos: int) -> jax.Array:
  """(V,) bool: the tokens decoding never emits. UNK as in EnvDrop. Choice (paper silent): PAD
  and BOS too, so that tok_mask is exactly "not PAD" and BOS appears only first."""
  return jnp.zeros((vocab,), bool).at[jnp.array([PAD, UNK, bos])].set(True)


def _decoder_keys(rng: jax.Array, train: bool):
  """The decoder's three dropout keys (word embedding, LSTM output, attended output; None when
  not training) and its sampling key, from one rng. The dropout keys are the same at every
  position (the masks are keyed by row and position, SpeakerModule._drop) and the same for
  `teacher_force` and `decode` given one rng."""
  keys = jax.random.split(rng, 4)
  return (list(keys[:3]) if train else None), keys[3]


def decoder_dropout_keys(rng: jax.Array | None, train: bool):
  """The dropout keys of _decoder_keys, or None when not training."""
  if train and rng is None:
    raise ValueError("train=True needs an rng for dropout")
  return _decoder_keys(rng, True)[0] if train else None


def _safe_entropy(logp: jax.Array) -> jax.Array:
  # -sum p log p over the last axis, with 0 log 0 = 0 for the -inf (forbidden) entries.
  p = jnp.exp(logp)
  return -jnp.sum(jnp.where(p > 0, p * logp, 0.0), axis=-1)


@dataclasses.dataclass(frozen=True)
class Speaker:
  """The pure interface of the speaker; `module` is the underlying Flax module."""
  module: SpeakerModule

  @property
  def bos(self) -> int:
    return self.module.cfg.bos

  def _dummy_inputs(self) -> tuple:
    """Inputs of `_init_all` of the right sizes (one route of one step, BOS EOS)."""
    d = self.module.feat_dim + ANGLE_DIM
    tokens = jnp.array([[self.bos, EOS]], jnp.int32)
    return (jnp.zeros((1, 1, NUM_VIEWS, d)), jnp.zeros((1, 1, d)), jnp.ones((1, 1), bool), tokens,
            tokens != PAD)

  def init(self, rng: jax.Array):
    return self.module.init(rng, *self._dummy_inputs(), method=_init_all)

  def prepare(self, params):
    """params with decode_step's weights computed once (layers.prepare), for a decoding loop."""
    return prepare(self.module, params, _init_all, *self._dummy_inputs())

  def init_carry(self, batch: int) -> LSTMState:
    return zero_state(batch, self.module.cfg.hidden)

  def encode(self, params, pano: jax.Array, act: jax.Array, route_mask: jax.Array,
             rng: jax.Array | None = None, train: bool = False,
             env_mask: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    # -> memory (B, T, H) float32, mem_mask (B, T) bool
    return self.module.apply(params, pano, act, route_mask, train, env_mask, method="encode",
                             rngs=rngs_for(rng, train))

  def decode_step(self, params, carry: LSTMState, prev_token: jax.Array, memory: jax.Array,
                  mem_mask: jax.Array, rng: jax.Array | None = None, train: bool = False,
                  position: jax.Array | int = 0) -> tuple[LSTMState, jax.Array]:
    # -> carry, logits (B, V) float32 (unmasked: UNK is only forbidden when decoding). The same
    # rng at every position: dropout is keyed by position (SpeakerModule._drop).
    return self.module.apply(params, carry, prev_token, memory, mem_mask,
                             decoder_dropout_keys(rng, train), position, method="decode_step")

  def teacher_force(self, params, memory: jax.Array, mem_mask: jax.Array, tokens: jax.Array,
                    tok_mask: jax.Array, rng: jax.Array | None = None, train: bool = False,
                    decoding_policy=False) -> tuple[jax.Array, jax.Array]:
    # -> per-token log P(tokens[:, 1:] | tokens[:, :-1], route) (B, L-1), its mask (B, L-1).
    # decoding_policy (bool or (B,) bool): rows scored under decode's policy (samples); a
    # sample decoded with this rng and first_row = its row here gets its decoding log-probs.
    return self.module.apply(params, memory, mem_mask, tokens, tok_mask,
                             decoder_dropout_keys(rng, train), decoding_policy,
                             method="teacher_force")

  def decode(self, params, memory: jax.Array, mem_mask: jax.Array, rng: jax.Array | None,
             max_len: int, greedy: bool, train: bool = False, early_exit: bool = True,
             first_row: int = 0) -> Decoded:
    """Samples (or takes the argmax of) max_len - 1 words after BOS with a fixed-length lax.scan
    whose steps do no work once every row has ended (early_exit=False computes them all: the
    same outputs bit for bit). Dropout (train=True) is that of rows first_row.. of
    teacher_force with the same rng. To train on a sample's log-probability, differentiate
    `score` (or teacher_force with decoding_policy: the same values) rather than this loop."""
    b = memory.shape[0]
    banned = banned_tokens(self.module.cfg.vocab_size, self.bos)
    if rng is None:
      if not greedy or train:
        raise ValueError("sampling or train=True decoding needs an rng")
      rng = jax.random.key(0)  # unused: greedy, no dropout
    # Drawn once, outside the loop: the same keys at every position.
    drop_keys, sample_key = _decoder_keys(rng, train)
    params = self.prepare(params)  # the step's weights once, not once per step

    def body(carry, xs):  # xs: this step's sampling key and position
      key, t = xs
      lstm, prev, done = carry
      lstm, logits = self.module.apply(params, lstm, prev, memory, mem_mask, drop_keys, t,
                                       first_row, method="decode_step")
      logp_all = jax.nn.log_softmax(jnp.where(banned, -jnp.inf, logits), axis=-1)
      tok = argmax(logp_all) if greedy else categorical(key, logp_all)
      tok = tok.astype(jnp.int32)
      valid = ~done
      logp = jnp.take_along_axis(logp_all, tok[:, None], axis=-1)[:, 0]
      out = (jnp.where(valid, tok, PAD), valid, jnp.where(valid, logp, 0.0),
             jnp.where(valid, _safe_entropy(logp_all), 0.0))
      return (lstm, out[0], done | (tok == EOS)), out

    def finished(carry, xs):  # what `body` returns once every row has emitted EOS
      zero = jnp.zeros((b,), jnp.float32)
      return carry, (jnp.full((b,), PAD, jnp.int32), jnp.zeros((b,), bool), zero, zero)

    def active(carry, xs):  # early_exit=False: every step computed (as rollout.follow)
      # any(~done), not ~all(done): jax has no derivative rule for all (the custom VJP's
      # integer outputs reach it with zero tangents)
      return jnp.any(~carry[2]) if early_exit else xs[1] < max_len

    start = (self.init_carry(b), jnp.full((b,), self.bos, jnp.int32), jnp.zeros((b,), bool))
    # Choice (paper silent): a row that never emits EOS within max_len is not cut with a forced EOS.
    with jax.named_scope("speaker_decode"):  # names the ops in profiles
      _, (toks, valid, logp, ent) = skip_scan(  # matmuls kept, rest recomputed
          active, body, start, (step_keys(sample_key, max_len - 1, 1)[:, 0],
                                jnp.arange(max_len - 1)), finished)
    toks, valid, logp, ent = (x.T for x in (toks, valid, logp, ent))  # time-major -> (B, Lmax-1)
    tokens = jnp.concatenate([jnp.full((b, 1), self.bos, jnp.int32), toks], axis=1)
    tok_mask = jnp.concatenate([jnp.ones((b, 1), bool), valid], axis=1)
    return Decoded(tokens, tok_mask, logp, valid, ent)

  def score(self, params, memory: jax.Array, mem_mask: jax.Array, dec: Decoded,
            rng: jax.Array | None, train: bool = False) -> jax.Array:
    """(B, Lmax-1) log-probabilities of a decoded sample's tokens, 0 where masked: `dec.logp`
    recomputed by teacher forcing with the rng `decode` was given (the same dropout masks), so
    that its gradient is the sample's score-function gradient. Differentiating the decoding loop
    instead runs max_len small recurrent steps backwards; teacher forcing has the LSTM's input
    projections and the whole readout as a few large matmuls (docs/performance.md)."""
    logp, _ = self.teacher_force(params, memory, mem_mask, dec.tokens, dec.tok_mask, rng, train,
                                 decoding_policy=True)
    return jnp.where(dec.mask, logp, 0.0)

  def sample(self, params, memory, mem_mask, rng: jax.Array, max_len: int,
             train: bool = False, first_row: int = 0) -> Decoded:
    return self.decode(params, memory, mem_mask, rng, max_len, greedy=False, train=train,
                       first_row=first_row)

  def greedy(self, params, memory, mem_mask, max_len: int, rng: jax.Array | None = None,
             train: bool = False) -> Decoded:
    return self.decode(params, memory, mem_mask, rng, max_len, greedy=True, train=train)


def make_speaker(cfg: ModelConfig, feat_dim: int) -> Speaker:
  return Speaker(SpeakerModule(cfg, feat_dim))
