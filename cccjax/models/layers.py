"""Building blocks shared by every agent: sizes, one LSTM, one soft-dot attention, a sequence encoder.

All modules are Flax Linen modules used as pure functions (`module.init` / `module.apply`). Arrays
are batch-major; the LSTMs run their steps in a `lax.scan` of their own (`LSTM.scan`, with a step
that does nothing once every row is done), the route encoders of the creator and discriminator in
an `nn.scan`: parameters are shared over time and one compile serves every sequence length.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
from typing import Callable, NamedTuple

from flax import struct
import flax.linen as nn
import jax
from jax.custom_derivatives import SymbolicZero
from jax.extend import core as jax_core
import jax.numpy as jnp

from cccjax.constants import ANGLE_DIM, ANGLE_FEAT_DIM, ANGLE_REPEATS

# --------------------------------------------------------------------------------------------------
# Sizes


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Sizes and dropout rates of all agents (REFERENCE A2-A5, B4)."""
  vocab_size: int  # including the appended BOS (R2R: 991 + 1)
  wemb: int = 256  # word embedding
  hidden: int = 512  # LSTM hidden (bi-LSTMs use hidden // 2 per direction)
  aemb: int = 64  # EnvDrop action (heading) embedding
  low_aemb: int = 32  # Seq2Seq low-level action embedding (A5)
  dot_dim: int = 256  # Speaker-Follower visual attention and eltwise scoring (A4)
  dropout: float = 0.5  # follower / creator / discriminator
  feat_dropout: float = 0.3  # on the visual dims of view features
  speaker_dropout: float = 0.6  # EnvDrop speaker (B2)

  @property
  def bos(self) -> int:
    return self.vocab_size - 1


def rngs_for(rng: jax.Array | None, train: bool) -> dict[str, jax.Array]:
  """The `rngs` argument of `apply`: dropout only draws in training."""
  if not train:
    return {}
  if rng is None:
    raise ValueError("train=True needs an rng for dropout")
  return {"dropout": rng}


def param_count(params) -> int:
  return int(sum(x.size for x in jax.tree.leaves(params)))


# --------------------------------------------------------------------------------------------------
# Weights prepared once per loop
#
# Some layers compute their product's weights from their parameters (an LSTM concatenates its
# gates' kernels, a layer reading angle blocks folds them). In a loop step that is a weight-sized
# copy per step forward, again in remat's recomputation, and a split and pad of its gradient per
# step backward: at 2048-d features a fifth of a rollout's time (docs/performance.md). `prepare`
# computes them once before the loop; the steps read them from the PREPARED collection, and their
# gradients reach the parameters through that one preparation.

PREPARED = "prepared"


def prepared(module: nn.Module, name: str, make: Callable):
  """The weights `make()` computes from `module`'s parameters: read from the PREPARED collection
  where `prepare` filled it, computed here otherwise (and stored while it is being filled)."""
  if module.has_variable(PREPARED, name):
    return module.get_variable(PREPARED, name)
  value = make()
  if not module.is_initializing() and module.is_mutable_collection(PREPARED):
    module.put_variable(PREPARED, name, value)
  return value


def prepare(module: nn.Module, variables, method, *args) -> dict:
  """`variables` with the PREPARED weights of every layer that `method(*args)` runs (any inputs
  of the right sizes: only the weights are kept, the rest is dead code under jit). For a loop
  whose steps apply `module` with these variables."""
  _, filled = module.apply(variables, *args, method=method, mutable=[PREPARED])
  return {**variables, **filled}


# --------------------------------------------------------------------------------------------------
# View features: concat(visual F dims, 4 angle values)
#
# EnvDrop repeats a view's 4 angle values 32 times (REFERENCE C8). Arrays here carry them once;
# a layer reading them keeps EnvDrop's parameter shape (one row per copy, the same initialisation)
# and sums each value's 32 rows before its product: the same function, without materialising,
# concatenating and multiplying the copies at every rollout step (docs/performance.md).

_EXTRA = ANGLE_FEAT_DIM - ANGLE_DIM  # nominal minus stored size of one angle block


def check_view_dim(x: jax.Array, feat_dim: int, what: str) -> None:
  if x.shape[-1] != feat_dim + ANGLE_DIM:
    raise ValueError(f"{what}: last dim {x.shape[-1]}, expected feat_dim + {ANGLE_DIM} ="
                     f" {feat_dim + ANGLE_DIM} (visual dims, then the 4 angle values)")


def nominal_size(n: int, angles: tuple[int, ...]) -> int:
  """The size of an axis of n stored entries with angle blocks at `angles` once each block is
  tiled to EnvDrop's 128 dims."""
  return n + _EXTRA * len(angles)


def fold_angles(w: jax.Array, angles: tuple[int, ...], axis: int = 0) -> jax.Array:
  """w with its `axis` in EnvDrop's tiled layout (angle blocks of 128) reduced to the stored one:
  each block's 32 copies of each of its 4 entries summed. `angles`: the blocks' stored offsets,
  ascending. x_stored . fold_angles(W) == tile_angles(x_stored) . W."""
  if not angles:
    return w
  axis = axis % w.ndim
  # Sliced and summed along `axis` where it lies: moving it to the front made XLA lay the
  # kernel gradient out transposed, and the optimizer then read it with a stride (5 passes of
  # 7-12 ms per paper step over each (512, 2176) attention kernel; docs/performance.md).
  cut = lambda a, b: jax.lax.slice_in_dim(w, a, b, axis=axis)
  parts, prev = [], 0
  for i, c in enumerate(angles):
    p = c + _EXTRA * i  # where the block starts in the tiled layout
    block = cut(p, p + ANGLE_FEAT_DIM)
    block = block.reshape(w.shape[:axis] + (ANGLE_REPEATS, ANGLE_DIM) + w.shape[axis + 1:])
    parts += [cut(prev, p), block.sum(axis)]
    prev = p + ANGLE_FEAT_DIM
  parts.append(cut(prev, w.shape[axis]))
  return jnp.concatenate(parts, axis)


def tile_angles(x: jax.Array, angles: tuple[int, ...]) -> jax.Array:
  """The last axis of x in EnvDrop's layout: each 4-value angle block at the stored offsets
  `angles` repeated 32 times (for comparisons and for feeding EnvDrop-shaped code)."""
  parts, prev = [], 0
  for c in angles:
    parts += [x[..., prev:c], jnp.tile(x[..., c:c + ANGLE_DIM], ANGLE_REPEATS)]
    prev = c + ANGLE_DIM
  parts.append(x[..., prev:])
  return jnp.concatenate(parts, -1)


# Visual dims from which a layer reads a view feature as its visual and its angle part (a kernel
# of rows split to match, two products): the feature is then never concatenated, which copies the
# panorama at every rollout step. rcm_base paper-64 at 2048-d: 8% faster; at the cpu scale's 64
# dims the extra products cost more than the copy (10% slower); docs/performance.md.
SPLIT_VIEWS_FROM = 512


def _visual_part(size: int, angles: tuple[int, ...]) -> int | None:
  """The visual dims of an input of `size` whose only angle block is last, when split (above)."""
  F = size - ANGLE_DIM
  return F if angles == (F,) and F >= SPLIT_VIEWS_FROM else None


def rows_dot(x: jax.Array, kernel: jax.Array) -> jax.Array:
  """x (..., I) @ kernel (I, O) as one product of the (rows, I) matrix: the same floats as the
  product of x as it is, but autodiff's kernel gradient is then a plain (I, rows) x (rows, O)
  product, where for a 3-D x XLA:CPU ran it 10-60% slower (the speaker's vocabulary projection,
  64 x 79 rows, 512 -> 992: 28.5 against 23.6 ms; docs/performance.md)."""
  if x.ndim <= 2:
    return jax.lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))
  y = jax.lax.dot_general(x.reshape(-1, x.shape[-1]), kernel, (((1,), (0,)), ((), ())))
  return y.reshape(x.shape[:-1] + kernel.shape[1:])


