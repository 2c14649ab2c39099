"""Train a preset: `python -m experiments.run --preset sf_ccc` (synthetic world, cpu scale).

The run directory holds config.json, metrics.jsonl, orbax checkpoints (latest, best val_unseen
SR), plots and the final results table. Started again on the same directory, a run resumes from
its latest checkpoint and ends exactly as an uninterrupted run would.

Training is data parallel over every device. With --coordinator_address, --num_processes and
--process_id, one such process per machine trains over the devices of all of them: each builds
the same batches from the seed and feeds its own rows; process 0 writes the run directory's
files (orbax writes the checkpoints from every process, as it needs).
"""

from __future__ import annotations

import argparse
import dataclasses
import fcntl
import functools
import json
import math
import os
import platform
import socket
import sys
import time

import numpy as np

from experiments.cli import DEFAULT_CACHE, UsageError, int_at_least

RESULT_KEYS = ("sr", "spl", "ne", "osr", "tl", "ndtw")
TEXT_KEYS = ("bleu1", "bleu4", "cider", "meteor", "rouge_l", "spice")
FORMAT_VERSION = 2  # 2: packed checkpoints (cccjax/checkpoint.py; format 1 ones still restore)


def parse_args(argv):
  from cccjax.config import SCALES
  p = argparse.ArgumentParser(prog="python -m experiments.run", description=__doc__)
  p.add_argument("--preset", default="sf_ccc")
  p.add_argument("--list", action="store_true", help="print every preset with its paper row")
  p.add_argument("--data", choices=("synthetic", "r2r"), default="synthetic")
  p.add_argument("--data_dir", help="R2R-layout directory (default: the synthetic world's cache)")
  p.add_argument("--features", default="auto",
                 help="feature store path, 'none' (angle features only) or 'auto'")
  p.add_argument("--scale", choices=SCALES, default="cpu")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--world_seed", type=int_at_least(0), default=0, help="seed of the synthetic world")
  p.add_argument("--workdir", help="run directory (default: runs/<preset>-<scale>-seed<seed>)")
  p.add_argument("--steps", type=int, help="training steps (default: the scale's)")
  p.add_argument("--ckpt_every", type=int_at_least(1), help="steps between checkpoints (default: min(eval, 200))")
  p.add_argument("--cache_dir", default=DEFAULT_CACHE)
  p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                 help="config overrides, e.g. --set lr=3e-4 w_cycle=0.5")
  p.add_argument("--aug", metavar="FILE", help="also train the follower on an augmentation file"
                 " (R2R annotation format, e.g. from experiments.eval --label-paths; base presets)")
  p.add_argument("--no-progress", dest="progress", action="store_false")
  p.add_argument("--no-tensorboard", dest="tensorboard", action="store_false",
                 help="do not write TensorBoard scalars (default: RUN_DIR/tensorboard)")
  g = p.add_argument_group("many machines (jax.distributed; one process per machine)")
  g.add_argument("--coordinator_address", help="host:port of process 0, e.g. 10.0.0.1:12355")
  g.add_argument("--num_processes", type=int_at_least(1), help="processes in all")
  g.add_argument("--process_id", type=int_at_least(0), help="this process, 0 .. num_processes - 1")
  return p.parse_args(argv)


def distributed_args(args) -> dict | None:
  """The jax.distributed.initialize arguments, or None for a single-process run."""
  given = [args.coordinator_address, args.num_processes, args.process_id]
  if all(v is None for v in given):
    return None
  if any(v is None for v in given):
    raise UsageError("--coordinator_address, --num_processes and --process_id go together")
  if args.num_processes < 1 or not 0 <= args.process_id < args.num_processes:
    raise UsageError(f"--process_id {args.process_id}: expected 0 .. {args.num_processes - 1}")
  return dict(coordinator_address=args.coordinator_address, num_processes=args.num_processes,
              process_id=args.process_id)


def list_presets() -> str:
  from cccjax.config import PRESETS
  width = max(map(len, PRESETS))
  return "\n".join(f"{name:<{width}}  {row}" for name, (_, _, row) in PRESETS.items())


