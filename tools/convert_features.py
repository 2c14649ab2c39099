"""Converts the official image-feature TSV (REFERENCE C3) into a cccjax feature store.

  python -m tools.convert_features --tsv img_features/ResNet-152-imagenet.tsv \\
      --out data/features/resnet152 --connectivity data/r2r/connectivity

The TSV has no header; each line is scanId, viewpointId, image_w, image_h, vfov, features with
features = base64 of little-endian float32 (36, dim). The 4.2 GB file is streamed twice in
constant memory: pass 1 reads only the ids and small fields (field count, image size, vfov,
duplicates, coverage of the graphs), so bad input fails before the slow part; pass 2 decodes one
row at a time into a preallocated memory-mapped array (`StoreWriter`). Rows keep the TSV order.

  python -m tools.convert_features --hdf5 vit_features.hdf5 --out data/features/vit \
      --connectivity data/r2r/connectivity

The HDF5 layout of HAMT/DUET: one dataset per "<scan>_<viewpoint>" name, of shape (36, D) in
float16/float32 (D = 512 or 768 for CLIP/ViT, 2048 for ResNet; read from the first dataset unless
--dim is given). It is read one dataset at a time, with the TSV's checks (names, shapes, NaN/inf,
float16 range, coverage of the graphs); rows keep the file's name order.

Exit codes: 0 converted; 2 bad input, bad arguments or a refused output path. On exit 2 nothing is
left behind and an existing store at --out is untouched.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import dataclasses
import os
import re
import shutil
import sys
import time
from typing import Callable, Iterator, Sequence

import numpy as np
from tqdm import tqdm

from cccjax.constants import NUM_VIEWS
from cccjax.data.features import (STORE_DTYPES, FeatureStoreError, StoreWriter,
                                  check_store_target, key)
from experiments.cli import int_at_least

FIELDS = ("scanId", "viewpointId", "image_w", "image_h", "vfov", "features")
EXIT_OK = 0
EXIT_BAD = 2
FLOAT16_MAX = float(np.finfo(np.float16).max)  # 65504; larger values would become inf
_ID = re.compile(rb"[A-Za-z0-9_-]+")  # Matterport ids; '/' would break "<scan>/<viewpoint>" keys
_UINT = re.compile(rb"[0-9]+")
# Plausible ranges of the small fields (the official file has 640, 480, 60).
_LIMITS = {"image_w": (1, 65536), "image_h": (1, 65536), "vfov": (1, 179)}
_MAX_EXAMPLES = 5


class ConversionError(Exception):
  """Input that cannot be converted; the message names the file, line and field."""


@dataclasses.dataclass(frozen=True)
class RowHeader:
  """The small fields of one TSV line (everything but the features)."""
  lineno: int
  scan: str
  viewpoint: str
  image_w: int
  image_h: int
  vfov: int

  @property
  def key(self) -> str:
    return key(self.scan, self.viewpoint)


def _where(path: str, lineno: int, field: str | None = None) -> str:
  return f"{path}: line {lineno}" + (f", field {field!r}" if field else "")


def _text(raw: bytes) -> str:
  """A field for an error message: decoded leniently and cut short (ids are short, rows are not)."""
  return raw[:40].decode("utf-8", "replace") + ("..." if len(raw) > 40 else "")


def _parse_id(path: str, lineno: int, field: str, raw: bytes) -> str:
  if not _ID.fullmatch(raw):
    raise ConversionError(f"{_where(path, lineno, field)}: {_text(raw)!r} is not a valid id"
                          " (letters, digits, '_' or '-')")
  return raw.decode("ascii")


def _parse_uint(path: str, lineno: int, field: str, raw: bytes) -> int:
  lo, hi = _LIMITS[field]
  if not _UINT.fullmatch(raw):
    hint = " (the official TSV has no header line)" if lineno == 1 and raw[:1].isalpha() else ""
    raise ConversionError(
        f"{_where(path, lineno, field)}: {_text(raw)!r} is not a non-negative integer{hint}")
  value = int(raw)
  if not lo <= value <= hi:
    raise ConversionError(
        f"{_where(path, lineno, field)}: {value} is implausible (expected {lo}..{hi})")
  return value


def iter_headers(path: str, progress: Callable[[int], None] | None = None
                 ) -> Iterator[tuple[RowHeader, bytes]]:
  """Yields (header, base64 features field) per line, one line in memory at a time.

  Blank lines are skipped but counted, so line numbers match an editor's. `progress` gets the
  byte length of every raw line read.
  """
  with open(path, "rb") as f:
    for lineno, raw in enumerate(f, 1):
      if progress is not None:
        progress(len(raw))
      line = raw.rstrip(b"\r\n")
      if not line or line.isspace():  # isspace: no copy of a 400 kB line
        continue
      fields = line.split(b"\t")
      if len(fields) != len(FIELDS):
        raise ConversionError(
            f"{_where(path, lineno)}: expected {len(FIELDS)} tab-separated fields"
            f" ({', '.join(FIELDS)}), found {len(fields)}")
      header = RowHeader(
          lineno=lineno,
          scan=_parse_id(path, lineno, "scanId", fields[0]),
          viewpoint=_parse_id(path, lineno, "viewpointId", fields[1]),
          image_w=_parse_uint(path, lineno, "image_w", fields[2]),
          image_h=_parse_uint(path, lineno, "image_h", fields[3]),
          vfov=_parse_uint(path, lineno, "vfov", fields[4]))
      yield header, fields[5]


def _check_encoded_length(path: str, header: RowHeader, text: bytes, dim: int) -> None:
  """Pass-1 size check from the base64 length alone, so a wrong --dim fails before pass 2."""
  expected = NUM_VIEWS * dim * 4
  if len(text) == 4 * -(-expected // 3):
    return
  decoded = len(text) // 4 * 3 - text[-2:].count(b"=") if len(text) % 4 == 0 else None
  hint = ""
  if decoded and decoded % (NUM_VIEWS * 4) == 0:
    hint = f"; that is dim {decoded // (NUM_VIEWS * 4)}, pass --dim if that is intended"
  size = f"decodes to {decoded} bytes" if decoded is not None else (
      f"has {len(text)} base64 characters (not a multiple of 4)")
  raise ConversionError(
      f"{_where(path, header.lineno, 'features')} ({header.key}): {size}, expected {NUM_VIEWS} x"
      f" {dim} float32 = {expected}{hint}")


def decode_features(path: str, header: RowHeader, text: bytes, dim: int,
                    dtype: str = "float32") -> np.ndarray:
  """Decodes and checks one features field -> (36, dim) float32 (a read-only view of the bytes).

  `dtype` is the store dtype: for float16 every value must fit its range, or the row is an error
  (a silent inf would poison every model that reads it).
  """
  where = _where(path, header.lineno, "features")
  try:
    raw = base64.b64decode(text, validate=True)
  except (binascii.Error, ValueError) as e:
    raise ConversionError(f"{where} ({header.key}): not valid base64 ({e})") from None
  expected = NUM_VIEWS * dim * 4
  if len(raw) != expected:
    hint = ""
    if len(raw) % (NUM_VIEWS * 4) == 0 and raw:
      hint = f"; that is dim {len(raw) // (NUM_VIEWS * 4)}, pass --dim if that is intended"
    raise ConversionError(
        f"{where} ({header.key}): decoded to {len(raw)} bytes, expected {NUM_VIEWS} x {dim}"
        f" float32 = {expected}{hint}")
  return check_values(where, header.key, np.frombuffer(raw, dtype="<f4").reshape(NUM_VIEWS, dim),
                      dtype)


def check_values(where: str, k: str, values: np.ndarray, dtype: str) -> np.ndarray:
  """Raises ConversionError on a NaN/inf or (for a float16 store) a value past float16's range."""
  peak = float(np.max(np.abs(values)))  # nan and inf propagate, so one reduction checks both
  if not np.isfinite(peak):
    bad = ~np.isfinite(values)
    view, i = np.argwhere(bad)[0]
    raise ConversionError(
        f"{where} ({k}): {int(bad.sum())} non-finite value(s), first {values[view, i]}"
        f" at view {view}, index {i}")
  if dtype == "float16" and peak > FLOAT16_MAX:
    view, i = np.argwhere(np.abs(values) > FLOAT16_MAX)[0]
    raise ConversionError(
        f"{where} ({k}): value {values[view, i]:g} at view {view}, index {i} exceeds the"
        f" float16 range (|x| <= {FLOAT16_MAX:g}); convert with --dtype float32")
  return values


