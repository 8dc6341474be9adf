"""Drivers: registry and config errors, sim (lockstep / real time, watchdog), serial over loop://
and a pty, CAN over python-can's virtual bus; bad frames counted and never used as data."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

import drivers
from drivers import protocol as P
from drivers import sample as S
from drivers.base import DriverConfigError, DriverError
from tests import _fakes


def FakePlant(fs=2000.0):
    """tests._fakes.FakePlant with the PID-off bit of 1x set: the plant's own bit must survive."""
    return _fakes.FakePlant(fs, flags=S.FLAG_PID_OFF_1X)


def frame(seq, sensor0=0.1, age=1e-3):
    s = S.new_sample()
    s[S.SEQ] = seq
    s[S.T] = seq / 2000.0
    s[S.SENSOR:S.SENSOR + 4] = (sensor0, 0.2, 0.3, 0.4)
    s[S.TACH_EDGE_AGE] = age
    b = bytearray(P.SAMPLE_FRAME_LEN)
    P.encode_sample_into(b, s)
    return bytes(b)


# --- registry and config ------------------------------------------------------------------------
def test_registry_and_config_errors_name_the_value():
    with pytest.raises(DriverConfigError, match=r"unknown driver kind 'usb'.*can, serial, sim"):
        drivers.open_driver("usb")
    with pytest.raises(DriverConfigError, match="watchdog_ms=0"):
        drivers.make_driver("sim", watchdog_ms=0, plant=FakePlant())
    with pytest.raises(DriverConfigError, match="url=None"):
        drivers.make_driver("serial")
    with pytest.raises(DriverConfigError, match="interface=None"):
        drivers.make_driver("can", channel="x")
    with pytest.raises(DriverConfigError, match="fs=-5"):
        drivers.make_driver("sim", fs=-5, plant=FakePlant())
    for bad in (-1.0, math.nan, "slow"):
        with pytest.raises(DriverConfigError, match="trip_fade_ms="):
            drivers.make_driver("sim", trip_fade_ms=bad, plant=FakePlant())
    with pytest.raises(DriverConfigError, match=r"'bogus': unknown key of the sim driver; "
                       r"expected one of its keys: fs, rpm, .*watchdog_ms"):
        drivers.make_driver("sim", bogus=1)
    with pytest.raises(DriverConfigError, match="mode='fast'"):
        drivers.make_driver("sim", mode="fast", plant=FakePlant())
    with pytest.raises(DriverConfigError, match=r"rpm=70000: expected 0 \.\. 60000 rpm"):
        drivers.make_driver("sim", rpm=70000, plant=FakePlant())
    d = drivers.make_driver("sim", plant=FakePlant(), mode="lockstep")
    with pytest.raises(DriverError, match="closed"):
        d.read(S.new_sample(), 0.01)


