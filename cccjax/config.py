"""Training configuration and the presets that reproduce the paper's tables.

A preset names a follower and a `Method`; the method decides at trace time which loss terms
exist in `train_step`. Scale (smoke, cpu, paper) is a separate choice, so every preset runs at
every scale on every dataset.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from typing import Any, Callable, Mapping

from flax.core import FrozenDict

from cccjax.constants import ADV_FORMS, BT_SPEAKERS, CREATOR_MIXES, L2_FORMS, LAMBDA_LOGITS
from cccjax.data.synthetic.config import SIZES
from cccjax.models.layers import ModelConfig

FOLLOWERS = ("seq2seq", "sf", "rcm")
MODEL_FIELDS = tuple(f.name for f in dataclasses.fields(ModelConfig) if f.name != "vocab_size")
SCALES = ("smoke", "cpu", "lowres", "lowres2", "lowres3", "paper")


_CHOICES = dict(disc_loss=("bce", "difference"), creator_logit=LAMBDA_LOGITS, creator_mix=CREATOR_MIXES,
                bt_speaker=BT_SPEAKERS, adv_form=ADV_FORMS, l2_form=L2_FORMS,
                prng_impl=("rbg", "threefry2x32", "unsafe_rbg"), instructions=("paired", "unrelated"),
                follower=FOLLOWERS, scale=SCALES, world=tuple(SIZES))

_Bound = tuple[str, Callable[[Any], bool]]
_AT_LEAST_1: _Bound = ("an integer >= 1", lambda v: v >= 1)
_POSITIVE: _Bound = ("a finite number > 0", lambda v: v > 0)
_NON_NEGATIVE: _Bound = ("a finite number >= 0", lambda v: v >= 0)
_FRACTION: _Bound = ("a number in [0, 1)", lambda v: 0 <= v < 1)
# Range of every numeric field (checked once the scale's values are in).
_BOUNDS: dict[str, _Bound] = dict(
    # numpy's generators take non-negative seeds and jax keys 32-bit ones.
    seed=("an integer in [0, 2**31)", lambda v: 0 <= v < 2**31),
    steps=_AT_LEAST_1, batch=_AT_LEAST_1, unlabeled_batch=_AT_LEAST_1, horizon=_AT_LEAST_1,
    low_teacher_horizon=_AT_LEAST_1, route_len=_AT_LEAST_1, eval_every=_AT_LEAST_1,
    eval_batch=_AT_LEAST_1, pretrain_steps=("an integer >= 0", lambda v: v >= 0),
    path_min_edges=_AT_LEAST_1,
    path_max_edges=_AT_LEAST_1, lr=_POSITIVE, clip_norm=_POSITIVE,
    il_weight=_NON_NEGATIVE, il_weight_aug=_NON_NEGATIVE, w_cycle=_NON_NEGATIVE,
    w_cf_task=_NON_NEGATIVE, w_l2=_NON_NEGATIVE, w_adv=_NON_NEGATIVE, w_disc=_NON_NEGATIVE,
    w_disc_mismatch=_NON_NEGATIVE,
    w_aps=_NON_NEGATIVE,
    env_dropout=_FRACTION, baseline_momentum=_FRACTION)
_MODEL_BOUNDS: dict[str, _Bound] = {
    f: _FRACTION if "dropout" in f else _AT_LEAST_1 for f in MODEL_FIELDS + ("vocab_size",)}


class ConfigError(ValueError):
  """A field of the wrong type, out of range or not one of its choices."""

  def __init__(self, what: str, field: str, value: Any, expected: str):
    super().__init__(f"{what} {field}={value!r}: expected {expected}")
    self.field, self.value, self.expected = field, value, expected


def _type_ok(value, kind) -> bool:
  if kind is float:  # an integer is a number too; a bool is not
    return isinstance(value, (int, float)) and not isinstance(value, bool)
  if kind is int:
    return isinstance(value, int) and not isinstance(value, bool)
  return isinstance(value, kind)


def _check_fields(obj, bounds: Mapping[str, _Bound], what: str) -> None:
  """Every field of a frozen dataclass against its annotation, its bound and its choices; a
  ConfigError names the field, the value and what is expected. Integers in float fields become
  floats (config.json then records one type)."""
  hints = typing.get_type_hints(type(obj))
  for f in dataclasses.fields(obj):
    value, kind = getattr(obj, f.name), hints[f.name]
    kinds = typing.get_args(kind) if isinstance(kind, types.UnionType) else (kind,)
    if value is None and type(None) in kinds:
      continue
    kinds = tuple(k for k in kinds if k is not type(None))
    if not any(_type_ok(value, k) for k in kinds):
      names = " or ".join(k.__name__ for k in kinds) + (" or None" if len(kinds) < len(
          typing.get_args(kind)) else "")
      raise ConfigError(what, f.name, value, names)
    if isinstance(value, float) and not math.isfinite(value):
      raise ConfigError(what, f.name, value, "a finite number")
    if f.name in bounds and not bounds[f.name][1](value):
      raise ConfigError(what, f.name, value, bounds[f.name][0])
    if f.name in _CHOICES and value not in _CHOICES[f.name]:
      raise ConfigError(what, f.name, value, f"one of {_CHOICES[f.name]}")
    if float in kinds and not isinstance(value, float):
      object.__setattr__(obj, f.name, float(value))


@dataclasses.dataclass(frozen=True)
class Method:
  """Which terms the train step computes."""
  name: str
  cycle_a: bool = False  # Δ^A_E: speaker samples X̂ for A, follower scores log P(A|X̂)
  cycle_x: bool = False  # Δ^X_E: follower samples Â for X, speaker scores log P(X|Â)
  cycle_u: bool = False  # Δ^{A'}_E on unlabeled sampled paths
  counterfactual: bool = False  # the creator makes Ē; task losses are also trained on it
  cf_cycle: bool = False  # the cycle terms above are also computed on Ē
  use_reference: bool = True  # the creator mixes in a reference scene E^r
  creator_l2: bool = True  # L_ℓ2 in the creator loss (Eq. 12)
  creator_adv: bool = True  # L_adv in the creator loss (and a discriminator to fool)
  bt: bool = False  # back-translation: a frozen speaker labels sampled paths (REFERENCE B3)
  aps: bool = False  # adversarial path sampling: the frozen speaker labels π_APS's paths (B6)

  def __post_init__(self):
    _check_fields(self, {}, "method field")

  @property
  def any_cycle(self) -> bool:
    return self.cycle_a or self.cycle_x or self.cycle_u


BASE = Method("base")
BT = Method("bt", bt=True)
APS = Method("aps", aps=True)
CCC = Method("ccc", cycle_a=True, cycle_x=True, cycle_u=True, counterfactual=True, cf_cycle=True)

METHODS: dict[str, Method] = {
    "base": BASE,
    "bt": BT,
    "aps": APS,
    "ccc": CCC,
    # Table 4: cycle-consistent learning alone.
    "cyc_a": Method("cyc_a", cycle_a=True),
    "cyc_x": Method("cyc_x", cycle_x=True),
    "cyc_ax": Method("cyc_ax", cycle_a=True, cycle_x=True),
    "cyc_axu": Method("cyc_axu", cycle_a=True, cycle_x=True, cycle_u=True),
    # Table 4: counterfactual environments alone, without and with the reference environment.
    "cf_noref": Method("cf_noref", counterfactual=True, use_reference=False),
    "cf_ref": Method("cf_ref", counterfactual=True),
    # Supplement Table 5: the creator's loss terms.
    "creator_l2": dataclasses.replace(CCC, name="creator_l2", creator_adv=False),
    "creator_adv": dataclasses.replace(CCC, name="creator_adv", creator_l2=False),
}


@dataclasses.dataclass(frozen=True)
class Scale:
  """Everything that changes with the compute budget: the world, the schedule, batches, horizons
  and the agents' sizes (`model`: models.ModelConfig fields). A `Config` resolves them."""
  world: str  # synthetic world size used by default at this scale
  batch: int
  unlabeled_batch: int
  horizon: int  # follower sampling / greedy step limit
  low_teacher_horizon: int  # the low-level teacher needs turns: a longer limit
  route_len: int  # longest follower route the speaker reads in Δ^X
  steps: int
  pretrain_steps: int  # base (IL + NLL) steps before the cycle/creator terms start
  eval_every: int
  eval_batch: int
  lr: float  # learning rate of every agent at this scale (reference: 1e-4)
  model: Mapping[str, Any]  # agent sizes and dropout rates; unset fields: ModelConfig's (paper)


