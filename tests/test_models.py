"""Module-boundary tests for cccjax.models: shapes, masks, padding, dropout, creator/speaker rules."""

import dataclasses
import functools

import flax.linen as nn
import jax
from jax.extend import core as jax_core
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import bitwise, users_compile

from cccjax import config, models, train
from cccjax.constants import ANGLE_DIM, EOS, NUM_LOW_ACTIONS, NUM_VIEWS, PAD, UNK
from cccjax.models import (LowInput, PanoInput, make_creator, make_discriminator, make_follower,
                           make_speaker, mix, rebuild_action, record_action)
from cccjax.models.layers import (LSTM, SPLIT_VIEWS_FROM, Dense, Dropout, argmax, LSTMState,
                                  SeqEncoder, SoftDotAttention, categorical, keep_mask, masked_max,
                                  map_valid_rows, masked_softmax, open_uniform, reverse_valid,
                                  rngs_for, rows_sequence_dropout, sequence_dropout,
                                  sequence_keep_mask, tile_angles, zero_state)

VOCAB = 12
BOS = VOCAB - 1
CFG = config.make_config("sf_base", "smoke").model_config(VOCAB)
B, K1 = 3, 4  # batch, candidate slots (3 neighbours + STOP)


def rand(seed, shape):
  # Host-side data: no XLA compile per shape.
  return jnp.asarray(np.random.default_rng(seed).standard_normal(shape).astype(np.float32))


def key(seed):
  # rbg keys: dropout compiles several times faster on CPU than with threefry (the models do not
  # depend on the key implementation; speaker sampling below uses the default one).
  return jax.random.key(seed, impl="rbg")


def tokens_padded(length):
  """Three instructions (BOS ... EOS) right-padded to `length`."""
  rows = [[BOS, 4, 5, 6, EOS], [BOS, 3, EOS], [BOS, 7, 8, 9, 10, 3, EOS]]
  toks = np.full((len(rows), length), PAD, np.int32)
  for i, r in enumerate(rows):
    toks[i, :len(r)] = r
  toks = jnp.asarray(toks)
  return toks, toks != PAD


def pano_obs(feat_dim, seed=0):
  d = feat_dim + ANGLE_DIM
  cand = rand(seed + 1, (B, K1, d)).at[:, -1].set(0.0)  # STOP slot is all zeros
  cand_mask = jnp.array([[1, 1, 1, 1], [1, 0, 0, 1], [0, 1, 0, 1]], bool)
  return PanoInput(rand(seed, (B, NUM_VIEWS, d)), cand, cand_mask, rand(seed + 2, (B, ANGLE_DIM)))


def low_obs(feat_dim, seed=0):
  return LowInput(rand(seed, (B, feat_dim + ANGLE_DIM)), jnp.array([6, 0, 4], jnp.int32))


def obs_for(kind, feat_dim, seed=0):
  return low_obs(feat_dim, seed) if kind == "seq2seq" else pano_obs(feat_dim, seed)


def route(feat_dim, t=3, seed=10):
  d = feat_dim + ANGLE_DIM
  pano = rand(seed, (B, t, NUM_VIEWS, d))
  act = rand(seed + 1, (B, t, d))
  lengths = np.array([3, 2, 1])
  route_mask = np.arange(t)[None, :] < lengths[:, None]
  stop = np.arange(t)[None, :] == lengths[:, None] - 1
  act = jnp.asarray(np.where(stop[..., None], 0.0, np.asarray(act)).astype(np.float32))
  return pano, act, jnp.asarray(route_mask)


def close(a, b, tol=1e-5):
  np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol)


def random_tree(shapes, seed=0):
  """Random arrays shaped like an `eval_shape` tree: kernels ~ N(0, 1/fan_in), vectors ~ N(0, 0.01)."""
  rng = np.random.default_rng(seed)
  scale = lambda shape: 1.0 / np.sqrt(shape[0]) if len(shape) > 1 else 0.1
  draw = lambda x: (scale(x.shape) * rng.standard_normal(x.shape)).astype(np.float32)
  return jax.tree.map(lambda x: jnp.asarray(draw(x)), shapes)


@functools.lru_cache(maxsize=None)
def params_of(obj):
  """Parameters of a facade without compiling its `init` (keeps the file fast; `test_real_init`
  runs the real initialisers once)."""
  return random_tree(jax.eval_shape(obj.init, jax.random.key(0)))


@functools.lru_cache(maxsize=None)
def jitted(obj, name, static=("train",)):
  """One jitted wrapper per (facade, method): repeated shapes compile once per file."""
  return jax.jit(getattr(obj, name), static_argnames=static)


# --------------------------------------------------------------------------------------------------
# layers


class _Lstm(nn.Module):
  def setup(self):
    self.lstm = LSTM(2)

  def step(self, state, x, mask=None):
    return self.lstm(state, x, mask)

  def seq(self, state, xs, mask):
    return self.lstm.scan(state, xs, mask)


def apply_jit(module, method):
  return jax.jit(functools.partial(module.apply, method=method))


def test_lstm_step_hand_checked():
  m = _Lstm()
  shapes = jax.eval_shape(functools.partial(m.init, method="step"), jax.random.key(0),
                          zero_state(1, 2), jnp.ones((1, 3)))
  params = jax.tree.map(lambda x: jnp.zeros(x.shape), shapes)
  params["params"]["lstm"]["cell"]["hg"]["bias"] = jnp.ones((2,))  # g = tanh(1); i = f = o = 1/2
  step = apply_jit(m, "step")
  s1, out1 = step(params, zero_state(1, 2), jnp.ones((1, 3)))
  c1 = 0.5 * np.tanh(1.0)
  close(s1.c, np.full((1, 2), c1))
  close(out1, np.full((1, 2), 0.5 * np.tanh(c1)))
  s2, _ = step(params, s1, jnp.ones((1, 3)))
  close(s2.c, np.full((1, 2), 0.5 * c1 + 0.5 * np.tanh(1.0)))
  # A masked step keeps the carry and emits zeros.
  s3, out3 = step(params, s1, jnp.ones((1, 3)), jnp.array([False]))
  close(s3.c, s1.c)
  close(out3, np.zeros((1, 2)))


def test_lstm_scan_matches_python_loop():
  m = _Lstm()
  xs = rand(0, (2, 5, 3))
  mask = jnp.array([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], bool)
  params = random_tree(jax.eval_shape(functools.partial(m.init, method="seq"), jax.random.key(0),
                                      zero_state(2, 2), xs, mask))
  final, outs = apply_jit(m, "seq")(params, zero_state(2, 2), xs, mask)
  step = apply_jit(m, "step")
  for row, length in enumerate([3, 5]):
    s = zero_state(1, 2)
    for t in range(length):
      s, o = step(params, s, xs[row:row + 1, t])
      close(outs[row, t], o[0])
    close(final.h[row], s.h[0])
    close(final.c[row], s.c[0])
  assert np.all(np.asarray(outs[0, 3:]) == 0.0)


def test_seq_encoder_padding_does_not_leak():
  enc = SeqEncoder(hidden=4, bidirectional=True)
  x = rand(0, (1, 3, 5))
  params = random_tree(jax.eval_shape(enc.init, jax.random.key(0), x, jnp.ones((1, 3), bool)))
  run = jax.jit(enc.apply)
  ref = run(params, x, jnp.ones((1, 3), bool))  # no padding at all
  for length, seed in [(4, 1), (7, 2)]:
    garbage = 100.0 * rand(seed, (1, length - 3, 5))  # padding must not matter, whatever it holds
    out = run(params, jnp.concatenate([x, garbage], axis=1), jnp.arange(length)[None] < 3)
    close(out.outputs[:, :3], ref.outputs)
    assert np.all(np.asarray(out.outputs[:, 3:]) == 0.0)
    close(out.final.h, ref.final.h)
    close(out.final.c, ref.final.c)
  # Forward final = output at the last valid token; backward final = backward output at token 0.
  close(ref.final.h[:, :2], ref.outputs[:, 2, :2])
  close(ref.final.h[:, 2:], ref.outputs[:, 0, 2:])


