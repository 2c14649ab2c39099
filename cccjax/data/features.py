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
from typing import Iterable, Mapping, Sequence

import numpy as np

from cccjax.constants import NUM_VIEWS

FORMAT = "cccjax-features"
VERSION = 1
ARRAY_FILE = "features.npy"
INDEX_FILE = "index.json"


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
  try:
    with open(index_path) as f:
      index = json.load(f)
  except json.JSONDecodeError as e:
    raise FeatureStoreError(f"{index_path}: malformed JSON ({e})") from None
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