# --- sim ------------------------------------------------------------------------------------------
def test_sim_lockstep_arm_write_and_watchdog():
    plant = FakePlant()
    sample, cmd = S.new_sample(), S.new_command()
    with drivers.open_driver("sim", plant=plant, mode="lockstep", fs=2000.0) as drv:
        assert drv.read(sample, 0.0) and sample[S.SEQ] == 1
        cmd[:] = (0.2, -0.2, 0.1, -0.1)
        drv.write(cmd)                              # not armed: the board outputs zero
        assert drv.read(sample, 0.0) and sample[S.SEQ] == 2
        assert np.all(plant.u_log[-1] == 0.0)
        assert not int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_ARMED
        drv.arm()                                   # arm does not advance the plant
        drv.write(cmd)
        assert drv.read(sample, 0.0) and sample[S.SEQ] == 3
        np.testing.assert_array_equal(plant.u_log[-1], cmd)
        assert int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_ARMED and int(sample[S.FLAGS]) & S.FLAG_PID_OFF_1X
        # stop writing: reads advance with the held correction until the default 50 ms of plant
        # time pass, then the trip (flags at once) fades it out over 20 ms = 40 periods (rot
        # unknown: held)
        assert drv.watchdog_ms == P.WATCHDOG_DEFAULT_S * 1e3 == 50.0
        trip_at = None
        fade = []
        for _ in range(170):
            drv.read(sample, 0.0)
            if int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_TRIPPED:
                if trip_at is None:
                    trip_at = sample[S.T]
                fade.append(plant.u_log[-1].copy())
            assert not (int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_TRIPPED
                        and int(sample[S.FLAGS]) & S.FLAG_WATCHDOG_ARMED)
        assert trip_at is not None
        assert 0.050 < trip_at - 3 / 2000.0 <= 0.050 + 2 / 2000.0
        g = np.array([f[0] / cmd[0] for f in fade])
        np.testing.assert_allclose(g[:40], (40 - np.arange(1, 41)) / 40, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(fade) / cmd, np.outer(g, np.ones(4)), atol=1e-12)
        assert np.all(np.array(fade[39:]) == 0.0) and drv.health()["trip_fades"] == 1
        drv.write(cmd)                              # no auto re-arm
        drv.read(sample, 0.0)
        assert np.all(plant.u_log[-1] == 0.0)
        n = plant.n                                 # latest=True (as ambd reads): one per call
        drv.write(cmd)
        assert drv.read(sample, 0.01, True) and plant.n == n + 1
        assert drv.read(sample, 0.01, True) and plant.n == n + 2
        h = drv.health()
        assert h["seq_gaps"] == 0 and h["frames_bad"] == 0 and h["watchdog_trips"] == 1
        assert h["board_tripped"] and not h["board_armed"]


def test_sim_lockstep_withheld_command_gets_the_prediction():
    """A read with no write in between (the command for that period withheld): the plant steps
    with the look-ahead row for that period, then the hold of the last row past the horizon;
    ahead=None keeps the version-1 hold of corr.  The samples carry the board's report of each
    period: BRIDGED where every axis had a prediction, UNBRIDGED where one was missing."""
    plant = FakePlant()
    sample, cmd, ahead = S.new_sample(), S.new_command(), S.new_ahead()
    with drivers.open_driver("sim", plant=plant, mode="lockstep", fs=2000.0, watchdog_ms=50) as drv:
        assert drv.read(sample, 0.0)
        drv.arm()
        cmd[:] = (0.1, 0.2, 0.3, 0.4)
        for j in range(S.AHEAD):
            ahead[j] = (1.0 + j, -1.0 - j, 0.5 * j, 2.0)
        ahead[1, 3] = math.nan                     # no prediction there: falls back to row 0
        drv.write(cmd, ahead)
        assert drv.read(sample, 0.0)
        np.testing.assert_array_equal(plant.u_log[-1], cmd)          # the answered period
        assert int(sample[S.FLAGS]) & (S.FLAG_BRIDGED | S.FLAG_UNBRIDGED) == 0      # fresh
        reported = []
        for k in range(6):                         # withheld: 6 reads, no write
            assert drv.read(sample, 0.0)
            want = ahead[min(k, S.AHEAD - 1)].copy()
            if k >= 1:
                want[3] = 2.0
            np.testing.assert_allclose(plant.u_log[-1], want, rtol=0, atol=2.5e-4)
            reported.append(int(sample[S.FLAGS]) & (S.FLAG_BRIDGED | S.FLAG_UNBRIDGED))
        b, u = S.FLAG_BRIDGED, S.FLAG_UNBRIDGED
        assert reported == [b, u, b, b, u, u]       # row 1 lacks 2y: that period is unbridged
        h = drv.health()
        assert h["lookahead_used"] == 3 and h["lookahead_exhausted"] == 3 and h["late_periods"] == 6
        drv.write(cmd)                             # ahead=None: the old hold
        assert drv.read(sample, 0.0)
        np.testing.assert_array_equal(plant.u_log[-1], cmd)
        assert drv.read(sample, 0.0)
        np.testing.assert_array_equal(plant.u_log[-1], cmd)
        assert drv.health()["lookahead_used"] == 3


