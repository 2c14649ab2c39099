"""Transparent huge pages for XLA:CPU's buffers, by re-executing a command-line entry point once.

XLA:CPU allocates a program's temporaries afresh at every execution (409 MB for sf_ccc's cpu-32
step), and glibc serves such large blocks with new mappings: the kernel faults in and zeroes
every 4 KiB page at its first touch, 105,000 faults per step, 15% of the step's CPU time in the
kernel. glibc 2.35+ asks for 2 MiB pages on those mappings with the tunable
`glibc.malloc.hugetlb=1` (the kernel's THP mode `madvise` or `always` grants them): 600 faults
a step, and the step 1.19x as fast (docs/performance.md: huge pages). Tunables are read when
a process starts, so `python -m experiments.<cli>` re-executes itself once with the tunable
set, before it imports anything heavy. Values are unchanged: only the page size of the
buffers differs. `CCCJAX_HUGE_PAGES=0` turns this off; a `GLIBC_TUNABLES` that already sets
`glibc.malloc.hugetlb` is left as it is.

No JAX import here: this runs before the command imports anything else.
"""

from __future__ import annotations

import os
import platform
import sys

TUNABLE = "glibc.malloc.hugetlb"
OFF_VAR = "CCCJAX_HUGE_PAGES"
THP_MODE_FILE = "/sys/kernel/mm/transparent_hugepage/enabled"


def thp_mode(path: str = THP_MODE_FILE) -> str | None:
  """The kernel's transparent-huge-page mode ('always', 'madvise', 'never'), None if unknown."""
  try:
    with open(path) as f:
      text = f.read()
  except OSError:
    return None
  start, end = text.find("["), text.find("]")
  return text[start + 1:end] if 0 <= start < end else None


def _glibc_at_least(major: int, minor: int) -> bool:
  name, version = platform.libc_ver()
  if name != "glibc":
    return False
  try:
    return tuple(int(p) for p in version.split(".")[:2]) >= (major, minor)
  except ValueError:
    return False


def huge_pages_env(env: dict[str, str], mode: str | None) -> dict[str, str] | None:
  """The environment to re-execute with, or None where that would change nothing: already set
  (or turned off), a kernel without THP, or a C library without the tunable."""
  if env.get(OFF_VAR, "1") == "0" or TUNABLE in env.get("GLIBC_TUNABLES", ""):
    return None
  if mode not in ("always", "madvise") or not _glibc_at_least(2, 35):
    return None
  tunables = ":".join(t for t in (env.get("GLIBC_TUNABLES", ""), f"{TUNABLE}=1") if t)
  return {**env, "GLIBC_TUNABLES": tunables}


def huge_pages_on() -> bool:
  """Whether this process runs with the tunable (what a run directory records)."""
  return f"{TUNABLE}=1" in os.environ.get("GLIBC_TUNABLES", "").split(":")


def reexec_with_huge_pages() -> None:
  """Replaces this process by the same command with the tunable set (same pid, same file
  descriptors); returns where there is nothing to change."""
  env = huge_pages_env(dict(os.environ), thp_mode())
  if env is None:
    return
  sys.stdout.flush()
  sys.stderr.flush()
  try:
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
  except OSError:  # no usable interpreter path (an embedded Python): go on without them
    return