def iter_rows(path: str, dim: int, dtype: str = "float32"
              ) -> Iterator[tuple[RowHeader, np.ndarray]]:
  """Yields every row, fully validated, one at a time (a generator: memory stays constant)."""
  for header, text in iter_headers(path):
    yield header, decode_features(path, header, text, dim, dtype)


@dataclasses.dataclass
class Plan:
  """What pass 1 decided: which lines become which store rows, and what it warns about."""
  rows_read: int
  lines: list  # TSV line (or HDF5 dataset name) of each store row, in order
  keys: list[str]
  warnings: list[str]


def _examples(items: Sequence[str]) -> str:
  shown = ", ".join(items[:_MAX_EXAMPLES])
  return shown + (f", ... ({len(items) - _MAX_EXAMPLES} more)" if len(items) > _MAX_EXAMPLES else "")


def _included_viewpoints(connectivity: str) -> dict[str, frozenset[str]]:
  # Imported here: the graph module pulls in JAX, which a plain conversion does not need.
  from cccjax.data.graphs import GraphError, connectivity_files, load_connectivity
  try:
    graphs = [load_connectivity(f) for f in connectivity_files(connectivity, None)]
  except GraphError as e:
    raise ConversionError(f"--connectivity: {e}") from None
  return {g.scan: frozenset(g.viewpoints) for g in graphs}


