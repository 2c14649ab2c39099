"""Train and evaluate one run: the loop behind `python -m experiments.run`, for notebooks too.

    from cccjax import config, experiment
    cfg = config.make_config("sf_ccc", "cpu", seed=0)
    results = experiment.train_and_evaluate(cfg, experiment.resolve_data(world=cfg.world),
                                            "runs/sf_ccc-cpu-seed0")

The run directory (`cccjax.rundir`) holds config.json, metrics.jsonl, checkpoints (latest, best
val_unseen SR), plots and the final results. Started again on the same directory, a run resumes
from its latest checkpoint and ends exactly as an uninterrupted run would. Training is data
parallel over every device (and over every process of a `jax.distributed` run: each builds the
same batches from the seed and feeds its own rows; process 0 writes the run directory's files).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time

import numpy as np

from cccjax import rundir
from cccjax.errors import UsageError

DEFAULT_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "cccjax")
RESULT_KEYS = ("sr", "spl", "ne", "osr", "tl", "ndtw")
TEXT_KEYS = ("bleu1", "bleu4", "cider", "meteor", "rouge_l", "spice")


def resolve_data(kind: str = "synthetic", data_dir: str | None = None, features: str = "auto",
                 world_seed: int = 0, world: str = "small", cache_dir: str = DEFAULT_CACHE) -> dict:
  """Where the data comes from, as recorded in config.json: the synthetic world `world` (generated
  into `cache_dir` on first use) or an R2R-layout `data_dir`; `features`: a store, "none" or
  "auto" (the synthetic world's own; none for R2R)."""
  if kind == "synthetic":
    if data_dir:
      root = data_dir
    else:
      from cccjax import parallel
      from cccjax.data import synthetic
      make = lambda: synthetic.ensure_world(os.path.join(cache_dir, "worlds"), world, world_seed)
      if parallel.is_primary():  # one process generates the world; the others then find it
        root = make()
      parallel.sync("world_ready")
      if not parallel.is_primary():
        root = make()
  else:
    root = data_dir
    if not root:
      raise UsageError("--data r2r needs --data_dir (e.g. ../shared/data/r2r)")
  if not os.path.isdir(root):
    raise UsageError(f"--data_dir {root}: directory not found")
  if features not in ("auto", "none") and not os.path.exists(features):
    raise UsageError(f"--features {features}: feature store not found")
  if kind == "r2r" and features == "auto":
    features = "none"  # real image features are a separate download (tools/convert_features.py)
  return dict(kind=kind, root=os.path.abspath(root), features=features, world_seed=world_seed)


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


def train_and_evaluate(cfg, data: dict, workdir: str | None = None, *,
                       cache_dir: str = DEFAULT_CACHE, ckpt_every: int | None = None,
                       progress: bool = True, tensorboard: bool = True) -> dict | None:
  """Train `cfg` on `data` (`resolve_data`) in `workdir` (default runs/<preset>-<scale>-seed<seed>),
  resuming from its latest checkpoint, then evaluate: results.json, results.md and plots, also
  returned (None on every process but 0). ckpt_every: steps between checkpoints (default
  min(eval_every, 200)). A directory of another run, or one in use, is a UsageError."""
  from cccjax import parallel

  t_start = time.time()
  mesh = parallel.make_mesh()
  try:
    parallel.check_divisible(mesh, cfg.batch, "batch size")
    parallel.check_divisible(mesh, cfg.unlabeled_batch, "unlabeled batch size")
  except ValueError as err:
    raise UsageError(str(err)) from None
  workdir = workdir or os.path.join("runs", f"{cfg.preset}-{cfg.scale}-seed{cfg.seed}")
  rundir.refuse_foreign_dir(workdir)  # before the lock file goes in
  new_dir = not os.path.exists(workdir)
  lock = rundir.hold_run_dir(workdir)
  try:
    opts = dict(cache_dir=cache_dir, ckpt_every=ckpt_every, progress=progress,
                tensorboard=tensorboard)
    return _train_holding(cfg, data, mesh, workdir, t_start, **opts)
  finally:
    if lock is not None:
      if new_dir and os.listdir(workdir) == [rundir.LOCK_FILE]:  # failed before writing anything
        os.remove(lock.path)
        os.rmdir(workdir)
      lock.close()


def _train_holding(cfg, data, mesh, workdir, t_start, *, cache_dir, ckpt_every, progress,
                   tensorboard) -> dict | None:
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
                                cache_dir=cache_dir)
  if cfg.aug_labels:  # checked (viewpoints, edges, scans) before anything is written
    unlabeled = r2r.load_episodes(data["aug"], ds.index, ds.vocab)
    r2r.check_path_edges(unlabeled, ds.arrays, data["aug"])
  else:
    unlabeled = unlabeled_paths(cfg, ds)  # before anything is written: its settings may not fit
  record = dict(config=cfg.to_json(), data=data, feature_dim=ds.feature_dim,
                versions=rundir.versions(), device=rundir.device_info())
  resuming = rundir.check_run_dir(workdir, record)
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
  restored = latest.resume(train_lib.state_template(cfg, agents)) if resuming else None
  state = train_lib.init_state(cfg, agents, mesh=mesh) if restored is None else restored
  start = int(state.step)
  # Checkpoints ahead of the step resumed from (a best one saved just before the kill, a latest
  # one that did not restore) are saved anew when the run reaches them again.
  for store in (latest, best):
    store.discard_after(start)
  log = rundir.MetricsLog(os.path.join(workdir, "metrics.jsonl"), keep_until=start, writer=primary,
                   tensorboard_dir=os.path.join(workdir, "tensorboard") if tensorboard else None)
  best_sr = max([r["val_unseen"]["sr"] for r in log.rows if r["kind"] == "eval"], default=-1.0)
  best_sr = float(parallel.broadcast(best_sr))  # only process 0 has read the log
  say = print if primary else (lambda *a, **k: None)
  if start == 0:
    say(f"{cfg.preset} ({cfg.follower} follower, method {cfg.method.name}), scale {cfg.scale},"
          f" {cfg.steps} steps, data {data['root']} (F = {ds.feature_dim}); parameters: " +
          ", ".join(f"{a} {param_count(p):,}" for a, p in state.params.items()))
  else:
    say(f"resuming {workdir} at step {start}")

  train_eps = ds.splits["train"]
  step_fn = train_lib.make_phased_step(cfg, agents, mesh)
  fol_eval = evaluate.make_follower_eval(agents.follower, cfg.horizon)
  log_every = max(1, min(50, cfg.steps // 20))
  ckpt_every = ckpt_every or max(log_every, min(cfg.eval_every, 200))
  params_finite = jax.jit(lambda p: jnp.all(jnp.stack(
      [jnp.isfinite(x).all() for x in jax.tree.leaves(p)])))

  if cfg.method.aps:  # is the sampler adversarial? (evaluate.make_aps_check)
    aps_check = evaluate.make_aps_check(agents, cfg.low_teacher_horizon)
    aps_batch = unlabeled.take(np.arange(min(len(unlabeled), cfg.eval_batch)))

  def run_eval(st, step):
    row = dict(step=step, kind="eval")
    params = parallel.local_copy(st.params["follower"])
    for split in ("val_seen", "val_unseen"):
      summary, _, _ = evaluate.evaluate_follower(fol_eval, params, world, ds.splits[split],
                                                 cfg.eval_batch)
      row[split] = summary
    if cfg.method.aps:  # the same paths and draw at every evaluation
      out = aps_check(parallel.local_copy(st.params), world, aps_batch,
                      jax.random.key(cfg.seed, impl=cfg.prng_impl))
      row["aps"] = evaluate.aps_summary(jax.device_get(out))
    return row

  from tqdm import tqdm
  bar = tqdm(total=cfg.steps, initial=start, disable=not (progress and primary),
             dynamic_ncols=True,
             desc=cfg.preset, file=sys.stdout)
  compiled_at = None
  last_good = latest.steps()[-1] if latest.steps() else 0
  for i in range(start, cfg.steps):
    t0 = time.time()
    # The same global batch in every process; each transfers only its own rows.
    lab = train_eps.take(batch_indices(cfg.seed, i, len(train_eps), cfg.batch, 0))
    unl = unlabeled.take(batch_indices(cfg.seed, i, len(unlabeled), cfg.unlabeled_batch, 1))
    state, m = step_fn(world_mesh, state, parallel.shard_batch(mesh, lab),
                       parallel.shard_batch(mesh, unl), i)
    if compiled_at is None:
      jax.block_until_ready(state)
      compiled_at = time.time() - t0  # the first step of this process includes the compile
    done = i + 1
    bar.update(1)
    log_now = done % log_every == 0 or done == cfg.steps
    ckpt_now = done % ckpt_every == 0 or done == cfg.steps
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
    if done % cfg.eval_every == 0 or done == cfg.steps:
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
      from cccjax import plots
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
  from cccjax import evaluate, models, plots, text_metrics
  spk_eval = evaluate.make_speaker_eval(agents.speaker,
                                        models.decode_limit(ds.splits["train"].tokens))
  train_texts = evaluate.split_texts(os.path.join(data["root"], "annotations", "R2R_train.json"))
  trivial = evaluate.most_frequent_instruction(train_texts)
  texts_of = functools.lru_cache(maxsize=None)(lambda split: evaluate.split_texts(
      os.path.join(data["root"], "annotations", f"R2R_{split}.json")))

  def agents_on(params, split):
    eps = ds.splits[split]
    fol, _, trajs = evaluate.evaluate_follower(fol_eval, params["follower"], world, eps,
                                               cfg.eval_batch, ds.index)
    spk, hyps = evaluate.evaluate_speaker(spk_eval, params["speaker"], world, eps, ds.vocab,
                                          cfg.eval_batch, texts_of(split))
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
  return dict(preset=cfg.preset, scale=cfg.scale, seed=cfg.seed, steps=cfg.steps, splits=out,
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
  from cccjax import plots
  with open(landmarks_path) as f:
    truth = json.load(f)
  eps = ds.splits["val_unseen"]
  groups = evaluate.path_groups(eps)
  pids = sorted(groups, key=int)[:cfg.eval_batch]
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


def restore_run(run: str, splits, which: str = "best", data_dir: str | None = None,
                features: str | None = None, cache_dir: str = DEFAULT_CACHE):
  """(cfg, ds, agents, state, root) rebuilt from a run directory alone: its config.json and
  the `which` checkpoint ("best" falls back to "latest" when no best was saved)."""
  from cccjax import checkpoint, train
  from cccjax.data import dataset as dataset_lib
  from cccjax.data.jsonio import read_json
  path = os.path.join(run, "config.json")
  if not os.path.exists(path):
    raise UsageError(f"--run {run}: not a run directory (no config.json)")
  record = read_json(path, UsageError, "no config.json")
  cfg = rundir.recorded_config(record, path)
  root = data_dir or record["data"]["root"]
  features = features or record["data"]["features"]
  ds = dataset_lib.load_dataset(root, splits=list(dict.fromkeys(["train", *splits])),
                                features=features, cache_dir=cache_dir)
  if ds.feature_dim != record["feature_dim"]:
    raise UsageError(f"features of dimension {ds.feature_dim}, but the run was trained with"
                     f" {record['feature_dim']} (--features {features})")
  agents = train.make_agents(cfg, len(ds.vocab), ds.feature_dim)
  like = train.state_template(cfg, agents)  # shapes only: the checkpoint holds the values
  state = None
  for name in ((which, "latest") if which == "best" else ("latest",)):
    d = os.path.join(run, "ckpt_best" if name == "best" else "ckpt")
    if os.path.isdir(d):
      state = checkpoint.Checkpoints(d).restore(like)
    if state is not None:
      break
  if state is None:
    raise UsageError(f"--run {run}: no restorable checkpoint")
  return cfg, ds, agents, state, root
