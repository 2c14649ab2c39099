"""The adversarial path sampler π_APS (Fu et al., ECCV 2020; REFERENCE B6), a pure function.

A recurrent policy over panoramic observations with no instruction: at each step it attends
over the 36 views with its previous hidden state, reads [previous move; attended view] into an
LSTM, and scores the candidate moves. Choice (APS paper: "model-agnostic", architecture not
fixed): the Speaker-Follower follower's visual step without its text attention (REFERENCE A4), so
the sampler sees what the followers see. Which moves are allowed is the rollout's business
(`rollout.sample_paths`); the module returns logits over every candidate slot.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from cccjax.constants import ANGLE_DIM, NUM_VIEWS
from cccjax.models.follower import FollowerState, PanoInput, mask_logits, record_action
from cccjax.models.layers import (LSTM, Dense, Dropout, FeatureDropout, ModelConfig,
                                  SoftDotAttention, check_view_dim, prepare, rngs_for, zero_state)


class SamplerModule(nn.Module):
  cfg: ModelConfig
  feat_dim: int  # F, visual dims per view (0: angle features only)

  def setup(self):
    c, F = self.cfg, self.feat_dim
    self.drop = Dropout(c.dropout)
    self.feat_drop = FeatureDropout(F, c.feat_dropout)
    self.vis_att = SoftDotAttention(key_dim=c.dot_dim, angles=(F,))
    self.lstm = LSTM(c.hidden, angles_in=(F, F + ANGLE_DIM + F))  # reads [previous move; view]
    self.score_h = nn.Dense(c.dot_dim)
    self.score_a = Dense(c.dot_dim, angles_in=(F,))
    self.score_out = nn.Dense(1)

  def step(self, state: FollowerState, obs: Any, train: bool = False):
    # obs.pano: (B, 36, D); obs.cand: (B, K+1, D); obs.cand_mask: (B, K+1) -> state, (B, K+1)
    det = not train
    check_view_dim(obs.pano, self.feat_dim, "pano")
    pano = self.feat_drop(obs.pano, det)
    v = self.vis_att(state.lstm.h, pano).context
    x = self.drop(jnp.concatenate([self.feat_drop(state.act_feat, det), v], -1), deterministic=det)
    lstm, h = self.lstm(state.lstm, x)
    joint = self.score_h(self.drop(h, deterministic=det))[:, None, :] * self.score_a(
        self.feat_drop(obs.cand, det))
    return state._replace(lstm=lstm), mask_logits(self.score_out(joint)[..., 0], obs.cand_mask)


@dataclasses.dataclass(frozen=True)
class PathSampler:
  """Pure interface of π_APS: `start` then `step` per move, `record_action` after choosing."""
  module: SamplerModule

  @property
  def view_dim(self) -> int:
    return self.module.feat_dim + ANGLE_DIM

  def _dummy_inputs(self) -> tuple:
    """Inputs of `step` of the right sizes (one episode, one neighbour and STOP)."""
    d = self.view_dim
    obs = PanoInput(jnp.zeros((1, NUM_VIEWS, d)), jnp.zeros((1, 2, d)), jnp.ones((1, 2), bool),
                    jnp.zeros((1, ANGLE_DIM)))
    return self.start(1), obs

  def init(self, rng: jax.Array):
    return self.module.init(rng, *self._dummy_inputs(), method="step")

  def prepare(self, params):
    """params with the step's weights computed once (layers.prepare), for a loop of moves."""
    return prepare(self.module, params, "step", *self._dummy_inputs())

  def start(self, batch: int) -> FollowerState:
    """The state before the first move: zero LSTM state and no previous move."""
    return FollowerState(zero_state(batch, self.module.cfg.hidden),
                         jnp.zeros((batch, self.view_dim), jnp.float32))

  def step(self, params, state: FollowerState, obs: Any, rng: jax.Array | None = None,
           train: bool = False) -> tuple[FollowerState, jax.Array]:
    return self.module.apply(params, state, obs, train, method="step", rngs=rngs_for(rng, train))

  record_action = staticmethod(record_action)


def make_sampler(cfg: ModelConfig, feat_dim: int) -> PathSampler:
  return PathSampler(SamplerModule(cfg, feat_dim))

