"""experiments.run and experiments.eval end to end at the smoke scale: resume after SIGKILL is
bitwise identical, bad input exits 2 without overwriting, a run directory rebuilds its agents."""

import argparse
import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
from conftest import unresolved

from cccjax import decoding, rundir
from cccjax.errors import UsageError
from experiments import eval as eval_cli
from experiments import run as run_cli
from experiments import sweep as sweep_cli
from tools import convert_features as convert_cli

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 8  # smoke: checkpoints every 3 steps and at the end, evaluations every 3


def shares_the_run(test):
  """Slow, and with parallel workers on the worker of the `uninterrupted` run (one run, not two),
  which also builds sf_ccc's smoke step for test_parallel and test_train (group "sf-ccc-smoke")."""
  return pytest.mark.slow(pytest.mark.xdist_group("sf-ccc-smoke")(test))


def _cmd(workdir, world_dir, cache_dir, *extra, preset="sf_ccc"):
  return [sys.executable, "-m", "experiments.run", "--preset", preset, "--scale", "smoke",
          "--steps", str(STEPS), "--workdir", str(workdir), "--data_dir", world_dir,
          "--cache_dir", str(cache_dir), "--no-progress", *extra]


def _run(cmd, **kw):
  return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900, **kw)


def _holder(workdir, proc, timeout=600):
  """The lock file's holder once `proc` holds `workdir`."""
  deadline = time.time() + timeout
  while time.time() < deadline and proc.poll() is None:
    holder = rundir.read_lock_holder(str(workdir / rundir.LOCK_FILE))
    if holder and holder["pid"] == proc.pid:
      return holder
    time.sleep(0.05)
  raise AssertionError(f"process {proc.pid} never held {workdir} (exit code {proc.poll()})")


@pytest.fixture(scope="module")
def uninterrupted(tiny_world_dir, tmp_path_factory):
  """A run, and a second start of the same command while it lives. The sigkill test below
  compares a killed-and-resumed run with this one bit for bit: the second start changed nothing."""
  base = tmp_path_factory.mktemp("run")
  proc = subprocess.Popen(_cmd(base / "a", tiny_world_dir, base / "cache"), cwd=REPO, text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE)
  try:
    holder = _holder(base / "a", proc)
    second = _run(_cmd(base / "a", tiny_world_dir, base / "cache"))
    alive_after_second = proc.poll() is None
    _, err = proc.communicate(timeout=900)
  finally:
    proc.kill()
  assert proc.returncode == 0, err[-3000:]
  return base / "a", base, dict(holder=holder, second=second, alive=alive_after_second)


@shares_the_run
def test_a_second_run_on_a_live_directory_exits_2(uninterrupted):
  ref, _, start = uninterrupted
  second, holder = start["second"], start["holder"]
  assert start["alive"], "the first run ended before the second was refused"
  assert second.returncode == 2, second.stderr[-2000:]
  assert (f"--workdir {ref}: in use by a live run (pid {holder['pid']} on host {holder['host']})"
          in second.stderr)
  assert holder["host"] == socket.gethostname()
  # The holder's pid is the started process's: its re-execution with huge pages kept the pid.
  from cccjax import hostmem
  device = json.loads((ref / "config.json").read_text())["device"]
  assert device["huge_pages"] == (hostmem.huge_pages_on() or
                                  hostmem.huge_pages_env(dict(os.environ), hostmem.thp_mode())
                                  is not None)
  rows = [json.loads(line) for line in (ref / "metrics.jsonl").read_text().splitlines()]
  assert len({(r["step"], r["kind"]) for r in rows}) == len(rows)  # every row written once


def read_scalars(logdir) -> dict:
  """tag -> [(step, value)] from a directory's TensorBoard event files (TFRecord framing, the
  Event protos tensorboardX ships: no TensorFlow)."""
  import struct
  from tensorboardX.proto import event_pb2
  out = {}
  for name in sorted(os.listdir(logdir)):
    data = (logdir / name).read_bytes()
    i = 0
    while i < len(data):
      (n,) = struct.unpack("<Q", data[i:i + 8])
      event = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
      i += 12 + n + 4
      if event.HasField("session_log") and event.session_log.status == event.session_log.START:
        # A resumed run's purge (SummaryWriter(purge_step=...)): TensorBoard hides what the
        # killed run wrote from that step on.
        out = {t: [(s, v) for s, v in sv if s < event.step] for t, sv in out.items()}
      for v in event.summary.value:
        out.setdefault(v.tag, []).append((event.step, v.simple_value))
  return out


