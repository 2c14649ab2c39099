"""orbax checkpoints of the whole TrainState: `latest` (the last two) and `best` (val_unseen SR).

Saves are synchronous and atomic (orbax writes a temporary directory and renames it), so a
killed run leaves either the previous or the new checkpoint, never half of one. A checkpoint
that still fails to restore is skipped with a warning for the one before it.

The state is stored packed: one flat array per dtype, and a manifest (every leaf's path, dtype
and shape, in order). orbax's cost is per array (about 3 ms each on CPU: 1.7 s for sf_ccc's 563
leaves, 0.04 s packed); the manifest is checked against the restore target's leaves, so a
checkpoint of another model is refused by name instead of being sliced into wrong shapes.
`load_tree` reads one back as a nested dict without a target.
"""

from __future__ import annotations

import json
import os
import warnings

import jax
import numpy as np
import orbax.checkpoint as ocp

from cccjax.errors import UsageError
from cccjax.train import TrainState

_MANIFEST = "manifest"  # present in packed checkpoints; format 1 stored one array per leaf


def _to_tree(state: TrainState) -> dict:
  # Typed keys are stored as their raw key data; the impl comes from the config.
  return dict(step=state.step, params=state.params, opt_state=state.opt_state,
              baselines=state.baselines, key=jax.random.key_data(state.key))


def _from_tree(tree: dict, like: TrainState) -> TrainState:
  impl = jax.random.key_impl(like.key)
  return TrainState(step=tree["step"], params=tree["params"], opt_state=tree["opt_state"],
                    baselines=tree["baselines"], key=jax.random.wrap_key_data(tree["key"], impl=impl))


def _host(x) -> np.ndarray:
  # A replicated array's local replica (every process holds all of it).
  return np.asarray(x.addressable_data(0) if isinstance(x, jax.Array) else x)


def _key_name(k) -> str | int:
  # DictKey .key, GetAttrKey .name (optax's namedtuples), SequenceKey .idx
  for attr in ("key", "name", "idx"):
    if hasattr(k, attr):
      return getattr(k, attr)
  return str(k)


def _manifest(tree) -> list:
  """[[path, dtype, shape], ...] of every leaf in flattening order; a path is a list of names."""
  return [[[_key_name(k) for k in p], np.dtype(x.dtype).name, list(np.shape(x))]
          for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]]


def pack(tree) -> dict:
  """A pytree of arrays -> {"arrays": {dtype: flat array}, "manifest": JSON bytes as uint8}.
  Zero-size leaves are listed in the manifest only (orbax refuses zero-size arrays)."""
  groups: dict[str, list[np.ndarray]] = {}
  for x in jax.tree.leaves(tree):
    x = _host(x)
    groups.setdefault(x.dtype.name, []).append(x.ravel())
  arrays = {dt: np.concatenate(xs) for dt, xs in groups.items()}
  manifest = json.dumps(_manifest(tree)).encode()  # paths need a second (cheap) flatten
  return dict(arrays={dt: a for dt, a in arrays.items() if a.size},
              manifest=np.frombuffer(manifest, np.uint8))


def unpack(packed: dict) -> tuple[list, list[np.ndarray]]:
  """-> (manifest, leaf values in manifest order)."""
  manifest = json.loads(bytes(np.asarray(packed[_MANIFEST])).decode())
  offset: dict[str, int] = {}
  leaves = []
  for _, dt, shape in manifest:
    size = int(np.prod(shape))
    start = offset.get(dt, 0)
    flat = packed["arrays"][dt][start:start + size] if size else np.zeros(0, dt)
    leaves.append(flat.reshape(shape))
    offset[dt] = start + size
  return manifest, leaves


# The reward baselines before they were typed (terms.Baselines): a dict of running means and counts.
_UNTYPED_BASELINES = dict(f=("cycle_a", "mean"), nf=("cycle_a", "count"), s=("cycle_x", "mean"),
                          ns=("cycle_x", "count"), u=("cycle_u", "mean"), nu=("cycle_u", "count"),
                          p=("aps", "mean"), np=("aps", "count"))


def _agents(manifest: list) -> set:
  return {m[0][1] for m in manifest if len(m[0]) > 1 and m[0][0] == "params"}


def _upgraded(saved: list, leaves: list, expected: list) -> tuple[list, list]:
  """An older checkpoint's leaves under this version's names, in this version's order, where
  only their names changed (the untyped reward baselines) or it also holds agents that this
  version's state leaves out (presets that never train them: train.agents_of; their
  parameters and moments were never updated); any other manifest as it is."""
  if saved == expected:
    return saved, leaves
  rename = lambda path: (["baselines", *_UNTYPED_BASELINES[path[1]]] if len(path) == 2 and
                         path[0] == "baselines" and path[1] in _UNTYPED_BASELINES else path)
  unheld = _agents(saved) - _agents(expected)
  unheld_leaf = lambda path: path[0] in ("params", "opt_state") and not unheld.isdisjoint(path)
  by_name = {tuple(rename(m[0])): ([rename(m[0]), *m[1:]], x) for m, x in zip(saved, leaves)
             if not unheld_leaf(m[0])}
  if set(by_name) != {tuple(m[0]) for m in expected}:
    return saved, leaves
  pairs = [by_name[tuple(m[0])] for m in expected]
  return [m for m, _ in pairs], [x for _, x in pairs]


