"""daemon.shm: telemetry ring wrap/overrun/gaps, seqlock parameter block under a concurrent
writer process, loop-status block shared across processes."""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np
import pytest

from daemon import shm
from daemon.shm import REC_LEN, R_TICK, R_WSEQ, R_WSEQ_END, LoopStatus, ParamBlock, TelemetryRing

CTX = mp.get_context("spawn")


@pytest.fixture
def ring():
    r = TelemetryRing(64)
    yield r
    r.close()
    r.unlink()


def rec_for(i):
    rec = np.full(REC_LEN, float(i))
    return rec


def test_ring_in_order_without_loss(ring):
    out = np.empty((128, REC_LEN))
    for i in range(50):
        ring.push(rec_for(i))
    n, lost = ring.read(out)
    assert (n, lost) == (50, 0)
    assert np.array_equal(out[:n, R_TICK], np.arange(50))
    for i in range(50, 90):          # wraps the 64-slot ring
        ring.push(rec_for(i))
    n, lost = ring.read(out)
    assert (n, lost) == (40, 0)
    assert np.array_equal(out[:n, R_TICK], np.arange(50, 90))
    assert np.array_equal(out[:n, R_WSEQ], out[:n, R_WSEQ_END])
    assert ring.read(out) == (0, 0)


def test_slow_reader_sees_the_gap(ring):
    out = np.empty((128, REC_LEN))
    for i in range(200):
        ring.push(rec_for(i))
    n, lost = ring.read(out)
    assert n + lost == 200 and lost >= 200 - 64
    ticks = out[:n, R_TICK]
    assert ticks[-1] == 199 and np.all(np.diff(ticks) == 1)
    assert ticks[0] == lost                       # the gap is exactly the lost records
    assert int(ring.hdr[shm.T_OVERRUN]) == lost   # and it is visible in the ring header
    assert int(ring.hdr[shm.T_READ]) == 200


def test_read_in_small_batches(ring):
    out = np.empty((7, REC_LEN))
    for i in range(30):
        ring.push(rec_for(i))
    got = []
    while True:
        n, lost = ring.read(out)
        assert lost == 0
        if n == 0:
            break
        got.extend(out[:n, R_TICK])
    assert got == list(range(30))


def test_capacity_must_be_power_of_two():
    with pytest.raises(ValueError, match="power of two"):
        TelemetryRing(100)


def _ring_writer(name, cap, n):
    r = TelemetryRing.attach(name, cap)
    rec = np.zeros(REC_LEN)
    for i in range(n):
        rec[:] = i                       # every field = i: a torn record is visible
        r.push(rec)
    r.close()


def test_ring_under_concurrent_writer_process():
    cap, total = 256, 200_000
    r = TelemetryRing(cap)
    try:
        p = CTX.Process(target=_ring_writer, args=(r.name, cap, total))
        p.start()
        out = np.empty((cap, REC_LEN))
        seen = lost_total = pending = 0
        last = -1
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            n, lost = r.read(out)
            lost_total += lost
            pending += lost          # a call may lose records and return none
            if n:
                blk = out[:n]
                # whole records only: every field equals the record's tick
                assert np.all(blk[:, 1:REC_LEN - 1] == blk[:, [R_TICK]])
                assert np.all(blk[:, R_WSEQ] == blk[:, R_TICK])
                ticks = blk[:, R_TICK]
                assert ticks[0] == last + 1 + pending   # any gap is reported as lost
                pending = 0
                assert np.all(np.diff(ticks) == 1)
                last = int(ticks[-1])
                seen += n
            elif not p.is_alive() and r.written == total and r.pos == total:
                break
            else:
                time.sleep(0.0005)                      # a slow reader: overruns happen
        p.join(10)
        assert p.exitcode == 0
        assert seen + lost_total == total and last == total - 1
        assert lost_total == int(r.hdr[shm.T_OVERRUN])
    finally:
        r.close()
        r.unlink()


def _param_writer(name, n, count):
    b = ParamBlock.attach(name, n)
    for k in range(1, count + 1):
        b.publish(np.full(n, float(k)), wait_ack=False)
    b.close()


def test_param_block_consistent_under_concurrent_writer():
    n, count = 4096, 20_000      # a large block makes tearing likely if the seqlock were wrong
    b = ParamBlock(n)
    try:
        p = CTX.Process(target=_param_writer, args=(b.name, n, count))
        p.start()
        dst = np.zeros(n)
        loads, last = 0, 0.0
        end = time.monotonic() + 60
        while time.monotonic() < end:
            if b.try_load(dst):
                v = dst[0]
                assert np.all(dst == v), "torn parameter block"
                assert v >= last
                last = v
                loads += 1
                b.ack()
            elif not p.is_alive() and b.seq == 2 * count and last == count:
                break
        p.join(10)
        assert p.exitcode == 0
        assert last == count and loads > 1
    finally:
        b.close()
        b.unlink()


def _param_reader(name, n, stop_after):
    b = ParamBlock.attach(name, n)
    dst = np.zeros(n)
    got = 0
    while got < stop_after:
        if b.try_load(dst):
            b.ack()          # "runs with it"
            got += 1
        time.sleep(0.0005)   # a tick
    b.close()


def test_publish_waits_for_the_loop_ack():
    n = 32
    b = ParamBlock(n)
    try:
        with pytest.raises(TimeoutError, match="did not take parameter block 2"):
            b.publish(np.ones(n), timeout=0.05)    # nobody reading
        p = CTX.Process(target=_param_reader, args=(b.name, n, 3))
        p.start()
        b.wait_ack(2, timeout=30)                  # the reader takes the pending block
        for k in (2.0, 3.0):
            seq = b.publish(np.full(n, k), timeout=10)
            assert b.acked == seq
        p.join(10)
        assert p.exitcode == 0
        with pytest.raises(ValueError, match="float64\\[32\\]"):
            b.publish(np.ones(5))
    finally:
        b.close()
        b.unlink()


def test_try_load_skips_unchanged_and_in_progress():
    b = ParamBlock(8)
    try:
        dst = np.zeros(8)
        assert not b.try_load(dst)             # nothing published yet
        b.publish(np.arange(8.0), wait_ack=False)
        assert b.try_load(dst) and np.array_equal(dst, np.arange(8.0))
        assert not b.try_load(dst)             # same generation again: nothing new
        b.hdr[shm.P_SEQ] += 1                  # a writer in the middle of a write
        b.data[:] = -1
        assert not b.try_load(dst) and dst[0] == 0.0
        b.ack()
        assert b.acked == 2
    finally:
        b.close()
        b.unlink()


def _status_child(name):
    s = LoopStatus.attach(name)
    s.ints[shm.S_TICKS] = 1234
    s.histogram(shm.H_WAKE).add(5000.0)
    s.ints[shm.S_STATE] = shm.LS_TICKING
    s.close()


def test_loop_status_shared_across_processes():
    s = LoopStatus()
    try:
        p = CTX.Process(target=_status_child, args=(s.name,))
        p.start()
        p.join(30)
        assert p.exitcode == 0
        assert s.get(shm.S_TICKS) == 1234 and s.state == "ticking"
        assert s.histogram(shm.H_WAKE).summary_us()["p50"] == 5.0
    finally:
        s.close()
        s.unlink()
