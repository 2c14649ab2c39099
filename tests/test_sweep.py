"""The sweep: one table over seeds, and the same seed twice gives identical metrics."""

import csv
import json

import pytest

from conftest import unresolved
from test_convert_features import hdf5_store_of_the_world

from experiments import sweep

pytestmark = pytest.mark.slow  # train steps compile here: deselect with -m 'not slow'


def test_sweep_over_seeds_with_repeat_check(tiny_world_dir, tmp_path, capsys):
  # The runs train, checkpoint and evaluate on CLIP/ViT-size (768-d) features converted from
  # HDF5 (test_run's non-finite run trains on angles only, --features none).
  store = hdf5_store_of_the_world(capsys, tmp_path, tiny_world_dir)
  out = tmp_path / "sweep"
  rc = sweep.main(["--preset", "sf_base", "--seeds", "0", "1", "--scale", "smoke", "--steps", "4",
                   "--out", str(out), "--data_dir", tiny_world_dir, "--check-repeat",
                   "--features", store, "--cache_dir", str(tmp_path / "cache")])
  assert rc == 0
  record = json.loads((out / "sf_base-seed0" / "config.json").read_text())
  assert record["feature_dim"] == 768 and record["data"]["features"] == store
  res = json.loads((out / "sf_base-seed0" / "results.json").read_text())
  assert res["splits"]["val_unseen"]["follower"]["n"] > 0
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
                "--out", str(out), "--data_dir", tiny_world_dir, "--features", store])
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


def test_paired_differences_pair_seeds_and_bound_the_mean():
  rows = [dict(preset=p, seed=s, sr=v, spl=v, speaker_bleu4=None, speaker_cider=0.1,
               speaker_meteor=0.1) for p, s, v in
          [("sf_base", 0, 0.20), ("sf_base", 1, 0.30), ("sf_base", 2, 0.25),
           ("sf_bt", 0, 0.23), ("sf_bt", 1, 0.31), ("sf_bt", 2, 0.24), ("sf_bt", 3, 0.9)]]
  table = sweep.paired_table(rows, "sf_base")
  line = next(r for r in table.splitlines() if r.startswith("| sf_bt |"))
  cells = [c.strip() for c in line.strip("|").split("|")]
  assert cells[1] == "3"  # seed 3 has no baseline run: not paired
  mean, interval, positive = cells[2].split(" [")[0], cells[2].split("[")[1].split("]")[0], \
      cells[2].split("] ")[1]
  assert float(mean) == pytest.approx((0.03 + 0.01 - 0.01) / 3, abs=5e-4) and positive == "2/3"
  lo, hi = (float(x) for x in interval.split(", "))
  assert -0.01 <= lo <= float(mean) <= hi <= 0.03  # within the paired differences' range
  assert cells[4] == "n/a" and cells[5].startswith("+0.000")
  assert "| sf_base |" not in table
  assert sweep.paired_table(rows, "sf_base") == table  # a fixed bootstrap generator


def test_with_several_baselines_each_preset_is_paired_with_its_followers():
  rows = [dict(preset=p, seed=s, sr=v) for p, s, v in
          [("rcm_base", 0, 0.20), ("rcm_ccc", 0, 0.25), ("seq2seq_base", 0, 0.10),
           ("seq2seq_ccc", 0, 0.08), ("sf_ccc", 0, 0.5)]]
  table = sweep.paired_table(rows, ["seq2seq_base", "rcm_base"], keys=("sr",))
  cells = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")]
           for line in table.splitlines() if line.startswith("| ") and "---" not in line}
  assert cells["rcm_ccc"][1:4] == ["rcm_base", "1", "+0.050 [+0.050, +0.050] 1/1"]
  assert cells["seq2seq_ccc"][1:4] == ["seq2seq_base", "1", "-0.020 [-0.020, -0.020] 0/1"]
  assert "sf_ccc" not in cells and "rcm_base" not in cells  # no sf baseline given


@pytest.mark.parametrize("argv, named", [
    (["--preset", "sf_nope"], "unknown preset 'sf_nope'"),
    (["--scale", "huge"], "unknown scale 'huge'; valid scales: smoke, cpu, lowres, lowres2, lowres3, paper"),
    (["--set", "w_l2=-1"], "--set w_l2=-1: expected"),
    (["--set", "nope=1"], "--set 'nope=1': expected FIELD=VALUE"),
    (["--presets", "sf_base", "sf_bt", "--set", "sf_ccc:w_l2=1"],
     "'sf_ccc' is not a preset of this sweep (sf_base, sf_bt)"),
    (["--presets", "sf_base", "sf_bt", "--set", "sf_bt:bt_speaker=nope"], "bt_speaker"),
    (["--presets", "sf_base", "sf_bt", "--baseline", "rcm_base"], "--baseline rcm_base: not a"),
    (["--presets", "sf_base", "sf_bt", "--baseline", "sf_base", "sf_bt"], "two baselines of one"),
])
def test_a_sweep_that_cannot_run_exits_2_before_writing(tmp_path, capsys, argv, named):
  out = tmp_path / "sweep"
  assert sweep.main(argv + ["--out", str(out)]) == 2
  assert named in capsys.readouterr().err and not out.exists()


