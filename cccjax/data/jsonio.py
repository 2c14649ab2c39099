"""Reading JSON files with errors that name the file (missing, truncated, malformed)."""

from __future__ import annotations

import json
import os
from typing import Any


def read_json(path: str, error: type[Exception], missing: str) -> Any:
  """Parses `path`; raises `error` with "<path>: <missing>" or "<path>: malformed or truncated
  JSON (...)"."""
  if not os.path.exists(path):
    raise error(f"{path}: {missing}")
  try:
    with open(path, encoding="utf-8") as f:
      return json.load(f)
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise error(f"{path}: malformed or truncated JSON ({e})") from None