def _check_manifest(directory: str, step: int, saved: list, expected: list) -> None:
  if saved == expected:
    return
  name = lambda m: "/".join(map(str, m[0]))
  names = {name(m): m for m in saved}
  for m in expected:
    if name(m) not in names:
      why = f"it has no leaf {name(m)}"
      break
    if names[name(m)] != m:
      got = names[name(m)]
      why = f"leaf {name(m)} is {got[1]}{got[2]}, expected {m[1]}{m[2]}"
      break
  else:
    why = f"it holds {len(saved)} leaves, expected {len(expected)}"
  raise ValueError(f"{directory}: checkpoint {step} is not of this model ({why})")


class Checkpoints:
  def __init__(self, directory: str, max_to_keep: int = 2):
    self.directory = os.path.abspath(directory)
    self.manager = ocp.CheckpointManager(
        self.directory, options=ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False),
        item_handlers=ocp.StandardCheckpointHandler())  # known before a save: item_metadata

  def steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def save(self, state: TrainState, step: int | None = None) -> None:
    step = int(state.step) if step is None else step
    self.manager.save(step, args=ocp.args.StandardSave(pack(_to_tree(state))), force=True)
    self.manager.wait_until_finished()

  def discard_after(self, step: int) -> None:
    """Deletes the checkpoints of steps after `step`: those of a killed run past the step it
    resumes from, which the resumed run saves again (a save of an existing step is refused)."""
    for s in self.steps():
      if s > step:
        self.manager.delete(s)

  def _metadata(self, step: int) -> dict:
    meta = self.manager.item_metadata(step)
    return dict(getattr(meta, "tree", meta))

  def _read(self, step: int, meta: dict) -> dict:
    """A packed checkpoint ({"arrays", "manifest"}) as numpy."""
    abstract = jax.tree.map(lambda m: np.zeros(m.shape, m.dtype), meta)
    return self.manager.restore(step, args=ocp.args.StandardRestore(abstract))

  def _read_format1(self, step: int, template: dict) -> list:
    """Format 1's leaves (one array each; zero-size ones were left out), in template order."""
    empty = lambda x: x.size == 0
    abstract = jax.tree.map(lambda x: None if empty(x) else ocp.utils.to_shape_dtype_struct(x),
                            template)
    tree = self.manager.restore(step, args=ocp.args.StandardRestore(abstract))
    return [np.zeros(t.shape, t.dtype) if x is None else _host(x) for t, x in zip(
        jax.tree.leaves(template), jax.tree.leaves(tree, is_leaf=lambda x: x is None))]

  def load_tree(self, step: int | None = None) -> dict:
    """A checkpoint (default: the newest) as a nested dict of numpy arrays, without a target:
    {"step", "params", "opt_state", "baselines", "key"} (the key as raw key data)."""
    if step is None:
      steps = self.steps()
      if not steps:
        raise ValueError(f"{self.directory}: no checkpoint")
      step = steps[-1]
    meta = self._metadata(step)
    if _MANIFEST not in meta:
      raise ValueError(f"{self.directory}: checkpoint {step} predates packed checkpoints;"
                       " restore it with a target (Checkpoints.restore)")
    manifest, leaves = unpack(self._read(step, meta))
    out: dict = {}
    for (path, _, _), x in zip(manifest, leaves):
      node = out
      for k in path[:-1]:
        node = node.setdefault(k, {})
      node[path[-1]] = x
    return out

  def restore(self, like: TrainState, step: int | None = None) -> TrainState | None:
    """The newest restorable checkpoint (or `step`), shaped and placed like `like`; None if
    there is none."""
    template = _to_tree(like)
    candidates = [step] if step is not None else self.steps()[::-1]
    for s in candidates:
      try:
        meta = self._metadata(s)
        if _MANIFEST in meta:
          expected = _manifest(template)
          manifest, leaves = _upgraded(*unpack(self._read(s, meta)), expected)
          _check_manifest(self.directory, s, manifest, expected)
        else:
          leaves = self._read_format1(s, template)
        flat, treedef = jax.tree.flatten(template)
        placed = [jax.make_array_from_process_local_data(t.sharding, np.asarray(v, t.dtype),
                                                         t.shape) for t, v in zip(flat, leaves)]
        return _from_tree(jax.tree.unflatten(treedef, placed), like)
      except Exception as err:  # noqa: BLE001 - any unreadable checkpoint falls back
        warnings.warn(f"{self.directory}: checkpoint {s} could not be restored ({type(err).__name__}:"
                      f" {err}); falling back to the previous one")
    return None

  def resume(self, like: TrainState) -> TrainState | None:
    """The newest restorable checkpoint of a run being resumed; None where the run saved none.
    Where it saved some and none restores (another model, another version's layout), an error:
    starting again from the initial state would write over that run's checkpoints."""
    state = self.restore(like)
    if state is None and self.steps():
      raise UsageError(f"{self.directory}: none of the checkpoints (steps "
                       f"{', '.join(map(str, self.steps()))}) restores into this model (the"
                       " warnings above say why); use another --workdir")
    return state

  def close(self) -> None:
    self.manager.close()
