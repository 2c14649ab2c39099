"""R2R-layout split files as a TFDS dataset in array_record format (no TensorFlow needed).

One example per path record, exactly the JSON record's fields, so reading back goes through the
same validation and tokenisation as the JSON files (`r2r.episodes_from_items`). The builder config
is named after the source directory and a hash of its split files: a changed file is a new
dataset, never a stale one. Read with `as_data_source()`: random access, no `tf.data`.
"""

from __future__ import annotations

import hashlib
import os
from typing import Sequence

import numpy as np
import tensorflow_datasets as tfds

from cccjax.constants import SPLITS
from cccjax.data import r2r
from cccjax.data.graphs import GraphIndex
from cccjax.data.vocab import Vocab


def available_splits(source_dir: str) -> tuple[str, ...]:
  return tuple(s for s in SPLITS
               if os.path.exists(os.path.join(source_dir, "annotations", f"R2R_{s}.json")))


def _split_files(source_dir: str, splits: Sequence[str]) -> dict[str, str]:
  files = {s: os.path.join(source_dir, "annotations", f"R2R_{s}.json") for s in splits}
  for s, f in files.items():
    if not os.path.exists(f):
      raise r2r.EpisodeError(f"{f}: split file missing")
  return files


def config_name(source_dir: str, splits: Sequence[str]) -> str:
  h = hashlib.sha256()
  for s, f in sorted(_split_files(source_dir, splits).items()):
    h.update(s.encode())
    with open(f, "rb") as fh:
      h.update(hashlib.sha256(fh.read()).digest())
  base = "".join(c if c.isalnum() else "_" for c in os.path.basename(os.path.abspath(source_dir)))
  return f"{base.lower()}_{h.hexdigest()[:12]}"


class R2RSplits(tfds.core.GeneratorBasedBuilder):
  """The path records of R2R-format split files."""

  VERSION = tfds.core.Version("1.0.0")
  RELEASE_NOTES = {"1.0.0": "Path records of R2R_<split>.json, one example per record."}

  def __init__(self, *, source_dir: str, splits: Sequence[str], **kwargs):
    self._source_dir = source_dir
    self._splits = tuple(splits)
    config = tfds.core.BuilderConfig(name=config_name(source_dir, splits))
    super().__init__(config=config, file_format="array_record", **kwargs)

  def _info(self) -> tfds.core.DatasetInfo:
    return self.dataset_info_from_configs(features=tfds.features.FeaturesDict({
        "order": np.int64,  # position in the JSON file (TFDS shuffles storage order)
        "path_id": np.int64,
        "scan": tfds.features.Text(),
        "path": tfds.features.Sequence(tfds.features.Text()),
        "heading": np.float64,
        "instructions": tfds.features.Sequence(tfds.features.Text()),
    }))

  def _split_generators(self, dl_manager):
    del dl_manager  # local files only
    return {s: self._generate_examples(f)
            for s, f in _split_files(self._source_dir, self._splits).items()}

  def _generate_examples(self, path):
    items = r2r.read_split(path)
    for i, item in enumerate(items):
      # Malformed records are stored as they are and rejected on reading, naming the record.
      yield i, dict(order=i, path_id=int(item.get("path_id", -1)), scan=str(item.get("scan", "")),
                    path=list(item.get("path", [])), heading=float(item.get("heading", np.nan)),
                    instructions=list(item.get("instructions", [])))


def prepare(source_dir: str, tfds_dir: str, splits: Sequence[str] | None = None) -> R2RSplits:
  """Builds the dataset once (default: every split file the directory has), then reuses it."""
  splits = available_splits(source_dir) if splits is None else splits
  builder = R2RSplits(source_dir=source_dir, splits=splits, data_dir=tfds_dir)
  builder.download_and_prepare(download_config=tfds.download.DownloadConfig(
      download_mode=tfds.download.GenerateMode.REUSE_DATASET_IF_EXISTS))
  return builder


def _text(x) -> str:
  return x.decode("utf-8") if isinstance(x, bytes) else str(x)


def load_episodes(source_dir: str, split: str, index: GraphIndex, vocab: Vocab, tfds_dir: str,
                  **kwargs) -> r2r.Episodes:
  """Episodes of one split, read through the prepared TFDS dataset."""
  builder = prepare(source_dir, tfds_dir)
  source = builder.as_data_source(split=split)
  records = sorted((source[i] for i in range(len(source))), key=lambda r: int(r["order"]))
  items = [dict(path_id=int(r["path_id"]), scan=_text(r["scan"]),
                path=[_text(v) for v in r["path"]], heading=float(r["heading"]),
                instructions=[_text(t) for t in r["instructions"]]) for r in records]
  where = os.path.join(source_dir, "annotations", f"R2R_{split}.json")
  return r2r.episodes_from_items(items, where, index, vocab, **kwargs)