def test_bidirectional_encoder_rows_of_any_length_equal_each_row_alone():
  """The backward direction reads each row's own valid prefix backwards (rows of a batch end at
  different steps, and the loop skips the steps past the longest)."""
  enc = SeqEncoder(hidden=4, bidirectional=True)
  lengths = [2, 5, 3]
  x = rand(3, (3, 7, 5))
  mask = jnp.arange(7)[None] < jnp.array(lengths)[:, None]
  params = random_tree(jax.eval_shape(enc.init, jax.random.key(0), x, mask))
  run = jax.jit(enc.apply)
  both = run(params, x, mask)
  assert np.all(np.asarray(both.outputs[:, 5:]) == 0.0)  # past the longest row: skipped, zeros
  for row, n in enumerate(lengths):
    alone = run(params, x[row:row + 1, :n], jnp.ones((1, n), bool))
    close(both.outputs[row, :n], alone.outputs[0])
    assert np.all(np.asarray(both.outputs[row, n:]) == 0.0)
    close(both.final.h[row], alone.final.h[0])
    close(both.final.c[row], alone.final.c[0])


def test_dropout_masks():
  """keep_mask: the asked keep rate, independent entries, a function of the key; Dropout with
  feat_dim drops and rescales the visual dims only."""
  shape = (64, 36, 40)
  m = np.asarray(keep_mask(key(0), shape, 0.7))
  assert abs(m.mean() - 0.7) < 0.0075  # 92,160 draws: 5 standard deviations
  np.testing.assert_array_equal(m, np.asarray(keep_mask(key(0), shape, 0.7)))
  other = np.asarray(keep_mask(key(1), shape, 0.7))
  assert abs((m == other).mean() - (0.7 ** 2 + 0.3 ** 2)) < 0.008  # independent of key 0's
  flat = m.reshape(-1).astype(float)
  assert abs(np.corrcoef(flat[:-1], flat[1:])[0, 1]) < 0.02  # neighbours are not correlated
  assert abs(m.mean(axis=(0, 1)) - 0.7).max() < 0.045  # each last-axis position alike (5 sd)
  x = rand(0, (8, 36, 5 + ANGLE_DIM))
  drop = Dropout(0.4, feat_dim=5)
  y = np.asarray(drop.apply({}, x, False, rngs={"dropout": key(2)}))
  np.testing.assert_array_equal(y[..., 5:], np.asarray(x)[..., 5:])  # angle dims untouched
  kept = y[..., :5] != 0
  np.testing.assert_allclose(y[..., :5][kept], np.asarray(x)[..., :5][kept] / 0.6, rtol=1e-6)
  assert 0.45 < kept.mean() < 0.75
  np.testing.assert_array_equal(np.asarray(drop.apply({}, x, True)), np.asarray(x))
  # A sequence mask: one step at position t is the whole sequence's slice t (decoding and
  # teacher forcing draw the same dropout), and other positions differ.
  seq = np.asarray(sequence_keep_mask(key(3), (4, 9, 50), 0.6))
  assert abs(seq.mean() - 0.6) < 0.05
  at = jax.jit(lambda t: sequence_keep_mask(key(3), (4, 1, 50), 0.6, t))
  for t in range(9):
    np.testing.assert_array_equal(np.asarray(at(t))[:, 0], seq[:, t])
  assert (seq[:, 0] != seq[:, 1]).mean() > 0.3
  # Single entries (row, position) of a sequence batch get that batch's masks there.
  x = rand(4, (4, 9, 50))
  dense = np.asarray(sequence_dropout(x, key(3), 0.4, 2, 1))
  r, t = np.meshgrid(np.arange(4), np.arange(9), indexing="ij")
  rows = jax.jit(lambda x, r, t: rows_sequence_dropout(x, key(3), 0.4, r + 1, t + 2))(
      x.reshape(-1, 50), jnp.asarray(r.ravel()), jnp.asarray(t.ravel()))
  np.testing.assert_array_equal(np.asarray(rows).reshape(4, 9, 50), dense)


