"""Command-line entry points (`python -m experiments.<name>`) over the cccjax library."""

import sys

# `python -m experiments.<name>`: while the package is imported, before the module runs, argv[0]
# is "-m". Only then (not on an import from tests or user code): huge pages for XLA's buffers.
if sys.argv and sys.argv[0] == "-m":
  from cccjax import hostmem
  hostmem.reexec_with_huge_pages()
