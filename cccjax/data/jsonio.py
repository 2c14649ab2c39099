"""Reading JSON files with errors that name the file (missing, truncated, malformed)."""

from __future__ import annotations

import json
import os
from typing import Any, Callable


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


def write_json(path: str, obj: Any, check: Callable[[str], Any] | None = None,
               indent: int | None = None) -> None:
  """Writes `obj` atomically (a crash never leaves half a file); `check(tmp_path)`, when given,
  validates the written file first, and a file that fails it is removed, never renamed."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = f"{path}.tmp{os.getpid()}"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=indent)
  try:
    if check is not None:
      check(tmp)
  except BaseException:
    os.remove(tmp)
    raise
  os.replace(tmp, path)