@pytest.mark.parametrize("chunks", [1, 3, 8])
@pytest.mark.parametrize("valid", ["all", "none", "some", "first_chunk"])
def test_map_valid_rows_is_the_dense_map_masked(chunks, valid):
  """map_valid_rows: fn's rows where valid, zeros elsewhere, a tuple of outputs and integer
  operands included, with the dense map's gradients for the constants and the inputs; the
  chunks after the last valid row are not computed."""
  n = 29
  w = rand(1, (6, 4))
  x = rand(2, (n, 6))
  ids = jnp.arange(n, dtype=jnp.int32) % 5
  v = {"all": np.ones(n, bool), "none": np.zeros(n, bool),
       "some": np.random.default_rng(3).random(n) < 0.4, "first_chunk": np.arange(n) < 2}[valid]
  v = jnp.asarray(v)
  calls = []

  def fn(w, x, ids):
    jax.debug.callback(lambda: calls.append(1))
    y = jnp.tanh(x @ w)
    return y * ids[:, None], jnp.sum(y, -1)

  def dense(w, x):
    y, s = fn(w, x, ids)
    return jnp.where(v[:, None], y, 0.0), jnp.where(v, s, 0.0)

  packed = lambda w, x: map_valid_rows(functools.partial(fn, w), v, (x, ids), chunks)
  loss = lambda f: lambda w, x: jnp.sum(jnp.sin(f(w, x)[0])) + jnp.sum(f(w, x)[1] ** 2)
  out = jax.jit(packed)(w, x)
  jax.effects_barrier()
  size = -(-n // chunks)
  assert len(calls) == -(-int(v.sum()) // size)  # the chunks that hold a valid row, only
  for a, b in zip(out, dense(w, x), strict=True):
    close(a, b)
  for a, b in zip(jax.jit(jax.grad(loss(packed), (0, 1)))(w, x),
                  jax.grad(loss(dense), (0, 1))(w, x), strict=True):
    close(a, b, 1e-4)  # sums over the rows in another order


def test_argmax_is_jnp_argmax_ties_and_masks_included():
  x = jax.random.randint(jax.random.key(0), (64, 37), 0, 5).astype(jnp.float32)  # many ties
  x = jnp.where(jax.random.bernoulli(jax.random.key(1), 0.3, x.shape), -jnp.inf, x)
  np.testing.assert_array_equal(jax.jit(argmax)(x), jnp.argmax(x, axis=-1))
  np.testing.assert_array_equal(argmax(jnp.zeros((2, 3, 4))), jnp.zeros((2, 3), jnp.int32))


def test_categorical_samples_the_softmax():
  """layers.categorical: frequencies of softmax(logits), never a -inf entry, a function of the
  key (10,000 draws per row: 5 standard deviations of 0.005)."""
  logits = jnp.log(jnp.array([[0.1, 0.2, 0.7, 0.0], [0.25, 0.0, 0.25, 0.5]]))
  draws = np.asarray(jax.jit(jax.vmap(lambda k: categorical(k, logits)))(
      jax.random.split(key(0), 10_000)))
  for row in range(2):
    freq = np.bincount(draws[:, row], minlength=4) / len(draws)
    np.testing.assert_allclose(freq, np.exp(np.asarray(logits[row])), atol=0.025)
  assert not np.any(draws[:, 0] == 3) and not np.any(draws[:, 1] == 1)
  again = np.asarray(jax.jit(lambda k: categorical(k, logits))(key(0)))
  np.testing.assert_array_equal(again, np.asarray(jax.jit(lambda k: categorical(k, logits))(key(0))))


def test_gumbel_noise_is_finite_at_the_extreme_bits():
  """The largest 24-bit value once rounded to u = 1 (infinite noise, NaN on a masked entry, an
  index past the axis: a NaN APS loss in a low-resource run); every uint32 maps into (0, 1)."""
  bits = jnp.array([0, 255, 2**31, 2**32 - 257, 2**32 - 256, 2**32 - 1], jnp.uint32)
  u = np.asarray(open_uniform(bits))
  assert (u > 0).all() and (u < 1).all()
  noise = -np.log(-np.log(u))
  assert np.isfinite(noise).all()
  logits = np.array([-np.inf, 0.0])  # the masked entry plus the largest noise stays -inf
  assert np.isneginf(logits[0] + noise.max()) and np.argmax(logits + noise.max()) == 1


def test_soft_dot_attention_hand_checked():
  att = SoftDotAttention(tilde=True)
  q = jnp.array([[1.0, 0.0], [0.0, 2.0]])  # (B=2, Q=2)
  ctx = jnp.array([[[1.0, 0.0], [0.0, 1.0], [2.0, 0.0]]] * 2)  # (2, 3, 2)
  mask = jnp.array([[True, True, False], [False, False, False]])
  params = {"params": {"w_in": {"kernel": jnp.eye(2)},
                       "w_out": {"kernel": jnp.concatenate([jnp.eye(2), jnp.zeros((2, 2))])}}}
  assert (jax.tree.map(jnp.shape, params) ==
          jax.tree.map(jnp.shape, jax.eval_shape(att.init, jax.random.key(0), q, ctx, mask)))
  out = jax.jit(att.apply)(params, q, ctx, mask)
  close(out.scores, [[1.0, 0.0, 2.0], [0.0, 2.0, 0.0]])  # raw, unmasked
  e = np.exp([1.0, 0.0])
  close(out.weights[0], [e[0] / e.sum(), e[1] / e.sum(), 0.0])
  close(out.context[0], [e[0] / e.sum(), e[1] / e.sum()])
  close(out.h_tilde[0], np.tanh(out.context[0]))  # W_out picks the context half
  # A fully masked row is finite: zero weights, zero context, finite gradients.
  close(out.weights[1], np.zeros(3))
  close(out.context[1], np.zeros(2))
  grad = jax.jit(jax.grad(lambda c: att.apply(params, q, c, mask).context.sum()))(ctx)
  assert np.all(np.isfinite(np.asarray(grad)))


def test_stored_angle_blocks_compute_what_envdrops_tiled_ones_do():
  """Layers reading 4-value angle blocks (at stored offsets) hold EnvDrop's parameters for the
  128-dim tiled blocks, initialised alike, and compute what those parameters compute on them."""
  angles = (5, 15)  # two blocks: [5 visual, angles, 6 other, angles, 2 other]
  x = rand(0, (3, 5 + ANGLE_DIM + 6 + ANGLE_DIM + 2))
  xt = tile_angles(x, angles)
  assert xt.shape == (3, 5 + 128 + 6 + 128 + 2)
  np.testing.assert_array_equal(xt[:, 5:133], jnp.tile(x[:, 5:9], 32))
  q, keys = rand(1, (3, 8)), rand(2, (3, 9, 5 + ANGLE_DIM))
  state, mask = LSTMState(rand(3, (3, 6)), rand(4, (3, 6))), jnp.array([True, False, True])
  xs, xs_mask = rand(5, (3, 4, x.shape[-1])), jnp.arange(4)[None] < jnp.array([[4], [2], [1]])
  ctx = rand(6, (3, 9, 5 + ANGLE_DIM))

  def pairs(key):  # (stored-layout module's params, EnvDrop-layout module's params, outputs)
    out = {}
    p = Dense(7, angles_in=angles).init(key, x)
    out["dense"] = (p, nn.Dense(7).init(key, xt),
                    Dense(7, angles_in=angles).apply(p, x), nn.Dense(7).apply(p, xt))
    # Stored angle blocks in the output: a dot product with stored keys is the tiled one.
    w, wt = Dense(5 + ANGLE_DIM, angles_out=(5,), use_bias=False), nn.Dense(133, use_bias=False)
    p = w.init(key, q)
    out["dense_out"] = (p, wt.init(key, q), jnp.einsum("bnc,bc->bn", keys, w.apply(p, q)),
                        jnp.einsum("bnc,bc->bn", tile_angles(keys, (5,)), wt.apply(p, q)))
    p = LSTM(6, angles).init(key, state, x, mask)
    out["lstm_step"] = (p, LSTM(6).init(key, state, xt, mask), LSTM(6, angles).apply(p, state, x, mask),
                        LSTM(6).apply(p, state, xt, mask))
    p = SeqEncoder(6, True, angles).init(key, xs, xs_mask)
    out["encoder"] = (p, SeqEncoder(6, True).init(key, tile_angles(xs, angles), xs_mask),
                      SeqEncoder(6, True, angles).apply(p, xs, xs_mask),
                      SeqEncoder(6, True).apply(p, tile_angles(xs, angles), xs_mask))
    for key_dim in (None, 4):
      att, att_t = SoftDotAttention(key_dim, True, (5,)), SoftDotAttention(key_dim, True)
      p = att.init(key, q, ctx)
      got, want = att.apply(p, q, ctx), att_t.apply(p, q, tile_angles(ctx, (5,)))
      out[f"attention_{key_dim}"] = (p, att_t.init(key, q, tile_angles(ctx, (5,))),
                                     (got.scores, got.h_tilde, tile_angles(got.context, (5,))),
                                     (want.scores, want.h_tilde, want.context))
    return out

  for name, (p, p_tiled, got, want) in jax.jit(pairs)(jax.random.key(0)).items():
    jax.tree.map(np.testing.assert_array_equal, p, p_tiled)  # names, shapes, initial values
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
      close(a, b)


def test_views_read_in_two_parts_compute_what_envdrops_tiled_layers_do():
  """From SPLIT_VIEWS_FROM visual dims, Dense and SoftDotAttention read a view feature as its
  visual and angle parts (two products, no concatenation): still EnvDrop's function."""
  F = SPLIT_VIEWS_FROM
  q, ctx = rand(1, (3, 8)), rand(2, (3, 9, F + ANGLE_DIM))
  tiled = tile_angles(ctx, (F,))

  def pairs(key):
    p = Dense(7, angles_in=(F,)).init(key, ctx)
    out = {"dense": (Dense(7, angles_in=(F,)).apply(p, ctx), nn.Dense(7).apply(p, tiled))}
    for key_dim in (None, 4):
      att, att_t = SoftDotAttention(key_dim, True, (F,)), SoftDotAttention(key_dim, True)
      p = att.init(key, q, ctx)
      got, want = att.apply(p, q, ctx), att_t.apply(p, q, tiled)
      out[f"attention_{key_dim}"] = ((got.scores, got.h_tilde, tile_angles(got.context, (F,))),
                                     (want.scores, want.h_tilde, want.context))
    return out

  for name, (got, want) in jax.jit(pairs)(jax.random.key(0)).items():
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
      close(a, b, tol=1e-4)


def test_masked_helpers():
  x = jnp.array([[1, 2, 3, 0], [4, 5, 0, 0]])
  m = x != 0
  np.testing.assert_array_equal(reverse_valid(x, m), [[3, 2, 1, 0], [5, 4, 0, 0]])
  h = jnp.array([[[1.0], [-5.0], [9.0]], [[-3.0], [-2.0], [7.0]]])
  hm = jnp.array([[True, True, False], [True, True, False]])
  close(masked_max(h, hm), [[1.0], [-2.0]])
  assert np.all(np.isfinite(np.asarray(masked_softmax(jnp.zeros((2, 3)), jnp.zeros((2, 3), bool)))))


# --------------------------------------------------------------------------------------------------
# followers

KINDS = ["envdrop", "sf", "seq2seq"]


def follower(kind, feat_dim=5, cfg=CFG):
  f = make_follower(kind, cfg, feat_dim)
  return f, params_of(make_follower(kind, CFG, feat_dim))  # dropout rates do not change the tree


def encode(f, params, toks, tm, rng=None, train=False):
  return jitted(f, "encode")(params, toks, tm, rng, train)


def step(f, params, state, obs, ctx, cm, rng=None, train=False, env_mask=None):
  return jitted(f, "step")(params, state, obs, ctx, cm, rng, train, env_mask)


@pytest.mark.parametrize("feat_dim", [0, 5])
@pytest.mark.parametrize("kind", KINDS)
def test_follower_shapes_and_masks(kind, feat_dim):
  f, params = follower(kind, feat_dim)
  toks, tm = tokens_padded(8)
  ctx, ctx_mask, state = encode(f, params, toks, tm)
  assert ctx.shape == (B, 8, CFG.hidden) and ctx_mask.shape == (B, 8)
  assert state.act_feat.shape == (B, feat_dim + ANGLE_DIM)
  obs = obs_for(kind, feat_dim)
  new, logits, value = step(f, params, state, obs, ctx, ctx_mask)
  assert value.shape == (B,) and np.all(np.isfinite(np.asarray(value)))
  assert jax.tree.map(jnp.shape, new) == jax.tree.map(jnp.shape, state)
  if kind == "seq2seq":
    assert logits.shape == (B, NUM_LOW_ACTIONS) and np.all(np.isfinite(np.asarray(logits)))
    return
  assert logits.shape == (B, K1)
  m = np.asarray(obs.cand_mask)
  lg = np.asarray(logits)
  assert np.all(lg[~m] == -np.inf) and np.all(np.isfinite(lg[m]))
  probs = np.asarray(jax.nn.softmax(logits, axis=-1))
  assert np.all(probs[~m] == 0.0) and np.allclose(probs.sum(-1), 1.0)


@pytest.mark.parametrize("feat_dim", [5, SPLIT_VIEWS_FROM])
@pytest.mark.parametrize("kind", KINDS)
def test_prepared_weights_change_no_step_output_or_gradient(kind, feat_dim):
  """A loop's steps read the weights `prepare` computed once (gates concatenated, angle rows
  folded); the step's outputs and every parameter's gradient are those of the plain step."""
  f, params = follower(kind, feat_dim)
  toks, tm = tokens_padded(8)
  obs = obs_for(kind, feat_dim)

  def run(p, prep):
    ctx, cm, st = f.encode(p, toks, tm)
    st, logits, value = f.step(f.prepare(p) if prep else p, st, obs, ctx, cm, key(1), True)
    return jnp.sum(jnp.where(jnp.isfinite(logits), logits, 0.0)) + value.sum() + st.lstm.h.sum()

  both = jax.jit(lambda p: [jax.value_and_grad(run)(p, prep) for prep in (False, True)])
  (v0, g0), (v1, g1) = both(params)
  close(v0, v1)
  jax.tree.map(close, g0, g1)  # a prepared weight's gradient reaches its parameters


@pytest.mark.parametrize("kind", ["envdrop", "sf"])  # seq2seq has the same encoder as sf
def test_follower_padding_does_not_change_encoding(kind):
  f, params = follower(kind)
  t1, m1 = tokens_padded(8)
  t2, m2 = tokens_padded(11)
  ctx1, _, s1 = encode(f, params, t1, m1)
  ctx2, _, s2 = encode(f, params, t2, m2)
  close(ctx1 * m1[..., None], ctx2[:, :8] * m2[:, :8, None])
  close(s1.lstm.h, s2.lstm.h)
  close(s1.lstm.c, s2.lstm.c)


@pytest.mark.parametrize("kind", KINDS)
def test_follower_dropout(kind):
  f, params = follower(kind)
  toks, tm = tokens_padded(8)
  obs = obs_for(kind, 5)

  def run(seed, train):
    rng = key(seed)
    ctx, cm, st = encode(f, params, toks, tm, jax.random.fold_in(rng, 0), train)
    return np.asarray(step(f, params, st, obs, ctx, cm, jax.random.fold_in(rng, 1), train)[1])

  # train=False passes no rng to flax (a Dropout that still drew would raise), so eval is rng-free.
  assert rngs_for(key(1), False) == {}
  ctx, cm, st = encode(f, params, toks, tm)
  off = np.asarray(step(f, params, st, obs, ctx, cm)[1])
  np.testing.assert_array_equal(off, np.asarray(step(f, params, st, obs, ctx, cm)[1]))
  np.testing.assert_array_equal(run(1, True), run(1, True))
  assert not np.allclose(run(1, True), run(2, True))
  assert not np.allclose(run(1, True), off)


@pytest.mark.parametrize("kind", ["envdrop", "sf"])
def test_env_mask_replaces_feature_dropout(kind):
  f0, params = follower(kind)
  toks, tm = tokens_padded(8)
  ctx, cm, st = encode(f0, params, toks, tm)  # the encoder in eval mode ignores dropout rates
  st = st._replace(act_feat=rand(5, st.act_feat.shape))
  obs = pano_obs(5)
  # Only feature dropout is on, and it is strong: any leftover would show.
  f = make_follower(kind, dataclasses.replace(CFG, dropout=0.0, feat_dropout=0.9), 5)
  k = key(3)
  ref = step(f, params, st, obs, ctx, cm)[1]
  close(step(f, params, st, obs, ctx, cm, k, True, jnp.ones((B, 5)))[1], ref)
  assert not np.allclose(np.asarray(step(f, params, st, obs, ctx, cm, k, True)[1]),
                         np.asarray(ref))
  # A zero mask is the same as zeroing the visual dims of every input.
  zero_vis = lambda x: jnp.asarray(np.asarray(x) * (np.arange(x.shape[-1]) >= 5))
  obs0 = PanoInput(zero_vis(obs.pano), zero_vis(obs.cand), obs.cand_mask, obs.heading_feat)
  st0 = st._replace(act_feat=zero_vis(st.act_feat))
  close(step(f, params, st, obs, ctx, cm, k, True, jnp.zeros((B, 5)))[1],
        step(f, params, st0, obs0, ctx, cm)[1])


def test_seq2seq_env_mask_zeroes_front_visual():
  f, params = follower("seq2seq")
  toks, tm = tokens_padded(8)
  ctx, cm, st = encode(f, params, toks, tm)
  obs = low_obs(5)
  obs0 = obs._replace(front=obs.front.at[:, :5].set(0.0))
  masked = step(f, params, st, obs, ctx, cm, None, False, jnp.zeros((B, 5)))[1]
  close(masked, step(f, params, st, obs0, ctx, cm)[1])
  assert not np.allclose(np.asarray(masked), np.asarray(step(f, params, st, obs, ctx, cm)[1]))


def test_record_action_feeds_speaker_follower():
  f, params = follower("sf")
  toks, tm = tokens_padded(8)
  ctx, cm, st = encode(f, params, toks, tm)
  obs = pano_obs(5)
  action = jnp.array([1, K1 - 1, 0])  # row 1 stops
  st2 = record_action(st, obs.cand, action)
  feat, cand = np.asarray(st2.act_feat), np.asarray(obs.cand)
  close(feat[0], cand[0, 1])
  close(feat[1], np.zeros(5 + ANGLE_DIM))
  close(feat[2], cand[2, 0])
  # The previous action is an input of the next SF step.
  l1 = step(f, params, st, obs, ctx, cm)[1]
  l2 = step(f, params, st2, obs, ctx, cm)[1]
  assert not np.allclose(np.asarray(l1[0]), np.asarray(l2[0]))


# --------------------------------------------------------------------------------------------------
# speaker


def speaker(feat_dim=5):
  s = make_speaker(CFG, feat_dim)
  return s, params_of(s)


@pytest.mark.parametrize("feat_dim", [0, 5])
def test_speaker_shapes(feat_dim):
  s, params = speaker(feat_dim)
  pano, act, rm = route(feat_dim)
  memory, mem_mask = jitted(s, "encode")(params, pano, act, rm)
  assert memory.shape == (B, 3, CFG.hidden)
  np.testing.assert_array_equal(mem_mask, rm)
  carry, logits = jitted(s, "decode_step")(params, s.init_carry(B), jnp.full((B,), BOS), memory,
                                           mem_mask)
  assert logits.shape == (B, VOCAB) and carry.h.shape == (B, CFG.hidden)
  toks, tm = tokens_padded(8)
  logp, mask = jitted(s, "teacher_force")(params, memory, mem_mask, toks, tm)
  assert logp.shape == (B, 7)
  np.testing.assert_array_equal(mask, tm[:, 1:])
  assert np.all(np.asarray(logp) <= 0) and np.all(np.asarray(logp)[~np.asarray(mask)] == 0)


def test_speaker_route_padding_and_dropout():
  s, params = speaker()
  enc, tf = jitted(s, "encode"), jitted(s, "teacher_force")
  pano, act, rm = route(5, t=3)
  extra = 2
  pano2 = jnp.concatenate([pano, 50.0 * rand(1, (B, extra) + pano.shape[2:])], axis=1)
  act2 = jnp.concatenate([act, 50.0 * rand(2, (B, extra, act.shape[-1]))], axis=1)
  rm2 = jnp.concatenate([rm, jnp.zeros((B, extra), bool)], axis=1)
  m1, mm1 = enc(params, pano, act, rm)
  m2, mm2 = enc(params, pano2, act2, rm2)
  close(m1 * rm[..., None], m2[:, :3] * rm[..., None])
  toks, tm = tokens_padded(8)
  close(tf(params, m1, mm1, toks, tm)[0], tf(params, m2, mm2, toks, tm)[0])
  # Dropout: off is deterministic, on depends on the rng.
  close(enc(params, pano, act, rm, key(1))[0], m1)
  on = lambda seed: np.asarray(enc(params, pano, act, rm, key(seed), True)[0])
  np.testing.assert_array_equal(on(1), on(1))
  assert not np.allclose(on(1), on(2))


@pytest.mark.parametrize("drop,chunk", [("dropout", 1), ("dropout", 2), ("env_mask", 4)])
def test_speaker_reads_panoramas_by_reference_as_the_array(drop, chunk, monkeypatch):
  """Panoramas (a feature table, scene rows over some steps, a fully masked last step) read by
  the speaker's attention, `chunk` steps at a time, give the dense array's memory and
  gradients, for the parameters and for the scene, with the same dropout masks."""
  F, T = 5, 4
  monkeypatch.setattr(models.layers, "PANORAMA_CHUNK_BYTES", chunk * B * NUM_VIEWS * F * 4)
  s, params = speaker(F)
  rng = np.random.default_rng(0)
  table = jnp.asarray(rng.standard_normal((6, NUM_VIEWS, F)).astype(np.float16))
  scene = rand(3, (B, 2, NUM_VIEWS, F))
  row = jnp.asarray(rng.integers(0, 6, (B, T)), jnp.int32)
  over = jnp.array([[0, -1, 1, -1], [-1, 2, -1, -1], [5, 3, -1, -1]], jnp.int32)  # b * 2 + j
  lengths = np.array([3, 2, 1])
  mask = jnp.asarray(np.arange(T)[None] < lengths[:, None])
  angles = rand(4, (B, T, NUM_VIEWS, ANGLE_DIM))
  act = rand(5, (B, T, F + ANGLE_DIM))
  emask = (rand(6, (B, F)) > 0).astype(jnp.float32) if drop == "env_mask" else None
  pano = lambda sc: models.Panoramas(table, sc, row, over, angles, mask)
  assert models.layers._chunk(pano(scene)) == chunk

  def memory(p, sc, by_ref):
    x = pano(sc) if by_ref else pano(sc).dense()
    m, _ = s.encode(p, x, act, mask, key(7), drop == "dropout", emask)
    return m

  def loss(p, sc, by_ref):
    return jnp.sum(jnp.sin(memory(p, sc, by_ref)) * mask[..., None])

  run = jax.jit(lambda p, sc, by_ref: (memory(p, sc, by_ref),
                                       jax.grad(loss, (0, 1))(p, sc, by_ref)), static_argnums=2)
  (m_ref, g_ref), (m_arr, g_arr) = run(params, scene, True), run(params, scene, False)
  close(m_ref, m_arr)
  for a, b in zip(jax.tree.leaves(g_ref), jax.tree.leaves(g_arr), strict=True):
    close(a, b, 1e-4)
  assert float(jnp.abs(g_ref[1][0, 0]).sum()) > 0  # an override read on the route
  np.testing.assert_array_equal(g_ref[1][1, 1], 0.0)  # scene row 3: read off the route only
  np.testing.assert_array_equal(pano(scene).dense()[0, 0, :, :F], scene[0, 0])


def test_teacher_force_matches_decode_steps():
  s, params = speaker()
  pano, act, rm = route(5)
  memory, mem_mask = jitted(s, "encode")(params, pano, act, rm)
  toks, tm = tokens_padded(8)
  logp, mask = jitted(s, "teacher_force")(params, memory, mem_mask, toks, tm)
  carry = s.init_carry(B)
  for t in range(7):
    carry, logits = jitted(s, "decode_step")(params, carry, toks[:, t], memory, mem_mask)
    lp = jnp.take_along_axis(jax.nn.log_softmax(logits), toks[:, t + 1, None], axis=-1)[:, 0]
    close(jnp.where(mask[:, t], logp[:, t], 0.0), jnp.where(mask[:, t], lp, 0.0))
  # More padding on the tokens changes nothing at valid positions.
  toks2, tm2 = tokens_padded(12)
  close(logp, jitted(s, "teacher_force")(params, memory, mem_mask, toks2, tm2)[0][:, :7])


LMAX = 12


def test_score_is_the_sampling_policys_log_probability():
  """Speaker.score teacher-forces a training-mode sample with decode's rng: the same per-token
  log-probabilities (the same dropout at every position, the banned tokens renormalised), so the
  same gradient as differentiating the decoding loop; with another rng's dropout they differ."""
  s, params = speaker()
  pano, act, rm = route(5)

  def run(p, seed, score_seed):
    mem, mm = s.encode(p, pano, act, rm, key(1), True)
    dec = s.sample(p, mem, mm, key(seed), LMAX, train=True)
    return dec, s.score(p, mem, mm, dec, key(score_seed), True)

  dec, score = jax.jit(run, static_argnums=(1, 2))(params, 7, 7)
  assert np.asarray(dec.mask).sum() > B  # several words per row
  close(score, dec.logp)
  grad = lambda f: jax.jit(jax.grad(f))(params)
  g_loop = grad(lambda p: jnp.sum(run(p, 7, 7)[0].logp))
  g_score = grad(lambda p: jnp.sum(run(p, 7, 7)[1]))
  for a, b in zip(jax.tree.leaves(g_loop), jax.tree.leaves(g_score)):
    close(b, a, tol=1e-4 * max(1.0, float(np.abs(np.asarray(a)).max())))
  _, other = jax.jit(run, static_argnums=(1, 2))(params, 7, 8)
  assert not np.allclose(np.asarray(other), np.asarray(dec.logp), atol=1e-3)

  # Decoded as rows 2.. of a teacher-forced batch that scores two ground-truth instructions first
  # (terms.make_loss's single pass): the same log-probs there.
  def merged(p):
    mem, mm = s.encode(p, pano, act, rm, key(1), True)
    dec = s.sample(p, mem, mm, key(7), LMAX, train=True, first_row=2)
    toks, tm = tokens_padded(LMAX)
    lp, _ = s.teacher_force(p, jnp.concatenate([mem[:2], mem]), jnp.concatenate([mm[:2], mm]),
                            jnp.concatenate([toks[:2], dec.tokens]),
                            jnp.concatenate([tm[:2], dec.tok_mask]), key(7), True,
                            decoding_policy=jnp.arange(2 + B) >= 2)
    return dec, jnp.where(dec.mask, lp[2:], 0.0)
  dec2, score2 = jax.jit(merged)(params)
  assert not np.array_equal(np.asarray(dec2.tokens), np.asarray(dec.tokens))  # other dropout
  close(score2, dec2.logp)


def test_sample_stops_after_eos():
  s, params = speaker()
  params = jax.tree.map(lambda x: x, params)  # a copy: the cached tree stays untouched
  bias = params["params"]["proj"]["bias"]
  params["params"]["proj"]["bias"] = bias.at[EOS].add(2.0)  # make EOS likely, so rows end early
  pano, act, rm = route(5)
  memory, mem_mask = jitted(s, "encode")(params, pano, act, rm)
  sample = jitted(s, "sample", ("max_len", "train"))
  out = sample(params, memory, mem_mask, jax.random.key(7), LMAX)
  toks, tm = np.asarray(out.tokens), np.asarray(out.tok_mask)
  assert toks.shape == (B, LMAX) and out.logp.shape == (B, LMAX - 1)
  assert np.all(toks[:, 0] == BOS) and not np.any(np.isin(toks[:, 1:], [UNK, BOS]))
  np.testing.assert_array_equal(tm, toks != PAD)
  np.testing.assert_array_equal(out.mask, tm[:, 1:])
  ended_early = 0
  for row in range(B):
    eos = np.flatnonzero(toks[row] == EOS)
    if eos.size:
      first = eos[0]
      ended_early += first < LMAX - 1
      assert np.all(toks[row, first + 1:] == PAD) and not np.any(tm[row, first + 1:])
      assert np.all(tm[row, :first + 1])
  assert ended_early > 0
  logp, ent, m = np.asarray(out.logp), np.asarray(out.entropy), np.asarray(out.mask)
  assert np.all(logp[~m] == 0) and np.all(ent[~m] == 0)
  assert np.all(logp[m] < 0) and np.all(ent[m] > 0)
  # The returned log-probs are those of the decoding policy (UNK, PAD, BOS banned).
  carry = s.init_carry(B)
  for t in range(LMAX - 1):
    carry, logits = jitted(s, "decode_step")(params, carry, out.tokens[:, t], memory, mem_mask)
    logits = logits.at[:, jnp.array([PAD, UNK, BOS])].set(-jnp.inf)
    lp = jnp.take_along_axis(jax.nn.log_softmax(logits), out.tokens[:, t + 1, None], axis=-1)[:, 0]
    close(jnp.where(m[:, t], lp, 0.0), logp[:, t], tol=1e-4)
  # Same key, same words; another key, other words.
  again = sample(params, memory, mem_mask, jax.random.key(7), LMAX).tokens
  other = sample(params, memory, mem_mask, jax.random.key(8), LMAX).tokens
  np.testing.assert_array_equal(again, toks)
  assert not np.array_equal(np.asarray(other), toks)


def test_greedy_takes_the_argmax():
  s, params = speaker()
  pano, act, rm = route(5)
  memory, mem_mask = jitted(s, "encode")(params, pano, act, rm)
  g = jitted(s, "greedy", ("max_len", "train"))(params, memory, mem_mask, LMAX)
  carry = s.init_carry(B)
  for t in range(3):
    carry, logits = jitted(s, "decode_step")(params, carry, g.tokens[:, t], memory, mem_mask)
    best = jnp.argmax(logits.at[:, jnp.array([PAD, UNK, BOS])].set(-jnp.inf), axis=-1)
    np.testing.assert_array_equal(np.where(g.mask[:, t], g.tokens[:, t + 1], 0),
                                  np.where(g.mask[:, t], best, 0))


# --------------------------------------------------------------------------------------------------
# creator and discriminator


def create(c, params, pano, act, rm, ref, toks, tm, rng=None, train=False):
  return jitted(c, "create")(params, pano, act, rm, ref, toks, tm, rng, train)


@pytest.mark.parametrize("feat_dim", [0, 5])
def test_creator_shapes_and_lambda(feat_dim):
  c = make_creator(CFG, feat_dim)
  pano, act, rm = route(feat_dim)
  toks, tm = tokens_padded(8)
  cf, lam = create(c, params_of(c), pano, act, rm, rand(99, pano.shape), toks, tm)
  assert cf.shape == pano.shape and lam.shape == (B, 3, NUM_VIEWS)
  lam = np.asarray(lam)
  assert np.all(lam > 0) and np.all(lam < 1)
  np.testing.assert_array_equal(cf[..., feat_dim:], pano[..., feat_dim:])  # angle dims kept
  if feat_dim == 0:
    np.testing.assert_array_equal(cf, pano)
  else:
    assert not np.allclose(np.asarray(cf), np.asarray(pano))


def test_real_init():
  # The real initialisers: a parameter tree like the one the tests use, and λ starting unsaturated.
  c = make_creator(CFG, 5)
  params = jax.jit(c.init)(jax.random.key(0))
  assert jax.tree.map(jnp.shape, params) == jax.tree.map(jnp.shape, params_of(c))
  pano, act, rm = route(5)
  pano = jnp.abs(pano)  # ResNet-like: non-negative
  toks, tm = tokens_padded(8)
  _, lam = create(c, params, pano, act, rm, pano, toks, tm)
  assert 0.2 < float(lam.min()) and float(lam.max()) < 0.8


@pytest.mark.parametrize("logit", ["centred", "paper", "words"])
def test_lambda_logit_w3_ignores_a_push_on_every_view(logit):
  # The task losses on Ē and L_ℓ2 push every λ of a panorama the same way. With the centred logit
  # only its bias answers such a push; with Eq. 11's literal logit all of W3 does (and saturates).
  c = make_creator(CFG, 5, lambda_logit=logit)
  params = params_of(c)
  zero = lambda w: {"kernel": jnp.zeros_like(params["params"][w]["kernel"])}
  params = {"params": {**params["params"], "w3": zero("w3"),
                       **({"w4": zero("w4")} if logit == "words" else {})}}
  pano, act, rm = route(5)
  pano = jnp.abs(pano)  # ResNet-like: non-negative, so every view shares a mean direction
  toks, tm = tokens_padded(8)
  mean_lam = lambda p: jnp.mean(c.create(p, pano, act, rm, pano, toks, tm)[1])
  g = jax.jit(jax.grad(mean_lam))(params)["params"]
  g_w3 = float(jnp.abs(g["w3"]["kernel"]).max())
  if logit != "paper":
    assert g_w3 < 1e-6 and abs(float(g["lam_bias"])) > 0.1  # d mean σ(b) / db ≈ 0.25
    if logit == "words":
      assert float(jnp.abs(g["w4"]["kernel"]).max()) < 1e-6
  else:
    assert "lam_bias" not in g and g_w3 > 1e-3


def test_words_logit_is_each_views_best_word_match():
  # "words": λ_k = σ(b + u^T W3 c_k + m_k - mean_j m_j), m_k = max_l x_l^T W4 c_k, c_k the view
  # centred in its panorama, the max over the instruction's words only (padding never matches).
  c = make_creator(CFG, 5, lambda_logit="words")
  params = params_of(c)
  params = {"params": {**params["params"], "w3": {"kernel": jnp.zeros_like(
      params["params"]["w3"]["kernel"])}, "lam_bias": jnp.float32(0.3)}}
  pano, act, rm = route(5)
  toks, tm = tokens_padded(8)
  _, lam = create(c, params, pano, act, rm, pano, toks, tm)
  ctx = c.module.apply(params, toks, tm, True, method=lambda m, t, k, d: m.text(t, k, d)[0])
  w4 = np.asarray(params["params"]["w4"]["kernel"])
  vis = np.asarray(pano)[..., :5]
  cen = vis - vis.mean(axis=2, keepdims=True)
  match = np.einsum("btkf,blf->btkl", cen, np.asarray(ctx) @ w4)
  match = np.where(np.asarray(tm)[:, None, None, :], match, -np.inf).max(-1)
  match -= match.mean(axis=2, keepdims=True)
  close(lam, 1 / (1 + np.exp(-(0.3 + match))))
  _, lam_long = create(c, params, pano, act, rm, pano, *tokens_padded(12))
  close(lam, lam_long)
  # The same push on every view's logit moves b alone, whatever W4 is (a max over words is not
  # zero-mean over the views; its centring makes it so).
  logits = lambda p: c.module.apply(p, pano, act, rm, toks, tm, method=lambda m, v, a, r, t, k: (
      m.lambda_logits(v, *m.descriptor(v, a, r, t, k), k)))
  g = jax.grad(lambda p: jnp.mean(logits(p)))(params)["params"]
  assert float(jnp.abs(g["w4"]["kernel"]).max()) < 1e-6 and abs(float(g["lam_bias"]) - 1) < 1e-5


def test_mix_formula():
  f = 5
  pano, _, _ = route(f)
  ref = rand(3, pano.shape)
  ones = jnp.ones(pano.shape[:3])
  close(mix(pano, ref, ones, f), pano)  # λ = 1 keeps the scene
  cf0 = np.asarray(mix(pano, ref, jnp.zeros_like(ones), f))  # λ = 0 gives g_k
  v, vr = np.asarray(pano)[1, 0, 7, :f], np.asarray(ref)[1, 0, :, :f]
  q = np.exp(vr @ v - (vr @ v).max())
  close(cf0[1, 0, 7, :f], (q / q.sum()) @ vr)
  close(mix(pano, None, 0.3 * ones, f)[..., :f], 0.3 * pano[..., :f])
  # "norm": the convex mix's direction, at the interpolated norm; λ = 1 and λ = 0 as before.
  lam = jnp.asarray(np.random.default_rng(4).uniform(size=ones.shape).astype(np.float32))
  conv, kept = (np.asarray(mix(pano, ref, lam, f, form))[..., :f] for form in ("convex", "norm"))
  n = lambda x: np.linalg.norm(x, axis=-1)
  want = np.asarray(lam) * n(np.asarray(pano)[..., :f]) + (1 - np.asarray(lam)) * n(cf0[..., :f])
  close(n(kept), want)
  close(kept / n(kept)[..., None], conv / n(conv)[..., None])
  close(mix(pano, ref, ones, f, "norm"), pano)
  close(mix(pano, ref, jnp.zeros_like(ones), f, "norm"), cf0)
  close(mix(pano, None, 0.3 * ones, f, "norm"), mix(pano, None, 0.3 * ones, f))  # no g: as convex


def test_creator_reference_use():
  pano, act, rm = route(5)
  toks, tm = tokens_padded(8)
  ref1, ref2 = rand(1, pano.shape), rand(2, pano.shape)
  c = make_creator(CFG, 5)
  p = params_of(c)
  a1, _ = create(c, p, pano, act, rm, ref1, toks, tm)
  a2, _ = create(c, p, pano, act, rm, ref2, toks, tm)
  assert not np.allclose(np.asarray(a1), np.asarray(a2))
  c0 = make_creator(CFG, 5, use_reference=False)
  b1, lam = create(c0, p, pano, act, rm, ref1, toks, tm)
  b2, _ = create(c0, p, pano, act, rm, ref2, toks, tm)
  np.testing.assert_array_equal(b1, b2)
  close(b1[..., :5], lam[..., None] * pano[..., :5])


def test_creator_route_padding_and_dropout():
  c = make_creator(CFG, 5)
  params = params_of(c)
  pano, act, rm = route(5)
  ref = rand(4, pano.shape)
  toks, tm = tokens_padded(8)
  pad = lambda x: jnp.concatenate([x, 30.0 * rand(8, (B, 2) + x.shape[2:])], axis=1)
  rm2 = jnp.concatenate([rm, jnp.zeros((B, 2), bool)], axis=1)
  _, lam1 = create(c, params, pano, act, rm, ref, toks, tm)
  _, lam2 = create(c, params, pad(pano), pad(act), rm2, pad(ref), toks, tm)
  close(lam1, lam2[:, :3])
  run = lambda seed, train: np.asarray(
      create(c, params, pano, act, rm, ref, toks, tm, key(seed), train)[1])
  close(run(1, False), run(2, False))
  np.testing.assert_array_equal(run(1, True), run(1, True))
  assert not np.allclose(run(1, True), run(2, True))


def test_rebuild_action_zero_at_stop():
  f = 5
  pano, act, rm = route(f)
  cf = rand(5, pano.shape)
  act_view = jnp.array([[4, 30, -1], [12, -1, 35], [-1, 0, 0]], jnp.int32)
  out = np.asarray(jax.jit(rebuild_action, static_argnums=3)(cf, act, act_view, f))
  cf, act = np.asarray(cf), np.asarray(act)
  close(out[0, 0, :f], cf[0, 0, 4, :f])
  close(out[0, 1, :f], cf[0, 1, 30, :f])
  close(out[1, 0, :f], cf[1, 0, 12, :f])
  close(out[0, 0, f:], act[0, 0, f:])
  # STOP steps (zero act) stay zero whatever act_view holds (REFERENCE A6 item 4 bug not repeated).
  for b, t in [(0, 2), (1, 1), (2, 0)]:
    assert np.all(np.asarray(out[b, t]) == 0.0)


@pytest.mark.parametrize("feat_dim", [0, 5])
def test_discriminator_reads_only_action_geometry(feat_dim):
  d = make_discriminator(CFG, feat_dim)
  params = params_of(d)
  pano, act, rm = route(feat_dim)
  toks, tm = tokens_padded(8)

  def prob_sum(a, p):
    prob = d(params, p, a, rm, toks, tm)
    return prob.sum(), prob

  (g_act, g_pano), prob = jax.jit(jax.grad(prob_sum, argnums=(0, 1), has_aux=True))(act, pano)
  prob, g_act, g_pano = np.asarray(prob), np.asarray(g_act), np.asarray(g_pano)
  assert prob.shape == (B,) and np.all((prob > 0) & (prob < 1))
  assert np.all(g_act[..., :feat_dim] == 0.0)
  assert np.abs(g_act[..., feat_dim:]).max() > 0
  assert np.abs(g_pano).max() > 0



def test_discriminator_scores_routes_against_one_encoding_as_logits_does():
  # terms.creator encodes the instruction once for the real and counterfactual routes: the same
  # logits as one `logits` call per route, dropout included, and the same gradients.
  d = make_discriminator(CFG, 5)
  params = params_of(d)
  (pano, act, rm), (pano2, act2, _) = route(5), route(5, seed=20)
  toks, tm = tokens_padded(8)
  rng = jax.random.key(3)

  def apart(p):
    return (d.logits(p, pano, act, rm, toks, tm, rng, True),
            d.logits(p, pano2, act2, rm, toks, tm, rng, True))

  def shared(p):
    text = d.instruction(p, toks, tm, rng, True)
    return (d.route_logits(p, pano, act, rm, text, rng, True),
            d.route_logits(p, pano2, act2, rm, text, rng, True))

  loss = lambda f: lambda p: (lambda a, b: (a.sum() + 2.0 * b.sum(), (a, b)))(*f(p))
  (g_apart, v_apart), (g_shared, v_shared) = jax.jit(lambda p: (
      jax.grad(loss(apart), has_aux=True)(p), jax.grad(loss(shared), has_aux=True)(p)))(params)
  for a, b in zip(v_apart, v_shared):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert not np.allclose(np.asarray(v_apart[0]), np.asarray(d.logits(params, pano, act, rm, toks,
                                                                     tm, rng, False)))  # dropout on
  jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6),
               g_apart, g_shared)

