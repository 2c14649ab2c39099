"""Packed checkpoints: a state comes back bit for bit, typed and placed like the target; a
checkpoint of another model is refused by leaf name; format 1's one-array-per-leaf ones restore."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest

from cccjax import checkpoint, parallel
from cccjax.errors import UsageError
from cccjax.train import TrainState


def _state(seed=0, width=3):
  """A small TrainState with what a real one holds: nested params, optax's namedtuple states,
  several dtypes, a zero-size leaf (an angle-only creator's visual weights) and a typed key."""
  rng = np.random.default_rng(seed)
  params = dict(follower=dict(w=rng.normal(size=(width, 2)).astype(np.float32),
                              empty=np.zeros((0, 4), np.float32)),
                speaker=dict(emb=rng.normal(size=(5,)).astype(np.float32)))
  opt_state = optax.adam(1e-3).init(params)
  tree = dict(step=np.int32(seed + 7), params=params, opt_state=opt_state,
              baselines=dict(f=rng.normal(size=2).astype(np.float32), n=np.float32(3)))
  tree = parallel.replicate(parallel.make_mesh(), tree)
  return TrainState(key=jax.random.key(seed, impl="rbg"), **tree)


def _leaves(state):
  return [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
                     else x) for x in jax.tree.leaves(state)]


def test_packed_round_trip_is_exact_typed_and_placed(tmp_path):
  state = _state(1)
  store = checkpoint.Checkpoints(str(tmp_path / "ckpt"))
  store.save(state)
  like = _state(2)  # the same shapes, other values
  back = checkpoint.Checkpoints(str(tmp_path / "ckpt")).restore(like)
  assert jax.tree.structure(back) == jax.tree.structure(state)
  for x, y, t in zip(jax.tree.leaves(back), jax.tree.leaves(state), jax.tree.leaves(like),
                     strict=True):
    assert x.dtype == y.dtype and x.shape == y.shape and x.sharding == t.sharding
  for x, y in zip(_leaves(back), _leaves(state), strict=True):
    np.testing.assert_array_equal(x, y)
  assert jax.random.key_impl(back.key) == jax.random.key_impl(like.key)
  # One array per dtype on disk, whatever the number of leaves.
  stored = store.manager.item_metadata(int(state.step))
  assert sorted(dict(getattr(stored, "tree", stored))["arrays"]) == ["float32", "int32", "uint32"]
  # Read back without a target: nested dicts by name.
  tree = store.load_tree()
  np.testing.assert_array_equal(tree["params"]["follower"]["w"], _leaves(state.params)[1])
  assert tree["params"]["follower"]["empty"].shape == (0, 4) and int(tree["step"]) == 8
  np.testing.assert_array_equal(tree["opt_state"][0]["mu"]["speaker"]["emb"],
                                np.asarray(state.opt_state[0].mu["speaker"]["emb"]))


def test_a_checkpoint_of_another_model_is_refused_by_leaf(tmp_path):
  checkpoint.Checkpoints(str(tmp_path)).save(_state(0, width=3))
  # The first leaf that differs, in flattening order (the optimizer's moments come first).
  with pytest.warns(UserWarning, match=r"not of this model \(leaf opt_state/0/mu/follower/w is "
                                       r"float32\[3, 2\], expected float32\[4, 2\]\)"):
    assert checkpoint.Checkpoints(str(tmp_path)).restore(_state(0, width=4)) is None
  # A resumed run whose checkpoints none restores stops, rather than start over on them.
  with pytest.warns(UserWarning), pytest.raises(UsageError,
                                                match=r"none of the checkpoints \(steps 7\)"):
    checkpoint.Checkpoints(str(tmp_path)).resume(_state(0, width=4))
  assert checkpoint.Checkpoints(str(tmp_path / "none")).resume(_state(0, width=4)) is None


def test_a_format_1_checkpoint_restores(tmp_path):
  # Format 1 (cccjax format 1 run directories): every leaf its own array, zero-size ones left out.
  state = _state(3)
  tree = dict(step=state.step, params=state.params, opt_state=state.opt_state,
              baselines=state.baselines, key=jax.random.key_data(state.key))
  tree = jax.tree.map(lambda x: None if x.size == 0 else x, tree)
  with ocp.CheckpointManager(str(tmp_path), options=ocp.CheckpointManagerOptions(
      create=True, enable_async_checkpointing=False)) as old:
    old.save(10, args=ocp.args.StandardSave(tree))
    old.wait_until_finished()
  back = checkpoint.Checkpoints(str(tmp_path)).restore(_state(4))
  for x, y in zip(_leaves(back), _leaves(state), strict=True):
    np.testing.assert_array_equal(x, y)
  with pytest.raises(ValueError, match="predates packed checkpoints"):
    checkpoint.Checkpoints(str(tmp_path)).load_tree()
  with pytest.raises(ValueError, match="no checkpoint"):
    checkpoint.Checkpoints(str(tmp_path / "none")).load_tree()