def _unknown(included: dict[str, frozenset[str]], scan: str) -> str:
  """Why the graphs do not know a row's viewpoint."""
  return ("scan has no navigation graph" if scan not in included
          else "not an included viewpoint of the scan")


def plan_rows(path: str, dim: int, included: dict[str, frozenset[str]] | None,
              allow_missing: bool, progress: bool = True) -> Plan:
  """Pass 1: checks everything but the features and decides the store rows."""
  first_line: dict[str, int] = {}
  lines, keys, unknown = [], [], []
  with tqdm(total=os.path.getsize(path), unit="B", unit_scale=True, desc="pass 1/2 ids",
            file=sys.stderr, disable=not progress) as bar:
    for header, text in iter_headers(path, progress=bar.update):
      _check_encoded_length(path, header, text, dim)
      k = header.key
      if k in first_line:
        raise ConversionError(
            f"{_where(path, header.lineno, 'scanId/viewpointId')}: duplicate row for {k}"
            f" (first at line {first_line[k]})")
      first_line[k] = header.lineno
      if included is not None and header.viewpoint not in included.get(header.scan, ()):
        unknown.append(f"line {header.lineno} {k} ({_unknown(included, header.scan)})")
        continue
      lines.append(header.lineno)
      keys.append(k)
  if not first_line:
    raise ConversionError(f"{path}: no rows")
  return Plan(rows_read=len(first_line), lines=lines, keys=keys,
              warnings=_coverage(path, set(first_line), unknown, included, allow_missing, keys))


def _coverage(path: str, seen: set[str], unknown: list[str],
              included: dict[str, frozenset[str]] | None, allow_missing: bool,
              keys: list[str]) -> list[str]:
  """The findings of a comparison with the graphs: an error unless `allow_missing`."""
  findings = []
  if unknown:
    findings.append(f"{len(unknown)} row(s) whose viewpoint the graphs do not know"
                    f"{' (skipped)' if allow_missing else ''}: {_examples(unknown)}")
  if included is not None:
    missing = [key(s, v) for s in sorted(included) for v in sorted(included[s])
               if key(s, v) not in seen]
    if missing:
      findings.append(f"{len(missing)} included viewpoint(s) of the graphs have no row: "
                      f"{_examples(missing)}")
  if findings and not allow_missing:
    raise ConversionError(f"{path}: does not match the graphs:\n  " + "\n  ".join(findings)
                          + "\n(pass --allow-missing to skip unknown rows and only warn)")
  if not keys:
    raise ConversionError(f"{path}: no row is left to write")
  return findings


def write_rows(path: str, plan: Plan, writer: StoreWriter, dim: int, progress: bool = True) -> None:
  """Pass 2: decodes the planned rows in order into the writer."""
  j = 0
  with tqdm(total=len(plan.keys), unit="row", desc="pass 2/2 features", file=sys.stderr,
            disable=not progress) as bar:
    for header, text in iter_headers(path):
      if j < len(plan.lines) and header.lineno == plan.lines[j]:
        if header.key != plan.keys[j]:
          raise ConversionError(f"{_where(path, header.lineno)}: file changed during conversion")
        writer.append(decode_features(path, header, text, dim, writer.dtype.name))
        j += 1
        bar.update(1)
  if j != len(plan.keys):
    raise ConversionError(f"{path}: file changed during conversion ({j} of {len(plan.keys)} rows)")