def test_sim_realtime_late_reader_steps_on_the_predictions():
    """Real time: the reader oversleeps several periods after a write; the plant did not wait,
    the periods it stepped meanwhile got the look-ahead rows, not the held corr, and the reader
    then finds every one of those samples, in order."""
    plant = FakePlant()
    sample, cmd, ahead = S.new_sample(), S.new_command(), S.new_ahead()
    block = S.new_block(256)
    drv = drivers.open_driver("sim", plant=plant, fs=2000.0, mode="realtime", watchdog_ms=60)
    try:
        assert drv.read_block(block, 0.05) >= 1     # what the board queued since it opened
        drv.arm()
        cmd[:] = (0.1, 0.1, 0.1, 0.1)
        for j in range(S.AHEAD):
            ahead[j] = 1.0 + j
        assert drv.read(sample, 0.05)               # the next one, at its instant
        seq = int(sample[S.SEQ])
        n_before = len(plant.u_log)
        h0 = drv.health()            # the periods between arm and this write were unbridged
        drv.write(cmd, ahead)
        time.sleep(0.004)                          # ~8 periods late
        n = drv.read_block(block, 0.05)
        assert n >= 1 + S.AHEAD, n
        np.testing.assert_array_equal(block[:n, S.SEQ], np.arange(seq + 1, seq + 1 + n))
        steps = plant.u_log[seq:]                   # u_log[k]: the output over period k
        # the answered period got cmd -- or, had the write come after that period ended (a
        # loaded host), the ARM's zero; either way the next ones got the look-ahead rows
        assert np.array_equal(steps[0], cmd) or not np.any(steps[0]), steps[0]
        for k, u in enumerate(steps[1:1 + S.AHEAD]):
            np.testing.assert_array_equal(u, ahead[k])
        h = drv.health()
        assert h["seq_gaps"] == 0 and h["fifo_overflow"] == 0
        assert h["lookahead_used"] - h0["lookahead_used"] == S.AHEAD
    finally:
        drv.close()


def test_sim_real_plant_one_withheld_command_predicted_vs_held():
    """The real plant with 0.96 V 200 Hz corrections on bearing 1 (the converged canceller's
    size at 12,000 rpm; on a balanced rotor, so that only the correction's error moves it):
    a withheld command kicks sensor 1x when the board holds corr, and not measurably when it
    applies the command's prediction for that period."""

    def u(m):
        ph = 2 * math.pi * 200 * m / 2000.0
        return 0.96 * math.sin(ph), 0.96 * math.cos(ph)

    def run(withhold, predict):
        sample, cmd, ahead = S.new_sample(), S.new_command(), S.new_ahead()
        x = []
        with drivers.open_driver("sim", mode="lockstep", fs=2000.0, rpm=12000.0, seed=3,
                                 imbalance="none", noise=False, watchdog_ms=50) as drv:
            drv.read(sample, 0.0)
            drv.arm()
            for k in range(300):
                seq = int(sample[S.SEQ])
                if seq not in withhold:
                    cmd[0], cmd[1] = u(seq)
                    ahead[:, 2:] = 0.0             # bearing 2: 0 V predicted (as the bank does)
                    for j in range(S.AHEAD):
                        ahead[j, 0], ahead[j, 1] = u(seq + 1 + j)
                    drv.write(cmd, ahead if predict else None)
                assert drv.read(sample, 0.0)
                x.append(sample[S.SENSOR])
            h = drv.health()
        return np.array(x), h

    ref, _ = run(set(), True)
    kicks = {}
    for miss in (1, 2):
        gone = set(range(200, 200 + miss))
        held, h_held = run(gone, False)
        pred, h = run(gone, True)
        assert h["lookahead_used"] == miss and h_held["lookahead_used"] == 0
        kicks[miss] = (np.abs(held - ref).max(), np.abs(pred - ref).max())
        print(f"\n{miss} withheld command(s): sensor 1x kick {kicks[miss][0]:.4f} V with the "
              f"hold, {kicks[miss][1]:.2e} V with the prediction")
    for miss, (k_held, k_pred) in kicks.items():
        assert k_held > 0.1                        # holding a 0.96 V sinusoid is a real step
        assert k_pred < 1e-3 * k_held              # the prediction removes it
    assert kicks[2][0] > 1.5 * kicks[1][0]


