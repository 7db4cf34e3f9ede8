"""``ik batch MODEL IN OUT``: stream a file of targets through the service into a file of results.

Both files are read and written as the work goes (``IKClient.solve_stream``), so memory stays
bounded whatever their length. Formats, by suffix:

- targets: ``.npy`` (an ``(N, 7)`` float array ``x y z qx qy qz qw`` [m], unit quaternion; an
  ``(N, 3)`` array is positions only, solved with orientation weight 0), ``.csv`` (the same
  columns, a header line optional), ``.jsonl`` (one pose map ``{"position", "orientation"}`` or
  one list of 7 or 3 numbers per line);
- results: ``.jsonl`` (one map per target: ``index``, ``success``, ``code``, ``status``,
  ``position_residual`` [m], ``rotation_residual`` [rad], ``positions`` [rad or m]), ``.csv``
  (the same, ``q0..q<n-1>`` columns), ``.npy`` (an ``(N, 4 + n)`` float array: success, code,
  position residual, rotation residual, joint values).

``--resume`` continues a ``.jsonl`` or ``.csv`` results file: the targets it already holds (whole
lines) are skipped and the rest appended. A progress bar (tqdm, if installed) is drawn only when
stderr is a terminal; the summary (success rate, throughput, each instance's share) ends the run.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from ik_client.types import SolveResult

FORMATS = (".npy", ".csv", ".jsonl")
"""File suffixes read and written."""
RESULT_FIELDS = ("index", "success", "code", "status", "position_residual", "rotation_residual")
"""The leading fields of a result line (then ``positions``)."""


def add_batch_parser(subparsers: Any) -> Any:
    """Add the ``batch`` sub-command to the ``ik`` parser's subparsers."""
    s = subparsers.add_parser("batch", help="solve a file of targets into a file of results")
    s.add_argument("model")
    s.add_argument("input", help="targets: .npy, .csv or .jsonl (x y z qx qy qz qw)")
    s.add_argument("output", help="results: .npy, .csv or .jsonl")
    s.add_argument("--chunk", type=int, default=200, help="targets per request")
    s.add_argument("--in-flight", type=int, help="requests in flight per instance")
    s.add_argument("--timeout-ms", type=float, help="solver time budget per target [ms]")
    s.add_argument("--rng-seed", type=int)
    s.add_argument("--tip")
    s.add_argument("--resume", action="store_true", help="continue a .jsonl/.csv results file")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    return s


# -- reading ------------------------------------------------------------------------------------


def _pose(values: Any, where: str) -> dict[str, Any]:
    if isinstance(values, dict):
        return values
    v = [float(x) for x in values]
    if len(v) == 3:
        return {"position": v, "orientation": [0.0, 0.0, 0.0, 1.0]}
    if len(v) != 7:
        raise ValueError(f"{where}: a target has 7 numbers (x y z qx qy qz qw) or 3, got {len(v)}")
    return {"position": v[:3], "orientation": v[3:]}


def count_targets(path: Path) -> int:
    """How many targets a file holds (an ``.npy`` header, else its non-blank, non-header lines)."""
    if path.suffix == ".npy":
        return int(_numpy().load(path, mmap_mode="r").shape[0])  # the header only
    with path.open(encoding="utf-8") as f:
        n = sum(1 for line in f if line.strip())
    return n - int(path.suffix == ".csv" and _has_header(path))


def _has_header(path: Path) -> bool:
    with path.open(encoding="utf-8") as f:
        first = f.readline()
    try:
        [float(x) for x in first.split(",")]
    except ValueError:
        return True
    return False


def position_only(path: Path) -> bool:
    """Whether the targets are positions only (3 numbers each, judged on the first)."""
    if path.suffix == ".npy":
        return int(_numpy().load(path, mmap_mode="r").shape[1]) == 3
    with path.open(encoding="utf-8") as f:
        lines = (line for line in f if line.strip())
        if path.suffix == ".csv" and _has_header(path):
            next(lines, None)
        first = next(lines, "")
    if path.suffix == ".csv":
        return len(first.split(",")) == 3
    try:
        row = json.loads(first)
    except json.JSONDecodeError:
        return False
    return isinstance(row, list) and len(row) == 3


