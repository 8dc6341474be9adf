"""Drivers: the registry and config errors, and the sim driver (lockstep and real time, the
watchdog, the predictions for a withheld command, pacing, FIFO overflow, the real plant).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

import drivers
from drivers import protocol as P
from drivers import sample as S
from drivers.base import DriverConfigError, DriverError

from tests._driver_fakes import FakePlant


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


@pytest.mark.realtime      # a wall-clock bound: never beside another worker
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


@pytest.mark.realtime      # a wall-clock bound: never beside another worker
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


@pytest.mark.realtime      # a wall-clock bound: never beside another worker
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
