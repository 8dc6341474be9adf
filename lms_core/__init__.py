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


def _cache_dirs() -> list[Path]:
    dirs = [_HERE / "__pycache__"]
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        # numba keeps one directory per source directory below NUMBA_CACHE_DIR, named after
        # the directory plus a hash of its full path ("lms_core_<sha1>")
        root = Path(env)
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
                stamp.write_text(digest + "\n")
            except OSError:
                pass
    except OSError:  # a read-only install: numba falls back to its own behaviour
        pass


_check_numba_cache()