def _numpy() -> Any:
    """numpy, needed for ``.npy`` files only (the light ``ik-client`` has no numpy)."""
    try:
        import numpy
    except ImportError:
        raise ValueError(".npy files need numpy: pip install numpy (or use .csv/.jsonl)") from None
    return numpy


def npy_blocks(path: Path, rows: int = 4096) -> Iterator[Any]:
    """An ``(N, 7)`` or ``(N, 3)`` ``.npy`` file in blocks of ``rows`` rows.

    Read, not memory-mapped: pages read once are not kept in this process's memory.
    """
    np = _numpy()
    with path.open("rb") as f:
        version = np.lib.format.read_magic(f)
        read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                else np.lib.format.read_array_header_2_0)  # fmt: skip
        shape, fortran, dtype = read(f)
        if len(shape) != 2 or shape[1] not in (3, 7) or fortran or dtype.hasobject:
            raise ValueError(f"{path}: an (N, 7) or (N, 3) C-order array, got shape {shape}")
        width = int(shape[1])
        left = int(shape[0])
        while left > 0:
            k = min(rows, left)
            data = f.read(k * width * dtype.itemsize)
            if len(data) < k * width * dtype.itemsize:
                raise ValueError(f"{path}: the file ends before its {shape[0]} rows")
            yield np.frombuffer(data, dtype).reshape(k, width).astype(np.float64)
            left -= k


def read_targets(path: Path) -> Iterator[dict[str, Any]]:
    """The targets of a file as wire poses, read lazily."""
    if path.suffix == ".npy":
        n = 0
        for block in npy_blocks(path):
            for row in block:
                yield _pose(row, f"{path} row {n}")
                n += 1
        return
    header = path.suffix == ".csv" and _has_header(path)
    with path.open(encoding="utf-8") as f:
        lines = (line for line in f if line.strip())
        if header:
            next(lines, None)
        for n, line in enumerate(lines):
            where = f"{path} target {n}"
            if path.suffix == ".csv":
                yield _pose(line.split(","), where)
            else:
                try:
                    yield _pose(json.loads(line), where)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{where}: not JSON: {exc}") from None


# -- writing ------------------------------------------------------------------------------------


def _row(i: int, r: SolveResult) -> list[Any]:
    return [i, r.success, r.code, r.status, r.position_residual, r.rotation_residual]


class Writer:
    """Results to a file in order, as they come (see the module docstring for the layouts)."""

    def __init__(self, path: Path, total: int, nq: int, start: int = 0) -> None:
        self.path = path
        self.nq = nq
        self._file: IO[str] | None = None
        self._npy: IO[bytes] | None = None
        self._rows: list[list[float]] = []
        if path.suffix == ".npy":
            self._npy = path.open("wb")
            header = {"descr": "<f8", "fortran_order": False, "shape": (total, 4 + nq)}
            _numpy().lib.format.write_array_header_2_0(self._npy, header)
            return
        self._file = path.open("a" if start else "w", encoding="utf-8", newline="")
        if path.suffix == ".csv":
            self._csv = csv.writer(self._file)
            if not start:
                self._csv.writerow([*RESULT_FIELDS, *(f"q{k}" for k in range(nq))])

    def write(self, i: int, r: SolveResult) -> None:
        """Write the result of target ``i``."""
        q = list(r.positions) or [math.nan] * self.nq
        if self._npy is not None:  # rows come in order: appended, in blocks
            self._rows.append([float(r.success), r.code, r.position_residual,
                               r.rotation_residual, *q])  # fmt: skip
            if len(self._rows) >= 4096:
                self._flush()
        elif self.path.suffix == ".csv":
            self._csv.writerow([*_row(i, r), *q])
        else:
            assert self._file is not None
            line = dict(zip(RESULT_FIELDS, _row(i, r), strict=True), positions=q)
            self._file.write(json.dumps(line, allow_nan=True) + "\n")

    def _flush(self) -> None:
        assert self._npy is not None
        if self._rows:
            self._npy.write(_numpy().asarray(self._rows, dtype="<f8").tobytes())
            self._rows = []

    def close(self) -> None:
        """Flush and close (an ``.npy`` cut short holds the rows written, the header says all)."""
        if self._npy is not None:
            self._flush()
            self._npy.close()
            self._npy = None
        if self._file is not None:
            self._file.close()
            self._file = None


