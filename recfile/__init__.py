"""Records: CSV with one header row + a JSON sidecar ``FILE.json`` (docs/record-format.md).

The one module that writes and reads records: the daemon's telemetry recorder
(``daemon/recorder.py``), ``amb-hil simulate --record``, ``ambctl plot`` and the tests all use
it.  It imports nothing of ours (numpy only), so every package may import it
(docs/architecture.md, "Layering").  Readable without this project: MATLAB
``readtable("run.csv")``, pandas ``pd.read_csv("run.csv")``; the sidecar holds units,
descriptions and metadata.

Not real-time code: writes files (the daemon runs it in the supervisor, never the hard loop).
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

FORMAT_NAME = "ambalance-record"
FORMAT_VERSION = 2
#: sidecar versions :func:`read_record` understands (1: ``complete`` meant "closed")
READ_VERSIONS = (1, 2)


class RecordError(ValueError):
    """A record cannot be written or read; the message names the file and the problem."""


class RecordExists(RecordError):
    """The record (or its sidecar) is already there and overwriting was not asked for;
    ``.path`` is the file found."""

    def __init__(self, path: Path):
        self.path = path
        super().__init__(f"{path}: already exists (a record is never overwritten unless asked; "
                         "remove it, choose another name, or ask to overwrite)")


@dataclass(frozen=True)
class Column:
    name: str
    unit: str
    description: str


GAP_COLUMN = Column("gap", "1", "1 on the first row after missing ticks or board samples "
                               "(and on an end marker row), else 0")


def sidecar_path(path: str | Path) -> Path:
    """The JSON sidecar of ``path``: ``run.csv`` -> ``run.csv.json``."""
    p = Path(path)
    return p.with_name(p.name + ".json")


def _fmt(v: float) -> str:
    if v != v:  # NaN
        return "NaN"
    if math.isinf(v):
        return "Inf" if v > 0 else "-Inf"
    if v == int(v) and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v)) if abs(v) >= 1e-4 or v == 0 else f"{v:.17g}"


class RecordWriter:
    """Streaming CSV writer with a JSON sidecar (not RT-safe: file I/O).

    ``RecordWriter(path, columns, metadata)`` writes the header row and the sidecar at once
    (``closed: false``, ``complete: false``: a record cut short by a crash is still readable
    and says so), then :meth:`write_row` / :meth:`write_rows` append rows; :meth:`close`
    rewrites the sidecar with the row count, the end time, ``closed: true`` and ``complete``
    as the caller states it (default true: every row it meant to write is there).  A ``gap``
    column is added first unless ``columns`` has one (``write_row(values, gap=True)``).
    The directory must exist: the writer creates none.  An existing ``path`` (or sidecar) is
    :class:`RecordExists` unless ``overwrite``.  Use as a context manager.
    """

    def __init__(self, path: str | Path, columns: Sequence[Column | tuple[str, str, str]],
                 metadata: dict[str, Any] | None = None, *, flush_every: int = 1000,
                 overwrite: bool = False):
        self.path = Path(path)
        cols = [c if isinstance(c, Column) else Column(*c) for c in columns]
        names = [c.name for c in cols]
        if len(set(names)) != len(names):
            raise RecordError(f"{self.path}: duplicate column names in {names}")
        for n in names:
            if not n or any(ch in n for ch in ',"\n\r'):
                raise RecordError(f"{self.path}: column name {n!r} must be non-empty without commas, quotes or newlines")
        if "gap" not in names:
            cols.insert(0, GAP_COLUMN)
        self.columns = cols
        self._gap_index = [c.name for c in cols].index("gap")
        self.metadata = dict(metadata or {})
        self.rows = 0
        self.complete = False
        self._flush_every = max(1, int(flush_every))
        self._started = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        if not overwrite:                   # the CSV named first: that is what the user gave
            for p in (self.path, sidecar_path(self.path)):
                if os.path.lexists(p):
                    raise RecordExists(p)
        try:
            # "x": created here, atomically; never a file someone else (or an earlier run) wrote
            self._f = open(self.path, "w" if overwrite else "x", newline="")
        except FileExistsError:
            raise RecordExists(self.path) from None
        except OSError as exc:
            raise RecordError(f"{self.path}: cannot write record ({exc.strerror})") from None
        self._f.write(",".join(c.name for c in cols) + "\n")
        self._write_sidecar(closed=False)

    # -- writing ----------------------------------------------------------------------------
    def write_row(self, values: Iterable[float], gap: bool = False) -> None:
        """Append one row: the values of every column except ``gap`` (if it was added)."""
        vals = [float(v) for v in values]
        if len(vals) == len(self.columns) - 1:
            vals.insert(self._gap_index, 1.0 if gap else 0.0)
        elif len(vals) != len(self.columns):
            raise RecordError(f"{self.path}: row has {len(vals)} values; expected {len(self.columns) - 1} "
                              f"(or {len(self.columns)} with gap)")
        self._f.write(",".join(_fmt(v) for v in vals) + "\n")
        self.rows += 1
        if self.rows % self._flush_every == 0:
            self._f.flush()

    def write_rows(self, block: np.ndarray, gap: np.ndarray | None = None) -> None:
        """Append a 2-D block (rows x columns-without-gap, or with the gap column)."""
        block = np.asarray(block, dtype=np.float64)
        if block.ndim != 2:
            raise RecordError(f"{self.path}: block must be 2-D, got shape {block.shape}")
        ncol = len(self.columns)
        if block.shape[1] == ncol - 1:
            g = np.zeros(block.shape[0]) if gap is None else np.asarray(gap, dtype=np.float64)
            block = np.insert(block, self._gap_index, g, axis=1)
        elif block.shape[1] != ncol:
            raise RecordError(f"{self.path}: block has {block.shape[1]} columns; expected {ncol - 1}")
        lines = [",".join(_fmt(v) for v in row) for row in block.tolist()]
        if lines:
            self._f.write("\n".join(lines) + "\n")
        self.rows += block.shape[0]
        self._f.flush()

    def close(self, complete: bool = True) -> None:
        """Flush, close and rewrite the sidecar (``closed: true``, ``complete``).  Idempotent."""
        if self._f.closed:
            return
        self._f.flush()
        try:
            os.fsync(self._f.fileno())
        except OSError:
            pass
        self._f.close()
        self.complete = bool(complete)
        self._write_sidecar(closed=True)

    def __enter__(self) -> "RecordWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(complete=exc_type is None)

    def _write_sidecar(self, closed: bool) -> None:
        doc = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "file": self.path.name,
            "started_utc": self._started,
            "closed": closed,
            "complete": bool(closed and self.complete),
            "rows": self.rows,
            "columns": [{"name": c.name, "unit": c.unit, "description": c.description} for c in self.columns],
            "metadata": self.metadata,
        }
        if closed:
            doc["closed_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        side = sidecar_path(self.path)
        tmp = side.with_name(side.name + ".tmp")
        try:
            tmp.write_text(json.dumps(doc, indent=2, default=_json_default) + "\n")
            os.replace(tmp, side)
        except OSError as exc:
            raise RecordError(f"{side}: cannot write the sidecar ({exc.strerror})") from None


def _json_default(o: Any):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# ------------------------------------------------------------------------------------------
# reading

@dataclass
class Record:
    """A record read back by :func:`read_record`.

    ``columns``: ``{name: float64 array}`` of the data rows (an end marker row is not among
    them: ``end_marker_tick`` holds its tick); ``units``: ``{name: unit}`` from the sidecar
    (empty without one); ``meta``: the sidecar's ``metadata``; ``sidecar``: the whole sidecar,
    or ``None`` for a CSV without one."""

    path: Path
    columns: dict[str, np.ndarray]
    units: dict[str, str] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    sidecar: dict[str, Any] | None = None
    end_marker_tick: float | None = None

    @property
    def rows(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __contains__(self, name: str) -> bool:
        return name in self.columns


def _cell(text: str) -> float:
    text = text.strip()
    return math.nan if text == "" else float(text)     # float() takes NaN, Inf, -Inf, 1e-5


def read_record(path: str | Path, *, require_sidecar: bool = False) -> Record:
    """Read a record back (not RT-safe).  One rule for every reader:

    * the CSV: one header row, then rows of numbers (``NaN``/``Inf``, or an empty cell = NaN),
      as many cells as the header has names; anything else is a :class:`RecordError` naming
      the file, the line and the column.  Only the last line of a record whose sidecar says
      ``closed: false`` (cut short while being written) may be incomplete; it is dropped.
    * the sidecar ``PATH.json``: optional (a CSV from elsewhere reads too) unless
      ``require_sidecar``; when present it must be valid JSON of this format, a version in
      :data:`READ_VERSIONS`, with exactly the CSV header's columns.
    * an end marker (the last row, ``gap`` 1 and nothing but ``tick`` set: the telemetry of
      the span's last ticks was lost) is taken out of the data rows into ``end_marker_tick``.
    """
    path = Path(path)
    side_p = sidecar_path(path)
    side: dict[str, Any] | None = None
    if side_p.exists() or require_sidecar:
        try:
            side = json.loads(side_p.read_text(encoding="utf-8"))
        except OSError as exc:
            raise RecordError(f"{side_p}: cannot read the sidecar ({exc.strerror})") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RecordError(f"{side_p}: not valid JSON ({exc})") from None
        if not isinstance(side, dict) or side.get("format") != FORMAT_NAME:
            got = side.get("format") if isinstance(side, dict) else type(side).__name__
            raise RecordError(f"{side_p}: format {got!r}; expected {FORMAT_NAME!r}")
        if side.get("version") not in READ_VERSIONS:
            raise RecordError(f"{side_p}: version {side.get('version')!r}; this reader reads "
                              f"versions {', '.join(map(str, READ_VERSIONS))}")
        if not isinstance(side.get("columns"), list) or not all(
                isinstance(c, dict) and isinstance(c.get("name"), str) for c in side["columns"]):
            raise RecordError(f"{side_p}: 'columns' must be a list of {{name, unit, description}}")
    try:
        fh = open(path, newline="", encoding="utf-8")
    except OSError as exc:
        raise RecordError(f"{path}: cannot read the record ({exc.strerror})") from None
    with fh:
        try:
            lines = list(csv.reader(fh))
        except (csv.Error, UnicodeDecodeError) as exc:
            raise RecordError(f"{path}: not a CSV record ({exc})") from None
    if not lines:
        raise RecordError(f"{path}: empty (expected a CSV header row)")
    header = [h.strip() for h in lines[0]]
    body = lines[1:]
    while body and not body[-1]:
        body.pop()
    if side is not None:
        names = [c["name"] for c in side["columns"]]
        if header != names:
            raise RecordError(f"{path}: header {header} does not match the sidecar's columns {names}")
        closed = side.get("closed", side.get("complete"))        # version 1 had no "closed"
        if closed is False and body and len(body[-1]) != len(header):
            body.pop()                    # the line being written when the writer stopped
    for i, row in enumerate(body):
        if len(row) != len(header):
            raise RecordError(f"{path}: line {i + 2} has {len(row)} cells; the header has "
                              f"{len(header)}")
    try:
        data = np.array(body, dtype=np.float64).reshape(len(body), len(header))
    except ValueError:                    # an empty cell (NaN), or text: cell by cell
        data = np.empty((len(body), len(header)))
        for i, row in enumerate(body):
            for j, text in enumerate(row):
                try:
                    data[i, j] = _cell(text)
                except ValueError:
                    raise RecordError(f"{path}: line {i + 2}, column {header[j]}: {text[:40]!r} "
                                      "is not a number") from None
    cols = {n: data[:, j].copy() for j, n in enumerate(header)}
    marker = None
    if len(body) and "gap" in cols and "tick" in cols and cols["gap"][-1] == 1.0:
        others = [n for n in header if n not in ("gap", "tick")]
        if others and all(np.isnan(cols[n][-1]) for n in others):
            marker = float(cols["tick"][-1])
            cols = {n: v[:-1] for n, v in cols.items()}
    units, meta = {}, {}
    if side is not None:
        units = {c["name"]: str(c.get("unit", "")) for c in side["columns"]}
        meta = side.get("metadata") if isinstance(side.get("metadata"), dict) else {}
    return Record(path=path, columns=cols, units=units, meta=meta, sidecar=side,
                  end_marker_tick=marker)
