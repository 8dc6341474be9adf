"""The monitor's count of re-convergence events and touchdowns from the records' state codes
(``daemon/monitor.py`` ``Monitor._count_reconverge``): an event that goes reconverging →
touchdown → reconverging is one event and one touchdown."""

from __future__ import annotations

import numpy as np

from daemon import shm
from daemon.monitor import Monitor
from drivers.sample import N_AXES
from lms_core import bank as B

AXES = ("1x", "1y", "2x", "2y")


def _monitor() -> Monitor:
    m = Monitor.__new__(Monitor)        # only the counters _count_reconverge uses
    m._state_prev = np.zeros(N_AXES)
    m.reconverge_events = {a: 0 for a in AXES}
    m.touchdown_events = {a: 0 for a in AXES}
    return m


def _block(states_1x) -> np.ndarray:
    blk = np.zeros((len(states_1x), shm.REC_LEN))
    blk[:, shm.R_TICK] = np.arange(len(states_1x))
    blk[:, shm.R_T] = blk[:, shm.R_TICK] * 5e-4
    blk[:, shm.R_STATE] = states_1x
    blk[:, shm.R_STATE + 1:shm.R_STATE + 4] = B.STATE_LOCKED
    return blk


def test_touchdown_inside_an_event_is_one_event_and_one_touchdown():
    m = _monitor()
    R, T, L = B.STATE_RECONVERGING, B.STATE_TOUCHDOWN, B.STATE_LOCKED
    seq = [L, L, R, R, T, T, T, R, R, L, L]
    m._count_reconverge(_block(seq[:5]))            # the event spans two drains
    m._count_reconverge(_block(seq[5:]))
    assert m.reconverge_events["1x"] == 1
    assert m.touchdown_events["1x"] == 1
    assert m.reconverge_events["1y"] == 0 and m.touchdown_events["1y"] == 0
    m._count_reconverge(_block([R, L, R]))          # two more events, no touchdown
    assert m.reconverge_events["1x"] == 3
    assert m.touchdown_events["1x"] == 1
