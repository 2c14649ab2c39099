"""Data parallelism over a mesh of every device: batches split along 'data', the rest replicated.

One device is a one-device mesh and takes the same code path. With several processes
(`jax.distributed.initialize`), the mesh spans every process's devices; each process builds the
same global batch from the seed and transfers only the rows its own devices hold.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

DATA = "data"  # the mesh axis the batch is split along


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
  """A 1-D mesh over `devices` (default: every device of every process)."""
  devices = jax.devices() if devices is None else list(devices)
  # Auto axes: XLA propagates shardings through the model code, which stays sharding-agnostic.
  return jax.make_mesh((len(devices),), (DATA,), axis_types=(AxisType.Auto,), devices=devices)


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec(DATA))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec())


def check_divisible(mesh: Mesh, size: int, what: str = "batch size") -> None:
  if size % mesh.size:
    raise ValueError(f"{what} {size} does not divide over the {mesh.size} devices of the mesh;"
                     f" use a multiple of {mesh.size}")


def process_rows(mesh: Mesh, size: int) -> slice:
  """The rows of a (size, ...) batch that this process's devices hold."""
  check_divisible(mesh, size)
  index = batch_sharding(mesh).addressable_devices_indices_map((size,))
  starts = sorted(ix[0].indices(size)[0] for ix in index.values())
  per_device = size // mesh.size
  rows = slice(starts[0], starts[-1] + per_device)
  # make_array_from_process_local_data expects one contiguous block per process.
  if rows.stop - rows.start != per_device * len(index):
    raise ValueError(f"the devices of process {jax.process_index()} are not contiguous in the mesh")
  return rows


def shard_batch(mesh: Mesh, batch: Any) -> Any:
  """Global host batch (a pytree of (B, ...) arrays, the same on every process) -> arrays split
  along the leading axis; this process transfers only its own rows."""
  sharding = batch_sharding(mesh)

  def put(x):
    x = np.asarray(x)
    rows = process_rows(mesh, x.shape[0])
    return jax.make_array_from_process_local_data(sharding, x[rows], x.shape)

  return jax.tree.map(put, batch)


def replicate(mesh: Mesh, tree: Any) -> Any:
  """A copy of `tree` on every device of the mesh (every process passes the same values)."""
  sharding = replicated(mesh)

  def put(x):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):  # typed keys travel as key data
      return jax.random.wrap_key_data(put(jax.random.key_data(x)), impl=jax.random.key_impl(x))
    # Not device_put: with several processes the target devices are not all addressable.
    return jax.make_array_from_process_local_data(sharding, np.asarray(x), np.shape(x))

  return jax.tree.map(put, tree)


def is_primary() -> bool:
  """The process that writes the run directory's files."""
  return jax.process_index() == 0


def sync(name: str) -> None:
  """A barrier across processes (nothing with one process)."""
  if jax.process_count() > 1:
    multihost_utils.sync_global_devices(name)


def broadcast(value: Any) -> Any:
  """Process 0's value on every process, as numpy (numbers, arrays and pytrees of them)."""
  return multihost_utils.broadcast_one_to_all(value)


def local_copy(tree: Any) -> Any:
  """This process's copy of a replicated tree, on one of its own devices: evaluation then runs
  in every process alone, with no cross-process collectives."""
  return jax.tree.map(lambda x: x.addressable_data(0), tree)