def _parse_overrides(items) -> dict:
  from cccjax.config import Config
  # Options of their own (aug_labels: --aug FILE, which also names the file).
  fixed = ("preset", "follower", "method", "scale", "seed", "steps", "aug_labels")
  allowed = sorted(f.name for f in dataclasses.fields(Config) if f.name not in fixed)
  out = {}
  for item in items:
    name, sep, value = item.partition("=")
    if sep and name in fixed:
      how = ("the preset sets it" if name in ("follower", "method") else
             "use --aug FILE" if name == "aug_labels" else f"use --{name}")
      raise UsageError(f"--set {item!r}: not a --set field ({how})")
    if not sep or name not in allowed:
      raise UsageError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {allowed}")
    try:
      out[name] = json.loads(value)  # numbers and booleans; anything else stays a string
    except json.JSONDecodeError:
      out[name] = value
  return out


def build_config(args):
  from cccjax import config as config_lib
  if args.preset not in config_lib.PRESETS:
    raise UsageError(f"unknown preset {args.preset!r}; valid presets:\n{list_presets()}")
  try:
    return config_lib.make_config(args.preset, args.scale, seed=args.seed, steps=args.steps,
                                  **_parse_overrides(args.set))
  except config_lib.ConfigError as e:  # a field of the wrong type, out of range or no choice
    typed = dict(item.partition("=")[::2] for item in args.set)  # the value as it was typed
    given = f"--{e.field} {e.value}" if e.field not in typed else f"--set {e.field}={typed[e.field]}"
    raise UsageError(f"{given}: expected {e.expected}") from None


def resolve_data(args, cfg) -> dict:
  """Where the data comes from, as recorded in config.json."""
  if args.data == "synthetic":
    if args.data_dir:
      root = args.data_dir
    else:
      from cccjax import parallel
      from cccjax.data import synthetic
      make = lambda: synthetic.ensure_world(os.path.join(args.cache_dir, "worlds"), cfg.s.world,
                                            args.world_seed)
      if parallel.is_primary():  # one process generates the world; the others then find it
        root = make()
      parallel.sync("world_ready")
      if not parallel.is_primary():
        root = make()
  else:
    root = args.data_dir
    if not root:
      raise UsageError("--data r2r needs --data_dir (e.g. ../shared/data/r2r)")
  if not os.path.isdir(root):
    raise UsageError(f"--data_dir {root}: directory not found")
  features = args.features
  if features not in ("auto", "none") and not os.path.exists(features):
    raise UsageError(f"--features {features}: feature store not found")
  if args.data == "r2r" and features == "auto":
    features = "none"  # real image features are a separate download (tools/convert_features.py)
  return dict(kind=args.data, root=os.path.abspath(root), features=features,
              world_seed=args.world_seed)


def versions() -> dict:
  import flax
  import jax
  import optax
  import orbax.checkpoint
  import cccjax
  return dict(cccjax=cccjax.__version__, format=FORMAT_VERSION, jax=jax.__version__,
              jaxlib=jax.lib.__version__, flax=flax.__version__, optax=optax.__version__,
              orbax=orbax.checkpoint.__version__, numpy=np.__version__,
              python=platform.python_version())


def device_info() -> dict:
  import jax
  from cccjax import hostmem, xla
  d = jax.devices()[0]
  return dict(platform=d.platform, kind=d.device_kind, count=jax.device_count(),
              processes=jax.process_count(),
              cpu=platform.processor() or platform.machine(), cores=os.cpu_count(),
              xla_flags=os.environ.get("XLA_FLAGS", ""),
              compiler_options=xla.compiler_options(), huge_pages=hostmem.huge_pages_on())


def refuse_foreign_dir(workdir: str) -> None:
  """A file, or a directory that holds something other than a run, is never written to."""
  if os.path.exists(workdir) and not os.path.isdir(workdir):
    raise UsageError(f"--workdir {workdir}: a file, not a directory")
  if os.path.isdir(workdir) and not os.path.exists(os.path.join(workdir, "config.json")) and \
      set(os.listdir(workdir)) - {LOCK_FILE}:
    raise UsageError(f"--workdir {workdir}: not empty and not a run directory (no config.json)")


def check_run_dir(workdir: str, record: dict) -> bool:
  """True when resuming. A directory from another preset, scale, seed, data or version is refused."""
  refuse_foreign_dir(workdir)
  path = os.path.join(workdir, "config.json")
  if not os.path.exists(path):
    return False
  with open(path) as f:
    old = json.load(f)
  # Records written before the schedule was recorded have none: not compared.
  keys = ("config", "data", "feature_dim") + (("schedule",) if "schedule" in old else ())
  for key in keys:
    if old.get(key) != record[key]:
      raise UsageError(f"--workdir {workdir}: a run with a different {key} "
                       f"({json.dumps(old.get(key))[:200]} vs {json.dumps(record[key])[:200]});"
                       " use another --workdir")
  if old["versions"]["format"] != record["versions"]["format"] or \
      old["versions"]["cccjax"] != record["versions"]["cccjax"]:
    raise UsageError(f"--workdir {workdir}: written by cccjax {old['versions']['cccjax']}"
                     f" (format {old['versions']['format']}); this is {record['versions']['cccjax']}")
  return True