_PAPER_MODEL = dict(wemb=256, hidden=512, aemb=64, low_aemb=32, dot_dim=256)
# Choice: lighter dropout at the cpu scale, where about a thousand steps must suffice (at 0.5 the
# follower underfitted even the training houses and never learned to use vision).
_CPU_MODEL = dict(wemb=64, hidden=128, aemb=32, low_aemb=16, dot_dim=64, dropout=0.25,
                  speaker_dropout=0.3)


SCALE_SETTINGS: dict[str, Scale] = {
    "smoke": Scale(world="tiny", batch=4, unlabeled_batch=4, horizon=6, low_teacher_horizon=24,
                   route_len=7, steps=6, pretrain_steps=2, eval_every=3,
                   eval_batch=16, lr=1e-3,
                   model=dict(wemb=16, hidden=32, aemb=8, low_aemb=8, dot_dim=16)),
    # 700 steps, 400 of them IL/NLL: the main run in under 20 minutes on the slowest 2-core
    # machine measured (README, The main run). `--steps 1200` is the budget of Table 4 and of the
    # earlier records (the same 400 IL/NLL steps, then 800 of the method).
    "cpu": Scale(world="small", batch=32, unlabeled_batch=16, horizon=10, low_teacher_horizon=32,
                 route_len=8, steps=700, pretrain_steps=400, eval_every=200,
                 eval_batch=128, lr=1e-3, model=_CPU_MODEL),
    "paper": Scale(world="large", batch=64, unlabeled_batch=64, horizon=35, low_teacher_horizon=60,
                   route_len=20, steps=80000, pretrain_steps=20000,
                   eval_every=1000, eval_batch=256, lr=1e-4, model=_PAPER_MODEL),
}
# The low-resource protocol: the cpu scale's sizes (models included) on the `lowres` world, 1,200
# steps (400 IL/NLL), evaluated every 100.
SCALE_SETTINGS["lowres"] = dataclasses.replace(SCALE_SETTINGS["cpu"], world="lowres", steps=1200,
                                               eval_every=100)