def test_sim_real_plant_pc_silent_for_good_fade_vs_cut():
    """The real plant, 0.96 V 200 Hz corrections on bearing 1 of a balanced rotor (as above; by
    linearity the deviation from the run where the PC keeps sending is what the sensor shows
    when a converged canceller's PC goes silent on an imbalanced rotor): the PC stops for good
    at sample 200.  The old board (4 predictions, hold ahead[3] until the 5 ms trip, then cut
    to 0 V) against this one (4 predictions, the 1x continuation with rot, faded out over
    20 ms at the trip): the largest sensor deviation with the fade stays under the 0.8 V guard
    and is well below the cut's."""
    fs, f = 2000.0, 200.0
    rot = np.array([math.cos(2 * math.pi * f / fs)])

    def u(m):
        ph = 2 * math.pi * f * m / fs
        return 0.96 * math.sin(ph), 0.96 * math.cos(ph)

    def run(silent_from, fade_ms, with_rot):
        sample, cmd, ahead = S.new_sample(), S.new_command(), S.new_ahead()
        x = []
        with drivers.open_driver("sim", mode="lockstep", fs=fs, rpm=12000.0, seed=3,
                                 imbalance="none", noise=False, watchdog_ms=5.0,
                                 trip_fade_ms=fade_ms) as drv:
            drv.read(sample, 0.0)
            drv.arm()
            for k in range(600):
                seq = int(sample[S.SEQ])
                if seq < silent_from:
                    cmd[0], cmd[1] = u(seq)
                    for j in range(S.AHEAD):
                        ahead[j, 0], ahead[j, 1] = u(seq + 1 + j)
                    drv.write(cmd, ahead, rot if with_rot else None)
                assert drv.read(sample, 0.0)
                x.append(sample[S.SENSOR:S.SENSOR + 4].copy())
            h = drv.health()
        return np.array(x), h

    ref, _ = run(10**9, 20.0, True)             # the PC never stops
    runout = np.abs(ref[300:, :2]).max()        # what the correction holds off (its response)
    cut, h_cut = run(200, 0.0, False)
    fade, h_fade = run(200, 20.0, True)
    dev_cut = np.abs(cut - ref)[:, :2].max()
    dev_fade = np.abs(fade - ref)[:, :2].max()
    print(f"\nPC silent for good: sensor deviation {dev_cut:.3f} V with hold + cut, {dev_fade:.3f} V "
          f"with the rot continuation + 20 ms fade (the correction's own response: {runout:.3f} V; "
          f"ratio {dev_cut / dev_fade:.2f})")
    assert h_cut["watchdog_trips"] == 1 and h_cut["trip_fades"] == 0 and h_cut["extrapolated"] == 0
    assert h_fade["watchdog_trips"] == 1 and h_fade["trip_fades"] == 1 and h_fade["extrapolated"] > 0
    assert h_cut["lookahead_exhausted"] == h_fade["lookahead_exhausted"] > 0
    # both end with the correction gone: the deviation settles to the correction's response
    assert np.abs(np.abs(fade - ref)[-100:, :2].max() - runout) < 0.25 * runout
    assert dev_fade < 0.8                       # under the displacement guard
    assert dev_cut >= 2.0 * dev_fade            # the cut's kick, the fade's none


