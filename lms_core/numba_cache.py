"""A staleness guard for one cached jitted function whose machine code froze values from other
modules: module-global constants (numba compiles a global int or float in as a constant) and
the jitted functions it calls (linked into its cache entry).

numba's ``cache=True`` keys an entry on the defining file's time stamp and size only, so an
edit of a constant in another module (``daemon/shm.py``'s record columns, ``drivers/sample.py``,
``lms_core/bank_layout.py``) leaves the entry in place and the next run executes the old
offsets.  :func:`guard_frozen` fingerprints what the function freezes — the value of every
global constant its code names (through a module too: ``S.SEQ``), the source of every jitted
function it calls, recursively — and keeps the fingerprint in a stamp file beside the cache
entry; when it differs, the function's cache index is flushed once and numba compiles anew.
Call it right after the definition, at import (set-up time only, never in the loop).  A comment
or an edit elsewhere in those modules does not change the fingerprint (no needless compile).

The package-wide guard of :mod:`lms_core` itself (a hash of its sources, ``lms_core/__init__``)
covers the kernels defined in lms_core; this one is for jitted code defined outside it
(``daemon/loop_record.py`` ``_post_tick``, the plant kernels of ``hil_sim/plant_kernels.py``).

Owns: nothing at run time.  May import: the standard library, numpy, numba.
"""

from __future__ import annotations

import hashlib
import inspect
import types
from pathlib import Path

import numpy as np


def _names(code) -> set[str]:
    """Every global or attribute name the code object (and the ones nested in it) uses."""
    out = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            out |= _names(c)
    return out


def frozen_digest(func) -> str:
    """sha256 of what the jitted ``func`` compiles in (see the module docstring)."""
    h = hashlib.sha256()
    seen: set = set()

    def add(key: str, v) -> None:
        if v is None or isinstance(v, (bool, int, float, complex, str, np.integer, np.floating)):
            h.update(f"{key}={v!r};".encode())
        elif isinstance(v, tuple) and all(isinstance(x, (bool, int, float, str)) for x in v):
            h.update(f"{key}={v!r};".encode())
        elif isinstance(v, np.ndarray):
            h.update(f"{key}:{v.dtype}{v.shape}=".encode())
            h.update(np.ascontiguousarray(v).tobytes())
        elif hasattr(v, "py_func"):            # a jitted function it calls: its code goes in too
            visit(v.py_func)

    def visit(py) -> None:
        if py in seen:
            return
        seen.add(py)
        h.update(f"<{py.__module__}.{py.__qualname__}>".encode())
        try:
            h.update(inspect.getsource(py).encode())
        except (OSError, TypeError):
            pass
        g = py.__globals__
        names = _names(py.__code__)
        for name in sorted(names):
            if name not in g:
                continue
            v = g[name]
            if isinstance(v, types.ModuleType):
                for attr in sorted(names):
                    if attr in vars(v):
                        add(f"{name}.{attr}", vars(v)[attr])
            else:
                add(name, v)

    visit(getattr(func, "py_func", func))
    return h.hexdigest()


def guard_frozen(func) -> bool:
    """Flush ``func``'s numba cache index when what it froze has changed since the entry was
    written (the stamp ``<qualname>.frozen.sha256`` beside the entry).  Returns True when it
    flushed.  A no-op under ``NUMBA_DISABLE_JIT=1`` (no cache) or on a read-only cache."""
    cache = getattr(func, "_cache", None)
    path = getattr(cache, "cache_path", None)
    if cache is None or path is None:
        return False
    try:
        digest = frozen_digest(func)
        stamp = Path(path) / f"{func.py_func.__module__}.{func.py_func.__qualname__}.frozen.sha256"
        if stamp.exists() and stamp.read_text().strip() == digest:
            return False
        Path(path).mkdir(parents=True, exist_ok=True)
        cache.flush()
        stamp.write_text(digest + "\n")
        return True
    except OSError:
        return False
