"""lms_core's own numba cache guard (``lms_core/__init__``: a hash of the package's sources
beside numba's ``lms_core_<sha1>`` directory under ``NUMBA_CACHE_DIR``).  On a scratch copy of
the tree with a fresh cache: what the first process compiled is loaded by the next one (a
clean clone used to compile everything twice: numba made the directory stamp-less and the next
import removed its entries as stale), and an edit of a lms_core source still flushes them."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]

pytestmark = pytest.mark.needs_jit      # about numba's on-disk cache (conftest.py)

PROBE = r"""
import json
import numpy as np
from lms_core import kernels as K
K._push(np.zeros(8), 0, 0, 4, 1.0)
print(json.dumps({"hits": sum(K._push.stats.cache_hits.values()),
                  "misses": sum(K._push.stats.cache_misses.values())}))
"""


@pytest.fixture()
def scratch(tmp_path):
    for pkg in ("drivers", "lms_core"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg,
                        ignore=shutil.ignore_patterns("__pycache__", "*.so", "build"))
    (tmp_path / "probe.py").write_text(PROBE)
    return tmp_path


def _run(tree: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), NUMBA_CACHE_DIR=str(tree / ".numba-cache"))
    r = subprocess.run([sys.executable, str(tree / "probe.py")], cwd=tree, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_a_fresh_cache_is_kept_by_the_next_process_and_flushed_by_an_edit(scratch):
    assert _run(scratch) == {"hits": 0, "misses": 1}            # compiled, saved
    assert _run(scratch) == {"hits": 1, "misses": 0}            # loaded, not removed as stale
    stamps = list((scratch / ".numba-cache").glob("lms_core_*/lms_core-sources.sha256"))
    assert len(stamps) == 1, stamps
    # an edit of another lms_core module (not the one that defines _push: numba alone would
    # keep the entry) removes it once; then it is cached again
    p = scratch / "lms_core" / "tach.py"
    p.write_text(p.read_text() + "\n# an edit\n")
    assert _run(scratch) == {"hits": 0, "misses": 1}
    assert _run(scratch) == {"hits": 1, "misses": 0}
