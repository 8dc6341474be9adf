"""Test helpers shared by the firmware conformance tests (tests/unit/firmware/test_firmware_*.py):
the float32 tolerance, a decoded record and its comparison, the counters both boards must agree on."""

from __future__ import annotations

import numpy as np

from drivers import protocol as P


# float32 rounding, propagated: the outputs of both boards agree within this (V); the largest
# difference seen is printed by the randomized tests
TOL_V = 1e-4


def _rec():
    return np.zeros(P.COMMAND_REC_LEN)


def _same_rec(a, b) -> bool:
    return bool(np.array_equal(a, b, equal_nan=True))


_COUNTERS = ("armed", "tripped", "fading", "trips", "trip_fades", "periods_fresh",
             "periods_bridged", "periods_unbridged", "extrapolated", "late_periods", "cmd_seq",
             "lead")