class Dense(nn.Module):
  """nn.Dense (same parameter names, shapes and initialisers) for inputs and/or outputs that hold
  angle blocks in the stored layout: `angles_in` / `angles_out` are their stored offsets in the
  input / output. The kernel is EnvDrop's (tiled rows and columns) and is folded for the product,
  so the output equals nn.Dense's on the tiled input with the tiled output's blocks summed (which
  is what a dot product with a stored angle block needs)."""
  features: int  # stored output size
  angles_in: tuple[int, ...] = ()
  angles_out: tuple[int, ...] = ()
  use_bias: bool = True
  kernel_init: Callable = nn.initializers.lecun_normal()
  bias_init: Callable = nn.initializers.zeros_init()

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    shape = (nominal_size(x.shape[-1], self.angles_in), nominal_size(self.features, self.angles_out))
    split = _visual_part(x.shape[-1], self.angles_in)

    def folded():
      kernel = self.param("kernel", self.kernel_init, shape, jnp.float32)
      kernel = fold_angles(fold_angles(kernel, self.angles_in, 0), self.angles_out, 1)
      kernels = (kernel,) if split is None else (kernel[:split], kernel[split:])
      if not self.use_bias:
        return kernels
      bias = self.param("bias", self.bias_init, (shape[1],), jnp.float32)
      return kernels + (fold_angles(bias, self.angles_out),)

    w = prepared(self, "folded", folded) if self.angles_in or self.angles_out else folded()
    if split is None:
      y, w = rows_dot(x, w[0]), w[1:]
    else:
      y, w = rows_dot(x[..., :split], w[0]) + rows_dot(x[..., split:], w[1]), w[2:]
    return y + w[0] if self.use_bias else y


def env_drop(x: jax.Array, feat_dim: int, env_mask: jax.Array) -> jax.Array:
  """Multiplies the visual dims of x (B, ..., F+128) by a per-sample mask env_mask (B, F); the
  angle dims pass through (one fused multiply: no split and re-concatenation of x)."""
  if feat_dim == 0:
    return x
  shape = (env_mask.shape[0],) + (1,) * (x.ndim - 2) + (feat_dim,)
  pad = [(0, 0)] * (x.ndim - 1) + [(0, x.shape[-1] - feat_dim)]
  return x * jnp.pad(env_mask.reshape(shape), pad, constant_values=1.0)


def _mix32(h: jax.Array) -> jax.Array:
  # A 32-bit integer finaliser (xor-shift-multiply, the "lowbias32" constants): a bijection whose
  # output bits each depend on every input bit.
  h = h ^ (h >> 16)
  h = h * jnp.uint32(0x7FEB352D)
  h = h ^ (h >> 15)
  h = h * jnp.uint32(0x846CA68B)
  return h ^ (h >> 16)


def flat_strides(shape: tuple[int, ...]) -> tuple[int, ...]:
  """Row-major strides of `shape` (the flat index of an entry is its index dotted with them)."""
  strides, n = [], 1
  for size in reversed(shape):
    strides.insert(0, n)
    n *= size
  return tuple(strides)


def _hash_bits(key: jax.Array, shape: tuple[int, ...], start: tuple | None = None,
               strides: tuple[int, ...] | None = None) -> jax.Array:
  """uint32 bits for every entry of `shape`, a deterministic function of `key` and of the entry's
  index: index = sum over axes of (iota + start) * stride (default: the flat index of `shape`).
  The key gives two 32-bit seeds; two hash rounds, so streams of two keys never align."""
  if strides is None:
    strides = flat_strides(shape)
  index = jnp.zeros(shape, jnp.uint32)
  for axis, stride in enumerate(strides):
    pos = jax.lax.broadcasted_iota(jnp.uint32, shape, axis)
    if start is not None:
      pos = pos + jnp.asarray(start[axis]).astype(jnp.uint32)
    index = index + pos * jnp.uint32(stride)  # wraps modulo 2^32: still one hash input per entry
  return _hash_index(key, index)


def _hash_index(key: jax.Array, index: jax.Array) -> jax.Array:
  """uint32 bits for each uint32 hash input `index`, keyed by `key` (see _hash_bits)."""
  seed = jax.random.bits(key, (2,), jnp.uint32)
  return _mix32(_mix32(index ^ seed[0]) + seed[1])


def _threshold(keep: float) -> jax.Array:
  return jnp.uint32(min(int(round(keep * 2.0 ** 32)), 2 ** 32 - 1))


def keep_mask(key: jax.Array, shape: tuple[int, ...], keep: float) -> jax.Array:
  """Bool mask of `shape`, each entry True with probability `keep` (to 2^-32), a deterministic
  function of `key`: each entry hashes its flat index with two seeds drawn from the key.
  Why not jax.random.bernoulli: XLA:CPU's generators cost 3-12 ns per element (60 ms for one
  64 x 36 x 2048 mask, drawn at every rollout step); the hash is fused elementwise integer
  arithmetic (2.6 ms), and under remat it is recomputed, not stored (docs/performance.md)."""
  return _hash_bits(key, shape) < _threshold(keep)


# Position stride of sequence masks: a mask entry is a function of (row, position, feature), so the
# mask of one decoding step is the same slice of the whole sequence's mask (sequences shorter
# than this; longer ones wrap, which only repeats hash inputs 2^12 positions apart).
MAX_POSITIONS = 4096


def sequence_keep_mask(key: jax.Array, shape: tuple[int, int, int], keep: float,
                       position: jax.Array | int = 0, row: jax.Array | int = 0) -> jax.Array:
  """keep_mask for a (B, T, d) block of a sequence batch, starting at row `row` and position
  `position`: the mask of one step t, shape (B, 1, d) at position t, equals the whole sequence's
  mask[:, t:t+1], and rows r.. of a batch are rows r.. of any larger batch's mask (speaker
  decoding and the teacher-forced scoring of its samples draw the same dropout)."""
  b, t, d = shape
  rows = jax.lax.broadcasted_iota(jnp.uint32, (b, t), 0) + jnp.asarray(row).astype(jnp.uint32)
  positions = (jax.lax.broadcasted_iota(jnp.uint32, (b, t), 1)
               + jnp.asarray(position).astype(jnp.uint32))
  return _hash_index(key, _sequence_index(rows, positions, d)) < _threshold(keep)


def _sequence_index(row: jax.Array, position: jax.Array, d: int) -> jax.Array:
  """(..., d) uint32 hash inputs of the entries (row, position, 0..d-1) of a sequence batch,
  row and position (...) of the same shape: one layout for a whole batch's mask and for single
  entries of it (wraps modulo 2^32, as _hash_bits)."""
  base = row.astype(jnp.uint32) * jnp.uint32(MAX_POSITIONS) + position.astype(jnp.uint32)
  return base[..., None] * jnp.uint32(d) + jax.lax.broadcasted_iota(
      jnp.uint32, base.shape + (d,), base.ndim)


def _inverted_dropout(x: jax.Array, keep: jax.Array, rate: float) -> jax.Array:
  """Inverted dropout with a given mask: x / (1 - rate) where `keep`, zero elsewhere."""
  return jnp.where(keep, x * jnp.asarray(1.0 / (1.0 - rate), x.dtype), 0.0)


def rows_sequence_dropout(x: jax.Array, key: jax.Array, rate: float, row: jax.Array,
                          position: jax.Array) -> jax.Array:
  """`sequence_dropout` of single entries of a sequence batch: x (R, d) holds the entries at
  (row[r], position[r]), each dropped with the mask the whole (B, T, d) batch gives it there."""
  if rate == 0.0:
    return x
  index = _sequence_index(row, position, x.shape[-1])
  return _inverted_dropout(x, _hash_index(key, index) < _threshold(1.0 - rate), rate)


def argmax(x: jax.Array) -> jax.Array:
  """jnp.argmax over the last axis (the first index of the maximum) as two plain reductions, a
  max and a min over the indices where it is reached: XLA:CPU runs argmax's variadic (value,
  index) reduce 3-6 times slower (the speaker's sampling at every decoding step, README,
  Performance). Not for NaNs (a row with one gives the axis's length)."""
  iota = jax.lax.broadcasted_iota(jnp.int32, x.shape, x.ndim - 1)
  top = jnp.max(x, axis=-1, keepdims=True)
  return jnp.min(jnp.where(x == top, iota, x.shape[-1]), axis=-1)


def categorical(key: jax.Array, logits: jax.Array) -> jax.Array:
  """A sample of the last axis's softmax(logits) (entries at -inf never), as
  jax.random.categorical by the Gumbel-max trick, with keep_mask's hash bits for the noise:
  the speaker samples a (B, V) draw at every decoding step, and XLA:CPU's generator spent
  3-12 ns per element on it (docs/performance.md)."""
  return argmax(logits - jnp.log(-jnp.log(open_uniform(_hash_bits(key, logits.shape)))))


def open_uniform(bits: jax.Array) -> jax.Array:
  """float32 uniforms in the open interval (0, 1) from uint32 bits (their top 24). k + 0.5 rounds
  to 2^24 for k = 2^24 - 1, and u = 1 made the Gumbel noise infinite: a masked (-inf) entry then
  read NaN and `argmax` answered the axis length (an action or token that does not exist, once
  in about 2^24 draws); the largest value is held below 1."""
  u = ((bits >> 8).astype(jnp.float32) + 0.5) * (2.0 ** -24)
  return jnp.minimum(u, 1.0 - 2.0 ** -24)


