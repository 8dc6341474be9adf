"""Shared test set-up: the ``needs_jit`` marker and the self-made noise of the real-time runs.

``@pytest.mark.needs_jit``: the test needs numba's JIT (a 2 kHz real-time loop, or tens of
seconds of plant time in lockstep); skipped, with that reason, under ``NUMBA_DISABLE_JIT=1``
(where the interpreted plant and bank take ~1 ms per step).  The one place this is decided.

``cpu_noise`` (per test) and ``cpu_noise_module`` (per module, for module-scoped fixtures that
run the daemon once for several tests): one busy process per core at normal priority for as long
as the test (module) runs, so that a quiet CI machine tests the loaded case as well
(``bench._procs.busy_cores``: killed and reaped afterwards, bounded in time, gone with this process).
Set ``AMB_TEST_NOISE=0`` to run without them (e.g. to compare).  Before the first busy process
starts, ``numba_warm`` (once per session) runs ``ambd --sim --lockstep`` for a second so that
the numba cache holds the plant, bank and loop kernels: a cold compile beside the busy
processes takes minutes, and the tests are about real time, not about compiling.

``make test`` runs the suite in two parts: ``-m "not realtime"`` over two xdist workers, then
``-m realtime`` in one process, one test at a time.  Collection fails on a test that asks for
the noise without the ``realtime`` marker, and on realtime tests selected in a run split over
more than one xdist worker.
"""

from __future__ import annotations

import os

import pytest
from bench._procs import busy_cores, warm_numba_cache

JIT_OFF = os.environ.get("NUMBA_DISABLE_JIT") == "1"
NEEDS_JIT_REASON = ("needs the numba JIT: with NUMBA_DISABLE_JIT=1 the interpreted plant and "
                    "bank cannot keep a 2 kHz real-time loop (nor run tens of seconds of plant "
                    "time in lockstep)")
NOISE = os.environ.get("AMB_TEST_NOISE", "1") != "0"


def pytest_configure(config):
    config.addinivalue_line("markers", "needs_jit: skipped under NUMBA_DISABLE_JIT=1 "
                                       "(conftest.py)")


NOISE_FIXTURES = ("cpu_noise", "cpu_noise_module")


def pytest_collection_modifyitems(config, items):
    # a run beside the self-made noise is a real-time run: marked so, it never runs in the
    # parallel part of `make test` (the busy processes would load the other worker's tests)
    unmarked = [i.nodeid for i in items if set(NOISE_FIXTURES) & set(getattr(i, "fixturenames", ()))
                and i.get_closest_marker("realtime") is None]
    if unmarked:
        raise pytest.UsageError(f"tests using {' or '.join(NOISE_FIXTURES)} must be marked "
                                f"realtime (pyproject.toml): {unmarked}")
    if not JIT_OFF:
        return
    skip = pytest.mark.skip(reason=NEEDS_JIT_REASON)
    for item in items:
        if item.get_closest_marker("needs_jit") is not None:
            item.add_marker(skip)


def pytest_collection_finish(session):
    # the real-time tests one at a time (issue 10): never in a run split over xdist workers
    # (`make test` runs them in a second, serial pytest; `-m "not realtime"` in parallel)
    workers = getattr(session.config, "workerinput", {}).get("workercount", 1)
    rt = [i.nodeid for i in session.items if i.get_closest_marker("realtime") is not None]
    if workers > 1 and rt:
        raise pytest.UsageError(f"{len(rt)} realtime test(s) selected in a run over {workers} "
                                f"xdist workers; run them without -n (-m realtime): {rt[:5]}")


@pytest.fixture(scope="session")
def numba_warm():
    """The numba cache warm (``ambd --sim --lockstep`` for 1 s, no busy processes yet)."""
    if JIT_OFF:
        return
    r = warm_numba_cache()
    if r.returncode != 0:
        pytest.fail(f"warming the numba cache: ambd --sim --lockstep exited {r.returncode}: "
                    f"{r.stderr[-2000:]}")


def _noise():
    if not NOISE:
        yield []
        return
    with busy_cores() as pids:
        yield pids


@pytest.fixture
def cpu_noise(numba_warm):
    """One busy process per core at normal priority for the test's duration; their pids."""
    yield from _noise()


@pytest.fixture(scope="module")
def cpu_noise_module(numba_warm):
    """As ``cpu_noise``, for a whole module (its module-scoped fixtures and tests)."""
    yield from _noise()
