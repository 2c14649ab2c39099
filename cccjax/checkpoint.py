"""orbax checkpoints of the whole TrainState: `latest` (the last two) and `best` (val_unseen SR).

Saves are synchronous and atomic (orbax writes a temporary directory and renames it), so a
killed run leaves either the previous or the new checkpoint, never half of one. A checkpoint
that still fails to restore is skipped with a warning for the one before it.
"""

from __future__ import annotations

import os
import warnings

import jax
import orbax.checkpoint as ocp

from cccjax.train import TrainState


def _to_tree(state: TrainState) -> dict:
  # Typed keys are stored as their raw key data; the impl comes from the config.
  return dict(step=state.step, params=state.params, opt_state=state.opt_state,
              baselines=state.baselines, key=jax.random.key_data(state.key))


def _drop_empty(tree: dict) -> dict:
  # orbax refuses zero-size arrays (the creator's visual weights when there are no visual
  # features); they hold no data, so they are left out and taken from the template on restore.
  return jax.tree.map(lambda x: None if x.size == 0 else x, tree)


def _fill_empty(tree: dict, like: dict) -> dict:
  return jax.tree.map(lambda x, y: y if x is None else x, tree, like, is_leaf=lambda x: x is None)


def _from_tree(tree: dict, like: TrainState) -> TrainState:
  impl = jax.random.key_impl(like.key)
  return TrainState(step=tree["step"], params=tree["params"], opt_state=tree["opt_state"],
                    baselines=tree["baselines"], key=jax.random.wrap_key_data(tree["key"], impl=impl))


class Checkpoints:
  def __init__(self, directory: str, max_to_keep: int = 2):
    self.directory = os.path.abspath(directory)
    self.manager = ocp.CheckpointManager(
        self.directory, options=ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=True, enable_async_checkpointing=False))

  def steps(self) -> list[int]:
    return sorted(self.manager.all_steps())

  def save(self, state: TrainState, step: int | None = None) -> None:
    step = int(state.step) if step is None else step
    self.manager.save(step, args=ocp.args.StandardSave(_drop_empty(_to_tree(state))), force=True)
    self.manager.wait_until_finished()

  def restore(self, like: TrainState, step: int | None = None) -> TrainState | None:
    """The newest restorable checkpoint (or `step`), shaped like `like`; None if there is none."""
    template = _to_tree(like)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _drop_empty(template))
    candidates = [step] if step is not None else self.steps()[::-1]
    for s in candidates:
      try:
        tree = self.manager.restore(s, args=ocp.args.StandardRestore(abstract))
        return _from_tree(_fill_empty(tree, template), like)
      except Exception as err:  # noqa: BLE001 - any unreadable checkpoint falls back
        warnings.warn(f"{self.directory}: checkpoint {s} could not be restored ({type(err).__name__}:"
                      f" {err}); falling back to the previous one")
    return None

  def close(self) -> None:
    self.manager.close()
