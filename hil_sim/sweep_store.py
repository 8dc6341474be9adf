"""The results table of ``amb-hil sweep``: Parquet (pyarrow) or CSV, resumable.

The table is the file ``OUT`` (``.parquet`` or ``.csv``), one row per case, the columns of
``hil_sim.sweep_case.COLUMNS``.  While a sweep runs, each finished batch is written at once as
its own small file in ``OUT.parts/`` (written to a temporary name, then renamed: a part is whole
or absent); at the end the table and the parts are merged into ``OUT`` (again by rename) and the
parts removed.  A sweep stopped at any point therefore loses at most the batches in flight, and
:func:`read_done` (the table plus any parts) tells a rerun which cases to skip.

Parquet needs pyarrow (the ``sweep`` extra); without it the default is CSV (the csv module, no
pandas needed; floats written with ``repr`` so they read back bit for bit, ``inf`` as ``inf``).
Either reads with pandas (``pd.read_parquet``/``pd.read_csv``).  Not real-time code.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

from .sweep_case import COLUMNS

SUFFIXES = {".parquet": "parquet", ".pq": "parquet", ".csv": "csv"}


class StoreError(ValueError):
    """An output path or file that cannot be used (one line naming it)."""


def have_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def default_path() -> str:
    return "sweep.parquet" if have_pyarrow() else "sweep.csv"


def table_format(path) -> str:
    """``"parquet"`` or ``"csv"`` from the file name; raises :class:`StoreError`."""
    suf = Path(path).suffix.lower()
    if suf not in SUFFIXES:
        raise StoreError(f"{str(path)!r}: expected a file name ending in .parquet or .csv")
    fmt = SUFFIXES[suf]
    if fmt == "parquet" and not have_pyarrow():
        raise StoreError(f"{str(path)!r}: Parquet needs pyarrow (pip install '.[sweep]'); "
                         "expected a .csv name without it")
    return fmt


def parts_dir(path) -> Path:
    p = Path(path)
    return p.with_name(p.name + ".parts")


# --- one file ----------------------------------------------------------------------------------

def _schema():
    import pyarrow as pa

    types = {str: pa.string(), int: pa.int64(), float: pa.float64(), bool: pa.bool_()}
    return pa.schema([(n, types[t]) for n, t in COLUMNS])


def _convert(name: str, typ, text: str):
    if typ is str:
        return text
    if typ is bool:
        if text not in ("True", "False"):
            raise ValueError(f"column {name}: {text!r} is not True or False")
        return text == "True"
    return typ(text)


def write_file(path, rows: list[dict], fmt: str | None = None) -> None:
    """Write ``rows`` to ``path`` atomically (a temporary file renamed over it)."""
    path = Path(path)
    fmt = fmt or table_format(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        if fmt == "parquet":
            import pyarrow as pa
            import pyarrow.parquet as pq

            pq.write_table(pa.Table.from_pylist(rows, schema=_schema()), tmp)
        else:
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow([n for n, _ in COLUMNS])
                for r in rows:
                    w.writerow([repr(r[n]) if t is float else str(r[n]) for n, t in COLUMNS])
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_file(path, fmt: str | None = None) -> list[dict]:
    """The rows of one table file; raises :class:`StoreError` naming the file if it is not one
    of ours (missing columns, unreadable)."""
    path = Path(path)
    fmt = fmt or table_format(path)
    names = [n for n, _ in COLUMNS]
    try:
        if fmt == "parquet":
            import pyarrow.parquet as pq

            t = pq.read_table(path)
            missing = [n for n in names if n not in t.column_names]
            if missing:
                raise StoreError(f"{path}: not an amb-hil sweep table (no columns {missing[:3]} ...)")
            return t.select(names).to_pylist()
        with open(path, newline="") as f:
            r = csv.reader(f)
            head = next(r, None)
            if head is None or [h for h in head if h in names] != names:
                raise StoreError(f"{path}: not an amb-hil sweep table (expected the header {names[:3]} ...)")
            idx = [head.index(n) for n in names]
            rows = []
            for line in r:
                if len(line) != len(head):
                    continue   # a line cut short by a crash: that case is run again
                rows.append({n: _convert(n, t, line[i]) for (n, t), i in zip(COLUMNS, idx)})
            return rows
    except StoreError:
        raise
    except (OSError, ValueError) as exc:
        raise StoreError(f"{path}: cannot read it as an amb-hil sweep table ({exc})") from None
    except Exception as exc:  # pyarrow's own errors (ArrowInvalid ...)
        raise StoreError(f"{path}: cannot read it as an amb-hil sweep table ({type(exc).__name__}: {exc})") from None


# --- table + parts ---------------------------------------------------------------------------------

def read_done(path) -> dict[str, dict]:
    """Every row already written for ``path`` (the table and any parts), by case id."""
    path = Path(path)
    fmt = table_format(path)
    done: dict[str, dict] = {}
    if path.exists():
        for r in read_file(path, fmt):
            done[r["case_id"]] = r
    pd = parts_dir(path)
    if pd.is_dir():
        for p in sorted(pd.glob(f"part-*{path.suffix}")):
            for r in read_file(p, fmt):
                done.setdefault(r["case_id"], r)
    return done


class PartWriter:
    """Writes each finished batch as ``OUT.parts/part-<pid>-<n>.<ext>``."""

    def __init__(self, path):
        self.path = Path(path)
        self.fmt = table_format(self.path)
        self.dir = parts_dir(self.path)
        self.n = 0

    def write(self, rows: list[dict]) -> None:
        if not rows:
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        p = self.dir / f"part-{os.getpid()}-{self.n:06d}{self.path.suffix}"
        while p.exists():
            self.n += 1
            p = self.dir / f"part-{os.getpid()}-{self.n:06d}{self.path.suffix}"
        write_file(p, rows, self.fmt)
        self.n += 1


def consolidate(path, sort_key) -> int:
    """Merge the table and its parts into ``path`` (rows sorted by ``sort_key(row)``), then
    remove the parts; the number of rows."""
    path = Path(path)
    rows = sorted(read_done(path).values(), key=sort_key)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_file(path, rows)
    pd = parts_dir(path)
    if pd.is_dir():
        for p in pd.glob(f"part-*{path.suffix}"):
            p.unlink()
    return len(rows)


class Lock:
    """``with Lock(OUT):`` one sweep at a time per output: ``OUT.parts/lock`` holds the pid;
    a second sweep on the same output gets a :class:`StoreError`; a lock left by a process
    that no longer runs is taken over.  On leaving, the lock and the (then empty) parts
    directory are removed."""

    def __init__(self, path):
        self.path = Path(path)
        self.dir = parts_dir(path)
        self.file = self.dir / "lock"

    def __enter__(self):
        self.dir.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.file, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    pid = int(self.file.read_text().strip() or 0)
                except (OSError, ValueError):
                    pid = 0
                if pid > 0 and pid != os.getpid() and _alive(pid):
                    raise StoreError(f"{self.path}: another sweep (pid {pid}) "
                                     f"is writing it; expected one sweep per output") from None
                self.file.unlink(missing_ok=True)   # left by a sweep that stopped
                continue
            with os.fdopen(fd, "w") as f:
                f.write(f"{os.getpid()}\n")
            return self
        raise StoreError(f"{self.file}: cannot take the lock")

    def __exit__(self, *exc):
        self.file.unlink(missing_ok=True)
        try:
            self.dir.rmdir()
        except OSError:
            pass   # parts left (a failed run) or something else in there: kept for a rerun
        return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
