"""The FakePlant the driver tests share (tests/unit/drivers/test_driver_*.py)."""

from __future__ import annotations

from drivers import sample as S
from tests import _fakes


def FakePlant(fs=2000.0):
    """tests._fakes.FakePlant with the PID-off bit of 1x set: the plant's own bit must survive."""
    return _fakes.FakePlant(fs, flags=S.FLAG_PID_OFF_1X)