def sequence_dropout(x: jax.Array, key: jax.Array, rate: float, position: jax.Array | int = 0,
                     row: jax.Array | int = 0):
  """Inverted dropout of a (B, T, d) sequence with `sequence_keep_mask` (see there)."""
  if rate == 0.0:
    return x
  return _inverted_dropout(x, sequence_keep_mask(key, x.shape, 1.0 - rate, position, row), rate)


def drop_visual(vis: jax.Array, key: jax.Array, rate: float, shape: tuple[int, ...],
                start: tuple | None = None) -> jax.Array:
  """Inverted dropout of the visual dims `vis` of a view-feature array of `shape` (visual dims
  first, then the angle values), with that array's masks: each entry hashes its index in `shape`
  (from `start`), so a block read apart gets the whole array's masks."""
  bits = _hash_bits(key, vis.shape, start=start, strides=flat_strides(shape))
  return _inverted_dropout(vis, bits < _threshold(1.0 - rate), rate)


class Dropout(nn.Module):
  """Inverted dropout with `keep_mask`'s hash bits; otherwise as flax's `nn.Dropout` (the
  'dropout' rng collection, `deterministic` turns it off). `feat_dim` set: only the first
  feat_dim entries of the last axis are dropped (the visual dims of a view feature; the 128
  angle dims pass through unscaled), in one fused select."""
  rate: float
  feat_dim: int | None = None

  @nn.compact
  def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
    if deterministic or self.rate == 0.0 or self.feat_dim == 0:
      return x
    if self.rate >= 1.0:
      raise ValueError(f"dropout rate must be below 1, got {self.rate}")
    if isinstance(x, Panoramas):  # dropped when read, with the dense array's masks
      if self.feat_dim != x.shape[-1] - ANGLE_DIM:
        raise ValueError(f"Dropout(feat_dim={self.feat_dim}) of panoramas of {x.shape}")
      return x.replace(drop_key=self.make_rng("dropout"), rate=self.rate)
    if self.feat_dim is None:
      keep = keep_mask(self.make_rng("dropout"), x.shape, 1.0 - self.rate)
      return _inverted_dropout(x, keep, self.rate)
    # The visual dims' entries of x's mask (the same bits), dropped before the angle dims are
    # joined back: the layers that read views slice that concatenation away (Dense,
    # SoftDotAttention), and XLA fuses the table gather, conversion and mask into one pass.
    F = self.feat_dim
    visual = drop_visual(x[..., :F], self.make_rng("dropout"), self.rate, x.shape)
    return jnp.concatenate([visual, x[..., F:]], -1)


class FeatureDropout(nn.Module):
  """Dropout on the visual dims only (REFERENCE A2 step 2); an env-drop mask replaces it."""
  feat_dim: int
  rate: float

  @nn.compact
  def __call__(self, x: jax.Array, deterministic: bool,
               env_mask: jax.Array | None = None) -> jax.Array:
    # x: (B, ..., F+128) float32; env_mask: (B, F) float32 or None
    if env_mask is not None:
      if isinstance(x, Panoramas):
        return x.replace(env_mask=env_mask)
      return env_drop(x, self.feat_dim, env_mask)
    return Dropout(self.rate, feat_dim=self.feat_dim)(x, deterministic)


# --------------------------------------------------------------------------------------------------
# Row-wise work on the valid rows only
#
# A teacher-forced readout runs on every (row, position) of a padded token batch, and R2R's
# instructions fill about half of their 80 positions (32.7 tokens per row in a paper batch). The
# rows are put in valid-first order and cut into chunks; a chunk without a valid row is skipped.

# Chunks of the valid-first order: more skip closer to the valid count, but each is a copy of the
# row-wise program to compile (compile memory). 4 and 8 ran alike on the speaker's readout
# (docs/performance.md).
VALID_ROW_CHUNKS = 4
# Sequences from this length (instructions: 80 tokens) have their LSTM input projections taken on
# the valid positions only; routes (at most 20 steps, mostly valid) keep the dense product.
PACK_FROM_POSITIONS = 32


@jax.custom_vjp
def _permute_rows(x: jax.Array, order: jax.Array, inverse: jax.Array) -> jax.Array:
  return jnp.take(x, order, axis=0)


def _permute_rows_fwd(x, order, inverse):
  return jnp.take(x, order, axis=0), (order, inverse)


def _permute_rows_bwd(res, ct):
  # A permutation's transpose is the inverse permutation: a gather, not autodiff's scatter-add.
  order, inverse = res
  return jnp.take(ct, inverse, axis=0), None, None


_permute_rows.defvjp(_permute_rows_fwd, _permute_rows_bwd)


def _take_rows(x: jax.Array, order: jax.Array, inverse: jax.Array) -> jax.Array:
  if jnp.issubdtype(x.dtype, jnp.inexact):
    return _permute_rows(x, order, inverse)
  return jnp.take(x, order, axis=0)


def map_valid_rows(fn: Callable, valid: jax.Array, xs: tuple, chunks: int | None = None):
  """fn(*xs) where `valid` (N,) holds and zeros elsewhere, computing only chunks of rows that
  hold a valid one: the rows (leading axis of each of xs) are put in valid-first order, cut into
  `chunks` chunks (default VALID_ROW_CHUNKS), and a chunk after the last valid row is skipped
  (lax.cond). fn must be row-wise: each row of its outputs a function of the same rows of xs
  (and of constants)."""
  chunks = chunks or VALID_ROW_CHUNKS
  n_rows = valid.shape[0]
  n = jnp.sum(valid, dtype=jnp.int32)
  # Each row's place in valid-first order (the valid rows, then the others, each in order).
  inverse = jnp.where(valid, jnp.cumsum(valid) - 1, n + jnp.cumsum(~valid) - 1).astype(jnp.int32)
  order = jnp.zeros_like(inverse).at[inverse].set(jnp.arange(n_rows, dtype=jnp.int32))
  size = -(-n_rows // chunks)
  pad = lambda x: jnp.pad(x, [(0, size * chunks - n_rows)] + [(0, 0)] * (x.ndim - 1))
  xs = [pad(_take_rows(x, order, inverse)) for x in xs]
  out_shape = jax.eval_shape(fn, *(x[:size] for x in xs))
  skipped = lambda *_: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape)
  # One cond per chunk, not a loop over them: independent, XLA runs them side by side, and the
  # speaker's readout ran 12% faster than in a scan (docs/performance.md).
  parts = [jax.lax.cond(k * size < n, fn, skipped, *(x[k * size:(k + 1) * size] for x in xs))
           for k in range(chunks)]
  kept = jnp.arange(n_rows) < n

  def back(*part):  # to the rows' order, zero on the invalid rows of the last computed chunk
    y = jnp.concatenate(part)[:n_rows]
    y = jnp.where(kept.reshape((-1,) + (1,) * (y.ndim - 1)), y, jnp.zeros((), y.dtype))
    return _take_rows(y, inverse, order)
  return jax.tree.map(back, *parts)


# --------------------------------------------------------------------------------------------------
# LSTM with an explicit carry


class LSTMState(NamedTuple):
  c: jax.Array  # (B, H) float32 cell
  h: jax.Array  # (B, H) float32 hidden


def zero_state(batch: int, features: int) -> LSTMState:
  z = jnp.zeros((batch, features), jnp.float32)
  return LSTMState(z, z)


def _keep_masked(state: LSTMState, new: LSTMState, out: jax.Array,
                 mask: jax.Array | None) -> tuple[LSTMState, jax.Array]:
  if mask is None:
    return new, out
  # Masked positions keep the old carry and emit zeros, so padding never leaks into valid outputs.
  m = mask[:, None]
  new = LSTMState(jnp.where(m, new.c, state.c), jnp.where(m, new.h, state.h))
  return new, jnp.where(m, out, 0.0)


def step_keys(key: jax.Array, steps: int, per_step: int) -> jax.Array:
  """(steps, per_step) keys, [t, j] = fold_in(fold_in(key, t), j): the keys a loop would fold in
  at each step, drawn before it in one vectorised call (threefry in a loop body costs a small
  while loop per call on CPU, in the forward pass and again in a rematerialised backward)."""
  fold = lambda k, n: jax.vmap(lambda i: jax.random.fold_in(k, i))(jnp.arange(n))
  return jax.vmap(lambda k: fold(k, per_step))(fold(key, steps))


