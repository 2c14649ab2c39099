"""Huge pages for XLA:CPU's buffers: when `python -m experiments.<cli>` re-executes itself."""

import json
import os
import subprocess
import sys

import pytest

from cccjax import hostmem

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GLIBC_OK = hostmem._glibc_at_least(2, 35)


@pytest.mark.skipif(not GLIBC_OK, reason="the tunable needs glibc 2.35 or newer")
def test_the_tunable_is_added_once_and_kept_beside_others():
  env = hostmem.huge_pages_env({"PATH": "/bin"}, "madvise")
  assert env == {"PATH": "/bin", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
  assert hostmem.huge_pages_env(env, "madvise") is None  # already set: no second exec
  other = hostmem.huge_pages_env({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, "always")
  assert other["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
  # The user's own choice, off, or a kernel that grants no huge pages: nothing to change.
  assert hostmem.huge_pages_env({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, "always") is None
  assert hostmem.huge_pages_env({hostmem.OFF_VAR: "0"}, "always") is None
  assert hostmem.huge_pages_env({}, "never") is None and hostmem.huge_pages_env({}, None) is None


def test_thp_mode_reads_the_bracketed_choice(tmp_path):
  path = tmp_path / "enabled"
  path.write_text("always [madvise] never\n")
  assert hostmem.thp_mode(str(path)) == "madvise"
  assert hostmem.thp_mode(str(tmp_path / "missing")) is None


def _probe(env):
  """(pid before, pid after, tunables after) of `python -m experiments.<module>`'s process once
  its package is imported (argv[0] is "-m" then, as here)."""
  code = ("import os, json, sys; sys.argv = ['-m']; import experiments; "
          "print(json.dumps([os.getpid(), os.environ.get('GLIBC_TUNABLES')]))")
  proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, env={**os.environ, **env})
  out, err = proc.communicate(timeout=120)
  assert proc.returncode == 0, err
  return (proc.pid, *json.loads(out))


def test_an_experiments_command_reexecutes_itself_with_the_tunable_where_it_helps():
  clean = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
  expected = hostmem.huge_pages_env(clean, hostmem.thp_mode())
  before, after, tunables = _probe({"GLIBC_TUNABLES": ""})
  assert before == after  # the same process (exec), not a child
  assert tunables == (expected["GLIBC_TUNABLES"] if expected else "")
  assert _probe({"GLIBC_TUNABLES": "", hostmem.OFF_VAR: "0"})[2] == ""