def test_pack_unpack_keeps_order_across_dtypes():
  tree = dict(a=jnp.arange(3, dtype=jnp.int32), b=jnp.ones((2, 2)), c=jnp.arange(2, dtype=jnp.int32))
  manifest, leaves = checkpoint.unpack(checkpoint.pack(tree))
  assert [m[0] for m in manifest] == [["a"], ["b"], ["c"]]
  for x, y in zip(leaves, jax.tree.leaves(tree), strict=True):
    np.testing.assert_array_equal(x, np.asarray(y))


def test_a_checkpoint_with_untyped_reward_baselines_restores_into_the_typed_ones(tmp_path):
  """Checkpoints from before terms.Baselines held the running means and counts as a dict
  (f, nf: Δ^A; s, ns: Δ^X; u, nu: Δ^{A'}); a run saved then resumes with the same values."""
  from cccjax import terms
  old = _state(1)
  rng = np.random.default_rng(5)
  values = {k: rng.normal(size=(2,) if k in ("f", "nf", "s", "ns") else ()).astype(np.float32)
            for k in ("f", "nf", "s", "ns", "u", "nu")}
  mesh = parallel.make_mesh()
  old = old.replace(baselines=parallel.replicate(mesh, values))
  checkpoint.Checkpoints(str(tmp_path)).save(old)
  like = old.replace(baselines=parallel.replicate(mesh, terms.Baselines.zeros(aps=False)))
  back = checkpoint.Checkpoints(str(tmp_path)).restore(like)
  bl = back.baselines
  for name, mean, count in (("cycle_a", "f", "nf"), ("cycle_x", "s", "ns"), ("cycle_u", "u", "nu")):
    np.testing.assert_array_equal(np.asarray(getattr(bl, name).mean), values[mean])
    np.testing.assert_array_equal(np.asarray(getattr(bl, name).count), values[count])
  for x, y in zip(_leaves(back.params), _leaves(old.params), strict=True):
    np.testing.assert_array_equal(x, y)


def test_a_checkpoint_with_agents_the_preset_no_longer_holds_restores(tmp_path):
  """A base preset's checkpoint saved before its state left out the agents it never trains
  (train.agents_of) holds a creator too: it restores without it, the rest bit for bit."""
  index = dict(creator=0, follower=1, speaker=2)

  def state(agents, seed):
    # Per-agent values and one Adam update, so that the moments are not zeros.
    rng = {a: np.random.default_rng([seed, index[a]]) for a in agents}
    params = {a: dict(w=rng[a].normal(size=(3, 2)).astype(np.float32)) for a in agents}
    grads = {a: dict(w=rng[a].normal(size=(3, 2)).astype(np.float32)) for a in agents}
    opt = optax.multi_transform({a: optax.adam(1e-3) for a in agents}, {a: a for a in agents})
    _, opt_state = opt.update(grads, opt.init(params), params)
    tree = parallel.replicate(parallel.make_mesh(), dict(
        step=np.int32(5), params=params, opt_state=opt_state, baselines=dict(n=np.float32(seed))))
    return TrainState(key=jax.random.key(seed, impl="rbg"), **tree)

  old = state(("creator", "follower", "speaker"), 1)
  checkpoint.Checkpoints(str(tmp_path)).save(old)
  back = checkpoint.Checkpoints(str(tmp_path)).restore(state(("follower", "speaker"), 2))
  assert set(back.params) == {"follower", "speaker"}
  for x, y in zip(_leaves(back), _leaves(state(("follower", "speaker"), 1)), strict=True):
    np.testing.assert_array_equal(x, y)
  # Not the other way: a checkpoint that lacks an agent the model holds is refused.
  checkpoint.Checkpoints(str(tmp_path / "b")).save(state(("follower", "speaker"), 3))
  with pytest.warns(UserWarning, match="not of this model"):
    assert checkpoint.Checkpoints(str(tmp_path / "b")).restore(old) is None
