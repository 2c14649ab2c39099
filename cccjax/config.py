"""Training configuration and the presets that reproduce the paper's tables.

A preset names a follower and a `Method`; the method decides at trace time which loss terms
exist in `train_step`. Scale (smoke, cpu, paper) is a separate choice, so every preset runs at
every scale on every dataset.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from cccjax.constants import LAMBDA_LOGITS

FOLLOWERS = ("seq2seq", "sf", "rcm")
SCALES = ("smoke", "cpu", "paper")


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

  @property
  def any_cycle(self) -> bool:
    return self.cycle_a or self.cycle_x or self.cycle_u


BASE = Method("base")
BT = Method("bt", bt=True)
CCC = Method("ccc", cycle_a=True, cycle_x=True, cycle_u=True, counterfactual=True, cf_cycle=True)

METHODS: dict[str, Method] = {
    "base": BASE,
    "bt": BT,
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
  """Sizes that change with the compute budget (model sizes live in `models.model_config`)."""
  world: str  # synthetic world size used by default at this scale
  batch: int
  unlabeled_batch: int
  horizon: int  # follower sampling / greedy step limit
  low_teacher_horizon: int  # the low-level teacher needs turns: a longer limit
  max_decode: int  # speaker decoding length (tokens, BOS included)
  route_len: int  # longest follower route the speaker reads in Δ^X
  steps: int
  pretrain_steps: int  # base (IL + NLL) steps before the cycle/creator terms start
  eval_every: int
  eval_batch: int
  lr: float  # learning rate of every agent at this scale (reference: 1e-4)


SCALE_SETTINGS: dict[str, Scale] = {
    "smoke": Scale(world="tiny", batch=4, unlabeled_batch=4, horizon=6, low_teacher_horizon=24,
                   max_decode=16, route_len=7, steps=6, pretrain_steps=2, eval_every=3,
                   eval_batch=16, lr=1e-3),
    "cpu": Scale(world="small", batch=32, unlabeled_batch=16, horizon=10, low_teacher_horizon=32,
                 max_decode=32, route_len=8, steps=1200, pretrain_steps=400, eval_every=200,
                 eval_batch=128, lr=1e-3),
    "paper": Scale(world="large", batch=64, unlabeled_batch=64, horizon=35, low_teacher_horizon=60,
                   max_decode=80, route_len=20, steps=80000, pretrain_steps=20000,
                   eval_every=1000, eval_batch=256, lr=1e-4),
}


_CHOICES = dict(disc_loss=("bce", "difference"), creator_logit=LAMBDA_LOGITS,
                prng_impl=("rbg", "threefry2x32", "unsafe_rbg"), instructions=("paired", "unrelated"))


@dataclasses.dataclass(frozen=True)
class Config:
  """Everything a run needs besides the data; serialised into the run directory."""
  preset: str
  follower: str
  method: Method
  scale: str
  seed: int = 0
  steps: int | None = None  # None: the scale's
  batch: int | None = None
  lr: float | None = None
  # Loss weights. Choice (paper silent): 1 for every cycle and counterfactual term.
  il_weight: float = 1.0  # rcm (IL + RL) uses 0.2 as EnvDrop (REFERENCE B1)
  il_weight_aug: float = 1.0  # BT augmentation (EnvDrop: 0.6 with rcm)
  w_cycle: float = 1.0
  w_cf_task: float = 1.0
  w_l2: float = 1.0  # Eq. 12's weight
  w_adv: float = 1.0
  creator_logit: str = "centred"  # or "paper": λ's logit as Eq. 11 writes it (models/creator.py)
  w_disc: float = 1.0
  disc_loss: str = "bce"  # or "difference": the paper's d(V̄) - d(V) as written (losses.py)
  clip_norm: float = 40.0
  env_dropout: float = 0.4  # BT environmental dropout (REFERENCE B3)
  baseline_momentum: float = 0.9
  # Choice: the RBG generator for every key. Dropout masks are drawn at every decoder step and
  # threefry's loops dominate CPU compile and run time (REFERENCE H); RBG is one XLA op.
  prng_impl: str = "rbg"
  # "unrelated": every episode's instruction is replaced by another episode's of the same split
  # (a grounding check: the follower must then fail).
  instructions: str = "paired"

  def __post_init__(self):
    for name, valid in _CHOICES.items():
      if getattr(self, name) not in valid:
        raise ValueError(f"config field {name}={getattr(self, name)!r}: expected one of {valid}")

  @property
  def rl(self) -> bool:
    return self.follower == "rcm"

  @property
  def s(self) -> Scale:
    return SCALE_SETTINGS[self.scale]

  @property
  def num_steps(self) -> int:
    return self.steps if self.steps is not None else self.s.steps

  @property
  def batch_size(self) -> int:
    return self.batch if self.batch is not None else self.s.batch

  @property
  def learning_rate(self) -> float:
    return self.lr if self.lr is not None else self.s.lr

  @property
  def pretrain_steps(self) -> int:
    """Steps of the base method first (IL-pretrained agents, as the CCC README recommends)."""
    if self.method.name == "base":
      return 0
    return min(self.s.pretrain_steps, self.num_steps // 3)

  def to_json(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @staticmethod
  def from_json(d: Mapping[str, Any]) -> "Config":
    d = dict(d)
    d["method"] = Method(**d["method"])
    return Config(**d)


# preset -> (follower, method, the paper row it reproduces)
PRESETS: dict[str, tuple[str, str, str]] = {}
for _f, _title in (("seq2seq", "Seq2Seq"), ("sf", "Speaker-Follower"), ("rcm", "RCM")):
  PRESETS[f"{_f}_base"] = (_f, "base", f"Table 1: {_title}")
  PRESETS[f"{_f}_bt"] = (_f, "bt", f"Table 1: {_title} + BT")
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
TABLE1 = tuple(f"{f}_{m}" for f in ("seq2seq", "sf", "rcm") for m in ("base", "bt", "ccc"))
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