LOCK_FILE = "run.lock"


class RunLock:
  """An exclusive OS lock on a run directory, held while the run lives. The kernel drops it when
  the process ends, SIGKILL included, so no lock is ever left stale. The file names the holder."""

  def __init__(self, workdir: str):
    os.makedirs(workdir, exist_ok=True)
    self.path = os.path.join(workdir, LOCK_FILE)
    self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
      fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      holder = read_lock_holder(self.path) or {}
      os.close(self.fd)
      raise UsageError(f"--workdir {workdir}: in use by a live run (pid {holder.get('pid', '?')} on"
                       f" host {holder.get('host', '?')}); wait for it to end or use another"
                       " --workdir") from None
    self.holder = dict(pid=os.getpid(), host=socket.gethostname(), run_id=os.urandom(8).hex())
    os.ftruncate(self.fd, 0)
    os.pwrite(self.fd, json.dumps(self.holder).encode(), 0)
    os.fsync(self.fd)

  def close(self) -> None:
    os.close(self.fd)  # releases the lock


def read_lock_holder(path: str) -> dict | None:
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError):  # none yet, or the holder is still writing it
    return None


def hold_run_dir(workdir: str) -> RunLock | None:
  """Process 0 locks the run directory; every other process of the run takes its outcome and,
  where it sees the same directory (a shared filesystem), checks that process 0's run holds it."""
  import jax
  from cccjax import parallel
  lock, refusal = None, ""
  if parallel.is_primary():
    try:
      lock = RunLock(workdir)
    except UsageError as err:
      refusal = str(err)
  if jax.process_count() == 1:
    if refusal:
      raise UsageError(refusal)
    return lock
  run_id = bytes.fromhex(lock.holder["run_id"]) if lock else bytes(8)
  run_id = parallel.broadcast(np.frombuffer(run_id, np.int32)).astype(np.int32).tobytes().hex()
  if run_id == bytes(8).hex():
    raise UsageError(refusal or f"--workdir {workdir}: process 0 could not lock the run directory")
  if lock is None:
    holder = read_lock_holder(os.path.join(workdir, LOCK_FILE))
    if holder is not None and holder.get("run_id") != run_id:
      raise UsageError(f"--workdir {workdir}: held by another run (pid {holder.get('pid')} on host"
                       f" {holder.get('host')}), not by this run's process 0")
  return lock


def scalars(row: dict, prefix: str = "") -> dict[str, float]:
  """A metrics row's numbers by TensorBoard tag: train/<term> for a training row, <split>/<metric>
  (and aps/<value>) for an evaluation."""
  if not prefix:
    prefix = "train/" if row.get("kind") == "train" else ""
  out = {}
  for k, v in row.items():
    if k in ("step", "kind"):
      continue
    if isinstance(v, dict):
      out.update(scalars(v, f"{prefix}{k}/"))
    elif isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
      out[prefix + k] = float(v)
  return out


class ScalarBoard:
  """A TensorBoard event file of scalars, each event on disk when `write` returns (tensorboardX's
  SummaryWriter queues events for a thread, and its flush does not wait for them: a killed run
  would lose them). purge_step: a resumed run's first step; TensorBoard hides what an earlier
  writer logged from there on, as the run redoes it."""

  def __init__(self, logdir: str, purge_step: int | None = None):
    from tensorboardX.event_file_writer import EventsWriter
    from tensorboardX.proto.event_pb2 import Event, SessionLog
    from tensorboardX.proto.summary_pb2 import Summary
    from tensorboardX.summary import scalar
    os.makedirs(logdir, exist_ok=True)
    self._event, self._summary, self._scalar = Event, Summary, scalar
    self._file = EventsWriter(os.path.join(logdir, "events"), f".{os.getpid()}")
    if purge_step is not None:
      self._file.write_event(Event(step=purge_step, wall_time=time.time(),
                                   session_log=SessionLog(status=SessionLog.START)))
    self._file.flush()

  def write(self, step: int, values: dict[str, float]) -> None:
    summary = self._summary(value=[v for tag, x in values.items()
                                   for v in self._scalar(tag, x).value])
    self._file.write_event(self._event(step=step, wall_time=time.time(), summary=summary))
    self._file.flush()

  def close(self) -> None:
    self._file.close()


