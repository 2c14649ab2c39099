"""Shared fixtures: the real R2R data (skipped when absent) and its graphs, loaded once."""

import gc
import os
import resource
import sys
import warnings

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
R2R_DIR = os.path.join(os.path.dirname(REPO), "shared", "data", "r2r")
# The suite checks logic, not speed: every program it builds, here and in the runs it starts
# (they inherit the environment), is compiled with LLVM at -O0, which takes about 30% less
# compile CPU on a train step (which then runs ~4x slower, unfelt over a few steps). Programs
# are compared bit for bit only with programs built the same way. A test whose claim is about
# the program users run compiles it with `users_compile()`. A level set in XLA_FLAGS is kept.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
  os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()


def users_compile() -> dict | None:
  """The compiler options of cccjax's programs where XLA_FLAGS sets no level (`xla`)."""
  import jax
  from cccjax import xla
  if jax.default_backend() != "cpu":
    return None
  return {"xla_backend_optimization_level": xla.CPU_LLVM_LEVEL,
          "xla_llvm_disable_expensive_passes": False}


def xla_env(*flags: str) -> dict:
  """os.environ with `flags` added to XLA_FLAGS (the suite's own stay): for a subprocess."""
  return {**os.environ, "XLA_FLAGS": " ".join([os.environ.get("XLA_FLAGS", ""), *flags]).strip()}


def _need_r2r():
  if not os.path.isdir(os.path.join(R2R_DIR, "connectivity")):
    pytest.skip(f"real R2R data not found at {R2R_DIR} (expected ../shared/data/r2r beside the repo)")


@pytest.fixture(scope="session")
def r2r_dir():
  _need_r2r()
  return R2R_DIR


@pytest.fixture(scope="session")
def r2r_graphs(r2r_dir, tmp_path_factory):
  """(arrays, index) for all 90 real scans."""
  from cccjax.data import graphs
  return graphs.load_graphs(os.path.join(r2r_dir, "connectivity"),
                            cache_dir=str(tmp_path_factory.mktemp("graph-cache")))


@pytest.fixture(scope="session")
def r2r_vocab(r2r_dir):
  from cccjax.data import vocab
  return vocab.load_vocab(os.path.join(r2r_dir, "vocab", "train_vocab.txt"))


@pytest.fixture(scope="session")
def r2r_episodes(r2r_dir, r2r_graphs, r2r_vocab):
  """split -> Episodes, loaded lazily."""
  from cccjax.data import r2r
  cache = {}

  def get(split):
    if split not in cache:
      with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the counted truncation warning
        cache[split] = r2r.load_episodes(
            os.path.join(r2r_dir, "annotations", f"R2R_{split}.json"), r2r_graphs[1], r2r_vocab)
    return cache[split]
  return get


@pytest.fixture(scope="session")
def r2r_world(r2r_graphs):
  from cccjax import sim
  from cccjax.data import graphs
  arrays, index = r2r_graphs
  return sim.make_world(graphs.with_feature_rows(arrays, index, None))


def pytest_addoption(parser):
  parser.addoption("--all-presets", action="store_true", default=False,
                   help="also run one train_step of every ablation preset (about a minute each)")


@pytest.fixture(scope="session", autouse=True)
def _compilation_cache(tmp_path_factory):
  """One persistent XLA cache per test session: identical programs (the same preset in a test
  and in a run subprocess) compile once."""
  import jax
  if os.environ.get("PYTEST_XDIST_WORKER"):  # parallel workers: one cache for all of them
    path = str(tmp_path_factory.getbasetemp().parent / "xla-cache")
    os.makedirs(path, exist_ok=True)
  else:
    path = str(tmp_path_factory.mktemp("xla-cache"))
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
  os.environ["JAX_COMPILATION_CACHE_DIR"] = path
  return path


@pytest.fixture(scope="session")
def tiny_world_dir(tmp_path_factory):
  """The built-in synthetic world at its tiny size (generated in about a second)."""
  from cccjax.data import synthetic
  return synthetic.ensure_world(str(tmp_path_factory.mktemp("worlds")), "tiny", 0)


@pytest.fixture(scope="session")
def tiny_world(tiny_world_dir, tmp_path_factory):
  from cccjax.data import dataset
  return dataset.load_dataset(tiny_world_dir, cache_dir=str(tmp_path_factory.mktemp("tw-cache")))