def skip_step(active: jax.Array, body: Callable, carry, x, skipped: Callable):
  """One loop step that does no work where `active` is False: `body(carry, x)` when active,
  else `skipped(carry, x)` (what body returns on a step where every row is finished, cheaply).
  A fixed-length `lax.scan` over this stops computing once a batch is done, also under
  `jax.grad` (a while loop would not differentiate) and in remat's recomputation. Not under a
  vmap that batches `active`: the cond then becomes a select (both sides run) and its
  gradients batched; `train.make_loss` folds its environments into the batch instead."""
  return jax.lax.cond(active, body, skipped, carry, x)


def remat_skip_step(active: jax.Array, body: Callable, carry, x, skipped: Callable,
                    save: Callable = jax.checkpoint_policies.dots_saveable):
  """`skip_step` under a VJP of its own that keeps only what `save` (a `jax.checkpoint` policy)
  saves of the step: forward, one cond that computes the step and those values (zeros where
  skipped); backward, one cond that recomputes the rest and transposes the step where
  `active`. The default keeps the matmuls' outputs and recomputes the elementwise work, gathers
  and panoramas (docs/performance.md). Why not
  jax.checkpoint around skip_step: the partial evaluation of a cond makes every weight the step
  reads (and the instruction context) a residual output of the recomputing cond, copied at every
  step: at 2048-d features 60 MB per rollout step. Here a saved value that is an input of the
  step is passed on as it is (a scan hoists the loop-invariant ones), and cotangents of the
  closed-over values that need none (the feature table, the graphs) are not formed. `skipped`
  may close over no traced value."""
  # Every closed-over value becomes an operand (jax.closure_convert keeps integer tracers in
  # the closure, which a custom_vjp's function may not hold).
  closed, out_shape = jax.make_jaxpr(body, return_shape=True)(carry, x)
  out_tree = jax.tree.structure(out_shape)

  def fn(c, xx, *consts):
    out = jax_core.jaxpr_as_fun(jax_core.ClosedJaxpr(closed.jaxpr, consts))(*jax.tree.leaves((c, xx)))
    return jax.tree.unflatten(out_tree, out)
  return _remat_skip(fn, skipped, save, active, carry, x, tuple(closed.consts))


def _is_float(x) -> bool:
  return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


def _is_flag(f) -> bool:
  return f is None or f == ()


def _wanted(flags) -> list[bool]:
  """Per input leaf: whether it needs a cotangent (its flag is None)."""
  return [f is None for f in jax.tree.leaves(flags, is_leaf=_is_flag)]


def _primals(args):
  """A custom VJP's (symbolic-zero) primal inputs as (flags, leaves, tree). Which inputs need a
  cotangent is static, so it travels as the residuals' tree structure: flags holds None where
  one is wanted (a perturbed float), () where not."""
  flags = jax.tree.map(lambda p: None if p.perturbed and _is_float(p.value) else (), args)
  leaves, tree = jax.tree.flatten(jax.tree.map(lambda p: p.value, args))
  return flags, leaves, tree


def _live(ct):
  """The cotangents to transpose, and a function picking the matching outputs: a symbolic zero
  is not made real (a zero times an infinite partial derivative, as at a masked token's
  entropy, would read NaN), nor is an integer output's float0."""
  cts = jax.tree.leaves(ct, is_leaf=lambda c: isinstance(c, SymbolicZero))
  live = [not isinstance(c, SymbolicZero) and jax.typeof(c).dtype != jax.dtypes.float0
          for c in cts]
  only_live = lambda outs: [o for o, lv in zip(jax.tree.leaves(outs), live, strict=True) if lv]
  return [c for c, lv in zip(cts, live) if lv], only_live


def _with_diff(tree, leaves, want, diff):
  """(carry, x, consts) with the wanted leaves replaced by `diff`, in order."""
  it = iter(diff)
  return jax.tree.unflatten(tree, [next(it) if w else l for l, w in zip(leaves, want)])


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2))
def _remat_skip(fn, skipped, save, active, carry, x, consts):
  return jax.lax.cond(active, lambda c, x, k: fn(c, x, *k), lambda c, x, k: skipped(c, x),
                      carry, x, consts)


def _remat_skip_fwd(fn, skipped, save, active, carry, x, consts):
  flags, leaves, tree = _primals((carry, x, consts))
  want = _wanted(flags)

  def linearized(*leaves):
    def step(*diff):
      c, xx, k = _with_diff(tree, leaves, want, diff)
      return fn(c, xx, *k)
    return jax.linearize(jax.checkpoint(step, policy=save),
                         *[l for l, w in zip(leaves, want) if w])

  # The linearisation's residuals that are inputs of the step are passed on as they are; the
  # others are outputs of the cond.
  lin, (out_shape, res_shape) = jax.make_jaxpr(linearized, return_shape=True)(*leaves)
  n_out = len(jax.tree.leaves(out_shape))
  index = {v: i for i, v in enumerate(lin.jaxpr.invars)}
  source = [index.get(v) if isinstance(v, jax_core.Var) else None
            for v in lin.jaxpr.outvars[n_out:]]
  made = [s for s, i in zip(jax.tree.leaves(res_shape), source) if i is None]

  def computed(*leaves):
    outs = jax_core.jaxpr_as_fun(lin)(*leaves)
    return outs[:n_out], [r for r, i in zip(outs[n_out:], source) if i is None]

  def passed(*leaves):
    c, xx, _ = jax.tree.unflatten(tree, list(leaves))
    return jax.tree.leaves(skipped(c, xx)), [jnp.zeros(s.shape, s.dtype) for s in made]

  out, res = jax.lax.cond(active.value, computed, passed, *leaves)
  res = iter(res)
  tangent = jax.tree.unflatten(jax.tree.structure(res_shape),
                               [leaves[i] if i is not None else next(res) for i in source])
  return (jax.tree.unflatten(jax.tree.structure(out_shape), out),
          (active.value, tangent, leaves, flags))


def _remat_skip_bwd(fn, skipped, save, res, ct):
  active, tangent, leaves, flags = res
  tree = jax.tree.structure(flags, is_leaf=_is_flag)
  want = _wanted(flags)
  diff_in = [leaf for leaf, w in zip(leaves, want) if w]
  floats, only_live = _live(ct)  # only the outputs with a cotangent are transposed

  def through_step(floats):
    return list(jax.linear_transpose(lambda *t: only_live(tangent(*t)), *diff_in)(floats))

  def through_skipped(floats):
    def passed(*diff):
      c, xx, _ = _with_diff(tree, leaves, want, diff)
      return only_live(skipped(c, xx))
    return list(jax.vjp(passed, *diff_in)[1](floats))

  grads = iter(jax.lax.cond(active, through_step, through_skipped, floats))
  c_ct, x_ct, k_ct = jax.tree.unflatten(tree, [next(grads) if w else None for w in want])
  return None, c_ct, x_ct, k_ct


_remat_skip.defvjp(_remat_skip_fwd, _remat_skip_bwd, symbolic_zeros=True)


# --------------------------------------------------------------------------------------------------
# Loops whose invariants' gradients are formed after them
#
# A scan's backward pass adds the gradient of every value its body closes over into a carry of
# that value's size, at every step: for a weight W read by x_t @ W, one (I, B) x (B, O) product
# per step and an (I, O) add (at the paper scale and 2048-d features the rollout LSTM's is 17 MB
# per step; the instruction context's, one (B, L, H) add per step). `skip_scan` takes such
# products' step values out of the loop instead, and forms their gradient after it as one
# product over every step (the weights' time and batch axes contracted together).


def skip_scan(active: Callable, body: Callable, carry, xs, skipped: Callable,
              save: Callable = jax.checkpoint_policies.dots_saveable):
  """`lax.scan` of `remat_skip_step(active(carry, x), body, carry, x, skipped, save)` over the
  leading axis of xs, with the gradients of the values `body` closes over that a dot_general
  reads directly (the step's weights, the instruction context) formed after the loop: the
  backward loop hands out each such product's step operand and output cotangent, and their
  product over all steps is taken once (where those stacks take at most DEFER_MAX_BYTES).
  Values are lax.scan's bit for bit; gradients equal up to the order of summation. `active`
  and `skipped` may close over no traced value."""
  x0 = jax.tree.map(lambda v: jax.ShapeDtypeStruct(v.shape[1:], v.dtype), xs)
  closed, out_shape = jax.make_jaxpr(body, return_shape=True)(carry, x0)
  length = jax.tree.leaves(xs)[0].shape[0]
  loop = _Loop(closed.jaxpr, jax.tree.structure(out_shape), active, skipped, save, length)
  return _skip_scan(loop, carry, xs, tuple(closed.consts))