def done_lines(path: Path) -> int:
    """Results already in a ``.jsonl``/``.csv`` file (whole lines; a torn last one is cut off)."""
    if not path.exists():
        return 0
    n, end = 0, 0
    with path.open("rb") as f:
        while block := f.read(1 << 20):
            n += block.count(b"\n")
            cut = block.rfind(b"\n")
            if cut >= 0:
                end = f.tell() - len(block) + cut + 1
    if end != path.stat().st_size:
        with path.open("r+b") as f:
            f.truncate(end)
    return max(0, n - 1) if path.suffix == ".csv" else n


# -- the command --------------------------------------------------------------------------------


def cmd_batch(ik: Any, args: Any) -> int:
    """``ik batch MODEL IN OUT``: solve every target of IN, write OUT, print the summary."""
    src, out = Path(args.input), Path(args.output)
    for p in (src, out):
        if p.suffix not in FORMATS:
            raise ValueError(f"{p}: unknown format {p.suffix!r}; valid: {', '.join(FORMATS)}")
    if not src.exists():
        raise ValueError(f"{src}: no such file")
    if args.resume and out.suffix == ".npy":
        raise ValueError("--resume needs a .jsonl or .csv results file")
    total = count_targets(src)
    start = done_lines(out) if args.resume else 0
    nq = len(ik.describe(args.model).joint_names)
    options: dict[str, Any] = {"tip": args.tip, "timeout_ms": args.timeout_ms,
                               "rng_seed": args.rng_seed}  # fmt: skip
    if position_only(src):
        options["weights"] = (1.0, 0.0)
    stream = ik.solve_stream(
        args.model, itertools.islice(read_targets(src), start, None), chunk=args.chunk,
        in_flight=args.in_flight, **options,
    )  # fmt: skip
    writer = Writer(out, total, nq, start)
    bar = _progress(total, start)
    t0 = time.monotonic()
    try:
        for i, r in enumerate(stream, start):
            writer.write(i, r)
            if bar is not None:
                bar.update(1)
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    elapsed = time.monotonic() - t0
    summary = {
        "targets": stream.count, "skipped": start, "solved": stream.solved,
        "success_rate": stream.solved / stream.count if stream.count else 0.0,
        "seconds": round(elapsed, 3),
        "targets_per_s": round(stream.count / elapsed, 1) if elapsed > 0 else 0.0,
        "shares": dict(stream.shares), "output": str(out),
    }  # fmt: skip
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{summary['targets']} targets ({start} skipped) in {elapsed:.2f} s "
            f"({summary['targets_per_s']:.0f}/s), success {100 * summary['success_rate']:.1f}%"
        )
        for zid, n in sorted(stream.shares.items()):
            print(f"  instance {zid}: {n} ({100 * n / max(1, stream.count):.1f}%)")
    return 0


def _progress(total: int, start: int) -> Any:
    """A tqdm bar on a terminal (None otherwise, or without tqdm)."""
    if not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=start, unit="target", file=sys.stderr)


__all__ = ["FORMATS", "Writer", "add_batch_parser", "cmd_batch", "count_targets", "read_targets"]
