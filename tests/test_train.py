"""The train step: one trace, every agent updated, learning, and one step of every preset."""

import dataclasses

import jax
import numpy as np
import pytest
from conftest import batches, finite, placed, users_compile

from cccjax import config, train
from cccjax.data import r2r

pytestmark = pytest.mark.slow  # train steps compile here: deselect with -m 'not slow'


# sf_ccc's smoke step is built once per worker (`smoke_step`): its users share one worker.
SHARES_SF_CCC_STEP = pytest.mark.xdist_group("sf-ccc-smoke")


@SHARES_SF_CCC_STEP
def test_train_step_traces_once_and_updates_everything(placed_world, smoke_step):
  ds, world, unl = placed_world
  cfg, agents, step = smoke_step("sf_ccc")
  state = train.init_state(cfg, agents)
  before = jax.tree.map(np.asarray, state.params)
  for i in range(3):
    lab, u = batches(ds, unl, cfg, i)
    state, m = step(world, state, lab, u)
    if i == 0:
      entries = step._cache_size()  # other files may have called it with other input types
  assert step._cache_size() == entries  # new batches, no new trace
  m = jax.device_get(m)
  assert finite(m) and int(state.step) == 3
  assert set(state.params) == set(train.agents_of(cfg)) == set(train.AGENTS[:4])  # no π_APS
  for a in train.agents_of(cfg):
    assert m[f"gnorm_{a}"] > 0, a
    moved = jax.tree.leaves(jax.tree.map(lambda x, y: np.abs(x - np.asarray(y)).max(), before[a],
                                         state.params[a]))
    assert max(moved) > 0, a
  bl = state.baselines
  assert float(bl.cycle_a.count[0]) == 3 and float(bl.cycle_x.count[1]) == 3 and bl.aps is None


def test_follower_and_speaker_learn_a_handful_of_episodes(placed_world, smoke_step):
  ds, world, unl = placed_world
  cfg, agents, step = smoke_step("sf_base")
  state = train.init_state(cfg, agents)
  tr = ds.splits["train"]
  lab = placed(tr.take(np.arange(8)))
  u = placed(unl.take(np.arange(cfg.unlabeled_batch)))
  # Up to 600 steps: compiled as users' programs are, which run them ~4x faster than -O0.
  step = step.lower(world, state, lab, u).compile(users_compile())
  from cccjax import evaluate
  run = evaluate.make_follower_eval(agents.follower, 8)
  sub = r2r.Episodes(**{f.name: (getattr(tr, f.name)[:8] if f.name not in ("has_goal",
                                                                          "num_truncated")
                                 else getattr(tr, f.name)) for f in dataclasses.fields(tr)})
  first = None
  for i in range(600):
    state, m = step(world, state, lab, u)
    if i == 0:
      first = float(m["nll"])
    if i % 50 == 49:
      summary, _, _ = evaluate.evaluate_follower(run, state.params["follower"], world, sub, 8)
      if summary["sr"] == 1.0 and float(m["nll"]) < 0.5 * first:
        break
  assert summary["sr"] == 1.0, summary
  # Training-mode NLL (speaker dropout 0.6) from chance level (log |V| ~ 4.9) to under half of it.
  assert float(m["nll"]) < 0.5 * first, (first, float(m["nll"]))


# By default, steps whose programs together hold every computation of Table 1's twelve: each
# follower's ccc step (counterfactual scene, cycles; its labeled terms are its base step's: IL, and
# A2C where the follower has it), sf_aps's step (π_APS, its reward, and BT's terms: a frozen
# speaker's labels and the follower's IL on them, `augmentation`), plus sf_base for the speaker's
# NLL on factual routes, which no aps step trains. The other aps steps join sf_aps's terms to a
# follower whose terms a ccc step already holds (the sampler and the augmentation are one function
# for every follower, `terms.make_loss`); they, the base and the bt steps run with --all-presets.
COVERING = {f"{f}_ccc" for f in ("seq2seq", "sf", "rcm")} | {"sf_aps", "sf_base"}


@pytest.mark.parametrize("preset", [pytest.param(p, marks=SHARES_SF_CCC_STEP) if p == "sf_ccc"
                                    else p for p in sorted(config.PRESETS)])
def test_one_train_step_of_every_preset(placed_world, preset, request, smoke_step):
  if preset not in COVERING and not request.config.getoption("--all-presets"):
    pytest.skip("compiles for about a minute and adds no computation to the default presets'"
                " steps: run with --all-presets")
  ds, world, unl = placed_world
  cfg, agents, step = smoke_step(preset)
  state = train.init_state(cfg, agents)
  lab, u = batches(ds, unl, cfg, 0)
  state, m = step(world, state, lab, u)
  m = jax.device_get(m)
  assert finite(m) and finite(state.params)
  # Gradient routing: which agents each method trains (BT's and APS's speaker is frozen); the
  # state holds no agent that no phase trains.
  uses_creator = cfg.method.counterfactual
  held = {"follower", "speaker"} | ({"creator"} if uses_creator else set()) | (
      {"discriminator"} if uses_creator and cfg.method.creator_adv else set()) | (
      {"sampler"} if cfg.method.aps else set())
  assert set(state.params) == held and {k for k in m if k.startswith("gnorm_")} == {
      f"gnorm_{a}" for a in held}
  for a in held - {"speaker"}:
    assert m[f"gnorm_{a}"] > 0, a
  assert (m["gnorm_speaker"] > 0) == (not (cfg.method.bt or cfg.method.aps))