# --- the speaker of the tiny world: decoding limits and early exit ---------------------------

@pytest.mark.slow  # the speaker of the tiny world compiles under grad
def test_decode_early_exit_changes_nothing(placed_world):
  ds, _, _ = placed_world
  cfg = config.make_config("sf_base", "smoke")
  spk = train.make_agents(cfg, len(ds.vocab), ds.feature_dim).speaker
  params = spk.init(jax.random.key(0))
  # EOS made likely, so that every row ends well before the limit and the skip is taken.
  bias = params["params"]["proj"]["bias"]
  params["params"]["proj"]["bias"] = bias.at[EOS].add(4.0)
  D = ds.feature_dim + ANGLE_DIM
  pano = jax.random.normal(jax.random.key(1), (3, 4, 36, D))
  act = jax.random.normal(jax.random.key(2), (3, 4, D))
  mask = jnp.arange(4)[None] < jnp.array([[4], [2], [3]])

  def run(params, early_exit):
    mem, mm = spk.encode(params, pano, act, mask, jax.random.key(3), True)
    dec = spk.decode(params, mem, mm, jax.random.key(4), 60, greedy=False, train=True,
                     early_exit=early_exit)
    return jnp.sum(dec.logp), dec

  grad = jax.jit(jax.grad(run, has_aux=True), static_argnums=1,
                 compiler_options=users_compile())
  (g_skip, d_skip), (g_full, d_full) = grad(params, True), grad(params, False)
  assert not np.asarray(d_full.mask[:, -10:]).any()  # every row ended 10 steps before the limit
  bitwise(d_skip, d_full)
  bitwise(g_skip, g_full)