@dataclasses.dataclass(frozen=True, eq=False)
class _Loop:
  jaxpr: jax_core.Jaxpr  # the body's, its closed-over values as constvars
  out_tree: jax.tree_util.PyTreeDef
  active: Callable
  skipped: Callable
  save: Callable
  length: int  # of the loop

  def body(self, jaxpr=None, consts=()):
    """`body` as a function (carry, x) -> (carry, y); given `_tap_dots`' rewrite, (carry, x,
    *taps) -> (carry, (y, [the step operands]))."""
    n_out = len(self.jaxpr.outvars)

    def fn(c, x, *taps):
      outs = jax_core.jaxpr_as_fun(jax_core.ClosedJaxpr(jaxpr or self.jaxpr, consts))(
          *jax.tree.leaves((c, x)), *taps)
      new, y = jax.tree.unflatten(self.out_tree, outs[:n_out])
      return (new, y) if jaxpr is None else (new, (y, list(outs[n_out:])))
    return fn


class _Tap(NamedTuple):
  const: int  # which constvar the product reads
  side: int  # its operand position (0: lhs)
  operand: int  # which extra output is the step's operand
  params: dict  # the dot_general's


def _tap_dots(jaxpr: jax_core.Jaxpr, defer: tuple[int, ...], length: int):
  """jaxpr with every dot_general that reads one of the constvars `defer` directly (and a step
  value as its other operand) computed from the stopped constvar plus a new input, the tap, the
  product's output size: the tap's cotangent is the product's, and the const's gradient through
  it is left to the caller, which gets the step operand as a new output. Returns the rewrite,
  the taps (`_Tap`), the taps' avals and the constvars read by nothing else (they need no
  cotangent from the step)."""
  targets = {jaxpr.constvars[i]: i for i in defer}
  constvars = set(jaxpr.constvars)
  eqns, taps, tap_vars, operands = [], [], [], {}
  elsewhere = {targets[v] for v in jaxpr.outvars if isinstance(v, jax_core.Var) and v in targets}
  for eqn in jaxpr.eqns:
    if not _tappable(eqn, targets, constvars, length):
      elsewhere |= {targets[v] for v in eqn.invars if isinstance(v, jax_core.Var) and v in targets}
      eqns.append(eqn)
      continue
    side = 0 if eqn.invars[0] in targets else 1
    const, other = eqn.invars[side], eqn.invars[1 - side]
    stopped, product = jax_core.Var(const.aval), jax_core.Var(eqn.outvars[0].aval)
    tap = jax_core.Var(eqn.outvars[0].aval)
    new = lambda ins, outs, prim, params: jax_core.new_jaxpr_eqn(
        ins, outs, prim, params, jax_core.no_effects, eqn.source_info, eqn.ctx)
    ops = [stopped, other] if side == 0 else [other, stopped]
    eqns += [new([const], [stopped], jax_core.primitives.stop_gradient_p, {}),
             new(ops, [product], eqn.primitive, eqn.params),
             new([product, tap], eqn.outvars, jax_core.primitives.add_p, {})]
    operands.setdefault(other, len(operands))
    taps.append(_Tap(targets[const], side, operands[other], dict(eqn.params)))
    tap_vars.append(tap)
  rewritten = jax_core.Jaxpr(jaxpr.constvars, list(jaxpr.invars) + tap_vars,
                             list(jaxpr.outvars) + list(operands), eqns, jaxpr.effects,
                             jaxpr.debug_info.with_unknown_names())
  return rewritten, taps, [v.aval for v in tap_vars], {t.const for t in taps} - elsewhere


# A deferred product stacks its step operand, its tap and its output cotangent for every step of
# the loop. Above this many bytes it is left in the loop: at the CCC step's batches (320 routes
# by 80 tokens at 2048-d features) the stacks cost 4 GB; at rcm_base paper-64 the largest are
# 94 MB, the LSTMs' over 80 tokens (docs/performance.md).
DEFER_MAX_BYTES = 128 * 2 ** 20


def _tappable(eqn, targets, constvars, length: int) -> bool:
  # A dot_general of one deferred const and one step value (not a literal, not another const)
  # whose output is used, with stacks of at most DEFER_MAX_BYTES over `length` steps.
  if (eqn.primitive is not jax_core.primitives.dot_general_p
      or isinstance(eqn.outvars[0], jax_core.DropVar)
      or any(isinstance(v, jax_core.Literal) for v in eqn.invars)):
    return False
  a, b = eqn.invars
  if not ((a in targets) != (b in targets) and (a in targets or a not in constvars)
          and (b in targets or b not in constvars)):
    return False
  other, out = b if a in targets else a, eqn.outvars[0]
  nbytes = lambda v: math.prod(v.aval.shape) * v.aval.dtype.itemsize
  return length * (nbytes(other) + 2 * nbytes(out)) <= DEFER_MAX_BYTES


def stacked_const_grad(side: int, params: dict, other: jax.Array, dy: jax.Array) -> jax.Array:
  """The gradient w.r.t. k of sum over t of dot_general(k, other[t]) (side 0) or
  dot_general(other[t], k) (side 1), `params` the dot's, at the output cotangents dy (T, ...):
  one dot_general that contracts the step axis and other's free axes of the stacks as they lie.
  `jax.linear_transpose` of the product vmapped over the steps gives the same sums, but XLA:CPU
  ran its form up to twice as slow: 24 against 11 ms for the speaker's teacher forcing (79 x 208
  rows, 128 -> 512), 54 against 25 ms for a bi-LSTM's per-direction kernels
  (docs/performance.md)."""
  (lc, rc), (lb, rb) = params["dimension_numbers"]
  oc, ob, kc, kb = (rc, rb, lc, lb) if side == 0 else (lc, lb, rc, rb)
  o_free = [d for d in range(other.ndim - 1) if d not in oc and d not in ob]
  n_batch = len(ob)
  n_kfree = dy.ndim - 1 - n_batch - len(o_free)
  k_ndim = n_kfree + len(kc) + len(kb)
  k_free = [d for d in range(k_ndim) if d not in kc and d not in kb]
  # The product's output axes: batch, then lhs free, then rhs free.
  o_out = [n_batch + (0 if side == 1 else n_kfree) + i for i in range(len(o_free))]
  dims = (([0] + [1 + d for d in o_free], [0] + [1 + p for p in o_out]),
          ([1 + d for d in ob], [1 + i for i in range(n_batch)]))
  g = jax.lax.dot_general(other, dy, dims,
                          preferred_element_type=params.get("preferred_element_type"))
  # g's axes: batch, other's contracting axes in order, k's free axes; as k's axes:
  pair = dict(zip(oc, kc))
  axes = list(kb) + [pair[d] for d in sorted(oc)] + k_free
  perm = [axes.index(d) for d in range(k_ndim)]
  return g if perm == list(range(k_ndim)) else jnp.transpose(g, perm)


def _plain_step(loop: _Loop, consts):
  fn = loop.body(consts=consts)
  return lambda c, x: jax.lax.cond(loop.active(c, x), fn, loop.skipped, c, x)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _skip_scan(loop, carry, xs, consts):
  return jax.lax.scan(_plain_step(loop, consts), carry, xs)


def _deferred(flags) -> tuple[int, ...]:
  """The constvars whose products `_tap_dots` rewrites: those that need a cotangent."""
  return tuple(i for i, w in enumerate(_wanted(flags[2])) if w)


def _step_wanted(flags, only_tapped) -> list[bool]:
  """Per input leaf: whether the loop's steps give it a cotangent (wanted, and not a const that
  only deferred products read)."""
  want = _wanted(flags)
  first = len(want) - len(flags[2])
  return [w and not (j >= first and j - first in only_tapped) for j, w in enumerate(want)]


def _skip_scan_fwd(loop, carry, xs, consts):
  flags, leaves, tree = _primals((carry, xs, consts))
  n_out = len(loop.jaxpr.outvars)
  tapped, taps, tap_avals, only_tapped = _tap_dots(loop.jaxpr, _deferred(flags), loop.length)
  want = _step_wanted(flags, only_tapped)

  def run(diff, tap_xs):
    c, x, k = _with_diff(tree, leaves, want, diff)
    fn = loop.body(tapped, k)

    def skipped(c, xt):
      new, y = loop.skipped(c, xt[0])
      return new, (y, [jnp.zeros(v.aval.shape, v.aval.dtype) for v in tapped.outvars[n_out:]])

    def step(c, xt):
      return remat_skip_step(loop.active(c, xt[0]), lambda c, xt: fn(c, xt[0], *xt[1]), c, xt,
                             skipped, loop.save)
    new, (ys, operands) = jax.lax.scan(step, c, (x, tap_xs))
    return (new, ys), operands

  tap_xs = [jnp.zeros((loop.length,) + a.shape, a.dtype) for a in tap_avals]
  diff = [l for l, w in zip(leaves, want) if w]
  out, tangent, operands = jax.linearize(run, diff, tap_xs, has_aux=True)
  return out, (tangent, diff, tap_xs, operands, flags)