def _open_hdf5(path: str):
  import h5py  # only HDF5 input needs it
  try:
    return h5py.File(path, "r")
  except OSError as e:
    raise ConversionError(f"{path}: not a readable HDF5 file ({e})") from None


def _hdf5_name(path: str, name: str) -> tuple[str, str]:
  """(scan, viewpoint) of a dataset named "<scan>_<viewpoint>" (scan ids have no '_')."""
  scan, sep, viewpoint = name.partition("_")
  if not (sep and _ID.fullmatch(scan.encode()) and _ID.fullmatch(viewpoint.encode())):
    raise ConversionError(f"{path}: dataset {name!r}: the name is not '<scan>_<viewpoint>'"
                          " (ids of letters, digits, '_' or '-')")
  return scan, viewpoint


def plan_hdf5(path: str, dim: int | None, included: dict[str, frozenset[str]] | None,
              allow_missing: bool) -> tuple[Plan, int]:
  """Pass 1 over an HDF5 file: names, shapes and dtypes (no feature is read), coverage; the
  plan and the feature dim (the first dataset's, unless `dim` is given)."""
  import h5py
  lines, keys, unknown, seen = [], [], [], set()
  with _open_hdf5(path) as f:
    for name in f:
      obj = f[name]
      where = f"{path}: dataset {name!r}"
      if not isinstance(obj, h5py.Dataset):
        raise ConversionError(f"{where}: a group, expected a ({NUM_VIEWS}, D) dataset")
      scan, viewpoint = _hdf5_name(path, name)
      if dim is None and len(obj.shape) == 2:
        dim = int(obj.shape[1])
      if obj.shape != (NUM_VIEWS, dim):
        raise ConversionError(f"{where}, field 'shape': {obj.shape}, expected ({NUM_VIEWS}, {dim})"
                              + ("" if len(obj.shape) != 2 or obj.shape[0] != NUM_VIEWS else
                                 "; every dataset needs the same D (pass --dim to choose it)"))
      if obj.dtype.kind != "f":
        raise ConversionError(f"{where}, field 'dtype': {obj.dtype}, expected float16 or float32")
      k = key(scan, viewpoint)
      seen.add(k)
      if included is not None and viewpoint not in included.get(scan, ()):
        unknown.append(f"dataset {name} ({_unknown(included, scan)})")
        continue
      lines.append(name)
      keys.append(k)
  if not seen:
    raise ConversionError(f"{path}: no datasets")
  findings = _coverage(path, seen, unknown, included, allow_missing, keys)
  return Plan(rows_read=len(seen), lines=lines, keys=keys, warnings=findings), dim


def write_hdf5(path: str, plan: Plan, writer: StoreWriter, progress: bool = True) -> None:
  """Pass 2: one dataset in memory at a time, checked, into the writer."""
  with _open_hdf5(path) as f, tqdm(total=len(plan.keys), unit="row", desc="pass 2/2 features",
                                    file=sys.stderr, disable=not progress) as bar:
    for name, k in zip(plan.lines, plan.keys):
      values = np.asarray(f[name][()], np.float32)
      writer.append(check_values(f"{path}: dataset {name!r}, field 'values'", k, values,
                                 writer.dtype.name))
      bar.update(1)


@dataclasses.dataclass(frozen=True)
class Report:
  out: str
  rows_read: int
  rows_written: int
  dtype: str
  dim: int
  bytes_on_disk: int
  seconds: float
  warnings: tuple[str, ...]

  def format(self) -> str:
    rate = self.rows_written / max(self.seconds, 1e-9)
    lines = [f"converted {self.out}",
             f"  rows read:    {self.rows_read}",
             f"  rows written: {self.rows_written}",
             f"  dtype:        {self.dtype}",
             f"  dim:          {self.dim}",
             f"  size on disk: {_human(self.bytes_on_disk)} ({self.bytes_on_disk:,} bytes)",
             f"  seconds:      {self.seconds:.2f}",
             f"  rows/s:       {rate:.1f}",
             f"  warnings:     {len(self.warnings)}"]
    return "\n".join(lines)


def _human(n: float) -> str:
  for unit in ("B", "KiB", "MiB", "GiB"):
    if n < 1024 or unit == "GiB":
      return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
    n /= 1024
  raise AssertionError("unreachable")


def _dir_bytes(path: str) -> int:
  return sum(os.path.getsize(os.path.join(path, f)) for f in os.listdir(path))