@pytest.mark.slow
def test_a_sampled_instruction_can_be_as_long_as_the_longest_training_one(placed_world):
  """The decoding limit is the instruction arrays' width: every training instruction of the
  world fits (R2R's: test_data), and a speaker that never emits EOS fills it."""
  ds, _, _ = placed_world
  tokens = ds.splits["train"].tokens
  limit = models.decode_limit(tokens)
  assert limit >= int((tokens != PAD).sum(1).max())
  cfg = config.make_config("sf_ccc", "smoke")
  spk = train.make_agents(cfg, len(ds.vocab), ds.feature_dim).speaker
  params = spk.init(jax.random.key(0))
  bias = params["params"]["proj"]["bias"]
  params["params"]["proj"]["bias"] = bias.at[EOS].add(-1e4)  # EOS never sampled
  D = ds.feature_dim + ANGLE_DIM
  pano = jax.random.normal(jax.random.key(1), (2, 4, 36, D))
  act = jax.random.normal(jax.random.key(2), (2, 4, D))
  mask = jnp.ones((2, 4), bool)
  dec = jax.jit(lambda p: spk.sample(p, *spk.encode(p, pano, act, mask, jax.random.key(3), True),
                                     jax.random.key(4), limit, train=True))(params)
  np.testing.assert_array_equal(np.asarray(dec.tok_mask.sum(1)), [limit, limit])


