"""Split files through the TFDS array_record builder equal the JSON path, without TensorFlow."""

import json
import os
import shutil
import sys

import numpy as np
import pytest

from cccjax.data import r2r, tfds_r2r


def test_tfds_episodes_equal_json(r2r_dir, r2r_graphs, r2r_vocab, tmp_path):
  _, index = r2r_graphs
  src = tmp_path / "r2r"
  (src / "annotations").mkdir(parents=True)
  shutil.copy(os.path.join(r2r_dir, "annotations", "R2R_val_seen.json"), src / "annotations")
  got = tfds_r2r.load_episodes(str(src), "val_seen", index, r2r_vocab, str(tmp_path / "tfds"))
  want = r2r.load_episodes(str(src / "annotations" / "R2R_val_seen.json"), index, r2r_vocab)
  assert got.instr_ids == want.instr_ids
  for field in ("scan", "start", "goal", "path", "path_len", "tokens", "heading"):
    np.testing.assert_array_equal(getattr(got, field), getattr(want, field))
  assert "tensorflow" not in sys.modules


def test_changed_split_file_is_a_new_dataset(r2r_dir, tmp_path):
  src = tmp_path / "r2r"
  (src / "annotations").mkdir(parents=True)
  f = src / "annotations" / "R2R_val_seen.json"
  shutil.copy(os.path.join(r2r_dir, "annotations", "R2R_val_seen.json"), f)
  before = tfds_r2r.config_name(str(src), ["val_seen"])
  items = json.loads(f.read_text())
  items[0]["instructions"][0] = "walk straight and stop ."
  f.write_text(json.dumps(items))
  assert tfds_r2r.config_name(str(src), ["val_seen"]) != before


def test_bad_record_named_on_read(r2r_graphs, r2r_vocab, r2r_dir, tmp_path):
  _, index = r2r_graphs
  src = tmp_path / "r2r"
  (src / "annotations").mkdir(parents=True)
  items = json.load(open(os.path.join(r2r_dir, "annotations", "R2R_val_seen.json")))[:3]
  items[2]["path"][1] = "0" * 32
  (src / "annotations" / "R2R_val_seen.json").write_text(json.dumps(items))
  with pytest.raises(r2r.EpisodeError, match=r"R2R_val_seen.json: record 2 .*viewpoint '0+'"):
    tfds_r2r.load_episodes(str(src), "val_seen", index, r2r_vocab, str(tmp_path / "tfds"))