def _record(preset, scale, **settings):
  """A config.json of this code's run of `preset` at `scale` with `settings` (every field)."""
  import cccjax
  from cccjax import config as config_lib
  from cccjax import rundir
  record = dict(config=config_lib.make_config(preset, scale, seed=0, **settings).to_json(),
                versions=dict(cccjax=cccjax.__version__, format=rundir.FORMAT_VERSION))
  return json.dumps(record)


def test_a_run_trained_with_other_set_values_is_refused(tmp_path, capsys):
  run_dir = tmp_path / "sweep" / "sf_ccc-seed0"
  run_dir.mkdir(parents=True)
  (run_dir / "config.json").write_text(_record("sf_ccc", "lowres", w_l2=2.5))
  args = sweep.parse_args(["--scale", "lowres", "--set", "w_l2=1"])
  assert "w_l2 2.5 (this sweep: 1)" in sweep.foreign_run(str(run_dir), "sf_ccc", 0, args)
  assert sweep.foreign_run(str(run_dir), "sf_ccc", 0, sweep.parse_args(
      ["--scale", "lowres", "--set", "w_l2=2.5"])) is None


def test_a_run_from_before_a_default_changed_is_refused(tmp_path):
  """No --set names the setting, but the run was trained when its default was another: the
  sweep does not count it as its own."""
  run_dir = tmp_path / "sf_ccc-seed0"
  run_dir.mkdir()
  args = sweep.parse_args(["--scale", "lowres3"])
  (run_dir / "config.json").write_text(_record("sf_ccc", "lowres3"))
  assert sweep.foreign_run(str(run_dir), "sf_ccc", 0, args) is None
  (run_dir / "config.json").write_text(_record("sf_ccc", "lowres3", w_l2=1.0))
  assert "w_l2 1.0 (this code: 3.5)" in sweep.foreign_run(str(run_dir), "sf_ccc", 0, args)
  (run_dir / "config.json").write_text(_record("sf_ccc", "lowres3", l2_form="mean"))
  assert "l2_form 'mean' (this code: 'rms')" in sweep.foreign_run(str(run_dir), "sf_ccc", 0, args)
  # A baseline never reads the creator's settings: trained under other ones, it is the same run.
  base_dir = tmp_path / "sf_base-seed0"
  base_dir.mkdir()
  (base_dir / "config.json").write_text(_record("sf_base", "lowres3", w_l2=1.0, w_adv=1.0))
  assert sweep.foreign_run(str(base_dir), "sf_base", 0, args) is None
  (base_dir / "config.json").write_text(_record("sf_base", "lowres3", w_l2=1.0, lr=3e-4))
  assert sweep.foreign_run(str(base_dir), "sf_base", 0, args) == "lr 0.0003 (this code: 0.001)"


def test_a_preset_prefixed_set_value_applies_to_that_preset_only(tmp_path):
  args = sweep.parse_args(["--scale", "lowres", "--set", "sf_bt:bt_speaker=nll", "w_l2=2"])
  assert sweep.sets_of(args.set, "sf_bt") == ["bt_speaker=nll", "w_l2=2"]
  assert sweep.sets_of(args.set, "sf_base") == ["w_l2=2"]
  for preset, speaker in (("sf_bt", "nll"), ("sf_base", "frozen")):
    run_dir = tmp_path / f"{preset}-seed0"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(_record(preset, "lowres", w_l2=2.0,
                                                 bt_speaker=speaker))
    assert sweep.foreign_run(str(run_dir), preset, 0, args) is None
  assert "bt_speaker 'frozen' (this sweep: 'nll')" in sweep.foreign_run(
      str(tmp_path / "sf_base-seed0"), "sf_bt", 0, args)


def _unresolved_record(preset, scale, schedule=None, **settings):
  """A config.json as versions before the resolved config wrote it: None for the scale's values,
  none of the fields added since, the step counts (if any) in `schedule`."""
  record = json.loads(_record(preset, scale, **settings))
  record["config"] = unresolved(record["config"], **settings)
  if schedule:
    record["schedule"] = schedule
  return json.dumps(record)