def test_sim_realtime_paces_and_keeps_every_sample_for_a_late_reader():
    """Samples come at their due instants t0 + k/fs: never faster than the board makes them;
    a late reader finds every sample it missed waiting in the board's FIFO, in order, at once
    (nothing skipped, no gap counted), then the stream is paced again."""
    sample = S.new_sample()
    block = S.new_block(256)
    period = 1 / 2000.0
    drv = drivers.open_driver("sim", plant=FakePlant(), fs=2000.0, mode="realtime")
    try:
        def paced(n):
            t0 = time.monotonic()
            seqs = []
            for _ in range(n):
                assert drv.read(sample, 0.05)
                seqs.append(int(sample[S.SEQ]))
            return seqs, time.monotonic() - t0
        drv.read_block(block, 0.05)                 # what was queued since open
        seqs, dt = paced(40)
        assert np.all(np.diff(seqs) == 1)
        assert dt >= 39 * period * 0.9, dt          # paced, not instant
        time.sleep(0.010)                           # a late reader: ~20 periods
        t0 = time.monotonic()
        n = drv.read_block(block, 0.05)
        took = time.monotonic() - t0
        assert n >= 18, n
        assert took < 0.5 * (n - 1) * period, took     # there at once: paced would take (n-1)/fs
        np.testing.assert_array_equal(block[:n, S.SEQ], np.arange(seqs[-1] + 1, seqs[-1] + 1 + n))
        last = int(block[n - 1, S.SEQ])
        seqs, dt = paced(10)                        # then paced again
        assert seqs[0] == last + 1 and np.all(np.diff(seqs) == 1)
        assert dt >= 9 * period * 0.9
        h = drv.health()
        assert h["seq_gaps"] == 0 and h["fifo_overflow"] == 0
    finally:
        drv.close()


def test_sim_realtime_fifo_overflow_is_loss_of_the_oldest():
    """A reader away for longer than the FIFO holds loses the oldest samples: the newest
    ``fifo_s`` of them are kept, contiguous up to now, and the sequence shows the gap."""
    block = S.new_block(256)
    drv = drivers.open_driver("sim", plant=FakePlant(), fs=2000.0, mode="realtime", fifo_s=0.01)
    try:
        sample = S.new_sample()
        assert drv.read(sample, 0.05)
        last = int(sample[S.SEQ])
        while (k := drv.read_block(block, 0.0)):
            last = int(block[k - 1, S.SEQ])
        time.sleep(0.05)                            # 100 periods; the FIFO holds 64
        n = drv.read_block(block, 0.05)
        assert n >= 64
        seqs = block[:n, S.SEQ]
        assert np.all(np.diff(seqs) >= 1) and seqs[0] > last + 1
        h = drv.health()
        assert h["fifo_overflow"] > 0
        assert h["seq_gaps"] == (seqs[-1] - last) - n      # exactly the numbers never read
    finally:
        drv.close()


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