_POLICIES = {"nothing": jax.checkpoint_policies.nothing_saveable,
             "dots": jax.checkpoint_policies.dots_saveable,
             "everything": jax.checkpoint_policies.everything_saveable}


def _skip_loop_loss(step_fn, w, h0, xs, table):
  """A scan whose steps read closed-over weights (differentiated), an integer table and an
  integer carry, and whose steps 5..8 are skipped; one output of the step is left unused."""
  def body(carry, x):
    h, n = carry
    h = jnp.tanh(h @ w + x * table[n % 3, :1].astype(jnp.float32))
    return (h, n + 1), (h.sum(-1), jnp.log(h ** 2))  # the second: no cotangent (log 0 = -inf)

  def skipped(carry, x):
    return carry, (jnp.zeros((3,), jnp.float32), jnp.zeros((3, 6), jnp.float32))

  def step(carry, x):
    return step_fn(carry[1] < 5, body, carry, x, skipped)
  (h, n), (out, _) = jax.lax.scan(step, (h0, jnp.int32(0)), xs)
  return (h ** 2).sum() + (out ** 3).sum(), n


@pytest.mark.parametrize("policy", list(_POLICIES))
def test_remat_skip_step_has_checkpointed_skip_steps_gradients(policy):
  """layers.remat_skip_step, under each save policy, against jax.checkpoint with that policy
  around skip_step, bit for bit, and against no remat at all."""
  from cccjax.models.layers import remat_skip_step, skip_step
  k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
  w = jax.random.normal(k1, (6, 6)) * 0.5
  table = jnp.arange(12, dtype=jnp.int32).reshape(3, 4) % 5
  xs = jax.random.normal(k2, (9, 3, 6))
  h0 = jax.random.normal(k3, (3, 6))
  save = _POLICIES[policy]
  ours = functools.partial(remat_skip_step, save=save)
  checkpointed = lambda *a: jax.checkpoint(skip_step, static_argnums=(1, 4), policy=save)(*a)
  grad = lambda fn: jax.jit(
      jax.value_and_grad(lambda w, h: _skip_loop_loss(fn, w, h, xs, table), (0, 1), has_aux=True),
      compiler_options=users_compile())(w, h0)
  (v_new, n_new), g_new = grad(ours)
  (v_ref, n_ref), g_ref = grad(checkpointed)
  assert int(n_new) == int(n_ref) == 5
  bitwise((v_new, g_new), (v_ref, g_ref))
  (v_plain, _), g_plain = grad(skip_step)
  np.testing.assert_allclose(v_new, v_plain, rtol=1e-6)
  for a, b in zip(g_new, g_plain):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_remat_skip_step_keeps_what_its_policy_saves():
  """What the policy saves is a per-step output of the forward loop, not recomputed backward:
  with dots_saveable the backward loop runs no matmul of the forward (its own two only), with
  nothing_saveable it recomputes it; the weights are passed on, not stacked per step."""
  from cccjax.models.layers import remat_skip_step
  w = jnp.ones((6, 6)) * 0.1
  xs, h0, table = jnp.ones((9, 3, 6)), jnp.ones((3, 6)), jnp.zeros((3, 4), jnp.int32)

  def loops(policy):
    jaxpr = jax.make_jaxpr(jax.grad(lambda w: _skip_loop_loss(
        functools.partial(remat_skip_step, save=_POLICIES[policy]), w, h0, xs, table)[0]))(w)
    fwd, bwd = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"]
    dots = lambda e: sum(q.primitive.name == "dot_general" for q in _eqns(e.params["jaxpr"].jaxpr))
    stacked = [v.aval.shape for v in fwd.outvars[2:]]  # past the carry (h, n)
    return dots(bwd), stacked

  dots_bwd, stacked = loops("dots")
  assert dots_bwd == 2  # dh and dw
  assert (9, 3, 6) in stacked and (9, 6, 6) not in stacked  # h @ w saved, w not stacked
  dots_bwd, nothing_stacked = loops("nothing")
  assert dots_bwd == 3 and (9, 6, 6) not in nothing_stacked
  # One (steps, 3, 6) array more than with nothing saved: h @ w (the unused log output and
  # the carry have that shape too).
  assert stacked.count((9, 3, 6)) == nothing_stacked.count((9, 3, 6)) + 1