def test_a_run_of_another_schedule_is_refused(tmp_path):
  """The cpu scale's default budget changed (1,200 to 700 steps): a run recorded, before the
  config was resolved, with the former schedule is not collected as this sweep's, though both
  have steps=None in their config."""
  run_dir = tmp_path / "sweep" / "sf_ccc-seed0"
  run_dir.mkdir(parents=True)
  write = lambda record: (run_dir / "config.json").write_text(record)
  args = sweep.parse_args(["--scale", "cpu"])
  write(_unresolved_record("sf_ccc", "cpu", schedule=dict(steps=1200, pretrain_steps=400)))
  assert sweep.foreign_run(str(run_dir), "sf_ccc", 0, args) == "steps 1200 (this sweep: 700)"
  write(_unresolved_record("sf_ccc", "cpu", schedule=dict(steps=700, pretrain_steps=400)))
  assert sweep.foreign_run(str(run_dir), "sf_ccc", 0, args) is None
  write(_unresolved_record("sf_ccc", "cpu"))  # no schedule: the scale's, as those runs read it
  assert sweep.foreign_run(str(run_dir), "sf_ccc", 0, args) is None
  write(_record("sf_ccc", "cpu", steps=1200))  # this version's record: every value in the config
  assert sweep.foreign_run(str(run_dir), "sf_ccc", 0, args) == "steps 1200 (this sweep: 700)"


def _finished(run_dir, preset, scale, sr, **settings):
  """A finished run directory: this code's config.json and a results.json scoring `sr`."""
  run_dir.mkdir(parents=True)
  (run_dir / "config.json").write_text(_record(preset, scale, **settings))
  scores = dict(follower={k: sr for k in sweep.FOLLOWER}, speaker={k: 0.2 for k in sweep.SPEAKER})
  (run_dir / "results.json").write_text(json.dumps(
      dict(preset=preset, seed=0, splits=dict(val_unseen=scores), creator=None)))


def test_variants_in_their_own_directory_pair_with_the_baseline_dir(tmp_path, capsys):
  _finished(tmp_path / "base" / "sf_base-seed0", "sf_base", "lowres3", 0.15)
  _finished(tmp_path / "variant" / "sf_ccc-seed0", "sf_ccc", "lowres3", 0.19, w_l2=3.5)
  argv = ["--presets", "sf_base", "sf_ccc", "--seeds", "0", "--scale", "lowres3", "--collect",
          "--set", "sf_ccc:w_l2=3.5", "--baseline", "sf_base", "--out", str(tmp_path / "variant")]
  assert sweep.main(argv + ["--baseline_dir", str(tmp_path / "base")]) == 0
  assert "| sf_ccc | 1 | +0.040 [+0.040, +0.040] 1/1 |" in capsys.readouterr().out
  assert sweep.main(argv) == 0  # without it the baseline's runs are looked for under --out
  assert "Not finished: sf_base seed 0" in capsys.readouterr().out
  assert sweep.main(argv[:-6] + ["--out", str(tmp_path), "--baseline_dir", "x"]) == 2
  assert "give --baseline" in capsys.readouterr().err


def test_the_creator_table_reads_d_from_the_last_steps_and_counts_the_target(tmp_path):
  runs = []
  for seed, (other, auc) in enumerate([(0.45, 0.71), (0.50, 0.80), (0.30, 0.69)]):
    run_dir = tmp_path / f"sf_ccc-seed{seed}"
    run_dir.mkdir()
    lines = [dict(kind="train", step=s, d_real=1.0 if s > 800 else 0.0, d_cf=s / 1000)
             for s in range(50, 1001, 50)] + [dict(kind="eval", step=1000)]
    (run_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    res = dict(steps=1000, creator=dict(keep_landmark=0.7, keep_other=other, auc=auc))
    runs.append(("sf_ccc", seed, sweep.creator_row(res, str(run_dir))))
  c = runs[0][2]
  assert c["d_real"] == 1.0 and c["d_cf"] == pytest.approx(0.925)  # steps 850-1000
  assert [r[2]["target"] for r in runs] == [True, False, False]  # λ 0.50 and AUC 0.69 miss it
  table = sweep.creator_table(runs)
  assert "| sf_ccc | 0 | 1.000 / 0.925 | 0.700 | 0.450 | 0.710 | yes |" in table
  assert "- sf_ccc: target met in 1 of 3 seeds" in table
  assert sweep.creator_row(dict(steps=1000, creator=None), str(tmp_path)) is None
  with pytest.raises(SystemExit, match="metrics.jsonl: missing"):
    sweep.creator_row(res, str(tmp_path))
  (tmp_path / "sf_ccc-seed0" / "metrics.jsonl").write_text('{"kind": "train"\n')
  with pytest.raises(SystemExit, match="sf_ccc-seed0/metrics.jsonl line 1: not JSON"):
    sweep.creator_row(dict(steps=1000, creator=dict(keep_landmark=0.7, keep_other=0.4,
                                                    auc=0.8)), str(tmp_path / "sf_ccc-seed0"))