class MetricsLog:
  """metrics.jsonl, and its numbers as TensorBoard scalars in `tensorboard_dir`; on resume,
  entries after the restored step are dropped (they are redone; TensorBoard hides the old ones
  from that step on). With `writer=False` (every process but 0) it reads and writes nothing."""

  def __init__(self, path: str, keep_until: int, writer: bool = True,
               tensorboard_dir: str | None = None):
    self.path, self.writer, self.board = path, writer, None
    if writer and tensorboard_dir:
      self.board = ScalarBoard(tensorboard_dir, purge_step=keep_until + 1 if keep_until else None)
    rows = []
    if writer and os.path.exists(path):
      with open(path) as f:
        for line in f:
          try:
            row = json.loads(line)
          except json.JSONDecodeError:
            break  # a line cut by a kill
          if row["step"] <= keep_until:
            rows.append(row)
    self.rows = rows
    if writer:
      with open(path, "w") as f:
        f.writelines(json.dumps(r, sort_keys=True) + "\n" for r in rows)

  def write(self, row: dict) -> None:
    self.rows.append(row)
    if not self.writer:
      return
    with open(self.path, "a") as f:
      f.write(json.dumps(row, sort_keys=True) + "\n")
      f.flush()
      os.fsync(f.fileno())
    if self.board is not None:
      self.board.write(row["step"], scalars(row))

  def close(self) -> None:
    if self.board is not None:
      self.board.close()


def _floats(d: dict) -> dict:
  return {k: (float(np.mean(v)) if v is not None else None) for k, v in d.items()}


def unrelated_instructions(ds, seed: int):
  """Each episode gets another episode's instruction: one random cycle through the split, so no
  episode keeps its own."""
  splits = {}
  for name, e in ds.splits.items():
    order = np.random.default_rng([seed, 7]).permutation(len(e))
    perm = np.empty_like(order)
    perm[order] = np.roll(order, -1)
    splits[name] = dataclasses.replace(e, tokens=e.tokens[perm])
  return dataclasses.replace(ds, splits=splits)


def batch_indices(seed: int, step: int, n: int, size: int, stream: int) -> np.ndarray:
  """Batches are a pure function of (seed, step): a resumed run draws the same ones."""
  rng = np.random.default_rng([seed, stream, step])
  return rng.choice(n, size=size, replace=size > n)


def unlabeled_paths(cfg, ds):
  """The run's unlabeled paths (cycle_u, BT, APS), as the config's path settings ask; settings
  that no pair of training viewpoints meets are a UsageError naming them."""
  from cccjax.data import r2r
  try:
    return r2r.sample_paths(ds.arrays, ds.index, ds.augmentation_scans(),
                            num=max(len(ds.splits["train"]), 1000), seed=cfg.seed,
                            min_edges=cfg.path_min_edges, max_edges=cfg.path_max_edges)
  except r2r.EpisodeError as err:
    raise UsageError(f"--set path_min_edges={cfg.path_min_edges} path_max_edges="
                     f"{cfg.path_max_edges}: {err}") from None


def train(args, cfg, data: dict) -> dict:
  from cccjax import parallel

  t_start = time.time()
  mesh = parallel.make_mesh()
  try:
    parallel.check_divisible(mesh, cfg.batch_size, "batch size")
    parallel.check_divisible(mesh, cfg.unlabeled_batch_size, "unlabeled batch size")
  except ValueError as err:
    raise UsageError(str(err)) from None
  workdir = args.workdir or os.path.join("runs", f"{cfg.preset}-{cfg.scale}-seed{cfg.seed}")
  refuse_foreign_dir(workdir)  # before the lock file goes in
  new_dir = not os.path.exists(workdir)
  lock = hold_run_dir(workdir)
  try:
    return _train_holding(args, cfg, data, mesh, workdir, t_start)
  finally:
    if lock is not None:
      if new_dir and os.listdir(workdir) == [LOCK_FILE]:  # failed before writing anything
        os.remove(lock.path)
        os.rmdir(workdir)
      lock.close()


