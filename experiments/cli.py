"""What the command-line programs share: their usage error, checked numeric options, the cache,
configs from --preset/--scale/--set, and the exit codes of a run."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import Callable, Sequence

from cccjax.errors import UsageError  # noqa: F401  (the programs import both from here)
from cccjax.experiment import DEFAULT_CACHE  # noqa: F401


def int_at_least(low: int):
  """An argparse type: an integer >= low (argparse then names the option and exits 2)."""

  def parse(text: str) -> int:
    try:
      value = int(text)
    except ValueError:
      raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}") from None
    if value < low:
      raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
    return value

  parse.__name__ = f"integer >= {low}"
  return parse


def unit_float(text: str) -> float:
  """An argparse type: a number in [0, 1]."""
  try:
    value = float(text)
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {text!r}") from None
  if not 0.0 <= value <= 1.0:  # NaN fails too
    raise argparse.ArgumentTypeError(f"expected a number in [0, 1], got {value}")
  return value


unit_float.__name__ = "number in [0, 1]"


def list_presets() -> str:
  from cccjax.config import PRESETS
  width = max(map(len, PRESETS))
  return "\n".join(f"{name:<{width}}  {row}" for name, (_, _, row) in PRESETS.items())


def parse_overrides(items) -> dict:
  """FIELD=VALUE items (--set) as make_config's keyword arguments; `model.NAME=VALUE` sets one
  agent size (models.ModelConfig's NAME) over the scale's."""
  from cccjax.config import MODEL_FIELDS, Config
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
    size = name.removeprefix("model.") if name.startswith("model.") else None
    if not sep or (name not in allowed and size not in MODEL_FIELDS):
      raise UsageError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {allowed}, or"
                       f" model.NAME with NAME one of {list(MODEL_FIELDS)}")
    try:
      value = json.loads(value)  # numbers and booleans; anything else stays a string
    except json.JSONDecodeError:
      pass
    if size is None:
      out[name] = value
    else:
      out["model"] = {**out.get("model", {}), size: value}
  return out


def build_config(preset: str, scale: str, seed: int = 0, steps: int | None = None,
                 sets: Sequence[str] = ()):
  """config.make_config from command-line values; `sets`: FIELD=VALUE items (--set)."""
  from cccjax import config as config_lib
  if preset not in config_lib.PRESETS:
    raise UsageError(f"unknown preset {preset!r}; valid presets:\n{list_presets()}")
  try:
    return config_lib.make_config(preset, scale, seed=seed, steps=steps, **parse_overrides(sets))
  except config_lib.ConfigError as e:  # a field of the wrong type, out of range or no choice
    typed = dict(item.partition("=")[::2] for item in sets)  # the value as it was typed
    given = f"--{e.field} {e.value}" if e.field not in typed else f"--set {e.field}={typed[e.field]}"
    raise UsageError(f"{given}: expected {e.expected}") from None


def input_errors() -> tuple[type[Exception], ...]:
  """Errors of bad input (flags, files, records): each program reports one line and exits 2."""
  from cccjax.data.features import FeatureStoreError
  from cccjax.data.graphs import GraphError
  from cccjax.data.r2r import EpisodeError
  return (UsageError, FileNotFoundError, GraphError, EpisodeError, FeatureStoreError)


def exit_code(run: Callable[[], object]) -> int:
  """`run()` (building a config, resolving data, training) as a program's exit code: 0 done,
  2 bad input (one line on stderr), 3 a non-finite loss (the last good checkpoint named)."""
  try:
    run()
  except input_errors() as err:
    print(f"error: {err}", file=sys.stderr)
    return 2
  except FloatingPointError as err:
    print(f"error: {err}", file=sys.stderr)
    return 3
  return 0
