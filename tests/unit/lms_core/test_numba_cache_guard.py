"""The numba cache staleness guard beyond lms_core (lms_core/numba_cache.py):
``daemon/loop_record.py``
``_post_tick`` freezes the record columns of ``daemon/shm.py`` (and the sample layout, the bank's
status columns, ``timing.hist_add``) into its cache entry, and numba re-checks only loop_record.py's
time stamp.  On a scratch copy of the tree: a constant changed in shm.py alone runs the old
machine code without the guard, and the new one with it."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]

pytestmark = pytest.mark.needs_jit      # the guard is about numba's on-disk cache (conftest.py)

PROBE = r"""
import json, sys
if sys.argv[1] == "noguard":
    import lms_core.numba_cache as nc
    nc.guard_frozen = lambda f: False          # daemon.loop_record binds the name at its import
import numpy as np
from daemon import loop_record as loop, shm, timing
from drivers import sample as S
data = np.zeros((4, shm.REC_LEN))
hc = np.zeros((3, timing.N_BINS), dtype=np.int64)
hs = np.zeros((3, timing.N_STATS))
status = np.zeros((4, 19))
loop._post_tick(data, 1, S.new_sample(), S.new_command(), status, np.zeros(10), hc, hs, 777.0,
                1.0, 2.0, 3.0, 0.0, 4.0, 0, 1, 3, 2, 0, 1, 2)
print(json.dumps({"tick_col": [int(i) for i in np.flatnonzero(data[1] == 777.0)],
                  "R_TICK": shm.R_TICK, "hits": sum(loop._post_tick.stats.cache_hits.values())}))
"""


@pytest.fixture()
def scratch(tmp_path):
    for pkg in ("daemon", "drivers", "lms_core", "hil_sim", "recfile"):
        if (ROOT / pkg).is_dir():
            shutil.copytree(ROOT / pkg, tmp_path / pkg,
                            ignore=shutil.ignore_patterns("__pycache__", "*.so", "build"))
    (tmp_path / "probe.py").write_text(PROBE)
    return tmp_path


def _run(tree: Path, mode: str) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), NUMBA_CACHE_DIR=str(tree / ".numba-cache"))
    r = subprocess.run([sys.executable, str(tree / "probe.py"), mode], cwd=tree, env=env,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _swap_tick_and_board_seq(tree: Path) -> None:
    p = tree / "daemon" / "shm.py"
    s = p.read_text()
    s2 = re.sub(r"^R_TICK = 1 ", "R_TICK = 2 ", s, flags=re.M)
    s2 = re.sub(r"^R_BSEQ = 2 ", "R_BSEQ = 1 ", s2, flags=re.M)
    assert s2 != s, "daemon/shm.py no longer has R_TICK = 1 / R_BSEQ = 2: update this test"
    st = (tree / "daemon" / "loop_record.py").stat()
    p.write_text(s2)
    os.utime(tree / "daemon" / "loop_record.py", ns=(st.st_atime_ns, st.st_mtime_ns))


def test_a_constant_changed_in_shm_recompiles_post_tick(scratch):
    first = _run(scratch, "guard")
    assert first["tick_col"] == [1] and first["hits"] == 0          # compiled, saved
    again = _run(scratch, "guard")
    assert again["tick_col"] == [1] and again["hits"] == 1          # loaded from the cache
    # a comment in shm.py changes no frozen value: the entry stays
    p = scratch / "daemon" / "shm.py"
    p.write_text(p.read_text() + "\n# a comment\n")
    assert _run(scratch, "guard")["hits"] == 1
    _swap_tick_and_board_seq(scratch)
    stale = _run(scratch, "noguard")
    # what the guard is for: numba alone runs the old offsets (the test would pass vacuously
    # if it did not)
    assert stale["R_TICK"] == 2 and stale["tick_col"] == [1] and stale["hits"] == 1
    fresh = _run(scratch, "guard")
    assert fresh["R_TICK"] == 2 and fresh["tick_col"] == [2] and fresh["hits"] == 0
    assert _run(scratch, "guard")["hits"] == 1                      # stamped: cached again


def test_the_digest_follows_frozen_values_and_called_kernels_only(monkeypatch):
    from numba import njit

    from daemon import loop_record as loop, timing
    from drivers import sample as S
    from lms_core import numba_cache as nc
    d0 = nc.frozen_digest(loop._post_tick)
    assert d0 == nc.frozen_digest(loop._post_tick)
    with monkeypatch.context() as mp:                    # a record column (a global int)
        mp.setattr(loop, "R_TICK", loop.R_TICK + 100)
        assert nc.frozen_digest(loop._post_tick) != d0
    with monkeypatch.context() as mp:                    # through a module: S.SEQ
        mp.setattr(S, "SEQ", S.SEQ + 100)
        assert nc.frozen_digest(loop._post_tick) != d0
    with monkeypatch.context() as mp:                    # a called kernel's code
        @njit(cache=False)
        def hist_add(counts, stats, x_ns):
            counts[0] += 2
        mp.setattr(timing, "hist_add", hist_add)
        assert nc.frozen_digest(loop._post_tick) != d0
    with monkeypatch.context() as mp:                    # what it does not use: no change
        mp.setattr(loop, "_warm_post_tick", lambda *a: None)
        mp.setattr(S, "TACH_EDGES", S.TACH_EDGES + 100)
        assert nc.frozen_digest(loop._post_tick) == d0
    assert nc.frozen_digest(loop._post_tick) == d0