def _skip_scan_bwd(loop, res, ct):
  tangent, diff, tap_xs, operands, flags = res
  tree = jax.tree.structure(flags, is_leaf=_is_flag)
  _, taps, _, only_tapped = _tap_dots(loop.jaxpr, _deferred(flags), loop.length)
  want, step_want = _wanted(flags), _step_wanted(flags, only_tapped)
  floats, only_live = _live(ct)  # the loop's transpose then passes symbolic zeros
  diff_ct, tap_ct = jax.linear_transpose(lambda d, t: only_live(tangent(d, t)), diff,
                                         tap_xs)(floats)
  # Each deferred product's gradient w.r.t. its const over every step at once.
  deferred = collections.defaultdict(list)
  for tap, dy in zip(taps, tap_ct):
    deferred[tap.const].append(stacked_const_grad(tap.side, tap.params, operands[tap.operand], dy))
  first_const = len(want) - len(loop.jaxpr.constvars)
  grads, leaves = iter(diff_ct), []
  for j, w in enumerate(step_want):
    g = next(grads) if w else None
    for d in deferred.get(j - first_const, ()):
      g = d if g is None else g + d
    leaves.append(g)
  return jax.tree.unflatten(tree, leaves)


_skip_scan.defvjp(_skip_scan_fwd, _skip_scan_bwd, symbolic_zeros=True)


def _lstm_gates(y: jax.Array, c: jax.Array) -> tuple[jax.Array, jax.Array]:
  """The new (c, h) from the pre-activations y (..., 4H) in the cell's gate order (i, f, g, o)."""
  i, f, g, o = jnp.split(y, 4, axis=-1)
  new_c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
  return new_c, jax.nn.sigmoid(o) * jnp.tanh(new_c)


def run_lstms(weights, states, xs: jax.Array, mask: jax.Array, reverse):
  """Runs D independent LSTMs over one right-padded sequence in a single loop (directions with
  reverse[d] read each row's valid prefix backwards): half the loop steps of one loop per
  direction. Same gates and summation order as flax's OptimizedLSTMCell; masked positions keep
  the carry and emit zeros. Every direction's valid steps come first, so the loop skips the
  steps where all rows are padding (the tail past the batch's longest sequence)."""
  # weights: D tuples (W_in (I, 4H), W_h (H, 4H), b (4H,)); states: D LSTMStates (B, H);
  # xs: (B, L, I) float32; mask: (B, L) bool, True on a prefix of each row.
  # Returns D final states and D outputs (B, L, H).
  D = len(weights)
  flip = lambda x, d: reverse_valid(x, mask) if reverse[d] else x  # batch-major
  m = mask.T[:, None, :, None]  # (L, 1, B, 1): the same for every direction
  w_h = jnp.stack([w[1] for w in weights])  # (D, H, 4H)
  bias = jnp.stack([w[2] for w in weights])[:, None]  # (D, 1, 4H)

  # The input projections of every step out of the loop (inside it they were a small matmul per
  # step, forward, recomputed and backward), each direction's as one 2-D matmul over its
  # time-major rows (`rows_dot`): as one einsum over (L, D, B, I) its weight gradient was a
  # batched dot with the batch axis inside, several times slower on CPU (docs/performance.md).
  L, B = mask.shape[1], mask.shape[0]
  steps = [jnp.moveaxis(flip(xs, d), 1, 0) for d in range(D)]  # (L, B, I), valid prefixes
  if L >= PACK_FROM_POSITIONS:  # token sequences: about half of their positions are padding
    project = lambda *rows: tuple(rows_dot(r, w[0]) for r, w in zip(rows, weights))
    xw = map_valid_rows(project, mask.T.reshape(L * B), tuple(x.reshape(L * B, -1) for x in steps))
    xw = jnp.stack([x.reshape(L, B, -1) for x in xw], 1)  # (L, D, B, 4H), zeros at padding
  else:
    xw = jnp.stack([rows_dot(x, w[0]) for x, w in zip(steps, weights)], 1)  # (L, D, B, 4H)

  def cell(carry, inp):
    c, h = carry
    xw_t, m_t = inp
    new_c, new_h = _lstm_gates(jnp.einsum("dbh,dhk->dbk", h, w_h) + bias + xw_t, c)
    return (jnp.where(m_t, new_c, c), jnp.where(m_t, new_h, h)), jnp.where(m_t, new_h, 0.0)

  # Rematerialised in the backward pass but for the matmul: saving a step's gates costs ~13
  # (B, H) arrays per step (a GB at the paper scale); recomputing them is cheaper on CPU.
  padding = lambda carry, inp: (carry, jnp.zeros_like(carry[1]))
  init = (jnp.stack([s.c for s in states]), jnp.stack([s.h for s in states]))
  (c, h), out = skip_scan(lambda carry, inp: jnp.any(inp[1]), cell, init, (xw, m),
                          padding)  # out: (L, D, B, H)
  finals = [LSTMState(c[d], h[d]) for d in range(D)]
  return finals, [flip(jnp.moveaxis(out[:, d], 0, 1), d) for d in range(D)]


