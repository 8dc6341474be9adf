"""``loop.deadlines: auto`` over a real link (``_HardLoop._judge_clock``): a board clock more
than 5 % off the host's, slower or faster, over a second in which the loop waited for each
sample, is a lockstep bench; a real-time board (crystal: ppm, not %) is not, nor is a second
with a backlog, a lost sample or a silence.  The judgement is run on a stand-in for the loop
with the host clock given, so each case is exact."""
from types import SimpleNamespace

import numpy as np
import pytest

from daemon import hardloop as L
from daemon import shm
from drivers import sample as S


def _judge(rates, backlog_at=(), gap_at=()):
    """Run one judgement per host second; the board advances ``rates[k]`` board seconds in
    second k.  Returns whether deadlines are still counted after each judgement."""
    st = np.zeros(shm.N_INT, dtype=np.int64)
    st[shm.S_DEADLINES_ON] = 1
    st[shm.S_DEADLINE_MISSES] = 7
    sample = np.zeros(S.SAMPLE_LEN, dtype=np.float64)
    fake = SimpleNamespace(st=st, sample=sample, rt_prev=None, not_rt=0, deadlines=True,
                           deadlines_auto=True, next_clock_ns=0,
                           NOT_RT_OFF=L._HardLoop.NOT_RT_OFF,
                           NOT_RT_CHECKS=L._HardLoop.NOT_RT_CHECKS)
    now = [10_000_000_000]
    out = []
    orig = L.time.monotonic_ns
    L.time.monotonic_ns = lambda: now[0]
    try:
        L._HardLoop._judge_clock(fake)          # the first judgement only takes a reference
        for k, r in enumerate(rates):
            now[0] += 1_000_000_000
            sample[S.T] += r
            if k in backlog_at:
                st[shm.S_BACKLOGS] += 1
            if k in gap_at:
                st[shm.S_SEQ_GAPS] += 3
            L._HardLoop._judge_clock(fake)
            out.append(fake.deadlines)
    finally:
        L.time.monotonic_ns = orig
    return out, fake


@pytest.mark.parametrize("rate", [1.0, 1.0001, 0.9999, 0.97, 1.03])
def test_a_real_time_board_keeps_its_deadlines(rate):
    out, fake = _judge([rate] * 5)
    assert out == [True] * 5
    assert fake.st[shm.S_DEADLINES_ON] == 1 and fake.st[shm.S_DEADLINE_MISSES] == 7


@pytest.mark.parametrize("rate", [0.9, 0.5, 1.1, 1.6])
def test_a_lockstep_bench_slower_or_faster_than_real_time_is_recognised_in_one_second(rate):
    """~0.9x was seen over CAN beside busy cores, 1.1x (2207 Hz) on a quiet CI machine."""
    out, fake = _judge([rate] * 3)
    assert out == [False] * 3
    assert fake.st[shm.S_DEADLINES_ON] == 0 and fake.st[shm.S_DEADLINE_MISSES] == 0
    assert fake.deadlines_auto is False


def test_a_second_with_a_backlog_or_a_lost_sample_says_nothing_about_the_clock():
    """A real-time board behind a stalled host: its samples queue (a backlog) and may be lost;
    the board time per host second then is not the board's clock rate."""
    out, _ = _judge([0.5, 1.5], backlog_at=(0, 1))
    assert out == [True, True]
    out, _ = _judge([0.5, 1.5], gap_at=(0, 1))
    assert out == [True, True]
    out, _ = _judge([0.5, 0.5], backlog_at=(0,))
    assert out == [True, False]
