"""The feature store: 36 view features per viewpoint, memory-mapped from disk.

Layout of a store directory:
  features.npy   (R, 36, F) float16 or float32, row r holds viewpoint keys[r]
  index.json     {"format": "cccjax-features", "version": 1, "dim": F, "dtype": ..., "views": 36,
                  "keys": ["<scan>/<viewpoint>", ...], "source": free text}

Written by `tools/convert_features.py` (official TSV) and by the synthetic world generator.
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
from typing import Iterable, Mapping, Sequence

import numpy as np

from cccjax.constants import NUM_VIEWS
from cccjax.data.jsonio import read_json

FORMAT = "cccjax-features"
VERSION = 1
ARRAY_FILE = "features.npy"
INDEX_FILE = "index.json"
STORE_FILES = frozenset({ARRAY_FILE, INDEX_FILE})
STORE_DTYPES = ("float16", "float32")


class FeatureStoreError(ValueError):
  """A feature store that is missing, malformed or does not cover the graphs."""


def key(scan: str, viewpoint: str) -> str:
  return f"{scan}/{viewpoint}"


@dataclasses.dataclass(frozen=True)
class FeatureStore:
  path: str
  features: np.ndarray  # (R, 36, F) float16/float32, memory-mapped
  row: Mapping[str, int]  # "<scan>/<viewpoint>" -> row

  @property
  def dim(self) -> int:
    return int(self.features.shape[-1])

  def lookup(self, scan: str, viewpoint: str) -> int:
    try:
      return self.row[key(scan, viewpoint)]
    except KeyError:
      raise FeatureStoreError(
          f"{self.path}: no feature row for viewpoint {viewpoint!r} of scan {scan!r}") from None


def open_store(path: str) -> FeatureStore:
  """Opens a store written by `write_store`; the array is memory-mapped, not read."""
  index_path = os.path.join(path, INDEX_FILE)
  array_path = os.path.join(path, ARRAY_FILE)
  for p in (index_path, array_path):
    if not os.path.exists(p):
      raise FeatureStoreError(f"{path}: not a feature store ({os.path.basename(p)} missing)")
  index = read_json(index_path, FeatureStoreError, "missing")
  if index.get("format") != FORMAT or index.get("version") != VERSION:
    raise FeatureStoreError(
        f"{index_path}: field 'format'/'version' is {index.get('format')!r}/{index.get('version')!r},"
        f" expected {FORMAT!r}/{VERSION}")
  features = np.load(array_path, mmap_mode="r")
  keys = index["keys"]
  if features.ndim != 3 or features.shape[0] != len(keys) or features.shape[1] != NUM_VIEWS:
    raise FeatureStoreError(
        f"{array_path}: shape {features.shape} does not match index.json ({len(keys)} keys,"
        f" {NUM_VIEWS} views)")
  if features.shape[2] != index["dim"]:
    raise FeatureStoreError(
        f"{array_path}: feature dim {features.shape[2]} but index.json field 'dim' says {index['dim']}")
  return FeatureStore(path=path, features=features, row={k: i for i, k in enumerate(keys)})


def write_store(path: str, keys: Sequence[str], features: np.ndarray, source: str = "") -> None:
  """Writes a whole store at once (small stores: synthetic worlds, tests)."""
  features = np.asarray(features)
  if features.ndim != 3 or features.shape[1] != NUM_VIEWS or features.shape[0] != len(keys):
    raise FeatureStoreError(f"{path}: features of shape {features.shape} for {len(keys)} keys")
  if len(set(keys)) != len(keys):
    raise FeatureStoreError(f"{path}: duplicate keys")
  os.makedirs(path, exist_ok=True)
  np.save(os.path.join(path, ARRAY_FILE), features)
  write_index(path, keys, dim=features.shape[2], dtype=str(features.dtype), source=source)


def write_index(path: str, keys: Iterable[str], dim: int, dtype: str, source: str = "") -> None:
  index = dict(format=FORMAT, version=VERSION, dim=int(dim), dtype=dtype, views=NUM_VIEWS,
               keys=list(keys), source=source)
  with open(os.path.join(path, INDEX_FILE), "w") as f:
    json.dump(index, f)


def check_store_target(path: str, overwrite: bool) -> None:
  """Raises unless a new store may be put at `path`.

  Allowed: nothing there, an empty directory, or (only with `overwrite`) an existing store. A
  directory holding anything else is never replaced, so a mistyped path cannot delete user data.
  """
  if not os.path.lexists(path):
    return
  if os.path.islink(path) or not os.path.isdir(path):
    raise FeatureStoreError(f"{path}: exists and is not a directory; refusing to replace it")
  entries = set(os.listdir(path))
  if not entries:
    return
  if not entries <= STORE_FILES:
    raise FeatureStoreError(
        f"{path}: exists and is not a feature store (holds {sorted(entries - STORE_FILES)[:3]});"
        " refusing to replace it")
  if not overwrite:
    raise FeatureStoreError(f"{path}: a feature store already exists there; refusing to overwrite it")


def _fresh_dir(parent: str, prefix: str) -> str:
  """Creates a new uniquely named directory (mkdir honours the umask, unlike mkdtemp's 0700)."""
  while True:
    path = os.path.join(parent, f"{prefix}{secrets.token_hex(4)}")
    try:
      os.mkdir(path)
      return path
    except FileExistsError:
      continue


def _fsync(path: str) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


class StoreWriter:
  """Streams rows into a new store; nothing at `path` changes until `commit`.

  Rows go into a preallocated memory-mapped features.npy inside a hidden directory next to
  `path` (same file system, so the final rename is atomic). index.json is written last, so a
  killed writer leaves only that hidden directory, which never opens as a store. Use as a
  context manager: leaving the block without `commit` (an error, Ctrl-C) removes it.
  """

  def __init__(self, path: str, keys: Sequence[str], dim: int, dtype: str = "float16",
               source: str = "", overwrite: bool = False, flush_rows: int = 256):
    self.path = os.path.abspath(path)
    self.flush_rows = max(1, int(flush_rows))
    self.keys = list(keys)
    self.dim = int(dim)
    self.dtype = np.dtype(dtype)
    self.source = source
    self.overwrite = overwrite
    if self.dtype.name not in STORE_DTYPES:
      raise FeatureStoreError(f"{path}: dtype {self.dtype.name!r} not one of {STORE_DTYPES}")
    if self.dim <= 0:
      raise FeatureStoreError(f"{path}: feature dim must be positive, got {self.dim}")
    if len(set(self.keys)) != len(self.keys):
      raise FeatureStoreError(f"{path}: duplicate keys")
    check_store_target(self.path, overwrite)
    parent = os.path.dirname(self.path)
    os.makedirs(parent, exist_ok=True)
    self.tmp_path = _fresh_dir(parent, f".{os.path.basename(self.path)}.tmp-")
    self._written = 0
    try:
      self._array = np.lib.format.open_memmap(
          os.path.join(self.tmp_path, ARRAY_FILE), mode="w+", dtype=self.dtype,
          shape=(len(self.keys), NUM_VIEWS, self.dim))
    except BaseException:
      shutil.rmtree(self.tmp_path, ignore_errors=True)
      raise

  @property
  def rows_written(self) -> int:
    return self._written

  @property
  def nbytes(self) -> int:
    return len(self.keys) * NUM_VIEWS * self.dim * self.dtype.itemsize

  def append(self, values: np.ndarray) -> None:
    """Writes the next row (36, dim), cast to the store dtype; rows follow `keys` order."""
    if self._array is None:
      raise FeatureStoreError(f"{self.path}: writer already closed")
    if self._written >= len(self.keys):
      raise FeatureStoreError(f"{self.path}: more rows than the {len(self.keys)} keys")
    values = np.asarray(values)
    if values.shape != (NUM_VIEWS, self.dim):
      raise FeatureStoreError(
          f"{self.path}: row {self._written} ({self.keys[self._written]}) has shape {values.shape},"
          f" expected {(NUM_VIEWS, self.dim)}")
    self._array[self._written] = values
    self._written += 1
    if self._written % self.flush_rows == 0:
      self._array.flush()  # bounds the dirty pages a multi-GB store piles up in memory

  def commit(self) -> None:
    """Flushes the array, writes index.json and moves the store into place."""
    if self._array is None:
      raise FeatureStoreError(f"{self.path}: writer already closed")
    if self._written != len(self.keys):
      raise FeatureStoreError(
          f"{self.path}: only {self._written} of {len(self.keys)} rows were written")
    self._array.flush()
    self._array = None  # drops the mapping before the file is renamed
    _fsync(os.path.join(self.tmp_path, ARRAY_FILE))
    write_index(self.tmp_path, self.keys, dim=self.dim, dtype=self.dtype.name, source=self.source)
    _fsync(os.path.join(self.tmp_path, INDEX_FILE))
    check_store_target(self.path, self.overwrite)  # again: something may have appeared meanwhile
    old = None
    if os.path.isdir(self.path) and os.listdir(self.path):
      old = _fresh_dir(os.path.dirname(self.path), f".{os.path.basename(self.path)}.old-")
      os.rename(self.path, old)  # onto the empty placeholder, so the name stays reserved
    os.rename(self.tmp_path, self.path)  # POSIX rename replaces an empty directory
    if old is not None:
      shutil.rmtree(old, ignore_errors=True)

  def abort(self) -> None:
    """Discards everything written; `path` is left as it was."""
    self._array = None
    shutil.rmtree(self.tmp_path, ignore_errors=True)

  def __enter__(self) -> "StoreWriter":
    return self

  def __exit__(self, *exc) -> None:
    if os.path.isdir(self.tmp_path):  # not committed (an error, or no commit call)
      self.abort()
