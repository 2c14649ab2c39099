"""A run directory: its record (config.json), its lock, its metrics log.

A directory holds one run: config.json (what the run is: its resolved config, data, feature size,
versions, device), metrics.jsonl (and TensorBoard scalars), checkpoints, plots, results. Started
again on the same directory, a run resumes; a directory of another run is refused, never written.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import platform
import socket
import time
import warnings

import numpy as np

from cccjax.data.jsonio import read_json
from cccjax.errors import UsageError

FORMAT_VERSION = 2  # 2: packed checkpoints (cccjax/checkpoint.py; format 1 ones still restore)
LOCK_FILE = "run.lock"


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
  """Where a run computes. `threads` (the CPUs this process may run on, which size XLA:CPU's
  thread pool) and `cpu_target` (a digest of the CPU's model and instruction set, for which
  LLVM emits its code) change a run's floats in their last bits."""
  import jax
  from cccjax import hostmem, xla
  d = jax.devices()[0]
  return dict(platform=d.platform, kind=d.device_kind, count=jax.device_count(),
              processes=jax.process_count(),
              cpu=platform.processor() or platform.machine(), cpu_model=cpu_model(),
              cpu_target=xla.cpu_target(), cores=os.cpu_count(),
              threads=usable_cpus(),
              xla_flags=os.environ.get("XLA_FLAGS", ""),
              compiler_options=xla.compiler_options(), huge_pages=hostmem.huge_pages_on())


def usable_cpus() -> int:
  """The CPUs this process may run on (its affinity mask where the OS has one, e.g. under
  taskset); elsewhere all of them."""
  if hasattr(os, "sched_getaffinity"):  # Linux; not macOS
    return len(os.sched_getaffinity(0))
  return os.cpu_count() or 1


def cpu_model() -> str:
  from cccjax import xla
  c = xla.cpu_info()
  return f"{c['model']} (family/model {c['family_model']})"


# What a run's floats depend on besides its config and data (bitwise resume needs them equal).
NUMERICS = (("versions", "jax"), ("versions", "jaxlib"), ("device", "platform"),
            ("device", "kind"), ("device", "count"), ("device", "processes"),
            ("device", "cpu_target"), ("device", "threads"), ("device", "xla_flags"),
            ("device", "compiler_options"))


def numerics_difference(was: dict, now: dict) -> str:
  """Where two run records' machines or compilers differ in what changes floats, as
  `field recorded (now: value)`; fields an older record lacks are not compared."""
  diffs = [f"{k} {was[g][k]!r} (now: {now.get(g, {}).get(k)!r})" for g, k in NUMERICS
           if k in was.get(g, {}) and was[g][k] != now.get(g, {}).get(k)]
  return ", ".join(diffs)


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
  old = read_json(path, UsageError, "no config.json")
  was = recorded_config(old, path).to_json()
  if changed_fields(was, record["config"]):
    raise UsageError(f"--workdir {workdir}: a run with a different config"
                     f" ({config_difference(was, record['config'])}); use another --workdir")
  for key in ("data", "feature_dim"):
    if old.get(key) != record[key]:
      raise UsageError(f"--workdir {workdir}: a run with a different {key} "
                       f"({json.dumps(old.get(key))[:200]} vs {json.dumps(record[key])[:200]});"
                       " use another --workdir")
  if old["versions"]["format"] != record["versions"]["format"] or \
      old["versions"]["cccjax"] != record["versions"]["cccjax"]:
    raise UsageError(f"--workdir {workdir}: written by cccjax {old['versions']['cccjax']}"
                     f" (format {old['versions']['format']}); this is {record['versions']['cccjax']}")
  if numerics := numerics_difference(old, record):
    warnings.warn(f"--workdir {workdir}: resuming with another machine or compiler"
                  f" ({numerics}):"
                  " the run goes on, but its floats may differ in their last bits from an"
                  " uninterrupted run's (README, Reproducibility)", stacklevel=2)
  return True


def recorded_config(record: dict, path: str):
  """The `Config` of a run record (config.json at `path`). Records from before the config was
  resolved hold None for the scale's values and their step counts in `schedule` (none before
  that: then the scale's, as those runs read them)."""
  from cccjax import config
  try:
    return config.Config.from_json(record["config"], record.get("schedule"))
  except (KeyError, TypeError, ValueError) as e:
    raise UsageError(f"{path}: field 'config' is not a config of this version ({e})") from None


def changed_fields(was: dict, now: dict) -> list[str]:
  """The fields two configs (`Config.to_json`) differ in, sorted, but those neither run reads
  (`Config.unread_fields`)."""
  from cccjax import config
  unread = set.intersection(*(set(config.Config.from_json(c).unread_fields()) for c in (was, now)))
  return sorted(k for k in (set(was) | set(now)) - unread if was.get(k) != now.get(k))


def config_difference(was: dict, now: dict) -> str:
  """The fields two configs differ in, each as `name recorded (now: value)`."""
  return ", ".join(f"{k} {was.get(k)!r} (now: {now.get(k)!r})" for k in changed_fields(was, now))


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
