"""After a board watchdog trip the loop brings the correction back in over 0.2 s
(``_HardLoop.REARM_FADE_S``), and the predictions it sends must say the same (issue 10).

A loop that works through a backlog after a stall answers samples the board has long passed: its
near rows are stale when they land, and the board plays the far rows (lead H - 3, 38 at the
default 20 ms horizon) of the commands before.  Those rows must carry the gain the bank will
really have in their period.  When the 0.2 s rise was a clamp the loop put on the bank's state
each tick, the far rows still assumed the bank's own 50 ms rise (+0.38 by a lead of 38): over
CAN after a 50 ms bench stall the board went from 0 to 45 % of the correction at once, and the
rotor past the 145 µm displacement guard.

The real ``_HardLoop.update`` (built with real shared-memory blocks and a driver that is never
called) on the deterministic toy plant of tests/_bank_stream: converged and frozen, then a run
of samples that show the board tripped, then armed again.  Every row the bank computed from the
first sample that shows the board armed again, at lead 1 and at the far lead, must equal the output the bank really
wrote that many ticks later (weights frozen, constant speed: exact to rounding).
"""

from __future__ import annotations

import math

import numpy as np

import _bank_stream as T
from daemon import shm
from daemon.config import build_config
from daemon.hardloop import _HardLoop
from daemon.loop import param_layout
from drivers import sample as S
from lms_core import bank as B

FS = 2000.0
RPM = 11873.0
HORIZON = 41                   # the daemon's: horizon_ms 20 at 2 kHz, + 1 (daemon/loop.py)


class _NoDriver:
    def __getattr__(self, name):
        raise AssertionError(f"the driver was called ({name}): update() must not touch it")


def _loop(bank):
    cfg = build_config({"fs": FS})
    n_set = B.N_SETTINGS
    roff, plen = param_layout(n_set)
    pbuf = np.zeros(plen)
    params = shm.ParamBlock(plen)
    ring = shm.TelemetryRing(64)
    status = shm.LoopStatus()
    settings = pbuf[:roff].reshape(4, n_set)
    resets = pbuf[roff:roff + 4]
    loop = _HardLoop(cfg, _NoDriver(), bank, params, pbuf, settings, resets, resets.copy(), ring,
                     status, (B.ST_STATE, B.ST_FAULT, B.ST_DISP_RUNOUT_V, B.ST_WEIGHT_NORM),
                     (0, 0, 0))
    return loop, (params, ring, status)


def toy_bank():
    """The bank on the toy path at the daemon's horizon: sync canceller, sine reference, 1×,
    μ 0.01, all four axes on; returns it and its settings (to change and ``apply`` again)."""
    bank = B.Bank(fs=FS, path=T.toy_path())
    bank.set_horizon(HORIZON)
    s = np.tile(B.DEFAULT_SETTINGS, (4, 1))
    s[:, B.SET_ENABLE] = 1.0
    s[:, B.SET_ALGORITHM] = B.ALGO_SYNC
    s[:, B.SET_REFERENCE] = B.REF_SINE
    s[:, B.SET_HARMONICS] = 1.0
    s[:, B.SET_MU] = 0.01
    bank.apply(s)
    return bank, s


def toy_sample(row, k: int, prev, tripped: bool) -> np.ndarray:
    """Fill ``row`` with sample ``k`` of the toy plant (tests/_bank_stream: 0.35 V of 1× runout
    at RPM on four axes, the two-tap path over ``prev``, the outputs the board applied in the two
    periods before) and the board's watchdog flags; returns the sensor volts."""
    f = RPM / 60.0
    theta = 2 * math.pi * f * k / FS + 0.3
    v = 0.35 * np.cos(theta + np.array([0.0, 1.0, 2.0, 3.0])) + T.H[0] * prev[0] + T.H[1] * prev[1]
    row[S.SEQ] = k + 1
    row[S.T] = (k + 1) / FS
    row[S.SENSOR:S.SENSOR + 4] = v
    row[S.CONTROL:S.CONTROL + 4] = T.KC * v + prev[0]
    frac = (theta / (2 * math.pi)) % 1.0
    row[S.TACH] = 5.0 if frac < 0.5 else 0.0
    row[S.TACH_EDGES] = math.floor(theta / (2 * math.pi)) % 65536
    row[S.TACH_EDGE_AGE] = frac / f
    row[S.FLAGS] = S.FLAG_WATCHDOG_TRIPPED if tripped else S.FLAG_WATCHDOG_ARMED
    return v


def test_rows_after_a_trip_carry_the_gain_the_bank_really_has_in_their_period():
    bank, s = toy_bank()
    loop, segs = _loop(bank)
    try:
        freeze, trip_at, tripped_n, total = 1200, 1400, 30, 2400
        row = S.new_sample()
        prev = np.zeros((2, 4))
        outs = np.zeros((total, 4))
        aheads = np.zeros((total, 4, 4))
        leads = np.zeros(total)
        for k in range(total):
            if k == freeze:
                s[:, B.SET_MU] = 0.0          # the weights exactly fixed from here on
                bank.apply(s)
            tripped = trip_at <= k < trip_at + tripped_n
            toy_sample(row, k, prev, tripped)
            loop.update(row)
            out = bank.out
            prev[1] = prev[0]
            prev[0] = out
            outs[k] = out
            aheads[k] = bank.ahead
            leads[k] = bank.lead[0]
        assert np.abs(outs[freeze:trip_at]).max() > 0.1, "no correction to predict"
        # the re-arm: down to the board's fade (30 tripped samples of a 40-period fade: 25 %),
        # then back to full at the 0.2 s rate (REARM_FADE_S), not the bank's 50 ms one
        full = np.abs(outs[freeze:trip_at]).max()
        env = np.array([np.abs(outs[k:k + 10]).max() for k in range(trip_at, total - 10)]) / full
        low_at = int(np.argmin(env))
        assert 0.15 < env[low_at] < 0.3, env[low_at]
        back = int(np.argmax(env[low_at:] > 0.99))
        slow = (0.99 - env[low_at]) * _HardLoop.REARM_FADE_S * FS
        assert 0.9 * slow <= back <= 1.1 * slow + 10, (back, slow)
        far = HORIZON - 3
        for lead in (far, 1):
            worst, n = 0.0, 0
            # from the first sample that shows the board armed again (rows made while it shows
            # the trip are dropped: its ARM empties the queue, and each tripped sample lowers
            # the cap to the fade's next position)
            for k in range(trip_at + tripped_n, total - lead - 3):
                if leads[k] != lead:
                    continue
                for j in range(4):
                    worst = max(worst, float(np.abs(aheads[k, j] - outs[k + lead + j]).max()))
                    n += 1
            assert n >= 4 * 300, (lead, n)
            assert worst < 1e-9, (f"rows at lead {lead} after the trip off by {worst:.3f} V from "
                                  "what the bank wrote in their periods")
    finally:
        for seg in segs:
            seg.close()
            seg.unlink()
