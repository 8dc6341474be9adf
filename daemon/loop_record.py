"""The telemetry record of one tick, written by the hard loop in one jitted call.

:func:`_post_tick` fills ring slot ``w`` of the shared-memory telemetry ring (``daemon.shm``
``R_*`` columns, the seqlock words ``R_WSEQ``/``R_WSEQ_END`` around it) and adds the tick's
three timings to the histograms (``daemon.timing``); RT-safe, no allocation.  Its numba cache
entry freezes the columns it names, so :func:`lms_core.numba_cache.guard_frozen` recompiles it
when any of them changed.  :func:`_warm_post_tick` compiles it before the daemon reports ready.

Imports: :mod:`daemon.shm`, :mod:`daemon.timing`, ``drivers.sample``, ``lms_core.bank``
(status columns) and ``lms_core.numba_cache``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from daemon import timing
from daemon.shm import (R_ANGLE, R_BSEQ, R_COMPUTE_NS, R_CONTROL, R_CORR, R_FAULT, R_FLAGS,
                        R_HEADROOM, R_IO_NS, R_MODE, R_MONO_NS, R_ORBIT_MARGIN, R_RPM, R_RUNOUT,
                        R_SENSOR, R_STATE, R_T, R_TACH, R_TACH_STATE, R_TICK, R_WAKE_NS, R_WNORM,
                        R_WSEQ, R_WSEQ_END)
from drivers import sample as S
from lms_core.bank import ST_HEADROOM, ST_MODE, ST_ORBIT_MARGIN
from lms_core.numba_cache import guard_frozen


@njit(cache=True)
def _post_tick(data, w, sample, out, status, tach, hc, hs, tick, wake, comp, io, flags, mono,
               st_state, st_fault, st_runout, st_wnorm, ts_rpm, ts_angle, ts_state):
    """Write the telemetry record for this tick into ring slot ``w`` and add the three timings
    to the histograms.  RT-safe (no allocation)."""
    row = data[w & (data.shape[0] - 1)]
    row[R_WSEQ_END] = -1.0
    row[R_WSEQ] = w
    row[R_TICK] = tick
    row[R_BSEQ] = sample[S.SEQ]
    row[R_T] = sample[S.T]
    for i in range(4):
        row[R_SENSOR + i] = sample[S.SENSOR + i]
        row[R_CONTROL + i] = sample[S.CONTROL + i]
        row[R_CORR + i] = out[i]
        row[R_STATE + i] = status[i, st_state]
        row[R_FAULT + i] = status[i, st_fault]
        row[R_RUNOUT + i] = status[i, st_runout]
        row[R_WNORM + i] = status[i, st_wnorm]
        row[R_MODE + i] = status[i, ST_MODE]
        row[R_HEADROOM + i] = status[i, ST_HEADROOM]
        row[R_ORBIT_MARGIN + i] = status[i, ST_ORBIT_MARGIN]
    row[R_TACH] = sample[S.TACH]
    row[R_RPM] = tach[ts_rpm]
    row[R_ANGLE] = tach[ts_angle]
    row[R_TACH_STATE] = tach[ts_state]
    row[R_WAKE_NS] = wake
    row[R_COMPUTE_NS] = comp
    row[R_IO_NS] = io
    row[R_FLAGS] = flags
    row[R_MONO_NS] = mono
    row[R_WSEQ_END] = w
    timing.hist_add(hc[0], hs[0], wake)
    timing.hist_add(hc[1], hs[1], comp)
    timing.hist_add(hc[2], hs[2], io)


# the cache entry of _post_tick holds the record columns (daemon.shm), the sample layout
# (drivers.sample), the bank's status columns and timing.hist_add as they were when it was
# compiled; numba checks only this file's time stamp: recompile when any of them changed
guard_frozen(_post_tick)


def _warm_post_tick(bank, ring, status, status_cols, tach_cols):
    """Compile ``_post_tick`` for exactly the array types the loop passes (the bank's status
    is a strided view: a warm-up on other layouts would leave a compile inside the loop)."""
    data = np.zeros_like(ring.data[:4])
    hc = np.zeros_like(status.hist_counts)
    hs = np.zeros_like(status.hist_stats)
    smp = S.new_sample()
    out = S.new_command()
    for w in range(5):
        _post_tick(data, w, smp, out, bank.status, bank.tach_status, hc, hs, w, 1000.0, 2000.0,
                   3000.0, 0.0, 1.0, *status_cols, *tach_cols)
    timing.hist_add(status.hist_counts[0].copy(), status.hist_stats[0].copy(), 1.0)