def convert(tsv: str | None, out: str, connectivity: str | None = None, dtype: str = "float16",
            dim: int | None = 2048, overwrite: bool = False, allow_missing: bool = False,
            progress: bool = True, hdf5: str | None = None) -> Report:
  """Converts `tsv` (or `hdf5`) into a store at `out`; raises ConversionError /
  FeatureStoreError. dim None: the HDF5 file's own (a TSV needs it)."""
  start = time.perf_counter()
  if dtype not in STORE_DTYPES:
    raise ConversionError(f"--dtype {dtype!r}: expected one of {STORE_DTYPES}")
  if dim is not None and dim <= 0:
    raise ConversionError(f"--dim {dim}: must be positive")
  src = hdf5 or tsv
  if not os.path.isfile(src):
    raise ConversionError(f"{src}: {'HDF5' if hdf5 else 'TSV'} file not found")
  check_store_target(out, overwrite)  # refuse a taken output before the slow passes
  included = _included_viewpoints(connectivity) if connectivity is not None else None
  if hdf5:
    plan, dim = plan_hdf5(hdf5, dim, included, allow_missing)
  else:
    dim = 2048 if dim is None else dim
    plan = plan_rows(tsv, dim, included, allow_missing, progress)
  for w in plan.warnings:
    print(f"convert_features: warning: {w}", file=sys.stderr)
  parent = os.path.dirname(os.path.abspath(out))
  needed = len(plan.keys) * NUM_VIEWS * dim * np.dtype(dtype).itemsize
  free = shutil.disk_usage(parent if os.path.isdir(parent) else ".").free
  if free < needed:
    raise ConversionError(f"{out}: needs {_human(needed)} but only {_human(free)} is free")
  source = (f"{os.path.basename(hdf5)} (HDF5, one dataset per viewpoint)" if hdf5 else
            f"{os.path.basename(tsv)} (official TSV)") + " via tools.convert_features"
  with StoreWriter(out, plan.keys, dim=dim, dtype=dtype, source=source,
                   overwrite=overwrite) as writer:
    if hdf5:
      write_hdf5(hdf5, plan, writer, progress)
    else:
      write_rows(tsv, plan, writer, dim, progress)
    writer.commit()
  return Report(out=out, rows_read=plan.rows_read, rows_written=len(plan.keys), dtype=dtype,
                dim=dim, bytes_on_disk=_dir_bytes(out), seconds=time.perf_counter() - start,
                warnings=tuple(plan.warnings))


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
  p = argparse.ArgumentParser(prog="python -m tools.convert_features", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  src = p.add_mutually_exclusive_group(required=True)
  src.add_argument("--tsv", help="official image-feature TSV (no header)")
  src.add_argument("--hdf5", help="HDF5 file of (36, D) datasets named <scan>_<viewpoint>")
  p.add_argument("--out", required=True, help="store directory to create")
  p.add_argument("--connectivity", help="connectivity dir: check rows against included viewpoints")
  p.add_argument("--dtype", choices=STORE_DTYPES, default="float16", help="store dtype")
  p.add_argument("--dim", type=int_at_least(1),
                 help="feature dim per view (TSV default 2048: ResNet-152; HDF5: the file's)")
  p.add_argument("--overwrite", action="store_true", help="replace an existing store at --out")
  p.add_argument("--allow-missing", action="store_true",
                 help="graph coverage gaps become warnings; rows unknown to the graphs are skipped")
  p.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")
  return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
  try:
    args = parse_args(argv)
  except SystemExit as e:  # argparse exits on --help (0) and on usage errors (2)
    return int(e.code or 0) if not isinstance(e.code, str) else EXIT_BAD
  try:
    report = convert(args.tsv, args.out, connectivity=args.connectivity, dtype=args.dtype,
                     dim=args.dim, overwrite=args.overwrite, allow_missing=args.allow_missing,
                     progress=not args.no_progress, hdf5=args.hdf5)
  except FeatureStoreError as e:
    hint = " (pass --overwrite to replace it)" if "already exists" in str(e) else ""
    print(f"convert_features: error: {e}{hint}", file=sys.stderr)
    return EXIT_BAD
  except (ConversionError, OSError) as e:
    print(f"convert_features: error: {e}", file=sys.stderr)
    return EXIT_BAD
  print(report.format())
  return EXIT_OK


if __name__ == "__main__":
  sys.exit(main())