def _eqns(jaxpr):
  for e in jaxpr.eqns:
    yield e
    for sub in jax_core.jaxprs_in_params(e.params):
      yield from _eqns(sub)


def _skip_scan_loss(scan, w, u, h0, xs, table):
  """A loop (`scan(active, body, carry, xs, skipped)`) whose steps read a weight w by a product
  (as its right operand) and elementwise, a weight u by a product as its left operand, an
  integer table and an integer carry; steps 5..8 are skipped; one output is left unused, with
  an infinite partial derivative (its zero cotangent must not be multiplied by it)."""
  def body(carry, x):
    h, n = carry
    h = jnp.tanh(h @ w + x * table[n % 3, :1].astype(jnp.float32) + w[0])
    h = h + jnp.einsum("ij,bj->bi", u, h)
    return (h, n + 1), (h.sum(-1), jnp.sqrt(jnp.maximum(h, 0.0)))

  def skipped(carry, x):
    return carry, (jnp.zeros((3,), jnp.float32), jnp.zeros((3, 16), jnp.float32))

  (h, n), (out, _) = scan(lambda carry, x: carry[1] < 5, body, (h0, jnp.int32(0)), xs, skipped)
  return (h ** 2).sum() + (out ** 3).sum(), n


def _remat_skip_scan(active, body, carry, xs, skipped):
  from cccjax.models.layers import remat_skip_step
  return jax.lax.scan(lambda c, x: remat_skip_step(active(c, x), body, c, x, skipped), carry, xs)