# `lowres2`: the same on the `lowres2` world, whose val_unseen split (selection) is as large as test.
SCALE_SETTINGS["lowres2"] = dataclasses.replace(SCALE_SETTINGS["lowres"], world="lowres2")
# `lowres3`: on the `lowres3` world, whose unlabeled paths also come from 36 houses without labels.
SCALE_SETTINGS["lowres3"] = dataclasses.replace(SCALE_SETTINGS["lowres"], world="lowres3")


# Read only where the method makes a counterfactual scene: the creator's and discriminator's
# losses and the weight of the terms on Ē (the creator's parameter layout, creator_logit, is in
# every state, so it is not among them).
COUNTERFACTUAL_ONLY = ("w_cf_task", "w_l2", "l2_form", "w_adv", "adv_form", "creator_mix",
                       "w_disc", "w_disc_mismatch", "disc_loss")


@dataclasses.dataclass(frozen=True)
class Config:
  """Everything a run needs besides the data, resolved: each field of the scale table (`Scale`)
  left None takes the scale's value in `__post_init__`, so a constructed Config holds every
  number the run uses, once, and config.json records them all."""
  preset: str
  follower: str
  method: Method
  scale: str
  seed: int = 0
  # The scale's fields (see `Scale`); None: the scale's. Never None once constructed.
  world: str | None = None
  batch: int | None = None
  unlabeled_batch: int | None = None
  horizon: int | None = None
  low_teacher_horizon: int | None = None
  route_len: int | None = None
  steps: int | None = None
  # None: 0 for the base method; the scale's, or at most a third of `steps` where `steps` is
  # given (a shortened run keeps its method phase).
  pretrain_steps: int | None = None
  eval_every: int | None = None
  eval_batch: int | None = None
  lr: float | None = None
  # Agent sizes (models.ModelConfig fields but vocab_size): given ones override the scale's.
  model: FrozenDict | None = None
  # Unlabeled paths (cycle_u, BT, APS): shortest paths of this many edges, R2R's range (B6).
  path_min_edges: int = 4
  path_max_edges: int = 6
  # Loss weights. Choice (paper silent): 1 for every cycle and counterfactual term.
  il_weight: float = 1.0  # rcm (IL + RL) uses 0.2 as EnvDrop (REFERENCE B1)
  il_weight_aug: float = 1.0  # BT augmentation (EnvDrop: 0.6 with rcm)
  w_cycle: float = 1.0
  w_cf_task: float = 1.0
  # Eq. 12's weights (paper: 1 and 1). Choice (measured, docs/results.md, The creator's weights):
  # L_ℓ2 (RMS, losses.creator_l2) at 3.5 and L_adv at 0.3. At L_ℓ2 1 the follower's IL on Ē
  # outpushed it on every view and λ drifted towards keep-everything; at L_adv 1 a creator that
  # fooled d for hundreds of steps did so by keeping views, and lost the landmarks' ranking.
  w_l2: float = 3.5
  # "rms" (Eq. 12's norm, per view); "mean": mean λ, whose push is the same on every view where
  # the RMS's grows with λ_k (losses.creator_l2).
  l2_form: str = "rms"
  w_adv: float = 0.3
  adv_form: str = "minimax"  # or "nonsaturating": -log d(V̄) (losses.creator_adv)
  # or "paper": λ's logit as Eq. 11 writes it; "words": also each view's best word (models/creator.py)
  creator_logit: str = "centred"
  creator_mix: str = "convex"  # or "norm": each mixed view keeps the interpolated norm (creator.mix)
  w_disc: float = 1.0
  # Choice (paper: d "estimates the alignment between environments and instruction-action
  # pairs"): with a weight > 0, the real route with another episode's instruction is a negative
  # for d as well as Ē, so that d judges (V, X, A) together and not only whether V was mixed.
  w_disc_mismatch: float = 0.0
  disc_loss: str = "bce"  # or "difference": the paper's d(V̄) - d(V) as written (losses.py)
  clip_norm: float = 40.0
  env_dropout: float = 0.4  # BT environmental dropout (REFERENCE B3)
  # BT's and APS's speaker after pretraining: "frozen" as EnvDrop, whose speaker was trained to
  # convergence first; "nll": it keeps its NLL on the labelled batch (no gradient from the paths
  # it labels), for budgets where pretraining stops before the speaker has converged (README).
  bt_speaker: str = "frozen"
  # Choice (APS paper silent on its scale): L_APS weighted 1, the sampler trained by Adam at the
  # scale's learning rate as the other agents.
  w_aps: float = 1.0
  baseline_momentum: float = 0.9
  # Choice: the RBG generator for every key. Dropout masks are drawn at every decoder step and
  # threefry's loops dominate CPU compile and run time (REFERENCE H); RBG is one XLA op.
  prng_impl: str = "rbg"
  # "unrelated": every episode's instruction is replaced by another episode's of the same split
  # (a grounding check: the follower must then fail).
  instructions: str = "paired"
  # experiments.run --aug FILE: the unlabeled batch is an augmentation file's labelled paths, and
  # the follower also trains on their instructions (IL weighted il_weight_aug, EnvDrop's --aug).
  aug_labels: bool = False

  def __post_init__(self):
    if self.scale not in SCALE_SETTINGS:
      raise ConfigError("config field", "scale", self.scale, f"one of {SCALES}")
    self._resolve(SCALE_SETTINGS[self.scale])
    _check_fields(self, _BOUNDS, "config field")
    if self.path_min_edges > self.path_max_edges:
      raise ConfigError("config field", "path_min_edges", self.path_min_edges,
                        f"at most path_max_edges ({self.path_max_edges})")
    if self.pretrain_steps > self.steps:
      raise ConfigError("config field", "pretrain_steps", self.pretrain_steps,
                        f"at most steps ({self.steps})")
    m = self.method
    if self.aug_labels and (m.cycle_u or m.bt or m.aps):  # the unlabeled batch is the file's
      raise ConfigError("config field", "aug_labels", self.aug_labels,
                        f"no augmentation file: method {m.name!r} draws its own unlabeled paths"
                        " (a file trains a base preset, e.g. sf_base, on its instructions)")

  def _resolve(self, scale: Scale) -> None:
    """Every None scale field from `scale` (frozen: set once, here)."""
    put = functools.partial(object.__setattr__, self)
    if self.pretrain_steps is None and (self.steps is None or _type_ok(self.steps, int)):
      put("pretrain_steps", 0 if self.method.name == "base" else scale.pretrain_steps
          if self.steps is None else min(scale.pretrain_steps, self.steps // 3))
    for f in dataclasses.fields(Scale):
      if f.name != "model" and getattr(self, f.name) is None:
        put(f.name, getattr(scale, f.name))
    if self.model is not None and not isinstance(self.model, Mapping):
      raise ConfigError("config field", "model", self.model, "a mapping of agent sizes")
    unknown = sorted(set(self.model or ()) - set(MODEL_FIELDS))
    if unknown:
      raise ConfigError("config field", "model", dict(self.model),
                        f"sizes among {MODEL_FIELDS} (not {', '.join(unknown)})")
    sizes = ModelConfig(vocab_size=1, **{**scale.model, **(self.model or {})})
    try:
      _check_fields(sizes, _MODEL_BOUNDS, "config field")
    except ConfigError as e:  # named as --set writes it
      raise ConfigError("config field", f"model.{e.field}", e.value, e.expected) from None
    put("model", FrozenDict({k: getattr(sizes, k) for k in MODEL_FIELDS}))

  @property
  def rl(self) -> bool:
    return self.follower == "rcm"

  def model_config(self, vocab_size: int) -> ModelConfig:
    """The agents' sizes for a vocabulary of `vocab_size` words (BOS included)."""
    return ModelConfig(vocab_size=vocab_size, **self.model)

  def to_json(self) -> dict[str, Any]:
    return {**dataclasses.asdict(self), "model": dict(self.model)}

  def unread_fields(self) -> tuple[str, ...]:
    """Fields this run never reads: without a counterfactual, COUNTERFACTUAL_ONLY (a baseline
    trained before a creator default changed is the same run)."""
    return () if self.method.counterfactual else COUNTERFACTUAL_ONLY

  @staticmethod
  def from_json(d: Mapping[str, Any], schedule: Mapping[str, int] | None = None) -> "Config":
    """The config a record describes. Records before the config was resolved hold None for
    the scale's values, their resolved step counts in the run record's `schedule`, and no
    fields added since (those take their defaults)."""
    d = dict(d)
    d["method"] = Method(**d["method"])
    if schedule and d.get("steps") is None:
      d.update(schedule)
    return Config(**d)


# preset -> (follower, method, the paper row it reproduces)
PRESETS: dict[str, tuple[str, str, str]] = {}
for _f, _title in (("seq2seq", "Seq2Seq"), ("sf", "Speaker-Follower"), ("rcm", "RCM")):
  PRESETS[f"{_f}_base"] = (_f, "base", f"Table 1: {_title}")
  PRESETS[f"{_f}_bt"] = (_f, "bt", f"Table 1: {_title} + BT")
  PRESETS[f"{_f}_aps"] = (_f, "aps", f"Table 1: {_title} + APS")
  PRESETS[f"{_f}_ccc"] = (_f, "ccc", f"Table 1: {_title} + CCC" +
                          ("; Table 4: full model; Table 5: L_l2 + L_adv" if _f == "sf" else ""))
PRESETS.update({
    "sf_cyc_a": ("sf", "cyc_a", "Table 4: Δ^A_E"),
    "sf_cyc_x": ("sf", "cyc_x", "Table 4: Δ^X_E"),
    "sf_cyc_ax": ("sf", "cyc_ax", "Table 4: Δ^A_E + Δ^X_E"),
    "sf_cyc_axu": ("sf", "cyc_axu", "Table 4: Δ^A_E + Δ^X_E + Δ^{A'}_E"),
    "sf_cf_noref": ("sf", "cf_noref", "Table 4: counterfactual environments w/o reference E^r"),
    "sf_cf_ref": ("sf", "cf_ref", "Table 4: counterfactual environments with reference E^r"),
    "sf_creator_l2": ("sf", "creator_l2", "Supp. Table 5: creator with L_l2 only"),
    "sf_creator_adv": ("sf", "creator_adv", "Supp. Table 5: creator with L_adv only"),
})
TABLE1 = tuple(f"{f}_{m}" for f in ("seq2seq", "sf", "rcm") for m in ("base", "bt", "aps", "ccc"))
TABLE4 = ("sf_base", "sf_cyc_a", "sf_cyc_x", "sf_cyc_ax", "sf_cyc_axu", "sf_cf_noref", "sf_cf_ref",
          "sf_ccc")


def make_config(preset: str, scale: str = "cpu", **overrides) -> Config:
  if preset not in PRESETS:
    raise KeyError(f"unknown preset {preset!r}; valid presets: {', '.join(sorted(PRESETS))}")
  if scale not in SCALES:
    raise KeyError(f"unknown scale {scale!r}; valid scales: {', '.join(SCALES)}")
  follower, method, _ = PRESETS[preset]
  base = dict(il_weight=0.2, il_weight_aug=0.6) if follower == "rcm" else {}
  return Config(preset=preset, follower=follower, method=METHODS[method], scale=scale,
                **{**base, **overrides})
