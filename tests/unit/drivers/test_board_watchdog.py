"""The board watchdog (drivers.protocol.BoardWatchdog): arm, feed, trip, re-arm; the look-ahead
rule for missed commands; the continuation past the horizon and the trip fade."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers import protocol as P
from drivers import sample as S

from tests._wire_cases import ROT_200HZ, armed_wd, corr, fed_wd, sinus


def test_watchdog_arm_feed_trip_rearm():
    wd = P.BoardWatchdog(fade_s=0.0)                     # the immediate cut (no trip fade)
    wd.command(1.0, 2.0, 3.0, 4.0, 0, 0, now=0.0)
    assert wd.out == [0.0] * 4 and not wd.armed          # not armed: outputs stay zero
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 2000, now=0.0)
    assert wd.armed and wd.timeout_s == pytest.approx(0.002)
    wd.command(1.0, 2.0, 3.0, 4.0, 0, 0, now=0.001)
    assert wd.out == [1.0, 2.0, 3.0, 4.0]
    assert not wd.check(0.0029)
    assert wd.check(0.0031) and wd.tripped and wd.out == [0.0] * 4
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.004)       # no auto re-arm
    assert wd.out == [0.0] * 4 and wd.flags() == S.FLAG_WATCHDOG_TRIPPED
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 0, now=0.005)
    assert wd.flags() == S.FLAG_WATCHDOG_ARMED and wd.timeout_s == P.WATCHDOG_DEFAULT_S


def true_corr(m):
    """A 200 Hz sinusoidal correction per axis at 2 kHz, for the period starting at sample m."""
    return np.array([0.96 * math.sin(2 * math.pi * 200 * m / 2000 + ph) for ph in (0, 1, 2, 3)])


def test_lookahead_1_to_4_missed_commands_apply_the_predictions_then_hold_the_last_row():
    """A stream of commands each predicting the true next 4 corrections; the commands after
    sample 20 are withheld for `miss` periods: the board applies exactly the true corrections
    for 1..4 misses (to the 0.5 mV step) and holds the 4th prediction beyond."""
    for miss in range(1, 9):
        wd = armed_wd(timeout_us=60000)
        applied, want = [], []
        for n in range(1, 40):
            t = n / 2000.0
            assert not wd.check(t)
            if not (20 < n <= 20 + miss):          # the PC's answer to sample n arrives in time
                ahead = np.array([true_corr(n + 1 + j) for j in range(S.AHEAD)])
                c = true_corr(n)
                wd.command(*c, 0, 0, now=t, seq=n, ahead=ahead)
            applied.append(list(wd.output_for(n)))
            if 20 < n <= 20 + miss:
                want.append(true_corr(min(n, 20 + S.AHEAD)) if n - 20 > S.AHEAD else true_corr(n))
            else:
                want.append(true_corr(n))
        applied, want = np.array(applied), np.array(want)
        err = np.abs(applied - want).max()
        assert err <= 0.00025 + 1e-9, (miss, err)
        # and with the version-1 behaviour (no look-ahead) the same misses would hold corr(20)
        held = np.abs(true_corr(21) - true_corr(20)).max()
        assert held > 0.2                        # what the look-ahead avoids
        assert wd.lookahead_used == min(miss, S.AHEAD)
        assert wd.lookahead_exhausted == max(0, miss - S.AHEAD)
        assert wd.late_periods == miss


def test_lookahead_no_prediction_rows_continue_per_axis():
    """An element without a prediction (NaN) and nothing queued for it: that axis continues
    from the last two values it applied (rot unknown here: it holds the last one), the others
    take their rows.  v2 fell back to the newest earlier row, else corr, which with rot unknown
    is the same value; what changed is the count: a period with any axis on the continuation
    is unbridged (v2 counted it as "look-ahead used")."""
    wd = armed_wd()
    corr = (1.0, 2.0, 3.0, 4.0)
    a = np.array([[1.1, np.nan, 3.1, 4.1],
                  [np.nan, np.nan, 3.2, 4.2],
                  [np.nan, np.nan, 3.3, np.nan],
                  [1.4, np.nan, np.nan, np.nan]])
    wd.command(*corr, 0, 0, now=0.001, seq=100, ahead=a)
    assert wd.output_for(100) == [1.0, 2.0, 3.0, 4.0] and wd.flags() == S.FLAG_WATCHDOG_ARMED
    assert wd.output_for(101) == [1.1, 2.0, 3.1, 4.1]
    assert wd.flags() == S.FLAG_WATCHDOG_ARMED | S.FLAG_UNBRIDGED          # 1y continued
    assert wd.output_for(102) == [1.1, 2.0, 3.2, 4.2]       # 1x: held (row 1 has none)
    assert wd.output_for(103) == [1.1, 2.0, 3.3, 4.2]
    assert wd.output_for(104) == [1.4, 2.0, 3.3, 4.2]
    assert wd.output_for(109) == [1.4, 2.0, 3.3, 4.2]       # 105..109 stepped: held
    assert (wd.periods_fresh, wd.periods_bridged, wd.periods_unbridged) == (1, 0, 9)
    assert wd.late_periods == 9 and wd.extrapolated == 0    # rot unknown: held, not continued
    assert wd.output_for(99) == [1.0, 2.0, 3.0, 4.0]        # the command is ahead of the board
    # all none (a version-1 command, or ahead=None): nothing new queued, corr continues (held)
    wd.command(*corr, 0, 0, now=0.002, seq=110)
    assert wd.output_for(110) == [1.0, 2.0, 3.0, 4.0]       # 100..109 again: the command is ahead
    for n in (111, 115, 130):
        assert wd.output_for(n) == [1.0, 2.0, 3.0, 4.0]
        assert wd.flags() == S.FLAG_WATCHDOG_ARMED | S.FLAG_UNBRIDGED
    assert wd.periods_fresh == 1 + 1 + 11 and wd.periods_unbridged == 9 + 20
    # seq wraps at 2**32: the board's count n keeps going, the queue's keys wrap with seq
    wd.output_for(2**32 - 2)                                 # a jump: restarts there
    wd.command(*corr, 0, 0, now=0.003, seq=2**32 - 1, ahead=a)
    assert wd.output_for(2**32 - 1) == [1.0, 2.0, 3.0, 4.0]
    assert wd.output_for(2**32) == [1.1, 2.0, 3.1, 4.1]
    assert wd.output_for(2**32 + 1) == [1.1, 2.0, 3.2, 4.2]
    assert wd.queued(2**32 + 3, 0) == 1.4 and wd.queued(3, 0) == 1.4


def test_lookahead_from_a_decoded_record_equals_the_direct_call():
    a = S.new_ahead()
    a[0] = (0.5, -0.5, 0.25, -0.25)
    a[2, 1] = 1.5
    b = bytearray(P.COMMAND_FRAME_LEN)
    P.encode_command_into(b, 9, 1.0, -1.0, 0.0, 0.0, P.CMD_ARM, 0, ahead=a)
    rec = np.zeros(P.COMMAND_REC_LEN)
    assert P.decode_command_frame(b, rec) == P.OK
    w1, w2 = P.BoardWatchdog(), P.BoardWatchdog()
    w1.command_rec(rec, 0.0)
    w2.command(1.0, -1.0, 0.0, 0.0, P.CMD_ARM, 0, 0.0, 9, a)
    for n in range(8, 16):
        assert w1.output_for(n) == w2.output_for(n)
    assert w1.output_for(12) == [0.5, 1.5, 0.25, -0.25]
    # a v1 record: no look-ahead
    v1 = bytearray(P.COMMAND_V1_FRAME_LEN)
    P.encode_command_into(v1, 20, 2.0, 0, 0, 0, version=1)
    assert P.decode_command_frame(v1, rec) == P.OK
    w1.command_rec(rec, 0.001)
    assert w1.output_for(23) == [2.0, 0.0, 0.0, 0.0]


def test_lookahead_does_not_change_the_watchdog():
    """Predictions never keep the outputs alive: the trip comes at the timeout as before, the
    outputs are zero while disarmed/tripped (here without the trip fade), and a command before
    ARM is ignored."""
    a = np.full((S.AHEAD, S.N_AXES), 0.7)
    wd = P.BoardWatchdog(fade_s=0.0)
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.0, seq=1, ahead=a)
    assert wd.output_for(2) == [0.0] * 4 and not wd.armed
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 2000, now=0.0, seq=1)
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.0005, seq=1, ahead=a)
    out = []
    for n in range(1, 12):
        t = n * 0.0005
        wd.check(t)
        out.append(wd.output_for(n)[0])
    # periods 2..4 on the predictions; the trip at the first check past 0.0005 + 2 ms (n = 6)
    assert out[:5] == [1.0, 0.7, 0.7, 0.7, 0.7] and out[5:] == [0.0] * 6
    assert wd.tripped and wd.trips == 1 and wd.trip_time == pytest.approx(0.003)
    wd.command(1.0, 1.0, 1.0, 1.0, 0, 0, now=0.004, seq=8, ahead=a)   # no auto re-arm
    assert wd.output_for(9) == [0.0] * 4
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_DISARM, 0, now=0.005, seq=9, ahead=a)
    assert wd.output_for(10) == [0.0] * 4 and wd.flags() == 0


def test_past_the_horizon_the_board_continues_the_sinusoid_with_rot():
    """6 (and 40) late periods with rot = cos(2 pi 200/2000): the board applies exactly the
    sinusoid the canceller would have sent (cos/sin closed form), not a held ahead[3]."""
    s = 20
    wd = fed_wd(s, ROT_200HZ)
    got = np.array([list(wd.output_for(n)) for n in range(s, s + 41)])
    want = np.array([sinus(n) for n in range(s, s + 41)])
    err = np.abs(got - want).max()
    print(f"\ncontinuation with rot over 40 late periods: max error {err:.2e} V "
          f"(holding ahead[3] would be off by {np.abs(want[5:] - want[4]).max():.3f} V)")
    assert err < 1e-9
    assert np.abs(want[5:7] - want[4]).max() > 0.3             # what the hold was
    assert wd.lookahead_used == 4 and wd.lookahead_exhausted == 36 and wd.extrapolated == 36
    assert wd.late_periods == 40
    # the same through the wire: quantised look-ahead (0.5 mV) and float32 rot
    b = bytearray(P.COMMAND_FRAME_LEN)
    ahead = np.array([sinus(s + 1 + j) for j in range(S.AHEAD)])
    P.encode_command_into(b, s, *sinus(s), ahead=ahead, rot=ROT_200HZ)
    rec = np.zeros(P.COMMAND_REC_LEN)
    assert P.decode_command_frame(b, rec) == P.OK
    w2 = P.BoardWatchdog()
    w2.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 60000, now=0.0, seq=0)
    w2.command_rec(rec, s / 2000.0)
    got2 = np.array([list(w2.output_for(n)) for n in range(s, s + 11)])
    err2 = np.abs(got2 - want[:11]).max()
    print(f"... through the wire (0.5 mV rows, f32 rot), 10 late periods: max error {err2:.2e} V")
    assert err2 < 3e-3


def test_past_the_horizon_with_rot_unknown_the_board_holds_the_last_value():
    s = 20
    wd = fed_wd(s, math.nan)
    got = np.array([list(wd.output_for(n)) for n in range(s + 1, s + 11)])
    np.testing.assert_array_equal(got[:4], [sinus(s + d) for d in range(1, 5)])
    np.testing.assert_array_equal(got[4:], np.tile(sinus(s + 4), (6, 1)))
    assert wd.extrapolated == 0 and wd.lookahead_exhausted == 6
    # a command out of [-1, 1] handed to the board directly is taken as unknown too
    w2 = fed_wd(s, 1.5)
    assert math.isnan(w2.rot)


def test_continuation_is_clamped_to_ten_volts():
    """rot = 1 continues a slope linearly; the board clamps each value to +-10 V."""
    wd = P.BoardWatchdog()
    wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 60000, now=0.0, seq=0)
    a = np.array([[1.0, -1.0, 0, 0], [2.0, -2.0, 0, 0], [3.0, -3.0, 0, 0], [4.0, -4.0, 0, 0]])
    wd.command(0.0, 0.0, 0.0, 0.0, 0, 0, now=0.0, seq=0, ahead=a, rot=1.0)
    got = [list(wd.output_for(n)[:2]) for n in range(1, 15)]
    assert [g[0] for g in got] == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 10, 10, 10, 10]
    assert [g[1] for g in got] == [-1, -2, -3, -4, -5, -6, -7, -8, -9, -10, -10, -10, -10, -10]


def test_trip_fades_to_zero_along_the_continuation_then_stays_zero():
    """Timeout 5 ms, fade 20 ms at 2 kHz: the flags change at the trip, the outputs follow the
    continued sinusoid times (N - k)/N for k = 1..N (N = 40), then exactly zero; a command
    without ARM changes nothing."""
    s, fs = 20, 2000.0
    t_cmd = s / fs + 1e-4
    wd = fed_wd(s, ROT_200HZ, fade_s=0.02, timeout_us=5000, fs=fs, now=t_cmd)
    assert wd.fade_n == 40
    out, flags, trip_n = [], [], None
    for n in range(s + 1, s + 80):
        if wd.check(n / fs):
            trip_n = n
        if n == s + 30:                         # a late command without ARM: ignored
            wd.command(5.0, 5.0, 5.0, 5.0, 0, 0, now=n / fs, seq=n, ahead=np.zeros((4, 4)), rot=0.0)
        out.append(list(wd.output_for(n)))
        flags.append(wd.flags())
    out = np.array(out)
    assert trip_n == s + 11                     # the first check more than 5 ms after t_cmd
    i = trip_n - (s + 1)
    arm, trip = S.FLAG_WATCHDOG_ARMED, S.FLAG_WATCHDOG_TRIPPED
    assert flags[:4] == [arm | S.FLAG_BRIDGED] * 4                 # the command's four rows
    assert flags[4:i] == [arm | S.FLAG_UNBRIDGED] * (i - 4)        # the continuation
    assert flags[i:i + 40] == [trip | S.FLAG_UNBRIDGED] * 40       # at once; the fade periods
    assert flags[i + 40:] == [trip] * (len(flags) - i - 40)        # zero by rule: neither bit
    gain = np.ones(len(out))
    k = np.arange(1, 41)
    gain[i:i + 40] = (40 - k) / 40
    gain[i + 40:] = 0.0
    want = np.array([sinus(n) for n in range(s + 1, s + 80)]) * gain[:, None]
    err = np.abs(out - want).max()
    print(f"\ntrip fade: {wd.fade_n} periods along the continuation, max error {err:.2e} V; "
          f"first faded period {np.abs(out[i]).max():.3f} V, last non-zero {np.abs(out[i + 38]).max():.4f} V")
    assert err < 1e-9
    assert np.all(out[i + 39:] == 0.0)          # period N of the fade and after: exactly zero
    assert np.abs(out[i + 38]).max() > 0.0
    assert wd.trips == 1 and wd.trip_fades == 1 and not wd.fading
    assert wd.output_for(s + 200) == [0.0] * 4


def test_arm_ends_the_fade_and_disarm_zeroes_at_once():
    s, fs = 20, 2000.0
    for how in ("arm", "disarm"):
        wd = fed_wd(s, ROT_200HZ, timeout_us=1000, now=s / fs + 1e-4)
        n = s + 1
        while not wd.check(n / fs):
            wd.output_for(n)
            n += 1
        for _ in range(5):                      # 5 periods into the fade
            wd.output_for(n)
            n += 1
        assert wd.fading and np.abs(wd.out).max() > 0.1 and wd.tripped
        faded = np.abs(wd.out).max()            # the level the fade has reached
        if how == "arm":                        # Driver.arm(): zero corr, no look-ahead
            wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 5000, now=n / fs, seq=n)
            assert wd.out == [0.0] * 4 and wd.armed and not wd.tripped and not wd.fading
            assert wd.output_for(n) == [0.0] * 4          # its own period: its corr
            # the next, with no command for it: the continuation, going on from the level the
            # fade had reached (docs/protocol.md: re-armed mid-fade), not the unfaded correction
            lvl = np.abs(wd.output_for(n + 1)).max()
            assert 0.0 < lvl <= faded * (1 + 1e-9), (lvl, faded)
            wd.command(0.3, 0.2, 0.1, 0.0, 0, 0, now=(n + 1) / fs, seq=n + 1)
            assert wd.output_for(n + 1) == [0.3, 0.2, 0.1, 0.0]   # armed again: corr applies
        else:
            wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_DISARM, 0, now=n / fs, seq=n)
            assert wd.out == [0.0] * 4 and not wd.fading and wd.flags() == 0
            assert wd.output_for(n) == [0.0] * 4


def test_fade_zero_is_the_old_immediate_cut_and_bad_arguments_are_errors():
    wd = fed_wd(20, ROT_200HZ, fade_s=0.0, timeout_us=1000, now=0.0101)
    n = 21
    while not wd.check(n / 2000.0):
        wd.output_for(n)
        n += 1
    assert wd.out == [0.0] * 4 and wd.output_for(n) == [0.0] * 4 and wd.trip_fades == 0
    for kw, word in ((dict(fade_s=-0.01), "fade"), (dict(fade_s=math.nan), "fade"),
                     (dict(fs=0.0), "fs"), (dict(fs=math.inf), "fs")):
        with pytest.raises(ValueError, match=word):
            P.BoardWatchdog(**kw)
    assert P.BoardWatchdog(fade_s=0.02, fs=10000.0).fade_n == 200