@shares_the_run
def test_tensorboard_scalars_mirror_the_metrics_log(uninterrupted):
  ref, _, _ = uninterrupted
  board = read_scalars(ref / "tensorboard")
  rows = [json.loads(line) for line in (ref / "metrics.jsonl").read_text().splitlines()]
  train = [r for r in rows if r["kind"] == "train"]
  evals = [r for r in rows if r["kind"] == "eval"]
  assert train and evals
  assert board["train/loss"] == [(r["step"], pytest.approx(r["loss"])) for r in train]
  assert [s for s, _ in board["train/il"]] == [r["step"] for r in train]
  for split in ("val_seen", "val_unseen"):
    assert board[f"{split}/sr"] == [(r["step"], pytest.approx(r[split]["sr"])) for r in evals]
    assert len(board[f"{split}/spl"]) == len(evals)
  assert all(tag.split("/")[0] in ("train", "val_seen", "val_unseen") for tag in board)


@shares_the_run
def test_resume_after_sigkill_is_bitwise_identical(uninterrupted, tiny_world_dir):
  ref, base, _ = uninterrupted
  workdir = base / "b"
  proc = subprocess.Popen(_cmd(workdir, tiny_world_dir, base / "cache"), cwd=REPO,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
  ckpt = workdir / "ckpt"
  deadline = time.time() + 600
  while time.time() < deadline and proc.poll() is None:
    if ckpt.is_dir() and any(p.name.isdigit() for p in ckpt.iterdir()):
      break
    time.sleep(0.05)
  assert proc.poll() is None, "the run ended before it could be killed"
  proc.send_signal(signal.SIGKILL)
  proc.wait()
  # The killed run's lock file stays behind, naming it; the kernel released the lock itself.
  assert rundir.read_lock_holder(str(workdir / rundir.LOCK_FILE))["pid"] == proc.pid
  steps_at_kill = sorted(int(p.name) for p in ckpt.iterdir() if p.name.isdigit())
  assert steps_at_kill and steps_at_kill[-1] < STEPS
  # A kill between an evaluation's best save and its latest save leaves a best checkpoint
  # ahead of the resumed step: planted here (any checkpoint of that step will do). The resumed
  # run must neither refuse to save that step again nor score it as its best.
  shutil.copytree(ref / "ckpt" / str(STEPS), workdir / "ckpt_best" / str(STEPS))
  # And a latest checkpoint ahead that does not restore (its arrays cut short): the run falls
  # back to the one before, warned, and must save that step again when it reaches it.
  shutil.copytree(ref / "ckpt" / str(STEPS), ckpt / str(STEPS))
  for f in (ckpt / str(STEPS)).rglob("*"):
    if f.is_file() and f.stat().st_size > 1000:
      f.write_bytes(b"")
  out = _run(_cmd(workdir, tiny_world_dir, base / "cache"))
  assert out.returncode == 0, out.stderr[-3000:]
  assert "resuming" in out.stdout
  assert (workdir / "metrics.jsonl").read_text() == (ref / "metrics.jsonl").read_text()
  assert (workdir / "results.json").read_text() == (ref / "results.json").read_text()
  assert read_scalars(workdir / "tensorboard") == read_scalars(ref / "tensorboard")
  import jax
  from cccjax import checkpoint, config, train
  from cccjax.data import dataset
  ds = dataset.load_dataset(tiny_world_dir, splits=["train"])
  cfg = config.make_config("sf_ccc", "smoke", steps=STEPS)
  like = train.state_template(cfg, train.make_agents(cfg, len(ds.vocab), ds.feature_dim))
  a = checkpoint.Checkpoints(str(ref / "ckpt")).restore(like)
  b = checkpoint.Checkpoints(str(workdir / "ckpt")).restore(like)
  assert int(a.step) == int(b.step) == STEPS
  for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@shares_the_run
def test_eval_rebuilds_agents_from_the_run_directory(uninterrupted, tmp_path, capsys):
  ref, base, _ = uninterrupted
  traj, caps, met = tmp_path / "traj.json", tmp_path / "caps.json", tmp_path / "m.json"
  rc = eval_cli.main(["--run", str(ref), "--split", "val_unseen", "--checkpoint", "latest",
                      "--out", str(traj), "--captions-out", str(caps), "--metrics-out", str(met),
                      "--cache_dir", str(base / "cache")])
  assert rc == 0
  m = json.loads(met.read_text())
  results = json.loads((ref / "results.json").read_text())
  # The final state is the latest checkpoint: the same follower numbers as the run's table.
  assert m["sr"] == pytest.approx(results["splits"]["val_unseen"]["follower"]["sr"])
  assert m["speaker"]["bleu4"] == pytest.approx(results["splits"]["val_unseen"]["speaker"]["bleu4"])
  trajs = json.loads(traj.read_text())
  assert len(trajs) == m["n"] and {"instr_id", "trajectory"} <= set(trajs[0])
  caps = json.loads(caps.read_text())
  assert all(isinstance(v, list) and "caption" in v[0] for v in caps.values())
  # The trajectory file scores to the same metrics through the external-scoring path.
  data_dir = json.loads((ref / "config.json").read_text())["data"]["root"]
  assert eval_cli.main(["--score", str(traj), "--data_dir", data_dir, "--split", "val_unseen",
                        "--metrics-out", str(tmp_path / "m2.json"),
                        "--cache_dir", str(base / "cache")]) == 0
  m2 = json.loads((tmp_path / "m2.json").read_text())
  for k in ("sr", "spl", "ne", "ndtw", "cls"):
    assert m2[k] == pytest.approx(m[k], rel=1e-5)


@shares_the_run
def test_eval_pragmatic_writes_routes_and_traversals_that_score_as_reported(uninterrupted,
                                                                            tmp_path):
  ref, base, _ = uninterrupted
  out, walk, met = tmp_path / "route.json", tmp_path / "walk.json", tmp_path / "m.json"
  rc = eval_cli.main(["--run", str(ref), "--split", "val_unseen", "--checkpoint", "latest",
                      "--decode", "pragmatic", "--beam", "3", "--out", str(out),
                      "--traversal-out", str(walk), "--metrics-out", str(met),
                      "--cache_dir", str(base / "cache")])
  assert rc == 0
  m = json.loads(met.read_text())
  assert m["decode"] == "pragmatic" and m["beam"] == 3 and 0 <= m["alpha"] <= 1
  assert set(m["val_seen_sr_by_alpha"]) == {str(a) for a in decoding.ALPHAS}
  assert m["sr"] <= m["oracle_sr"] + 1e-6 and m["tl_traversal"] >= m["tl"] - 1e-4
  data_dir = json.loads((ref / "config.json").read_text())["data"]["root"]
  for path, tl in ((out, m["tl"]), (walk, m["tl_traversal"])):
    assert eval_cli.main(["--score", str(path), "--data_dir", data_dir, "--split", "val_unseen",
                          "--metrics-out", str(tmp_path / "s.json"),
                          "--cache_dir", str(base / "cache")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["sr"] == pytest.approx(m["sr"]) and s["tl"] == pytest.approx(tl, rel=1e-5)


@shares_the_run
def test_augmentation_file_round_trip(uninterrupted, tiny_world_dir, tmp_path, capsys):
  # One run's speaker labels sampled training paths; the file (R2R annotation format) trains
  # another run's follower with its own IL term.
  ref, base, _ = uninterrupted
  aug = tmp_path / "aug.json"
  assert eval_cli.main(["--run", str(ref), "--checkpoint", "latest", "--label-paths", "12",
                        "--out", str(aug), "--cache_dir", str(base / "cache")]) == 0
  records = json.loads(aug.read_text())
  assert len(records) == 12 and {"scan", "path_id", "path", "heading", "distance",
                                 "instructions"} == set(records[0])
  assert all(5 <= len(r["path"]) <= 7 and len(r["instructions"]) == 1 for r in records)
  run = tmp_path / "run"
  common = ["--preset", "sf_base", "--scale", "smoke", "--steps", "2", "--data_dir", tiny_world_dir,
            "--cache_dir", str(base / "cache"), "--no-progress"]
  assert run_cli.main([*common, "--workdir", str(run), "--aug", str(aug)]) == 0
  record = json.loads((run / "config.json").read_text())
  assert record["config"]["aug_labels"] is True and record["data"]["aug"] == str(aug)
  rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
  assert all(r["il_aug"] > 0 for r in rows if r["kind"] == "train")
  capsys.readouterr()
  # Bad files: exit 2 naming the file, the record and the field; no run directory is made.
  bad = [dict(r) for r in records]
  bad[3]["path"] = [bad[3]["path"][0], bad[3]["path"][2]]  # skips a viewpoint: not an edge
  gone = [dict(r) for r in records]
  gone[5]["scan"] = "noSuchScan"
  for rows_, why in ((bad, "field 'path[1]': not a neighbour"), (gone, "record 5")):
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(rows_))
    assert run_cli.main([*common, "--workdir", str(tmp_path / "r2"), "--aug", str(f)]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and why in err, err
    assert not (tmp_path / "r2").exists()
  assert run_cli.main([*common[:1], "sf_ccc", *common[2:], "--workdir", str(tmp_path / "r3"),
                       "--aug", str(aug)]) == 2
  assert "draws its own unlabeled paths" in capsys.readouterr().err
  assert eval_cli.main(["--run", str(ref), "--label-paths", "3"]) == 2
  assert "--label-paths needs --out" in capsys.readouterr().err


def test_eval_decoding_options_are_checked(tmp_path, capsys):
  for bad, why in ((["--beam", "0"], "integer >= 1"), (["--alpha", "1.5"], "[0, 1]"),
                   (["--alpha", "nan"], "[0, 1]"), (["--decode", "sample"], "invalid choice")):
    with pytest.raises(SystemExit) as exit_:
      eval_cli.main(["--run", str(tmp_path), *bad])
    assert exit_.value.code == 2 and why in capsys.readouterr().err


@shares_the_run
def test_best_val_unseen_checkpoint_is_scored_on_the_test_split(uninterrupted, tmp_path):
  ref, base, _ = uninterrupted
  results = json.loads((ref / "results.json").read_text())
  evals = [json.loads(line) for line in (ref / "metrics.jsonl").read_text().splitlines()]
  evals = [r for r in evals if r["kind"] == "eval"]
  sel = results["selected"]
  # The first evaluation of the highest val_unseen SR: selection never looks at test.
  best = max(evals, key=lambda r: (r["val_unseen"]["sr"], -r["step"]))
  assert sel["step"] == best["step"] and sel["by"] == "val_unseen sr"
  assert sel["val_unseen"]["follower"]["sr"] == pytest.approx(best["val_unseen"]["sr"])
  assert results["splits"]["test"]["follower"]["n"] == sel["test"]["follower"]["n"] > 0
  # The eval script, from the run directory's best checkpoint, gives the same test numbers.
  met = tmp_path / "m.json"
  assert eval_cli.main(["--run", str(ref), "--split", "test", "--checkpoint", "best",
                        "--metrics-out", str(met), "--cache_dir", str(base / "cache")]) == 0
  m = json.loads(met.read_text())
  for k in ("sr", "spl", "ne", "ndtw"):
    assert m[k] == pytest.approx(sel["test"]["follower"][k]), k
  assert m["speaker"]["bleu4"] == pytest.approx(sel["test"]["speaker"]["bleu4"])
  assert "| best (step " in (ref / "results.md").read_text()


@shares_the_run
def test_creator_probe_splits_the_push_on_lambda_by_term(uninterrupted, tmp_path, capsys):
  from experiments import creator_probe
  ref, base, _ = uninterrupted
  out = tmp_path / "probe.json"
  assert creator_probe.main(["--run", str(ref), "--batches", "1", "--out", str(out),
                             "--cache_dir", str(base / "cache")]) == 0
  r = json.loads(out.read_text())
  printed = capsys.readouterr().out
  # sf_ccc: the task and cycle terms on the counterfactual scene, L_l2 and L_adv all reach λ.
  assert {"cf_il", "cf_nll", "cf_cyc_a_follower", "cf_cyc_a_speaker", "cf_cyc_x_follower",
          "cf_cyc_x_speaker", "creator_l2", "creator_adv", "loss"} <= set(r["pushes"])
  # The weights mirror terms.make_loss: the weighted terms add up to the whole loss's push.
  assert r["scale"] > 0 and r["residual"] <= 1e-4 * r["scale"]
  assert r["pushes"]["creator_l2"]["mean"] < 0  # L_l2 only ever asks to replace
  assert r["pushes"]["cf_il"]["landmark"] is not None and 0 <= r["pushes"]["cf_il"]["auc"] <= 1
  assert "| creator_l2 | " in printed and "max |difference|" in printed
  assert creator_probe.main(["--run", str(tmp_path)]) == 2
  assert "not a run directory" in capsys.readouterr().err


@shares_the_run
def test_run_directory_of_another_preset_is_refused(uninterrupted, tiny_world_dir, capsys):
  ref, base, _ = uninterrupted
  before = (ref / "metrics.jsonl").read_text()
  rc = run_cli.main(["--preset", "sf_base", "--scale", "smoke", "--steps", str(STEPS),
                     "--workdir", str(ref), "--data_dir", tiny_world_dir,
                     "--cache_dir", str(base / "cache"), "--no-progress"])
  assert rc == 2
  assert "a run with a different config" in capsys.readouterr().err
  assert (ref / "metrics.jsonl").read_text() == before


@shares_the_run
def test_features_of_another_dimension_are_refused(uninterrupted, tmp_path, capsys):
  ref, base, _ = uninterrupted
  rc = eval_cli.main(["--run", str(ref), "--features", "none", "--cache_dir",
                      str(base / "cache")])
  assert rc == 2 and "features of dimension 0" in capsys.readouterr().err


def test_angle_only_agents_trace_and_checkpoint_bit_for_bit(tiny_world, tmp_path):
  """With no visual features (--features none, F = 0) sf_ccc's train step traces (shapes only:
  sf_base's run at F = 0 trains and checkpoints in the non-finite test below), and its state
  checkpoints. The creator's visual weights have zero size, which orbax cannot store: they are
  left out and taken from the template on restore. The state is shaped as init_state makes it
  and filled with distinct values. A run on the real data end to end, rebuilt from its
  directory by the eval script: test_convert_features."""
  import jax
  from cccjax import checkpoint, config, sim, train
  from cccjax.data import graphs, r2r
  ds = tiny_world
  cfg = config.make_config("sf_ccc", "smoke")
  agents = train.make_agents(cfg, len(ds.vocab), 0)
  key = jax.random.key(0, impl=cfg.prng_impl)
  params = {a: jax.eval_shape(getattr(agents, a).init, key) for a in train.agents_of(cfg)}
  shapes = jax.eval_shape(lambda p, k: train._init_rest(cfg, p, k), params, key)  # init_state's
  rng = np.random.default_rng(0)
  fill = lambda x: (jax.random.key(7, impl=cfg.prng_impl)
                    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
                    else jax.numpy.asarray(rng.normal(size=x.shape) * 100).astype(x.dtype))
  state = jax.tree.map(fill, shapes)
  assert any(x.size == 0 for x in jax.tree.leaves(state.params["creator"]))
  world = sim.make_world(graphs.with_feature_rows(ds.arrays, ds.index, None))
  unl = r2r.sample_paths(ds.arrays, ds.index, ds.split_scans("train"), 4, seed=0)
  out, metrics = jax.eval_shape(train.make_train_step(cfg, agents), world, state,
                                ds.splits["train"].take(np.arange(4)), unl.take(np.arange(4)))
  assert jax.tree.structure(out) == jax.tree.structure(state) and "cyc_a_follower" in metrics
  store = checkpoint.Checkpoints(str(tmp_path / "ckpt"))
  store.save(state)
  like = jax.tree.map(fill, shapes)  # other values: what is restored comes from the checkpoint
  back = checkpoint.Checkpoints(str(tmp_path / "ckpt")).restore(like)
  assert jax.tree.structure(back) == jax.tree.structure(state)
  for x, y in zip(jax.tree.leaves(back), jax.tree.leaves(state), strict=True):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      x, y = jax.random.key_data(x), jax.random.key_data(y)
    assert x.shape == y.shape and x.dtype == y.dtype
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_bad_command_lines_exit_2(tmp_path, capsys):
  assert run_cli.main(["--preset", "nope"]) == 2
  err = capsys.readouterr().err
  assert "unknown preset 'nope'" in err and "sf_ccc" in err and "rcm_bt" in err
  assert run_cli.main(["--data", "r2r", "--data_dir", str(tmp_path / "missing")]) == 2
  assert "directory not found" in capsys.readouterr().err
  assert run_cli.main(["--set", "bogus=1"]) == 2
  assert "FIELD one of" in capsys.readouterr().err
  assert run_cli.main(["--set", "aug_labels=true"]) == 2
  assert "not a --set field (use --aug FILE)" in capsys.readouterr().err
  assert run_cli.main(["--set", "creator_logit=sigmoid"]) == 2
  assert "--set creator_logit=sigmoid: expected one of ('centred', 'paper', 'words')" in capsys.readouterr().err
  assert run_cli.main(["--list"]) == 0
  listing = capsys.readouterr().out
  assert "Table 4" in listing and "Supp. Table 5" in listing and len(listing.splitlines()) == 20
  assert "sf_aps          Table 1: Speaker-Follower + APS" in listing


def test_table_names_expand_to_the_papers_rows():
  table1 = sweep_cli.presets_of(argparse.Namespace(preset=None, presets=["table1"]))
  assert len(table1) == 12 and len(set(table1)) == 12  # 3 followers x base, BT, APS, CCC
  assert {"seq2seq_aps", "sf_aps", "rcm_aps"} <= set(table1)
  assert sweep_cli.presets_of(argparse.Namespace(preset=None, presets=["table4", "sf_aps"]))[
      -1] == "sf_aps"


# Every Config field a command line can set: (a value of the wrong type, an out-of-range value or
# an unknown choice). Fields set by the preset (follower, method) have no command-line form.
BAD_VALUES = dict(
    seed=("1.5", "-1"), steps=("two", "0"), batch=("2.5", "0"), lr=("fast", "0"),
    il_weight=("true", "-0.2"), il_weight_aug=("[1]", "-1"), w_cycle=("null", "-1"),
    w_cf_task=("one", "-1e-3"), w_l2=("false", "NaN"), w_adv=("{}", "-1"), w_disc=("x", "Infinity"),
    w_disc_mismatch=("much", "-1"),
    clip_norm=("big", "0"), env_dropout=("half", "1"), baseline_momentum=("0.9.1", "1.5"),
    creator_logit=("3", "sigmoid"), creator_mix=("1", "max"), disc_loss=("1", "hinge"),
    bt_speaker=("0", "thawed"), adv_form=("1", "hinge"), l2_form=("2", "l1"), w_aps=("big", "-1"),
    unlabeled_batch=("4.5", "0"), path_min_edges=("four", "0"), path_max_edges=("[6]", "-6"),
    prng_impl=("0", "philox"),
    instructions=("true", "shuffled"), world=("1", "huge"), horizon=("ten", "0"),
    low_teacher_horizon=("[]", "0"), route_len=("1.5", "0"), pretrain_steps=("some", "-1"),
    eval_every=("often", "0"), eval_batch=("all", "0"), model=("3", '{"depth":2}'),
    **{"model.hidden": ("wide", "0"), "model.dropout": ("1", "1.5")})
OWN_OPTION = ("seed", "steps")
BAD_OPTIONS = (["--ckpt_every", "0"], ["--ckpt_every", "often"], ["--world_seed", "-1"],
               ["--num_processes", "0"], ["--process_id", "-1"], ["--scale", "huge"],
               ["--data", "coco"], ["--set", "path_min_edges=7"])  # above path_max_edges (6)


def _exit_code(main, argv):
  try:
    return main(argv)
  except SystemExit as e:  # argparse's usage errors
    return e.code


def test_every_bad_value_exits_2_before_anything_is_written(tiny_world_dir, tmp_path, capsys):
  from cccjax.config import Config
  settable = {f.name for f in dataclasses.fields(Config)} - {"preset", "follower", "method",
                                                            "scale", "aug_labels"}
  assert set(BAD_VALUES) - {"model.hidden", "model.dropout"} == settable, \
      "a Config field without bad values to try"
  cases = []
  for field, values in BAD_VALUES.items():
    for value in values:
      cases.append([f"--{field}", value] if field in OWN_OPTION else ["--set", f"{field}={value}"])
  cases += BAD_OPTIONS
  base = ["--scale", "smoke", "--data_dir", tiny_world_dir, "--cache_dir", str(tmp_path / "cache"),
          "--workdir", str(tmp_path / "w")]
  for case in cases:
    assert _exit_code(run_cli.main, base + case) == 2, case
    err = capsys.readouterr().err.strip().splitlines()
    # One line naming the option and the value (argparse adds its usage line first).
    assert case[0] in err[-1] and case[1].split("=")[-1] in err[-1], (case, err)
    assert "expected" in err[-1] or "invalid" in err[-1], (case, err)
    assert not (tmp_path / "w").exists() and not (tmp_path / "cache").exists(), case
  # Path lengths that no pair of the training houses' viewpoints has: found once the graphs are
  # read, still before the run directory is written.
  long = ["--set", "path_min_edges=40", "path_max_edges=45"]
  assert run_cli.main(base + long) == 2
  err = capsys.readouterr().err
  assert "path_min_edges=40" in err and "longest such shortest path has" in err, err
  assert not (tmp_path / "w").exists()
  (tmp_path / "file").write_text("")
  assert run_cli.main(base[:-1] + [str(tmp_path / "file")]) == 2
  assert "a file, not a directory" in capsys.readouterr().err
  for main, argv in ((eval_cli.main, ["--agent", "stop", "--seed", "-1"]),
                     (sweep_cli.main, ["--steps", "0"]), (sweep_cli.main, ["--seeds", "0", "-2"]),
                     (convert_cli.main, ["--tsv", "x", "--out", str(tmp_path / "f"), "--dim", "0"])):
    assert _exit_code(main, argv) == 2, argv
    assert "expected an integer >=" in capsys.readouterr().err, argv
  print(f"{len(cases) + 5} bad command lines tried")


@pytest.mark.slow
def test_non_finite_loss_stops_with_the_last_checkpoint_intact(tiny_world_dir, tmp_path):
  # A learning rate of 1e30: the first update leaves huge but finite parameters (checkpointed),
  # the next forward pass overflows. On angles only (--features none): agents whose visual
  # weights have zero size train and checkpoint in a run (test_sweep's runs read 768-d features).
  out = _run(_cmd(tmp_path / "w", tiny_world_dir, tmp_path / "cache", "--set", "lr=1e30",
                  "--ckpt_every", "1", "--features", "none",
                  preset="sf_base"))  # one phase: one program to compile
  assert out.returncode == 3, out.stderr[-2000:]
  assert "non-finite loss at step" in out.stderr and "is intact" in out.stderr
  import jax
  from cccjax import checkpoint, config, train
  from cccjax.data import dataset
  ds = dataset.load_dataset(tiny_world_dir, splits=["train"])
  cfg = config.make_config("sf_base", "smoke", steps=STEPS, lr=1e30)
  like = train.state_template(cfg, train.make_agents(cfg, len(ds.vocab), 0))
  saved = checkpoint.Checkpoints(str(tmp_path / "w" / "ckpt"))
  assert saved.steps(), "no checkpoint was written before the failure"
  good = saved.restore(like)
  assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(good.params))


def test_a_run_directory_with_another_schedule_is_refused(tmp_path):
  """A scale's default step count may change between versions: a run directory holds its config
  resolved (every step count written), and one whose steps differ is not resumed with others.
  Records from before the config was resolved are read with the schedule they recorded."""
  from cccjax import config
  cfg = lambda steps=None: config.make_config("sf_ccc", "cpu", steps=steps).to_json()
  rec = lambda c, **more: dict(config=c, data={}, feature_dim=64, **more,
                               versions=dict(format=rundir.FORMAT_VERSION, cccjax="0.1.0"))
  write = lambda r: (tmp_path / "config.json").write_text(json.dumps(r))
  write(rec(cfg(1200)))
  assert rundir.check_run_dir(str(tmp_path), rec(cfg(1200)))  # the same schedule: resumed
  with pytest.raises(UsageError, match=r"different config \(steps 1200 \(now: 700\)\)"):
    rundir.check_run_dir(str(tmp_path), rec(cfg()))
  older = unresolved(cfg(1200))
  write(rec(older, schedule=dict(steps=1200, pretrain_steps=400)))  # an older version's
  assert rundir.check_run_dir(str(tmp_path), rec(cfg(1200)))
  with pytest.raises(UsageError, match="steps 1200 .now: 700"):
    rundir.check_run_dir(str(tmp_path), rec(cfg()))
  write(rec(older))  # written before schedules were recorded: the scale's, as they read it
  assert rundir.check_run_dir(str(tmp_path), rec(cfg()))
  write(rec(dict(older, hidden=64)))  # not a config of this version
  with pytest.raises(UsageError, match="field 'config' is not a config of this version"):
    rundir.check_run_dir(str(tmp_path), rec(cfg()))
  (tmp_path / "config.json").write_text('{"config": ')  # cut short
  with pytest.raises(UsageError, match=r"config.json: malformed or truncated JSON"):
    rundir.check_run_dir(str(tmp_path), rec(cfg()))


def test_a_baseline_resumes_across_a_change_of_the_creators_settings(tmp_path):
  """A run without a creator never reads the creator's weights (`Config.unread_fields`): after
  their defaults change it still resumes; a run with a creator is refused, naming them."""
  from cccjax import config
  rec = lambda preset, **fields: dict(
      config=config.make_config(preset, "cpu", **fields).to_json(), data={}, feature_dim=64,
      versions=dict(format=rundir.FORMAT_VERSION, cccjax="0.1.0"))
  (tmp_path / "config.json").write_text(json.dumps(rec("sf_base", w_l2=1.0, w_adv=1.0)))
  assert rundir.check_run_dir(str(tmp_path), rec("sf_base"))
  (tmp_path / "config.json").write_text(json.dumps(rec("sf_ccc", w_l2=1.0, w_adv=1.0)))
  with pytest.raises(UsageError, match=r"w_adv 1.0 \(now: 0.3\), w_l2 1.0 \(now: 3.5\)"):
    rundir.check_run_dir(str(tmp_path), rec("sf_ccc"))


def test_a_resume_on_another_machine_or_compiler_warns_and_goes_on(tmp_path):
  """XLA:CPU's floats depend on the thread count and the CPU model (a smoke sf_ccc run pinned to
  one core differs from one on two in the 7th digit at its first CCC step): such a resume is
  allowed, and warned of, naming what differs."""
  from cccjax import config
  rec = dict(config=config.make_config("sf_ccc", "cpu").to_json(), data={}, feature_dim=64,
             versions=rundir.versions(), device=rundir.device_info())
  (tmp_path / "config.json").write_text(json.dumps(rec))
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # the same machine: no warning
    assert rundir.check_run_dir(str(tmp_path), rec)
  was = dict(rec, device=dict(rec["device"], threads=rec["device"]["threads"] + 1))
  (tmp_path / "config.json").write_text(json.dumps(was))
  with pytest.warns(UserWarning, match=rf"another machine or compiler \(threads "
                    rf"{rec['device']['threads'] + 1} \(now: {rec['device']['threads']}\)\)"):
    assert rundir.check_run_dir(str(tmp_path), rec)


def test_the_pretraining_is_the_scales_or_a_third_of_a_shortened_run():
  from cccjax import config
  cfg = lambda scale, steps=None: config.make_config("sf_ccc", scale, steps=steps)
  assert (cfg("cpu").steps, cfg("cpu").pretrain_steps) == (700, 400)  # the main run
  assert cfg("cpu", 1200).pretrain_steps == 400  # Table 4's budget: 400, then 800 of the method
  assert cfg("cpu", 30).pretrain_steps == 10 and cfg("lowres").pretrain_steps == 400
  wide = cfg("lowres2")  # lowres with a larger selection split: the same schedule
  assert (wide.world, wide.steps, wide.pretrain_steps) == ("lowres2", 1200, 400)
  more = cfg("lowres3")  # lowres2 with unlabeled houses: the same schedule
  assert (more.world, more.steps, more.pretrain_steps) == ("lowres3", 1200, 400)
  assert config.make_config("sf_base", "cpu").pretrain_steps == 0


def test_a_config_holds_every_value_of_its_scale_resolved():
  """make_config resolves the scale's row into the Config: no field is None, a given field wins
  over the scale's, one agent size can be set over the others, and config.json's form round-trips."""
  from cccjax import config
  from experiments.cli import parse_overrides
  cfg = config.make_config("sf_ccc", "cpu")
  scale = config.SCALE_SETTINGS["cpu"]
  assert all(getattr(cfg, f.name) is not None for f in dataclasses.fields(cfg))
  assert (cfg.world, cfg.batch, cfg.horizon, cfg.eval_every, cfg.lr) == (
      scale.world, scale.batch, scale.horizon, scale.eval_every, scale.lr)
  assert dict(cfg.model) == {**{f: getattr(cfg.model_config(1), f) for f in config.MODEL_FIELDS},
                             **scale.model}
  sets = parse_overrides(["model.hidden=64", "horizon=12", "model.dropout=0"])
  assert sets == dict(model=dict(hidden=64, dropout=0), horizon=12)
  wide = config.make_config("sf_ccc", "cpu", **sets)
  assert (wide.horizon, wide.model["hidden"], wide.model["dropout"]) == (12, 64, 0.0)
  assert wide.model["wemb"] == scale.model["wemb"]  # the other sizes stay the scale's
  assert wide.model_config(10).hidden == 64 and isinstance(wide.model["dropout"], float)
  assert config.Config.from_json(json.loads(json.dumps(wide.to_json()))) == wide
  assert hash(wide) == hash(config.Config.from_json(wide.to_json()))  # a static jit argument
  for bad, named in ((dict(steps="two"), "steps='two'"),
                     (dict(model=dict(hidden=0)), "model.hidden=0"),
                     (dict(model=dict(depth=2)), "not depth"),
                     (dict(world="huge"), "world='huge'")):
    with pytest.raises(config.ConfigError, match=named):  # from Python too: named, not a TypeError
      config.make_config("sf_ccc", "cpu", **bad)