def _train_holding(args, cfg, data, mesh, workdir, t_start) -> dict:
  import jax
  import jax.numpy as jnp
  from cccjax import checkpoint, evaluate, parallel, sim
  from cccjax import train as train_lib
  from cccjax.data import dataset as dataset_lib, r2r
  from cccjax.models import param_count

  primary = parallel.is_primary()  # writes config.json, metrics.jsonl, plots and results
  if primary:  # the final evaluation's METEOR server loads its tables while the run trains
    from cccjax import text_metrics
    text_metrics.start_meteor()
  # The test split is scored only where it has goals (the synthetic worlds; R2R's does not).
  splits = ("train", "val_seen", "val_unseen") + (
      ("test",) if os.path.exists(os.path.join(data["root"], "annotations", "R2R_test.json")) else ())
  ds = dataset_lib.load_dataset(data["root"], splits=splits, features=data["features"],
                                cache_dir=args.cache_dir)
  if cfg.aug_labels:  # checked (viewpoints, edges, scans) before anything is written
    unlabeled = r2r.load_episodes(data["aug"], ds.index, ds.vocab)
    r2r.check_path_edges(unlabeled, ds.arrays, data["aug"])
  else:
    unlabeled = unlabeled_paths(cfg, ds)  # before anything is written: its settings may not fit
  record = dict(config=cfg.to_json(), data=data, feature_dim=ds.feature_dim, schedule=cfg.schedule,
                versions=versions(), device=device_info())
  resuming = check_run_dir(workdir, record)
  parallel.sync("run_dir_checked")  # every process has looked before process 0 writes
  if primary and not resuming:
    with open(os.path.join(workdir, "config.json"), "w") as f:
      json.dump(record, f, indent=1, sort_keys=True)

  if cfg.instructions == "unrelated":
    ds = unrelated_instructions(ds, cfg.seed)
  world = sim.make_world(ds.graphs(), ds.features)  # this process's copy: evaluation
  world_mesh = parallel.replicate(mesh, world)  # training
  agents = train_lib.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  latest = checkpoint.Checkpoints(os.path.join(workdir, "ckpt"), max_to_keep=2)
  best = checkpoint.Checkpoints(os.path.join(workdir, "ckpt_best"), max_to_keep=1)
  # A resume restores into a template: the initialisers are neither compiled nor run (they
  # took 26.5 s of the start against 2.7 s for sf_ccc's smoke agents on the slowest machine).
  restored = latest.restore(train_lib.state_template(cfg, agents)) if resuming else None
  state = train_lib.init_state(cfg, agents, mesh=mesh) if restored is None else restored
  start = int(state.step)
  log = MetricsLog(os.path.join(workdir, "metrics.jsonl"), keep_until=start, writer=primary,
                   tensorboard_dir=os.path.join(workdir, "tensorboard") if args.tensorboard
                   else None)
  best_sr = max([r["val_unseen"]["sr"] for r in log.rows if r["kind"] == "eval"], default=-1.0)
  best_sr = float(parallel.broadcast(best_sr))  # only process 0 has read the log
  say = print if primary else (lambda *a, **k: None)
  if start == 0:
    say(f"{cfg.preset} ({cfg.follower} follower, method {cfg.method.name}), scale {cfg.scale},"
          f" {cfg.num_steps} steps, data {data['root']} (F = {ds.feature_dim}); parameters: " +
          ", ".join(f"{a} {param_count(p):,}" for a, p in state.params.items()))
  else:
    say(f"resuming {workdir} at step {start}")

  train_eps = ds.splits["train"]
  step_fn = train_lib.make_phased_step(cfg, agents, mesh)
  fol_eval = evaluate.make_follower_eval(agents.follower, cfg.s.horizon)
  s = cfg.s
  log_every = max(1, min(50, cfg.num_steps // 20))
  ckpt_every = args.ckpt_every or max(log_every, min(s.eval_every, 200))
  params_finite = jax.jit(lambda p: jnp.all(jnp.stack(
      [jnp.isfinite(x).all() for x in jax.tree.leaves(p)])))

  if cfg.method.aps:  # is the sampler adversarial? (evaluate.make_aps_check)
    aps_check = evaluate.make_aps_check(agents, s.low_teacher_horizon)
    aps_batch = unlabeled.take(np.arange(min(len(unlabeled), s.eval_batch)))

  def run_eval(st, step):
    row = dict(step=step, kind="eval")
    params = parallel.local_copy(st.params["follower"])
    for split in ("val_seen", "val_unseen"):
      summary, _, _ = evaluate.evaluate_follower(fol_eval, params, world, ds.splits[split],
                                                 s.eval_batch)
      row[split] = summary
    if cfg.method.aps:  # the same paths and draw at every evaluation
      out = aps_check(parallel.local_copy(st.params), world, aps_batch,
                      jax.random.key(cfg.seed, impl=cfg.prng_impl))
      row["aps"] = evaluate.aps_summary(jax.device_get(out))
    return row

  from tqdm import tqdm
  bar = tqdm(total=cfg.num_steps, initial=start, disable=not (args.progress and primary),
             dynamic_ncols=True,
             desc=cfg.preset, file=sys.stdout)
  compiled_at = None
  last_good = latest.steps()[-1] if latest.steps() else 0
  for i in range(start, cfg.num_steps):
    t0 = time.time()
    # The same global batch in every process; each transfers only its own rows.
    lab = train_eps.take(batch_indices(cfg.seed, i, len(train_eps), cfg.batch_size, 0))
    unl = unlabeled.take(batch_indices(cfg.seed, i, len(unlabeled), cfg.unlabeled_batch_size, 1))
    state, m = step_fn(world_mesh, state, parallel.shard_batch(mesh, lab),
                       parallel.shard_batch(mesh, unl), i)
    if compiled_at is None:
      jax.block_until_ready(state)
      compiled_at = time.time() - t0  # the first step of this process includes the compile
    done = i + 1
    bar.update(1)
    log_now = done % log_every == 0 or done == cfg.num_steps
    ckpt_now = done % ckpt_every == 0 or done == cfg.num_steps
    if log_now or ckpt_now:
      m = _floats(jax.device_get(m))
      if not math.isfinite(m["loss"]) or (ckpt_now and not bool(params_finite(state.params))):
        bad = sorted(k for k, v in m.items() if v is not None and not math.isfinite(v)) or [
            "parameters"]
        raise FloatingPointError(
            f"non-finite loss at step {done} (non-finite terms: {bad}); the last good checkpoint"
            f" (step {last_good}) is intact in {os.path.join(workdir, 'ckpt')}")
      if log_now:
        log.write(dict(step=done, kind="train", **m))
        bar.set_postfix(loss=f"{m['loss']:.2f}", il=f"{m['il']:.2f}",
                        nll=f"{m.get('nll', float('nan')):.2f}")
    if done % s.eval_every == 0 or done == cfg.num_steps:
      row = run_eval(state, done)
      log.write(row)
      sr = row["val_unseen"]["sr"]
      if primary:
        bar.write(f"step {done}: val_seen SR {row['val_seen']['sr']:.3f}, val_unseen SR {sr:.3f}")
      # Saving is collective: every process takes process 0's decision.
      if bool(parallel.broadcast(sr > best_sr)):
        best_sr = sr
        best.save(state, done)
    if ckpt_now:
      latest.save(state, done)
      last_good = done
  bar.close()
  log.close()
  latest.close()
  best.close()
  results = None
  if primary:  # the final evaluation runs on process 0's own devices only
    results = final_results(cfg, ds, world, agents, parallel.local_copy(state), data, fol_eval,
                            workdir)
    with open(os.path.join(workdir, "results.json"), "w") as f:
      json.dump(results, f, indent=1, sort_keys=True)
    table = results_table(results)
    with open(os.path.join(workdir, "results.md"), "w") as f:
      f.write(table + "\n")
    try:
      from experiments import plots
      plots.learning_curves(log.rows, os.path.join(workdir, "plots", "learning_curves.png"),
                            cfg.preset)
      if cfg.method.aps:
        plots.aps_losses(log.rows, os.path.join(workdir, "plots", "aps_losses.png"), cfg.preset,
                         cfg.pretrain_steps)
    except ImportError:
      pass
    print(table)
    print(f"run directory: {workdir}; wall time {time.time() - t_start:.0f} s"
          f" (first step, compile included: {compiled_at or 0:.0f} s)")
  parallel.sync("results_written")  # no process leaves before the run directory is complete
  return results


def final_results(cfg, ds, world, agents, state, data, fol_eval, workdir) -> dict:
  """Follower and speaker of the final state beside the random agent / trivial speaker, plus
  the creator's keep-weights against the synthetic world's landmark views, and plots."""
  from cccjax import evaluate, text_metrics, train
  from experiments import plots
  s = cfg.s
  spk_eval = evaluate.make_speaker_eval(agents.speaker,
                                        train.decode_limit(ds.splits["train"].tokens))
  train_texts = evaluate.split_texts(os.path.join(data["root"], "annotations", "R2R_train.json"))
  trivial = evaluate.most_frequent_instruction(train_texts)
  texts_of = functools.lru_cache(maxsize=None)(lambda split: evaluate.split_texts(
      os.path.join(data["root"], "annotations", f"R2R_{split}.json")))

  def agents_on(params, split):
    eps = ds.splits[split]
    fol, _, trajs = evaluate.evaluate_follower(fol_eval, params["follower"], world, eps,
                                               s.eval_batch, ds.index)
    spk, hyps = evaluate.evaluate_speaker(spk_eval, params["speaker"], world, eps, ds.vocab,
                                          s.eval_batch, texts_of(split))
    return fol, trajs, spk, hyps

  scored = [sp for sp in ("val_seen", "val_unseen", "test")
            if sp in ds.splits and ds.splits[sp].has_goal]
  out = {}
  for split in scored:
    eps = ds.splits[split]
    texts = texts_of(split)
    fol, trajs, spk, hyps = agents_on(state.params, split)
    rnd = evaluate.evaluate_baseline(world, eps, "random", cfg.seed)
    triv = text_metrics.caption_metrics(texts, {p: trivial for p in evaluate.path_groups(eps)})
    out[split] = dict(follower=fol, random=rnd, speaker=spk, trivial_speaker=triv)
    if split == "test":
      continue
    # One episode as a picture: ground truth vs follower, human vs generated instruction.
    e, sc = 0, int(eps.scan[0])
    pid = eps.instr_ids[e].rsplit("_", 1)[0]
    n = len(ds.index.viewpoints[sc])
    agent_nodes = [ds.index.node_id(ds.index.scans[sc], v) for v, _, _ in trajs[e]]
    plots.trajectory(ds.arrays["pos"][sc, :n], ds.arrays["nbr"][sc, :n],
                     ds.arrays["nbr_mask"][sc, :n], list(eps.path[e, :eps.path_len[e]]),
                     agent_nodes, texts[pid][0], hyps[pid],
                     os.path.join(workdir, "plots", f"trajectory_{split}.png"),
                     f"{cfg.preset}: {split} {eps.instr_ids[e]} ({ds.index.scans[sc]})")
  landmarks = os.path.join(data["root"], "landmarks.json")
  creator = None
  if cfg.method.counterfactual and os.path.exists(landmarks):
    creator = creator_report(cfg, ds, world, agents, state, landmarks, workdir)
  return dict(preset=cfg.preset, scale=cfg.scale, seed=cfg.seed, steps=cfg.num_steps, splits=out,
              creator=creator, selected=selected_results(state, out, agents_on, workdir))


def selected_results(state, final: dict, agents_on, workdir) -> dict | None:
  """The checkpoint of best val_unseen SR (as R2R practice selects one), scored on the held-out
  test split: nothing on test ever chose it. None without a test split or a best checkpoint.
  `final`: the final state's scores per split, reused when the best checkpoint is the final one."""
  from cccjax import checkpoint
  best = checkpoint.Checkpoints(os.path.join(workdir, "ckpt_best"), max_to_keep=1)
  steps = best.steps()
  if "test" not in final or not steps:
    return None
  out = dict(step=steps[-1], by="val_unseen sr")
  if steps[-1] == int(state.step):
    return {**out, **{sp: dict(follower=final[sp]["follower"], speaker=final[sp]["speaker"])
                      for sp in ("val_unseen", "test")}}
  restored = best.restore(state, steps[-1])
  for split in ("val_unseen", "test"):
    fol, _, spk, _ = agents_on(restored.params, split)
    out[split] = dict(follower=fol, speaker=spk)
  return out


def creator_report(cfg, ds, world, agents, state, landmarks_path, workdir) -> dict:
  """λ on val_unseen paths vs the views that show a landmark the instruction names."""
  import jax
  from cccjax import evaluate
  from experiments import plots
  with open(landmarks_path) as f:
    truth = json.load(f)
  eps = ds.splits["val_unseen"]
  groups = evaluate.path_groups(eps)
  pids = sorted(groups, key=int)[:cfg.s.eval_batch]
  idx = np.array([groups[p][0] for p in pids])
  run = evaluate.make_creator_eval(agents.creator, cfg.method.use_reference)
  lam, mask = jax.device_get(run(state.params["creator"], world, eps.take(idx),
                                 jax.random.key(cfg.seed)))
  views = [truth[p]["views"] for p in pids]
  scores = evaluate.keep_scores(lam, mask, views)
  b = int(np.argmax([sum(map(len, v)) for v in views]))  # the path with most landmark views
  plots.keep_weights(lam[b, :int(mask[b].sum())], views[b],
                     os.path.join(workdir, "plots", "creator_keep_weights.png"),
                     f"{cfg.preset}: creator λ along val_unseen path {pids[b]}"
                     f" (AUC over {len(pids)} paths: {scores['auc'] or float('nan'):.3f})")
  return scores


def results_table(results: dict) -> str:
  fmt = lambda v: "n/a" if v is None else f"{v:.3f}"
  lines = [f"## {results['preset']} ({results['scale']} scale, seed {results['seed']},"
           f" {results['steps']} steps)", "",
           "| split | agent | SR | SPL | NE | OSR | TL | nDTW |", "|---|---|---|---|---|---|---|---|"]
  for split, r in results["splits"].items():
    for name, key in (("random agent", "random"), ("follower", "follower")):
      lines.append(f"| {split} | {name} | " + " | ".join(fmt(r[key][k]) for k in RESULT_KEYS) + " |")
  lines += ["", "| split | speaker | BLEU-1 | BLEU-4 | CIDEr | METEOR | ROUGE-L | SPICE |",
            "|---|---|---|---|---|---|---|---|"]
  for split, r in results["splits"].items():
    for name, key in (("most frequent train instruction", "trivial_speaker"), ("speaker", "speaker")):
      lines.append(f"| {split} | {name} | " + " | ".join(fmt(r[key][k]) for k in TEXT_KEYS) + " |")
  sel = results.get("selected")
  if sel:
    lines += ["", f"Selected by val_unseen SR: the checkpoint of step {sel['step']}, scored on the"
              " test split (unseen houses, never used for selection).", "",
              "| checkpoint | split | SR | SPL | NE | OSR | TL | nDTW | BLEU-4 | CIDEr | METEOR |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    final = {"val_unseen": results["splits"]["val_unseen"], "test": results["splits"]["test"]}
    for name, src in ((f"best (step {sel['step']})", sel), (f"final (step {results['steps']})",
                                                             final)):
      for split in ("val_unseen", "test"):
        r = src[split]
        lines.append(f"| {name} | {split} | " +
                     " | ".join(fmt(r["follower"][k]) for k in RESULT_KEYS) + " | " +
                     " | ".join(fmt(r["speaker"][k]) for k in ("bleu4", "cider", "meteor")) + " |")
  lines.append("")
  lines.append("SPICE: n/a (its Stanford CoreNLP models are a download that is not available here).")
  c = results.get("creator")
  if c and c["auc"] is not None:
    lines.append(f"Creator on val_unseen paths: mean λ {c['keep_landmark']:.3f} on views that show a"
                 f" named landmark, {c['keep_other']:.3f} on the others; AUC {c['auc']:.3f}.")
  return "\n".join(lines)


def main(argv=None) -> int:
  from cccjax.data.features import FeatureStoreError
  from cccjax.data.graphs import GraphError
  from cccjax.data.r2r import EpisodeError
  args = parse_args(argv)
  if args.list:
    print(list_presets())
    return 0
  try:
    dist = distributed_args(args)
    if dist is not None:  # before anything asks jax for its devices
      import jax
      jax.distributed.initialize(**dist)
    cfg = build_config(args)
    data = resolve_data(args, cfg)
    if args.aug:
      m = cfg.method
      if m.cycle_u or m.bt or m.aps:
        raise UsageError(f"--aug: preset {cfg.preset} draws its own unlabeled paths; --aug"
                         " trains a base preset (e.g. sf_base) on the file's instructions")
      if not os.path.isfile(args.aug):
        raise UsageError(f"--aug {args.aug}: file not found")
      cfg = dataclasses.replace(cfg, aug_labels=True)
      data = dict(data, aug=os.path.abspath(args.aug))
    train(args, cfg, data)
  except (UsageError, FileNotFoundError, GraphError, EpisodeError, FeatureStoreError) as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  except FloatingPointError as err:
    print(f"error: {err}", file=sys.stderr)
    return 3
  return 0


if __name__ == "__main__":
  sys.exit(main())
