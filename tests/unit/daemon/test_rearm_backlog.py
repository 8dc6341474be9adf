"""A backlog of tripped samples worked through with our ARM in flight must not wind the bank up
(issue 10: a freeze of the whole host).

When the whole host stops for ~350 ms (a VM's vCPU descheduled, seen here as a 344 ms wake
latency of the SCHED_FIFO loop and a 125 ms late bench in the same second), the board's watchdog
trips and fades its outputs to zero, and the loop wakes to ~700 samples that all show the board
tripped.  It sends one ARM at the first of them (``_HardLoop.REARM_NS``: no other for 20 ms of
wall time) and works through the rest in a few ms.  Those samples were made before the ARM
landed: the board's output in their periods was its own (zero), not the bank's.  Before the fix
the bank's fade cap rose through them at the 0.2 s re-arm rate (400 samples), reached full gain,
and the bank adapted on the uncorrected runout: it wound up to the 1.5 V clamp, and the command
that went out with the ARM kicked the rotor past the 145 µm guard (``ambd --sim``, the loop
SIGSTOPped 350 ms: ``displacement_limit`` on all four axes).

The real ``_HardLoop.update`` / ``write`` on the deterministic toy plant of tests/_bank_stream:
converged, then a burst of tripped samples in which the plant sees the board's faded output
(zero), the ARM sent at the first, then the board armed again and playing the bank's output.
"""

from __future__ import annotations

import time

import numpy as np

from daemon.hardloop import _HardLoop
from drivers import sample as S
from lms_core import bank as B
from test_rearm_predictions import FS, _loop, toy_bank, toy_sample


class _Driver:
    """Counts the ARMs and the commands the loop sends; sends nothing."""

    def __init__(self):
        self.arms = 0
        self.writes = 0

    def arm(self):
        self.arms += 1

    def write(self, *a, **k):
        self.writes += 1


def test_tripped_backlog_with_the_arm_in_flight_neither_adapts_nor_fades_in(monkeypatch):
    # the whole backlog inside one ARM's in-flight window, however fast this machine runs it
    monkeypatch.setattr(_HardLoop, "REARM_NS", 60_000_000_000)
    bank, _ = toy_bank()
    loop, segs = _loop(bank)
    drv = _Driver()
    loop.drv = drv
    try:
        trip_at, tripped_n, total = 1600, 700, 3600
        row = S.new_sample()
        prev = np.zeros((2, 4))
        outs = np.zeros((total, 4))
        sens = np.zeros((total, 4))
        wnorm = np.zeros((total, 4))
        for k in range(total):
            tripped = trip_at <= k < trip_at + tripped_n
            v = toy_sample(row, k, prev, tripped)
            if k == trip_at:
                # the loop wakes with the board already at the end of the backlog (its clock, as
                # the loop reads it from the earliest arrival)
                loop.anchor = time.monotonic_ns() - int((trip_at + tripped_n + 1) / FS * 1e9)
            loop.update(row)
            if k == trip_at:
                loop.write(k + 1)          # the ARM goes out with the first command after the trip
            out = bank.out.copy()
            applied = np.zeros(4) if tripped else out     # a tripped board plays its own zero
            prev[1] = prev[0]
            prev[0] = applied
            outs[k] = out
            sens[k] = v
            wnorm[k] = bank.status[:, B.ST_WEIGHT_NORM]
        assert drv.arms == 1, drv.arms
        full = np.abs(outs[trip_at - 200:trip_at]).max()
        assert full > 0.1, "no correction before the trip"
        settled = np.abs(sens[trip_at - 200:trip_at]).max()
        # the tripped samples (all but the first few, which lower the cap) were the board's:
        # the bank neither adapted on them nor faded back in on them
        burst = slice(trip_at + 5, trip_at + tripped_n)
        drift = np.abs(wnorm[burst] - wnorm[trip_at + 5]).max()
        assert drift < 1e-12, f"the weights moved by {drift:.3g} on samples of a tripped board"
        peak = np.abs(outs[burst]).max() / full
        assert peak < 0.01, (f"the bank faded back in to {peak:.0%} of its correction on samples "
                             "of a tripped board")
        # once the board shows armed: back in over REARM_FADE_S, no wind-up, converged again
        after = slice(trip_at + tripped_n, total)
        assert np.abs(outs[after]).max() < 1.05 * full, (np.abs(outs[after]).max(), full)
        env = np.array([np.abs(outs[k:k + 10]).max() for k in range(trip_at + tripped_n, total - 10)])
        back = int(np.argmax(env > 0.99 * full))
        slow = _HardLoop.REARM_FADE_S * FS
        assert 0.8 * slow <= back <= 1.2 * slow + 10, (back, slow)
        assert np.abs(sens[total - 200:]).max() < 2.0 * settled + 1e-3, (
            np.abs(sens[total - 200:]).max(), settled)
    finally:
        for seg in segs:
            seg.close()
            seg.unlink()
