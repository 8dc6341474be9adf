"""lms_core: adaptive balancing kernels, tach processing and the four-axis bank.

Importing the package checks that numba's on-disk cache of its kernels matches the sources.
numba's ``cache=True`` only watches the file that *defines* a function, not the modules whose
jitted functions it inlines (``bank_kernels._bank_tick`` inlines the other ``bank_*``
modules, ``tach.tach_tick``, ``path.gain_at`` and ``kernels.*``): after an edit of ``tach.py``
alone, a stale ``bank_kernels`` entry would run the old tach code.  So a hash of this
package's sources (and of ``drivers/sample.py``, whose constants are compiled in) is kept beside
the cache; when it changes, this package's cache files are removed once and numba recompiles.
Set-up time only (never in the loop).  Jitted code defined outside this package guards itself
with :func:`lms_core.numba_cache.guard_frozen`.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

_HERE = Path(__file__).resolve().parent


def _numba_subdir(root: Path) -> Path:
    """The directory numba's ``NUMBA_CACHE_DIR`` locator gives this package's kernels: the
    source directory's name plus the sha1 of its absolute path ("lms_core_<sha1>"; numba
    ``_CacheLocator.get_suitable_cache_subpath``, from the module's ``__file__``)."""
    src = os.path.dirname(os.path.abspath(__file__))
    return root / f"{os.path.basename(src)}_{hashlib.sha1(src.encode()).hexdigest()}"


def _cache_dirs() -> list[Path]:
    dirs = [_HERE / "__pycache__"]
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        # numba keeps one directory per source directory below NUMBA_CACHE_DIR, named after
        # the directory plus a hash of its full path ("lms_core_<sha1>"); this checkout's is
        # made now, so that its stamp is there before the first kernel is saved: created later
        # by numba, stamp-less, the next process to import lms_core took the fresh entries for
        # stale ones and removed them (a clean clone compiled every kernel twice)
        root = Path(env)
        try:
            _numba_subdir(root).mkdir(parents=True, exist_ok=True)
        except OSError:
            pass
        dirs.extend(p for p in root.glob("lms_core_*") if p.is_dir())
    return dirs


def _check_numba_cache() -> None:
    try:
        srcs = sorted(_HERE.glob("*.py")) + [_HERE.parent / "drivers" / "sample.py"]
        h = hashlib.sha256()
        for p in srcs:
            if p.exists():
                h.update(p.name.encode())
                h.update(p.read_bytes())
        digest = h.hexdigest()
        for d in _cache_dirs():
            if not d.is_dir():
                continue
            stamp = d / "lms_core-sources.sha256"
            if stamp.exists() and stamp.read_text().strip() == digest:
                continue
            for f in list(d.glob("*.nbi")) + list(d.glob("*.nbc")):
                try:
                    f.unlink()
                except OSError:
                    pass
            try:
                # whole or not at all: a process that read half a stamp would remove the
                # entries another one just saved
                tmp = stamp.with_name(f"{stamp.name}.{os.getpid()}.tmp")
                tmp.write_text(digest + "\n")
                os.replace(tmp, stamp)
            except OSError:
                pass
    except OSError:  # a read-only install: numba falls back to its own behaviour
        pass


_check_numba_cache()
