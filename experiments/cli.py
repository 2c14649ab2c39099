"""What the command-line programs share: their usage error, checked numeric options, the cache."""

from __future__ import annotations

import argparse
import os

DEFAULT_CACHE = os.path.join(os.path.expanduser("~"), ".cache", "cccjax")


class UsageError(Exception):
  """Bad command-line input: reported as one line, exit code 2, nothing written."""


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