@pytest.fixture(scope="session")
def smoke_step(tiny_world):
  """(preset, **overrides) -> (cfg, agents, jitted train_step) at the smoke scale, built once per
  session: every file that trains a preset shares its trace and its compile."""
  from cccjax import config, train
  built = {}

  def get(preset, **overrides):
    key = (preset, tuple(sorted(overrides.items())))
    if key not in built:
      cfg = config.make_config(preset, "smoke", **overrides)
      agents = train.make_agents(cfg, len(tiny_world.vocab), tiny_world.feature_dim)
      built[key] = cfg, agents, train.make_train_step(cfg, agents)
    return built[key]
  return get


# --- the tiny world placed as a run places it, and helpers of the files that train on it --------

@pytest.fixture(scope="session")
def placed_world(tiny_world):
  """(dataset, world, unlabeled paths): the tiny world placed as a run places it (replicated over
  a one-device mesh), so that the session's train steps (`smoke_step`) see the same input types
  in every file."""
  from cccjax import parallel, sim
  from cccjax.data import r2r
  ds = tiny_world
  world = parallel.replicate(parallel.make_mesh(), sim.make_world(ds.graphs(), ds.features))
  unl = r2r.sample_paths(ds.arrays, ds.index, ds.split_scans("train"), 32, seed=0)
  return ds, world, unl


def placed(batch):
  from cccjax import parallel
  return parallel.shard_batch(parallel.make_mesh(), batch)


def batches(ds, unl, cfg, step):
  """Step `step`'s labelled and unlabeled batches of cfg's sizes, placed."""
  import numpy as np
  tr = ds.splits["train"]
  rng = np.random.default_rng(step)
  return (placed(tr.take(rng.choice(len(tr), cfg.batch, replace=False))),
          placed(unl.take(rng.choice(len(unl), cfg.unlabeled_batch, replace=False))))


def unresolved(config_json: dict, **given) -> dict:
  """A config (`Config.to_json`) as versions before the resolved config wrote it: their four
  optional scale fields as given (None: the scale's), none of the scale's other values."""
  import dataclasses
  from cccjax.config import Scale
  optional = ("steps", "batch", "unlabeled_batch", "lr")
  later = {f.name for f in dataclasses.fields(Scale)} - set(optional)
  return {**{k: v for k, v in config_json.items() if k not in later},
          **{k: given.get(k) for k in optional}}


def finite(tree):
  import jax
  import numpy as np
  return all(bool(np.isfinite(np.asarray(x)).all()) for x in jax.tree.leaves(tree))


def bitwise(a, b):
  import jax
  import numpy as np
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def follower_on_4_episodes(placed_world, follower):
  """The smoke-scale follower of `follower`, its initial parameters, the world and 4 training
  episodes."""
  import jax
  import numpy as np
  from cccjax import config, train
  ds, world, _ = placed_world
  cfg = config.make_config(f"{follower}_base", "smoke")
  fol = train.make_agents(cfg, len(ds.vocab), ds.feature_dim).follower
  return fol, fol.init(jax.random.key(0)), world, ds.splits["train"].take(np.arange(4))


@pytest.fixture(scope="module", autouse=True)
def _release_memory():
  """What a file's tests leave is freed and the compiler's freed heap returned to the OS."""
  yield
  gc.collect()
  if "cccjax.train" in sys.modules:
    sys.modules["cccjax.train"].release_host_memory()


def _peak_rss() -> tuple[float, float]:
  """GiB: this process's peak resident memory and its largest finished subprocess's."""
  rss = lambda who: resource.getrusage(who).ru_maxrss / 2**20  # KiB -> GiB
  return rss(resource.RUSAGE_SELF), rss(resource.RUSAGE_CHILDREN)


_WORKER_RSS: list[tuple[float, float]] = []


def pytest_sessionfinish(session):
  if hasattr(session.config, "workeroutput"):  # a parallel worker reports to the controller
    session.config.workeroutput["peak_rss"] = _peak_rss()


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
  if "peak_rss" in getattr(node, "workeroutput", {}):
    _WORKER_RSS.append(tuple(node.workeroutput["peak_rss"]))


def pytest_terminal_summary(terminalreporter):
  """Peak memory beside pytest's own time: a change that doubles either shows in every log."""
  own, children = _peak_rss()
  if _WORKER_RSS:
    own, children = max(r[0] for r in _WORKER_RSS), max(r[1] for r in _WORKER_RSS)
    terminalreporter.write_line(f"peak RSS: largest of {len(_WORKER_RSS)} pytest workers"
                                f" {own:.2f} GiB, largest subprocess {children:.2f} GiB")
  else:
    terminalreporter.write_line(f"peak RSS: pytest process {own:.2f} GiB,"
                                f" largest subprocess {children:.2f} GiB")
