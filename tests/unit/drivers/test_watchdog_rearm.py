"""A board re-armed during its trip fade (issue 10: a PC stall of about the watchdog's length).

The PC stalls, the board bridges on its predictions and the continuation, trips at the 50 ms
watchdog and fades the correction out over 20 ms; the stall ends mid-fade and the PC re-arms.
Its first command answers a sample from before the re-arm (it worked through a backlog, and
the wire is slow), so its rows do not reach the next periods and the board continues alone.
That continuation must go on from the level the fade reached -- the board continued from the
unfaded history, stepping the rotor back up to the full correction for the periods until the
PC's rows landed (over CAN after a 50 ms stall: 36 % -> 100 % for 3 ms, a kick past the 145 µm
displacement guard).  Checked on the Python model and the firmware core alike.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers import protocol as P
from hil_sim import cboard as C

FS = 2000.0
F_ROT = 200.0                  # 12,000 rpm: 10 samples per turn
ROT = math.cos(2 * math.pi * F_ROT / FS)
AMP = np.array([0.96, 0.6, 0.3, 0.2])
PH = np.array([0.0, 1.0, 2.0, 3.0])


def _corr(n: int, gain: float = 1.0) -> list:
    return list(gain * AMP * np.cos(2 * math.pi * F_ROT * n / FS + PH))


def _boards():
    out = [P.BoardWatchdog(0.05, 0.02, FS)]
    try:
        out.append(C.CWatchdog(0.05, 0.02, FS))
    except C.CBoardError as exc:      # no C compiler here: the model alone, said so
        pytest.fail(f"the firmware core did not build: {exc}")
    return out


@pytest.mark.parametrize("fade_done", [5, 26, 39])
def test_rearm_mid_fade_continues_from_the_faded_level_not_the_full_correction(fade_done):
    for wd in _boards():
        t = 0.0
        n = 0
        wd.command(*_corr(0), P.CMD_ARM, 0, t, seq=0, rot=ROT, lead=1)
        for n in range(1, 200):                 # each period's command in time: fresh
            t = n / FS
            wd.command(*_corr(n), 0, 0, t, seq=n, rot=ROT, lead=1)
            wd.check(t)
            wd.output_for(n)
        assert np.abs(np.array(wd.out) - _corr(n)).max() < 1e-3
        # the PC stops: continuation, trip at 50 ms, the fade runs `fade_done` periods
        tripped_at = None
        while True:
            n += 1
            t = n / FS
            if wd.check(t):
                tripped_at = n
            wd.output_for(n)
            if tripped_at is not None and n - tripped_at + 1 >= fade_done:
                break
        assert tripped_at is not None and not wd.armed
        fade_n = round(0.02 * FS)
        g = (fade_n - fade_done) / fade_n
        applied = np.abs(np.array(wd.out)).max()
        assert applied <= g * AMP.max() + 1e-3, (type(wd).__name__, applied, g)
        # the PC is back: ARM, then its first command, which answers a sample 30 periods old
        # (its corr at the PC's estimate of the fade level, its lead-1 rows long past)
        seq = n - 30
        wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 0, t, seq=seq, rot=ROT, lead=1)
        wd.command(*_corr(seq, g), 0, 0, t, seq=seq, rot=ROT, lead=1,
                   ahead=np.array([_corr(seq + 1 + j, g) for j in range(4)]))
        assert wd.armed
        peaks = []
        for k in range(1, 9):                   # the board alone until the PC's rows land
            wd.check((n + k) / FS)
            peaks.append(np.abs(np.array(wd.output_for(n + k))).max())
        full = AMP.max()
        worst = max(peaks)
        assert worst <= g * full * 1.05 + 2e-3, (
            f"{type(wd).__name__}: re-armed {fade_done} periods into the fade (gain {g:.3f}): "
            f"the continuation reached {worst:.3f} V, the full correction is {full:.3f} V and "
            f"the faded level {g * full:.3f} V")
        if g > 0.2:                             # and it does continue (not a cut to zero)
            assert worst >= 0.8 * g * full, (type(wd).__name__, worst, g * full)


def test_an_arm_that_lands_alone_in_a_period_keeps_the_rotation():
    """Over CAN the daemon's ARM (``Driver.arm()``: zero correction, rot NaN) and the command
    after it are two frames; a board period can fall between them.  The ARM must not take the
    board's rot away: the period it lands in held the faded value (rot unknown), and the
    continuation after it ran from two equal values -- out of phase with the rotor until the
    PC's rows landed (0.87 V on the 1x sensor over CAN after a 50 ms stall, against 0.2 V)."""
    fade_done = 17
    for wd in _boards():
        n = 0
        wd.command(*_corr(0), P.CMD_ARM, 0, 0.0, seq=0, rot=ROT, lead=1)
        for n in range(1, 200):
            wd.command(*_corr(n), 0, 0, n / FS, seq=n, rot=ROT, lead=1)
            wd.check(n / FS)
            wd.output_for(n)
        tripped_at = None
        while tripped_at is None or n - tripped_at + 1 < fade_done:
            n += 1
            if wd.check(n / FS):
                tripped_at = n
            wd.output_for(n)
        g = (round(0.02 * FS) - fade_done) / round(0.02 * FS)
        # the ARM alone (seq: the newest sample the PC read, 8 periods back), one period, then
        # the command (late: its rows past), then the board alone
        wd.command(0.0, 0.0, 0.0, 0.0, P.CMD_ARM, 0, n / FS, seq=n - 8, rot=math.nan, lead=1)
        n += 1
        wd.check(n / FS)
        wd.output_for(n)
        seq = n - 9
        wd.command(*_corr(seq, g), 0, 0, n / FS, seq=seq, rot=ROT, lead=1)
        worst = 0.0
        for k in range(1, 7):
            wd.check((n + k) / FS)
            o = np.array(wd.output_for(n + k))
            worst = max(worst, float(np.abs(o - _corr(n + k, g)).max()))
        assert worst < 0.02 * AMP.max(), (
            f"{type(wd).__name__}: after an ARM alone in a period, the continuation is off the "
            f"faded correction by {worst:.3f} V (the faded amplitude {g * AMP.max():.3f} V)")