@pytest.mark.parametrize("side, dims, other, const", [
    (1, (((1,), (0,)), ((), ())), (8, 6), (6, 7)),  # x @ W, the common case
    (0, (((1,), (1,)), ((), ())), (8, 6), (7, 6)),  # W on the left, contracting its last axis
    (0, (((0,), (1,)), ((), ())), (8, 6), (6, 7)),
    (1, (((2,), (1,)), ((0,), (0,))), (2, 8, 6), (2, 6, 7)),  # per-direction kernels
    (0, (((2,), (2,)), ((0,), (0,))), (2, 8, 6), (2, 7, 6)),
    (1, (((1,), (0,)), ((), ())), (3, 8, 6), (8, 7)),  # a middle axis contracted
    (1, (((2,), (0,)), ((), ())), (4, 3, 6), (6, 5, 2)),  # two free axes on the const
])
def test_stacked_const_grad_is_the_transpose_of_the_product_over_the_steps(side, dims, other,
                                                                           const):
  """layers.stacked_const_grad (skip_scan's gradients of deferred products): the gradient w.r.t.
  the const of the product summed over a step axis, as jax.linear_transpose gives it, for each
  layout of the product (const on either side, batch axes, free axes on either operand)."""
  from cccjax.models.layers import stacked_const_grad
  params = dict(dimension_numbers=dims, precision=None, preferred_element_type=jnp.float32,
                out_sharding=None)
  k1, k2 = jax.random.split(jax.random.key(0))
  a = jax.random.normal(k1, (5,) + other)
  dot = jax_core.primitives.dot_general_p.bind
  over_steps = lambda k: jax.vmap(lambda at: dot(*((k, at) if side == 0 else (at, k)),
                                                 **params))(a)
  dy = jax.random.normal(k2, jax.eval_shape(over_steps, jnp.zeros(const)).shape)
  want = jax.linear_transpose(over_steps, jax.ShapeDtypeStruct(const, jnp.float32))(dy)[0]
  got = stacked_const_grad(side, params, a, dy)
  assert got.shape == want.shape
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_skip_scan_is_a_scan_of_remat_skip_steps_with_the_weights_gradients_after_it(monkeypatch):
  """layers.skip_scan: the values of a lax.scan of remat_skip_step bit for bit, its gradients to
  float rounding (NaN-free where an unused output has an infinite partial derivative); the
  weights' gradients are products after the loop, not in the backward loop (where the scan of
  remat_skip_step has one per weight and step), unless the step values are too large."""
  from cccjax.models import layers
  from cccjax.models.layers import skip_scan
  k1, k2, k3, k4 = jax.random.split(jax.random.key(0), 4)
  w, u = jax.random.normal(k1, (16, 16)) * 0.3, jax.random.normal(k4, (16, 16)) * 0.2
  table = jnp.arange(12, dtype=jnp.int32).reshape(3, 4) % 5
  xs, h0 = jax.random.normal(k2, (9, 3, 16)), jax.random.normal(k3, (3, 16))
  loss = lambda scan: lambda w, u, h: _skip_scan_loss(scan, w, u, h, xs, table)
  grad = lambda scan: jax.jit(jax.value_and_grad(loss(scan), (0, 1, 2), has_aux=True))(w, u, h0)
  (v_new, n_new), g_new = grad(skip_scan)
  (v_ref, n_ref), g_ref = grad(_remat_skip_scan)
  assert int(n_new) == int(n_ref) == 5
  bitwise(v_new, v_ref)
  bitwise(jax.jit(loss(skip_scan))(w, u, h0), jax.jit(loss(_remat_skip_scan))(w, u, h0))
  for a, b in zip(g_new, g_ref):
    assert np.all(np.isfinite(np.asarray(a)))
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
  # With the weights not differentiated (nothing to defer):
  only_h = lambda scan: jax.jit(jax.grad(lambda h: loss(scan)(w, u, h)[0]))(h0)
  np.testing.assert_allclose(only_h(skip_scan), only_h(_remat_skip_scan), rtol=1e-5, atol=1e-6)

  def weight_work(scan):  # (16, 16) products and adds in the backward loop, products after it
    jaxpr = jax.make_jaxpr(jax.grad(lambda w, u: loss(scan)(w, u, h0)[0], (0, 1)))(w, u)
    bwd = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"][-1]
    count = lambda es, prim: sum(e.primitive.name == prim and e.outvars[0].aval.shape == (16, 16)
                                 for e in es)
    in_loop = list(_eqns(bwd.params["jaxpr"].jaxpr))
    return (count(in_loop, "dot_general"), count(in_loop, "add_any"),
            count(jaxpr.jaxpr.eqns, "dot_general"))

  dots, adds, after = weight_work(_remat_skip_scan)
  assert (dots, after) == (2, 0) and adds >= 2  # dw and du at every step, added into the carry
  # Once, over every step; in the loop only the add of w's elementwise read (w[0]).
  assert weight_work(skip_scan) == (0, 1, 2)
  # 9 steps of (3, 16) float32 operands, taps and cotangents: 5,184 bytes per product.
  monkeypatch.setattr(layers, "DEFER_MAX_BYTES", 5183)  # now too large: left in the loop
  assert weight_work(skip_scan) == (dots, adds, after)