class LSTM(nn.Module):
  """One LSTM cell, usable one step at a time (`__call__`) or over a padded sequence (`scan`).
  `angles_in`: stored offsets of angle blocks in its input (see `Dense`)."""
  features: int
  angles_in: tuple[int, ...] = ()

  def setup(self):
    self.cell = nn.OptimizedLSTMCell(self.features)

  def __call__(self, state: LSTMState, x: jax.Array,
               mask: jax.Array | None = None) -> tuple[LSTMState, jax.Array]:
    # x: (B, I) float32; mask: (B,) bool or None
    w_in, w_h, b = self.weights(x.shape[-1])
    if self.angles_in:  # the folded input kernel (the cell's own call would want tiled inputs)
      y = x @ w_in + state.h @ w_h + b
    else:  # the cell's own sums, in its order: the same floats as nn.OptimizedLSTMCell
      y = (state.h @ w_h + b) + x @ w_in
    new = LSTMState(*_lstm_gates(y, state.c))
    return _keep_masked(state, new, new.h, mask)

  def weights(self, in_dim: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The cell's parameters as W_in (I, 4H), W_h (H, 4H), b (4H,), gates in the cell's order
    (i, f, g, o), W_in folded for the stored angle blocks (I = in_dim, the stored input size);
    the parameters themselves keep the cell's names, initialisers and EnvDrop's shapes."""
    if self.is_initializing():  # create them, as a first step would
      self.cell(tuple(zero_state(1, self.features)),
                jnp.zeros((1, nominal_size(in_dim, self.angles_in)), jnp.float32))

    def make():
      p = self.cell.variables["params"]
      cat = lambda pre, leaf: jnp.concatenate([p[f"{pre}{g}"][leaf] for g in "ifgo"], axis=-1)
      return fold_angles(cat("i", "kernel"), self.angles_in), cat("h", "kernel"), cat("h", "bias")
    return prepared(self, "weights", make)

  def scan(self, state: LSTMState, xs: jax.Array, mask: jax.Array,
           reverse: bool = False) -> tuple[LSTMState, jax.Array]:
    # xs: (B, L, I) float32; mask: (B, L) bool. Returns the final state and outputs (B, L, H).
    (final,), (out,) = run_lstms([self.weights(xs.shape[-1])], [state], xs, mask, [reverse])
    return final, out


class Encoded(NamedTuple):
  outputs: jax.Array  # (B, L, H) float32, zeros at padding
  final: LSTMState  # (B, H) each: last valid state, directions concatenated [fwd; bwd]


class SeqEncoder(nn.Module):
  """(Bi-)LSTM over a padded sequence. With masked updates the forward final state is the one at
  each sequence's last valid position and the backward pass starts at it."""
  hidden: int
  bidirectional: bool = True
  angles_in: tuple[int, ...] = ()  # stored offsets of angle blocks in the input (see `Dense`)

  def setup(self):
    if self.bidirectional and self.hidden % 2:
      raise ValueError(f"bidirectional encoder needs an even hidden size, got {self.hidden}")
    per_dir = self.hidden // 2 if self.bidirectional else self.hidden
    self.fwd = LSTM(per_dir, self.angles_in)
    if self.bidirectional:
      self.bwd = LSTM(per_dir, self.angles_in)

  def __call__(self, xs: jax.Array, mask: jax.Array) -> Encoded:
    # xs: (B, L, I) float32; mask: (B, L) bool
    b = xs.shape[0]
    per_dir = self.hidden // 2 if self.bidirectional else self.hidden
    if not self.bidirectional:
      f_state, f_out = self.fwd.scan(zero_state(b, per_dir), xs, mask)
      return Encoded(f_out, f_state)
    # Both directions in one loop (the backward one reversed in time).
    (f_state, b_state), (f_out, b_out) = run_lstms(
        [self.fwd.weights(xs.shape[-1]), self.bwd.weights(xs.shape[-1])],
        [zero_state(b, per_dir)] * 2, xs, mask, [False, True])
    final = LSTMState(jnp.concatenate([f_state.c, b_state.c], -1),
                      jnp.concatenate([f_state.h, b_state.h], -1))
    return Encoded(jnp.concatenate([f_out, b_out], -1), final)


def reverse_valid(x: jax.Array, mask: jax.Array) -> jax.Array:
  """Reverses each row's valid prefix (right-padded sequences); padding stays in place."""
  # x: (B, L, ...) ; mask: (B, L) bool, True on a prefix
  length = mask.sum(-1, keepdims=True)  # (B, 1)
  pos = jnp.arange(mask.shape[1])[None, :]
  idx = jnp.where(pos < length, length - 1 - pos, pos)  # (B, L)
  idx = idx.reshape(idx.shape + (1,) * (x.ndim - 2))
  return jnp.take_along_axis(x, idx, axis=1)


def masked_max(x: jax.Array, mask: jax.Array) -> jax.Array:
  """Max over axis 1 of the valid positions only; zeros for an all-padding row."""
  # x: (B, L, H); mask: (B, L) bool
  neg = jnp.finfo(x.dtype).min
  m = jnp.where(mask[..., None], x, neg).max(axis=1)
  return jnp.where(mask.any(axis=1)[:, None], m, 0.0)


# --------------------------------------------------------------------------------------------------
# Route panoramas by reference
#
# The speaker reads a (B, T, 36, F + 4) panorama at every step of every route. Built as one array,
# a CCC step's 320 routes of 20 steps at 2048-d features are 1.8 GB in float32, and XLA kept six
# such buffers (stacked by the route's scan, padded, joined, dropped out, and their gradients):
# most of that step's memory. `Panoramas` holds what they are made of, and `attend_panoramas`
# reads them one step at a time, forward and backward (docs/performance.md).


@struct.dataclass
class Panoramas:
  """(B, T, 36, F + 4) view features by reference. Step t of row b shows the stored views
  table[row[b, t]], or the scene's row over[b, t] where it is >= 0 (a counterfactual viewpoint;
  scene.reshape(-1, 36, F)[over]), then the 4 angle values angles[b, t]. Visual dims are dropped
  out when read, with the masks `Dropout` (drop_key, rate) or `env_drop` (env_mask) would draw
  on the dense array. `mask` (B, T): the steps on the route (attention reads no other)."""
  table: jax.Array  # (R, 36, F) float16 or float32
  scene: jax.Array | None  # (Bs, P, 36, F) float32; None: no overrides
  row: jax.Array  # (B, T) int32
  over: jax.Array  # (B, T) int32, -1 where the table's views are shown
  angles: jax.Array  # (B, T, 36, 4) float32
  mask: jax.Array  # (B, T) bool
  drop_key: jax.Array | None = None
  env_mask: jax.Array | None = None  # (B, F) float32
  rate: float = struct.field(pytree_node=False, default=0.0)

  @property
  def shape(self) -> tuple[int, int, int, int]:
    return self.angles.shape[:3] + (self.table.shape[-1] + ANGLE_DIM,)

  def _flat_scene(self) -> jax.Array:
    s = self.scene.shape  # no -1: F may be 0
    return self.scene.reshape((s[0] * s[1],) + s[2:])

  def _scene_rows(self, over: jax.Array) -> jax.Array | None:
    if self.scene is None:
      return None
    return self._flat_scene()[jnp.maximum(over, 0)]

  def visual(self, row: jax.Array, over: jax.Array, scene_rows: jax.Array | None,
             start: jax.Array | int = 0) -> jax.Array:
    """(B, n, 36, F) float32 visual dims of steps start.. given their (B, n) row and over (and
    the scene's rows at over, `_scene_rows`), dropped out."""
    vis = self.table[row].astype(jnp.float32)
    if scene_rows is not None:
      vis = jnp.where((over >= 0)[..., None, None], scene_rows, vis)
    if self.env_mask is not None:
      vis = vis * self.env_mask[:, None, None, :]
    if self.drop_key is not None:
      vis = drop_visual(vis, self.drop_key, self.rate, self.shape, start=(0, start, 0, 0))
    return vis

  def dense(self) -> jax.Array:
    """The (B, T, 36, F + 4) float32 array."""
    vis = self.visual(self.row, self.over, self._scene_rows(self.over))
    return jnp.concatenate([vis, self.angles], -1)

  def view_visual(self, view: jax.Array) -> jax.Array:
    """(B, T, F) float32 visual dims of view `view` (B, T) at each step (no dropout)."""
    vis = self.table[self.row, view].astype(jnp.float32)
    if self.scene is None:
      return vis
    flat = self._flat_scene()
    return jnp.where((self.over >= 0)[..., None], flat[jnp.maximum(self.over, 0), view], vis)

  def pad(self, length: int) -> "Panoramas":
    """Padded to `length` steps (off the route)."""
    extra = length - self.mask.shape[1]
    if extra <= 0:
      return self
    pad = lambda x, v=0: jnp.pad(x, [(0, 0), (0, extra)] + [(0, 0)] * (x.ndim - 2),
                                 constant_values=v)
    return self.replace(row=pad(self.row), over=pad(self.over, -1), angles=pad(self.angles),
                        mask=pad(self.mask))

  @staticmethod
  def concat(items: list["Panoramas"]) -> "Panoramas":
    """Joined along the batch axis. They must read one table; one scene array (the same traced
    value) is kept once, different ones are joined with their rows renumbered."""
    if any(p.table is not items[0].table for p in items):
      raise ValueError("Panoramas.concat: the panoramas read different feature tables")
    if any(p.drop_key is not None or p.env_mask is not None for p in items):
      raise ValueError("Panoramas.concat: join panoramas before dropout")
    scenes = []
    for p in items:
      if p.scene is not None and not any(p.scene is s for s in scenes):
        scenes.append(p.scene)
    scene, offsets = None, [0] * len(scenes)
    if len(scenes) == 1:
      scene = scenes[0]
    elif scenes:
      flat = [s.reshape((1, s.shape[0] * s.shape[1]) + s.shape[2:]) for s in scenes]
      offsets = [int(sum(f.shape[1] for f in flat[:i])) for i in range(len(flat))]
      scene = jnp.concatenate(flat, axis=1)
    over = []
    for p in items:
      if p.scene is None:
        over.append(p.over)
      else:
        off = offsets[next(i for i, s in enumerate(scenes) if s is p.scene)]
        over.append(jnp.where(p.over >= 0, p.over + off, -1))
    cat = lambda xs: jnp.concatenate(xs, axis=0)
    return Panoramas(items[0].table, scene, cat([p.row for p in items]), cat(over),
                     cat([p.angles for p in items]), cat([p.mask for p in items]))


def _read_views(vis: jax.Array, angles: jax.Array, target: jax.Array) -> jax.Array:
  # SoftDotAttention over each step's views (its non-shared, unmasked path, the same products):
  # vis (B, c, 36, F), angles (B, c, 36, 4), target (B, c, F + 4) -> context (B, c, F + 4).
  F = vis.shape[-1]
  scores = (jnp.einsum("...nc,...c->...n", vis, target[..., :F])
            + jnp.einsum("...nc,...c->...n", angles, target[..., F:]))
  w = jax.nn.softmax(scores, axis=-1)
  return jnp.concatenate([jnp.einsum("...n,...nc->...c", w, vis),
                          jnp.einsum("...n,...nc->...c", w, angles)], -1)


def attend_panoramas(pano: Panoramas, target: jax.Array) -> jax.Array:
  """(B, T, F + 4) the context of a soft-dot attention of target (B, T, F + 4) over each step's
  36 views, sum_v softmax_v(pano[b, t, v] . target[b, t]) pano[b, t, v], zeros off the route.
  A loop over chunks of steps that builds a chunk's views when it reads them, and again when it
  differentiates them (the scene's gradient is added into one buffer in place): no (B, T, 36, F)
  array is formed unless it fits one chunk. Gradients reach target and pano.scene (not the
  table, nor env_mask)."""
  return _attend(pano, target)


# A chunk's views at most this large (float32): at the paper's batch and 2048-d features the
# 64 ground-truth routes of a step without counterfactuals are one chunk (a loop of one trip,
# as the dense array was), a CCC step's 320 routes two steps at a time (docs/performance.md).
PANORAMA_CHUNK_BYTES = 256 * 2 ** 20


def _chunk(pano: Panoramas) -> int:
  """The steps per chunk: the largest divisor of T whose chunk fits PANORAMA_CHUNK_BYTES."""
  B, T, V, D = pano.shape
  step = B * V * max(D - ANGLE_DIM, 1) * 4
  fits = lambda c: c == 1 or c * step <= PANORAMA_CHUNK_BYTES
  return max(c for c in range(1, T + 1) if T % c == 0 and fits(c))


def _attend_xs(pano: Panoramas, target: jax.Array):
  # Per chunk: its first step, (B, c) rows and overs, (B, c, 36, 4) angles, (B, c, D) targets,
  # whether any route is on one of its steps.
  T, c = pano.mask.shape[1], _chunk(pano)
  chunks = lambda x: jnp.moveaxis(x.reshape((x.shape[0], T // c, c) + x.shape[2:]), 1, 0)
  return (jnp.arange(0, T, c), chunks(pano.row), chunks(pano.over), chunks(pano.angles),
          chunks(target), chunks(pano.mask).any((1, 2)))


def _unchunk(x: jax.Array) -> jax.Array:
  # (T / c, B, c, ...) -> (B, T, ...)
  x = jnp.moveaxis(x, 0, 1)
  return x.reshape((x.shape[0], x.shape[1] * x.shape[2]) + x.shape[3:])


@jax.custom_vjp
def _attend(pano: Panoramas, target: jax.Array) -> jax.Array:
  def step(_, xs):
    t, row, over, ang, tgt, active = xs
    read = lambda: _read_views(pano.visual(row, over, pano._scene_rows(over), t), ang, tgt)
    return None, jax.lax.cond(active, read, lambda: jnp.zeros_like(tgt))
  _, ctx = jax.lax.scan(step, None, _attend_xs(pano, target))
  return _unchunk(ctx)


def _attend_fwd(pano, target):
  return _attend(pano, target), (pano, target)


def _attend_bwd(res, ct):
  pano, target = res
  want_scene = pano.scene is not None
  S = 0 if pano.scene is None else pano.scene.shape[0] * pano.scene.shape[1]
  xs = _attend_xs(pano, target)
  T, c = pano.mask.shape[1], _chunk(pano)
  dctx = jnp.moveaxis(ct.reshape((ct.shape[0], T // c, c) + ct.shape[2:]), 1, 0)

  def step(acc, xs):
    (t, row, over, ang, tgt, active), dc = xs

    def grads():
      views = lambda rows: pano.visual(row, over, rows, t)
      rows = pano._scene_rows(over)
      vis, vjp_views = jax.vjp(views, rows) if want_scene else (views(None), None)
      _, vjp_read = jax.vjp(lambda v, g: _read_views(v, ang, g), vis, tgt)
      dvis, dtgt = vjp_read(dc)
      return (vjp_views(dvis)[0] if want_scene else None), dtgt

    def none():
      rows = (jnp.zeros(row.shape + pano.scene.shape[2:], jnp.float32) if want_scene else None)
      return rows, jnp.zeros_like(tgt)

    drows, dtgt = jax.lax.cond(active, grads, none)
    if want_scene:  # outside the cond: the carried buffer is updated in place
      acc = acc.at[jnp.where(active & (over >= 0), over, S)].add(drows, mode="drop")
    return acc, dtgt

  acc = jnp.zeros((S,) + pano.scene.shape[2:], jnp.float32) if want_scene else None
  acc, dtgt = jax.lax.scan(step, acc, (xs, dctx))
  dscene = None if acc is None else acc.reshape(pano.scene.shape)
  zero = jax.tree.map(lambda _: None, pano)
  return zero.replace(scene=dscene), _unchunk(dtgt)


_attend.defvjp(_attend_fwd, _attend_bwd)


# --------------------------------------------------------------------------------------------------
# Attention


class Attended(NamedTuple):
  context: jax.Array  # (..., C) weighted context
  weights: jax.Array  # (..., N) attention weights, zero on masked positions
  scores: jax.Array  # (..., N) raw (unmasked) scores ctx_j . W_in q
  h_tilde: jax.Array | None  # (..., Q) tanh(W_out [c; q]) when tilde=True


def masked_softmax(scores: jax.Array, mask: jax.Array | None) -> jax.Array:
  """Softmax over the last axis with masked entries at zero weight; a fully masked row gives all
  zeros (a large finite negative instead of -inf keeps it NaN-free, also in gradients)."""
  if mask is None:
    return jax.nn.softmax(scores, axis=-1)
  w = jax.nn.softmax(jnp.where(mask, scores, jnp.finfo(scores.dtype).min), axis=-1)
  return jnp.where(mask, w, 0.0)


class SoftDotAttention(nn.Module):
  """score_j = ctx_j . W_in q (REFERENCE A2). Leading axes of query/ctx are batch axes.

  key_dim: if set, ctx is first projected to key_dim for scoring (the Speaker-Follower visual
  attention, A4); the values are always the raw ctx. tilde: also return tanh(W_out [c; q]).
  angles: stored offsets of angle blocks in ctx (view features: (F,)); the parameters are those
  of EnvDrop's tiled ctx (see `Dense`), and the scores and outputs equal its.
  """
  key_dim: int | None = None
  tilde: bool = False
  angles: tuple[int, ...] = ()

  @nn.compact
  def __call__(self, query: jax.Array, ctx: jax.Array, mask: jax.Array | None = None,
               tilde_rows: Callable | None = None) -> Attended:
    # query: (..., Q) float32; ctx: (..., N, C) float32; mask: (..., N) bool or None.
    # Or query (..., L, Q) with ctx (..., N, C) of the same rank: all L queries read one ctx
    # (a batched matmul, where a ctx broadcast over L was an (..., L, N, C) array and its
    # gradient a sum over L).
    if isinstance(ctx, Panoramas):  # (B, T, 36, D) read step by step (attend_panoramas)
      if self.key_dim is not None or mask is not None or query.ndim != 3:
        raise ValueError("SoftDotAttention over Panoramas: (B, T, Q) queries, no key_dim or mask")
      target = Dense(ctx.shape[-1], angles_out=self.angles, use_bias=False, name="w_in")(query)
      context, weights, scores = attend_panoramas(ctx, target), None, None
    else:
      context, weights, scores = self._attend(query, ctx, mask)
    h_tilde = None
    if self.tilde:
      w_out = Dense(query.shape[-1], self.angles, use_bias=False, name="w_out")
      tilde = lambda c, q: jnp.tanh(w_out(jnp.concatenate([c, q], -1)))
      # tilde_rows(tilde, context, query), where given, stands for tilde(context, query) and
      # what follows it: a caller that reads out only some rows (map_valid_rows) runs it there.
      h_tilde = tilde(context, query) if tilde_rows is None else tilde_rows(tilde, context, query)
    return Attended(context, weights, scores, h_tilde)

  def _attend(self, query: jax.Array, ctx: jax.Array, mask: jax.Array | None):
    shared = ctx.ndim == query.ndim
    if self.key_dim is None:
      keys, key_angles = ctx, self.angles
    else:
      keys, key_angles = Dense(self.key_dim, self.angles, name="key")(ctx), ()
    target = Dense(keys.shape[-1], angles_out=key_angles, use_bias=False, name="w_in")(query)
    score, read = (("...nc,...lc->...ln", "...ln,...nc->...lc") if shared else
                   ("...nc,...c->...n", "...n,...nc->...c"))
    F = _visual_part(ctx.shape[-1], self.angles)
    if F is not None and self.key_dim is None:
      scores = (jnp.einsum(score, keys[..., :F], target[..., :F])
                + jnp.einsum(score, keys[..., F:], target[..., F:]))
    else:
      scores = jnp.einsum(score, keys, target)
    if shared and mask is not None:
      mask = mask[..., None, :]
    weights = masked_softmax(scores, mask)
    if F is None:
      context = jnp.einsum(read, weights, ctx)
    else:
      context = jnp.concatenate([jnp.einsum(read, weights, ctx[..., :F]),
                                 jnp.einsum(read, weights, ctx[..., F:])], -1)
    return context, weights, scores


class Critic(nn.Module):
  """Value head: Linear, ReLU, Dropout, Linear -> one scalar per sample (REFERENCE A2)."""
  hidden: int
  rate: float

  @nn.compact
  def __call__(self, h: jax.Array, deterministic: bool) -> jax.Array:
    # h: (B, H) float32 -> (B,) float32
    x = nn.relu(nn.Dense(self.hidden)(h))
    x = Dropout(self.rate)(x, deterministic=deterministic)
    return nn.Dense(1)(x)[..., 0]
