"""One call from a data directory in the R2R layout to everything the simulator and agents need.

Layout (real R2R and the synthetic world alike):
  DIR/connectivity/<scan>_connectivity.json   DIR/annotations/R2R_<split>.json
  DIR/vocab/train_vocab.txt                   DIR/features/ (optional feature store)
  DIR/annotations/unlabeled_scans.txt (optional): scans in no split whose paths augmentation may
  sample (cycle_u, BT, APS), one per line
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from typing import Mapping, Sequence

import numpy as np

from cccjax.constants import SPLITS
from cccjax.data import features as feature_store
from cccjax.data import graphs, r2r, vocab


@dataclasses.dataclass(frozen=True)
class Dataset:
  root: str
  arrays: Mapping[str, np.ndarray]  # padded graph tensors (numpy)
  index: graphs.GraphIndex
  vocab: vocab.Vocab
  splits: Mapping[str, r2r.Episodes]
  features: np.ndarray | None  # (R, 36, F) memory-mapped store, None for angle features only
  feat_row: np.ndarray  # (S, N) int32 store row of every viewpoint
  unlabeled_scans: tuple[str, ...] = ()  # DIR/annotations/unlabeled_scans.txt

  @property
  def feature_dim(self) -> int:
    return 0 if self.features is None else int(self.features.shape[-1])

  def graphs(self) -> graphs.Graphs:
    return graphs.to_device(self.arrays, self.feat_row)

  def split_scans(self, split: str) -> list[str]:
    return sorted({self.index.scans[s] for s in self.splits[split].scan})

  def augmentation_scans(self) -> list[str]:
    """Where unlabeled paths are sampled: the train scans and the unlabeled ones."""
    return sorted(set(self.split_scans("train")) | set(self.unlabeled_scans))


UNLABELED_SCANS = os.path.join("annotations", "unlabeled_scans.txt")


def read_unlabeled_scans(root: str, index: graphs.GraphIndex,
                         splits: Mapping[str, r2r.Episodes]) -> tuple[str, ...]:
  """DIR/annotations/unlabeled_scans.txt's scans (none when absent). Each needs a graph and must
  hold no episode of an evaluation split (val_unseen, test): augmenting there would train on the
  houses that selection and scoring read."""
  path = os.path.join(root, UNLABELED_SCANS)
  if not os.path.exists(path):
    return ()
  held = {index.scans[s]: name for name, e in splits.items() if name not in ("train", "val_seen")
          for s in np.unique(e.scan)}
  with open(path) as f:
    scans = [line.strip() for line in f]
  for n, scan in enumerate(scans, 1):
    if scan:
      index.scan_id(scan, f"{path}: line {n}: ")
      if scan in held:
        raise r2r.EpisodeError(f"{path}: line {n}: scan {scan!r} holds {held[scan]} episodes;"
                               " augmentation there would train on evaluation houses")
  return tuple(s for s in scans if s)


def resolve_features(root: str, features: str | None) -> str | None:
  """'auto' -> DIR/features when present; 'none'/None -> no visual features; else a store path."""
  if features in (None, "none"):
    return None
  if features == "auto":
    path = os.path.join(root, "features")
    return path if os.path.exists(os.path.join(path, feature_store.INDEX_FILE)) else None
  if not os.path.exists(features):
    raise FileNotFoundError(f"{features}: feature store not found")
  return features


def load_dataset(root: str, splits: Sequence[str] = SPLITS, features: str | None = "auto",
                 cache_dir: str | None = None, vocab_file: str = "train_vocab.txt",
                 quiet_truncation: bool = True, tfds_dir: str | None = None) -> Dataset:
  """Graphs (cached), vocabulary, episodes of `splits` and the feature store of a data directory.

  With `tfds_dir`, the splits are read through the prepared TFDS dataset (`tfds_r2r`), else
  straight from the JSON files; both give identical episodes.
  """
  if not os.path.isdir(root):
    raise FileNotFoundError(f"{root}: data directory not found")
  arrays, index = graphs.load_graphs(os.path.join(root, "connectivity"), cache_dir=cache_dir)
  voc = vocab.load_vocab(os.path.join(root, "vocab", vocab_file))
  episodes = {}
  for split in splits:
    path = os.path.join(root, "annotations", f"R2R_{split}.json")
    with warnings.catch_warnings():
      if quiet_truncation:  # the count is kept on Episodes.num_truncated
        warnings.simplefilter("ignore")
      if tfds_dir is None:
        episodes[split] = r2r.load_episodes(path, index, voc)
      else:
        from cccjax.data import tfds_r2r  # deferred: importing TFDS costs seconds
        episodes[split] = tfds_r2r.load_episodes(root, split, index, voc, tfds_dir)
    r2r.check_path_edges(episodes[split], arrays, path)
  store_path = resolve_features(root, features)
  feats, rows = None, None
  if store_path is not None:
    store = feature_store.open_store(store_path)
    feats, rows = store.features, store.row
  return Dataset(root=root, arrays=arrays, index=index, vocab=voc, splits=episodes,
                 features=feats, feat_row=graphs.feature_row_table(arrays, index, rows),
                 unlabeled_scans=read_unlabeled_scans(root, index, episodes))