# --- CAN over python-can's virtual bus --------------------------------------------------------
def test_can_virtual_round_trip_and_bad_frames():
    import can
    ch = f"amb-test-{os.getpid()}"
    board = can.Bus(interface="virtual", channel=ch)
    sample = S.new_sample()
    rec = np.zeros(P.COMMAND_REC_LEN)

    def send(seq, sensor0=0.1, mutate=None, dlen=P.CAN_SAMPLE_DLEN, arb=0x101):
        s = S.new_sample()
        s[S.SEQ] = seq
        s[S.SENSOR] = sensor0
        data = bytearray(P.CAN_SAMPLE_DLEN)
        P.encode_sample_into(data, s, sync=False)
        if mutate:
            mutate(data)
        board.send(can.Message(arbitration_id=arb, is_extended_id=False, is_fd=True, data=data[:dlen]))

    try:
        with drivers.open_driver("can", interface="virtual", channel=ch) as drv:
            send(1)
            send(2, mutate=lambda d: d.__setitem__(30, d[30] ^ 1))   # CRC
            send(3, dlen=48)                                         # wrong length
            send(4, sensor0=math.inf)                                # value
            send(5, arb=0x123)                                       # someone else's frame
            send(6)
            send(6)                                                  # duplicate
            got = []
            while drv.read(sample, 0.02):
                got.append(int(sample[S.SEQ]))
                assert np.isfinite(sample[S.SENSOR])
            assert got == [1, 6]
            h = drv.health()
            assert h["bad_crc"] == 1 and h["bad_length"] == 1 and h["bad_value"] == 1
            assert h["duplicates"] == 1 and h["frames_bad"] == 3 and h["seq_gaps"] == 4
            drv.arm()
            ahead = S.new_ahead()
            ahead[0] = (0.75, -0.75, 0.0, 0.25)
            drv.write(np.array([1.0, -1.0, 0.5, -0.5]), ahead)
            msgs = [board.recv(0.1) for _ in range(2)]
            assert all(m is not None and m.arbitration_id == 0x100 and m.is_fd for m in msgs)
            assert all(len(m.data) == P.CAN_COMMAND_DLEN for m in msgs)
            assert P.decode_command_can(msgs[0].data, rec) == P.OK and rec[P.CMD_FLAGS] == P.CMD_ARM
            assert np.all(np.isnan(rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD]))
            assert P.decode_command_can(msgs[1].data, rec) == P.OK and rec[P.CMD_SEQ] == 6
            np.testing.assert_array_equal(rec[P.CMD_CORR:P.CMD_CORR + 4], [1.0, -1.0, 0.5, -0.5])
            np.testing.assert_array_equal(rec[P.CMD_AHEAD:P.CMD_AHEAD + P.N_AHEAD], ahead.reshape(-1))
        m = board.recv(0.1)                          # close() sends a DISARM
        assert m is not None and P.decode_command_can(m.data, rec) == P.OK
        assert rec[P.CMD_FLAGS] == P.CMD_DISARM
    finally:
        board.shutdown()


def test_sim_with_the_real_plant_lockstep_correction_reaches_it():
    runs = []
    for corr in (0.0, 0.5):
        sample, cmd = S.new_sample(), S.new_command()
        with drivers.open_driver("sim", mode="lockstep", fs=2000.0, rpm=12000.0, seed=3) as drv:
            drv.read(sample, 0.0)
            drv.arm()
            x = []
            for k in range(400):
                cmd[0] = corr if k >= 200 else 0.0
                drv.write(cmd)
                assert drv.read(sample, 0.0)
                assert sample[S.SEQ] == k + 2 and sample[S.T] == pytest.approx((k + 2) / 2000.0)
                x.append(sample[S.SENSOR])
            assert np.isfinite(x).all() and drv.health()["seq_gaps"] == 0
        runs.append(np.array(x))
    d = np.abs(runs[1] - runs[0])
    assert d[:200].max() == 0.0            # same seed, same plant until the correction starts
    assert d[200:].max() > 1e-3            # then the 1x sensor moves: the correction reached the rig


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


def test_can_udp_multicast_stray_datagram_is_counted_not_fatal():
    pytest.importorskip("msgpack")
    import can
    import socket
    port = 44900 + os.getpid() % 90
    group = "239.74.163.2"
    board = can.Bus(interface="udp_multicast", channel=group, port=port)
    sample = S.new_sample()
    try:
        with drivers.open_driver("can", interface="udp_multicast", channel=group, port=port) as drv:
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            tx.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            tx.sendto(b"\xc1 not msgpack at all", (group, port))
            tx.close()
            s = S.new_sample()
            s[S.SEQ] = 9
            data = bytearray(P.CAN_SAMPLE_DLEN)
            P.encode_sample_into(data, s, sync=False)
            time.sleep(0.01)
            board.send(can.Message(arbitration_id=0x101, is_extended_id=False, is_fd=True, data=data))
            assert drv.read(sample, 1.0) and sample[S.SEQ] == 9
            assert drv.health()["rx_errors"] >= 1
    finally:
        board.shutdown()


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
