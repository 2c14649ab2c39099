"""The sweep: one table over seeds, and the same seed twice gives identical metrics."""

import csv
import json

import pytest

from experiments import sweep

pytestmark = pytest.mark.slow  # train steps compile here: deselect with -m 'not slow'


def test_sweep_over_seeds_with_repeat_check(tiny_world_dir, tmp_path, capsys):
  # Angle features only: the runs also train, checkpoint and evaluate agents whose visual
  # weights have zero size (a non-finite loss would stop a run with exit code 3).
  out = tmp_path / "sweep"
  rc = sweep.main(["--preset", "sf_base", "--seeds", "0", "1", "--scale", "smoke", "--steps", "4",
                   "--out", str(out), "--data_dir", tiny_world_dir, "--check-repeat",
                   "--features", "none", "--cache_dir", str(tmp_path / "cache")])
  assert rc == 0
  assert json.loads((out / "sf_base-seed0" / "config.json").read_text())["feature_dim"] == 0
  rows = list(csv.DictReader(open(out / "sweep.csv")))
  assert [r["seed"] for r in rows] == ["0", "1"] and {r["preset"] for r in rows} == {"sf_base"}
  table = (out / "sweep.md").read_text()
  assert "| sf_base | 2 |" in table and " ± " in table
  assert "trained twice gives identical metrics" in table
  # Different seeds are different runs.
  assert rows[0] != rows[1]
  # --collect trains nothing: the same table from the finished runs, and the others named.
  assert sweep.main(["--preset", "sf_base", "--seeds", "0", "1", "5", "--out", str(out),
                     "--collect"]) == 0
  collected = (out / "sweep.md").read_text()
  assert collected.split("\n\nNot finished")[0] == table.split("\n\nReproducibility")[0]
  assert "Not finished: sf_base seed 5." in collected and not (out / "sf_base-seed5").exists()
  assert sweep.main(["--preset", "sf_ccc", "--out", str(out), "--collect"]) == 2
  assert "no finished run" in capsys.readouterr().err
  # The same directory asked for another protocol (here: steps) is refused before any training.
  before = (out / "sf_base-seed0" / "metrics.jsonl").read_text()
  with pytest.raises(SystemExit) as exit_:
    sweep.main(["--preset", "sf_base", "--seeds", "0", "--scale", "smoke", "--steps", "5",
                "--out", str(out), "--data_dir", tiny_world_dir, "--features", "none"])
  assert exit_.value.code == 2
  err = capsys.readouterr().err
  assert "sf_base-seed0 holds a run of another protocol" in err and "steps 4 (this sweep: 5)" in err
  assert (out / "sf_base-seed0" / "metrics.jsonl").read_text() == before
  # Best-checkpoint rows read the test split's scores of the checkpoint chosen on val_unseen.
  assert sweep.main(["--preset", "sf_base", "--seeds", "0", "1", "--out", str(out), "--collect",
                     "--split", "test", "--checkpoint", "best"]) == 0
  best = list(csv.DictReader(open(out / "sweep.csv")))
  res = json.loads((out / "sf_base-seed0" / "results.json").read_text())
  assert float(best[0]["sr"]) == pytest.approx(res["selected"]["test"]["follower"]["sr"])
