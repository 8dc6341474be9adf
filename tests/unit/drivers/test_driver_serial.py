"""The serial driver over loop://, a pty and a socket URL: bad frames counted and never used as
data, stale samples skipped, commands sanitised (rot, lead), no allocations on the hot path,
garbage floods and late frames.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

import drivers
from drivers import protocol as P
from drivers import sample as S
from drivers.base import DriverError

from tests._driver_fakes import FakePlant


def frame(seq, sensor0=0.1, age=1e-3):
    s = S.new_sample()
    s[S.SEQ] = seq
    s[S.T] = seq / 2000.0
    s[S.SENSOR:S.SENSOR + 4] = (sensor0, 0.2, 0.3, 0.4)
    s[S.TACH_EDGE_AGE] = age
    b = bytearray(P.SAMPLE_FRAME_LEN)
    P.encode_sample_into(b, s)
    return bytes(b)


# --- serial over loop:// ------------------------------------------------------------------------
def loop_driver(**kw):
    import serial
    port = serial.serial_for_url("loop://", timeout=0, do_not_open=True)
    return drivers.open_driver("serial", url="loop://", port=port, **kw), port


class SentField:
    """Reads back what a ``loop_driver`` wrote: each call parses the next command frame from
    ``port`` into ``rec`` (asserting it is good) and returns its ``field``."""

    def __init__(self, port, field):
        self.port, self.field = port, field
        self.rec = np.zeros(P.COMMAND_REC_LEN)
        self.parser = P.StreamParser("command")

    def __call__(self):
        self.parser.feed(self.port.read(self.port.in_waiting))
        assert self.parser.next_into(self.rec) == P.OK
        return self.rec[self.field]


def test_serial_loop_bad_frames_counted_and_skipped():
    drv, port = loop_driver()
    sample = S.new_sample()
    try:
        good = [frame(i) for i in range(1, 11)]
        crc_bad = bytearray(good[2]); crc_bad[20] ^= 0x04
        nan = frame(4, sensor0=math.nan)
        oor = frame(5, sensor0=50.0)
        stream = (b"noise" + good[0] + good[1] + bytes(crc_bad) + nan + oor + good[5][:33]
                  + good[6] + good[6] + good[4] + good[7] + good[9])
        port.write(stream)
        got = []
        while drv.read(sample, 0.02):
            got.append(int(sample[S.SEQ]))
            assert np.isfinite(sample[S.SENSOR:S.SENSOR + 4]).all()
            assert abs(sample[S.SENSOR]) <= P.SAMPLE_VOLT_LIMIT
        assert got == [1, 2, 7, 8, 10]
        h = drv.health()
        # the leading "noise" is silent (joining a stream mid-frame); the rest count once each
        assert h["bad_value"] == 2 and h["bad_crc"] == 2 and h["bad_sync"] == 0
        assert h["frames_bad"] == 4 and h["bytes_skipped"] >= 5
        assert h["duplicates"] == 1 and h["out_of_order"] == 1
        assert h["seq_gaps"] == 4 + 1            # 3..6 missing before 7, 9 before 10
        assert h["timeouts"] == 1
    finally:
        drv.close()


def test_serial_latest_skips_stale_and_restart_after_timeout():
    drv, port = loop_driver()
    sample = S.new_sample()
    try:
        port.write(b"".join(frame(i) for i in range(201, 206)))
        time.sleep(0.01)
        assert drv.read(sample, 0.02, latest=True) and sample[S.SEQ] == 205
        assert drv.health()["stale_skipped"] == 4
        assert not drv.read(sample, 0.005)
        port.write(frame(0) + frame(1))          # the board restarted its count
        assert drv.read(sample, 0.02) and sample[S.SEQ] == 0
        assert drv.read(sample, 0.02) and sample[S.SEQ] == 1
        assert drv.health()["seq_restarts"] == 1
    finally:
        drv.close()


def test_serial_write_sanitises_commands():
    drv, port = loop_driver(watchdog_ms=2.5)
    rec = np.zeros(P.COMMAND_REC_LEN)
    try:
        drv.arm()
        drv.write(np.array([math.nan, 20.0, -math.inf, 0.25]))
        data = port.read(port.in_waiting)
        parser = P.StreamParser("command")
        parser.feed(data)
        assert parser.next_into(rec) == P.OK and rec[P.CMD_FLAGS] == P.CMD_ARM and rec[P.CMD_WD_US] == 2500
        assert parser.next_into(rec) == P.OK
        np.testing.assert_array_equal(rec[P.CMD_CORR:P.CMD_CORR + 4], [0.0, 10.0, 0.0, 0.25])
        h = drv.health()
        assert h["cmd_nonfinite"] == 2 and h["cmd_clamped"] == 1 and h["frames_out"] == 2
        assert np.all(np.isnan(rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD]))         # write(cmd): no prediction at all
        # the look-ahead: NaN passes as "no prediction" (uncounted), inf too (counted), clamp
        ahead = S.new_ahead()
        ahead[0] = (0.5, -12.0, math.inf, math.nan)
        ahead[3] = (10.0, -10.0, 1e300, -math.inf)
        keep = ahead.copy()
        drv.write(np.zeros(4), ahead)
        np.testing.assert_array_equal(ahead, keep)          # the caller's array is not touched
        parser.feed(port.read(port.in_waiting))
        assert parser.next_into(rec) == P.OK and rec[P.CMD_VERSION] == 3 and rec[P.CMD_LEAD] == 1
        got = rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD].reshape(S.AHEAD, S.N_AXES)
        want = S.new_ahead()
        want[0] = (0.5, -10.0, math.nan, math.nan)
        want[3] = (10.0, -10.0, 10.0, math.nan)
        np.testing.assert_array_equal(got, want)
        h = drv.health()
        assert h["cmd_nonfinite"] == 2 + 2 and h["cmd_clamped"] == 1 + 2
        with pytest.raises(ValueError, match=r"shape \(4,\).*float64\[4, 4\]"):
            drv.write(np.zeros(4), np.zeros(4))
        drv.arm()                                           # arm sends no prediction
        parser.feed(port.read(port.in_waiting))
        assert parser.next_into(rec) == P.OK and rec[P.CMD_FLAGS] == P.CMD_ARM
        assert np.all(np.isnan(rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD]))
        assert math.isnan(rec[P.CMD_ROT])                   # ... and rot unknown
    finally:
        drv.close()


def test_write_rot_float_array_none_and_bad_values():
    """write(cmd, ahead, rot): a float or a 1-element array (read in place) goes out as f32;
    None/NaN as NaN (uncounted); +-inf as NaN (cmd_nonfinite); beyond [-1, 1] as NaN
    (cmd_rot_invalid); a wrong type or shape is a ValueError naming it; arm/disarm send NaN."""
    drv, port = loop_driver()
    sent = SentField(port, P.CMD_ROT)
    rec = sent.rec
    c = math.cos(2 * math.pi * 200 / 2000)
    bank_rot = np.array([c])
    try:
        ahead = S.new_ahead()
        drv.write(np.zeros(4), ahead, bank_rot)
        assert sent() == pytest.approx(c, abs=1e-7)
        bank_rot[0] = -0.25                         # the view is read at each write
        drv.write(np.zeros(4), ahead, bank_rot)
        assert sent() == -0.25
        drv.write(np.zeros(4), None, 1.0)           # rot without a look-ahead, as a float
        assert sent() == 1.0
        drv.write(np.zeros(4), None, np.float64(-1.0))
        assert sent() == -1.0
        for r in (None, math.nan, np.array([math.nan])):
            drv.write(np.zeros(4), ahead, r)
            assert math.isnan(sent())
        drv.write(np.zeros(4))                      # write(cmd) still works: rot unknown
        assert math.isnan(sent())
        h = drv.health()
        assert h["cmd_nonfinite"] == 0 and h["cmd_rot_invalid"] == 0
        for r in (math.inf, -math.inf, np.array([math.inf])):
            drv.write(np.zeros(4), ahead, r)
            assert math.isnan(sent())
        for r in (1.0000001, -2.0, np.array([7.0])):
            drv.write(np.zeros(4), ahead, r)
            assert math.isnan(sent())
        h = drv.health()
        assert h["cmd_nonfinite"] == 3 and h["cmd_rot_invalid"] == 3
        with pytest.raises(ValueError, match=r"rot.*shape \(2,\)"):
            drv.write(np.zeros(4), ahead, np.zeros(2))
        with pytest.raises(ValueError, match="rot='fast'"):
            drv.write(np.zeros(4), ahead, "fast")
        assert port.in_waiting == 0                 # nothing went out for the bad calls
        drv.arm()
        assert math.isnan(sent()) and rec[P.CMD_FLAGS] == P.CMD_ARM
        drv.disarm()
        assert math.isnan(sent()) and rec[P.CMD_FLAGS] == P.CMD_DISARM
    finally:
        drv.close()


def test_write_lead_int_or_array_and_bad_values():
    """write(cmd, ahead, rot, lead): an int or a 1-element array (read in place, like bank.lead)
    goes out in the frame's lead byte; anything but an integer 1..252 is a ValueError naming it
    and nothing is sent; arm/disarm send lead 1; the sim board files the rows under it."""
    drv, port = loop_driver()
    sent = SentField(port, P.CMD_LEAD)
    rec = sent.rec
    bank_lead = np.array([37.0])
    try:
        ahead = S.new_ahead()
        ahead[0] = 0.5
        drv.write(np.zeros(4), ahead)
        assert sent() == 1
        drv.write(np.zeros(4), ahead, None, bank_lead)
        assert sent() == 37 and rec[P.CMD_AHEAD] == 0.5
        bank_lead[0] = 1.0                           # the view is read at each write
        drv.write(np.zeros(4), ahead, None, bank_lead)
        assert sent() == 1
        for ok in (2, 252, np.int64(100), 12.0, np.array(5.0)):
            drv.write(np.zeros(4), ahead, lead=ok)
            assert sent() == int(ok)
        drv.write(np.zeros(4), None, lead=9)         # no rows: the lead goes out all the same
        assert sent() == 9
        for bad, word in ((0, "lead=0"), (253, "lead=253"), (-1, "lead=-1"), (2.5, "lead=2.5"),
                          (math.nan, "lead=nan"), (np.array([300.0]), "lead=300"),
                          (np.zeros(2), r"lead\) of shape \(2,\)"), ("far", "lead='far'"),
                          (None, "lead=None")):
            with pytest.raises(ValueError, match=word):
                drv.write(np.zeros(4), ahead, lead=bad)
        assert port.in_waiting == 0                  # nothing went out for the bad calls
        drv.arm()
        assert sent() == 1 and rec[P.CMD_FLAGS] == P.CMD_ARM
        drv.disarm()
        assert sent() == 1 and rec[P.CMD_FLAGS] == P.CMD_DISARM
    finally:
        drv.close()
    plant = FakePlant()
    sample, cmd = S.new_sample(), S.new_command()
    with drivers.open_driver("sim", plant=plant, mode="lockstep", fs=2000.0) as sim:
        assert sim.read(sample, 0.0)
        sim.arm()
        s0 = int(sample[S.SEQ])
        far = np.full((S.AHEAD, S.N_AXES), 0.75)
        sim.write(cmd, far, None, np.array([3.0]))    # rows for s0+3 .. s0+6
        assert sim._wd.cmd_seq == s0 and sim._wd.lead == 3
        assert sim._wd.queued(s0 + 3, 1) == sim._wd.queued(s0 + 6, 1) == 0.75
        assert math.isnan(sim._wd.queued(s0 + 2, 1)) and math.isnan(sim._wd.queued(s0 + 7, 1))


# --- serial over a real pty (in process: the test plays the board) ----------------------------
@pytest.mark.realtime      # a wall-clock bound: never beside another worker
def test_serial_pty_round_trip_and_timeout(tmp_path):
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    link = tmp_path / "board"
    os.symlink(os.ttyname(slave), link)
    sample = S.new_sample()
    rec = np.zeros(P.COMMAND_REC_LEN)
    try:
        with drivers.open_driver("serial", url=str(link)) as drv:
            assert drv.health()["low_latency"] is False        # a pty has no serial driver
            os.write(master, frame(41) + frame(42))
            assert drv.read(sample, 0.1) and sample[S.SEQ] == 41
            assert drv.read(sample, 0.1) and sample[S.SEQ] == 42
            drv.write(np.array([0.1, 0.2, 0.3, 0.4]))
            time.sleep(0.01)
            parser = P.StreamParser("command")
            parser.feed(os.read(master, 4096))
            assert parser.next_into(rec) == P.OK
            assert rec[P.CMD_SEQ] == 42
            np.testing.assert_allclose(rec[P.CMD_CORR:P.CMD_CORR + 4], [0.1, 0.2, 0.3, 0.4], rtol=1e-6)
            t0 = time.monotonic()
            assert not drv.read(sample, 0.02)
            assert 0.015 < time.monotonic() - t0 < 0.1
        with pytest.raises(DriverError, match="cannot open"):
            drivers.open_driver("serial", url=str(tmp_path / "nothing-here"))
    finally:
        os.close(master)
        os.close(slave)


def test_serial_hot_path_keeps_no_allocations(tmp_path):
    """read + write over a pty: after warm-up, 80 further ticks leave no memory held by the
    driver code (tracemalloc, allocations attributed to drivers/*)."""
    import tracemalloc
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    sample, cmd, ahead = S.new_sample(), S.new_command(), S.new_ahead()
    ahead[:2] = 0.25                                # half the rows predicted, half "none"
    rot = np.array([math.cos(2 * math.pi * 200 / 2000)])   # as the daemon's bank.rot view
    lead = np.array([1.0])                                  # ... and bank.lead
    seq = [1]

    def ticks(n=40):
        os.write(master, b"".join(frame(seq[0] + i) for i in range(n)))
        seq[0] += n
        for i in range(n):
            assert drv.read(sample, 0.1)
            if i % 2:                               # with and without the look-ahead and rot
                lead[0] = 37.0 if i % 4 == 1 else 1.0   # the daemon's near / far alternation
                drv.write(cmd, ahead, rot, lead)
            else:
                drv.write(cmd, None)
        os.read(master, 65536)

    try:
        with drivers.open_driver("serial", url=os.ttyname(slave)) as drv:
            ticks()
            tracemalloc.start(4)
            try:
                ticks()
                before = tracemalloc.take_snapshot()
                ticks()
                ticks()
                after = tracemalloc.take_snapshot()
            finally:
                tracemalloc.stop()
            assert sample[S.SEQ] == 160
            ours = [tracemalloc.Filter(True, "*/drivers/*")]
            diff = after.filter_traces(ours).compare_to(before.filter_traces(ours), "lineno")
            growth = sum(d.size_diff for d in diff)
            kept = sum(d.count_diff for d in diff)
            print(f"\n80 ticks: memory held by drivers/ code grew by {growth} B in {kept} objects")
            # a replaced int counter can show up as one 32 B object, and the numba dispatcher
            # of the look-ahead kernels keeps one or two small objects of its own now and then
            # (bounded: none more after 10,000 further calls); anything kept per tick would be
            # >= 80 objects (>= 1280 B)
            assert kept <= 4 and growth <= 256, [str(d) for d in diff if d.size_diff][:5]
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.realtime      # a wall-clock bound: never beside another worker
def test_serial_socket_url_and_exclusive_pty(tmp_path):
    """socket:// goes through pyserial's generic read path; a pty opened twice with exclusive
    access fails with a clear error naming the URL."""
    import socket
    import tty
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    sample, cmd = S.new_sample(), S.new_command()
    rec = np.zeros(P.COMMAND_REC_LEN)
    try:
        with drivers.open_driver("serial", url=f"socket://127.0.0.1:{port}") as drv:
            conn, _ = srv.accept()
            conn.sendall(b"\x00\x01" + frame(1) + frame(2)[:20])
            assert drv.read(sample, 0.5) and sample[S.SEQ] == 1
            t0 = time.monotonic()
            assert not drv.read(sample, 0.02)            # half a frame: a timeout, not a hang
            assert time.monotonic() - t0 < 0.2
            conn.sendall(frame(2)[20:] + frame(3))
            assert drv.read(sample, 0.5) and sample[S.SEQ] == 2
            assert drv.read(sample, 0.5) and sample[S.SEQ] == 3
            drv.write(np.array([0.5, 0.0, 0.0, -0.5]))
            conn.settimeout(1.0)
            parser = P.StreamParser("command")
            parser.feed(conn.recv(4096))
            assert parser.next_into(rec) == P.OK and rec[P.CMD_SEQ] == 3 and rec[P.CMD_CORR] == 0.5
            assert drv.health()["bytes_skipped"] == 2 and drv.health()["frames_bad"] == 0
            conn.close()
    finally:
        srv.close()
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        with drivers.open_driver("serial", url=os.ttyname(slave)):
            with pytest.raises(DriverError, match="cannot open url=.*exclusive"):
                drivers.open_driver("serial", url=os.ttyname(slave))
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.realtime      # a wall-clock bound: never beside another worker
def test_garbage_flood_cannot_outlast_the_timeout():
    """A continuous stream of junk and duplicates: each read still ends by its deadline."""
    import threading
    drv, port = loop_driver()
    sample = S.new_sample()
    stop = threading.Event()

    def flood():                       # loop:// holds 4 kB; keep it full from a thread
        junk = bytes(range(256)) * 4
        while not stop.is_set():
            port.write(junk)

    try:
        port.write(frame(1))
        assert drv.read(sample, 0.5) and sample[S.SEQ] == 1
        th = threading.Thread(target=flood, daemon=True)
        th.start()
        t0 = time.monotonic()
        ok = drv.read(sample, 0.02)
        dt = time.monotonic() - t0
        stop.set()
        port.reset_input_buffer()          # a flood thread stuck on the full 4 kB queue sees stop
        th.join(2)
        assert not ok and dt < 0.2, dt
        assert drv.health()["bytes_skipped"] > 1000
    finally:
        stop.set()
        port.reset_input_buffer()          # else close()'s DISARM can block on the full queue
        drv.close()


def test_late_frame_after_a_timeout_is_out_of_order_not_a_restart():
    drv, port = loop_driver()
    sample = S.new_sample()
    try:
        port.write(frame(100) + frame(102))
        assert drv.read(sample, 0.05) and drv.read(sample, 0.05) and sample[S.SEQ] == 102
        assert not drv.read(sample, 0.005)                 # silence
        port.write(frame(101) + frame(103))                # the held-back one, then on
        assert drv.read(sample, 0.05) and sample[S.SEQ] == 103
        h = drv.health()
        assert h["out_of_order"] == 1 and h["seq_restarts"] == 0 and h["seq_gaps"] == 1
        assert not drv.read(sample, 0.005)
        port.write(frame(1) + frame(2))                    # a restarted board
        assert drv.read(sample, 0.05) and sample[S.SEQ] == 1
        assert drv.health()["seq_restarts"] == 1
    finally:
        drv.close()
