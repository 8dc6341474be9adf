"""``ambctl reset`` on an axis with a correction on the rotor: the correction fades out over
the axis' ``fade_s`` (weights frozen), then the weights are zeroed and the faults cleared, then
it fades back in and re-converges -- never a step of the whole correction (zeroing the weights
at once kicked the rotor).  ``ambd --sim`` in real time (lockstep runs ~20x faster than the
supervisor can record), measured from the daemon's own full-rate record: the 1x correction
amplitude per revolution.  The record must be complete (its sidecar says so) for the figures."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from bench._procs import AmbdProc

from daemon.ambctl_client import Client
from lms_core.measure import sync_amplitude
from recfile import read_record

#: ``realtime``: ambd in real time, its record asserted complete (no missing tick): never
#: beside another test (``make test`` runs these one at a time)
pytestmark = [pytest.mark.needs_jit, pytest.mark.slow, pytest.mark.realtime, pytest.mark.timeout(600)]

FS = 2000.0
FADE_S = 0.05          # the bank's default fade_s (lms_core.bank DEFAULT_SETTINGS)


def _wait(pred, timeout, what, d):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if d.proc.poll() is not None:
            raise AssertionError(f"ambd exited {d.proc.returncode} waiting for {what}: "
                                 f"{d.log_path.read_text()[-2000:]}")
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"no {what} after {timeout} s")


def _per_rev(c, axis):
    """The correction's 1x amplitude (V) over consecutive windows of one revolution (at the
    record's median speed), with the row each window ends at."""
    n = int(round(FS / (np.nanmedian(c["rpm"]) / 60.0)))
    x, ang = c[f"correction_{axis}"], c["angle"]
    ends = np.arange(n, x.size + 1, n)
    amp = np.array([sync_amplitude(x[i - n:i], ang[i - n:i], 1)[0] for i in ends])
    return ends, amp


def test_a_reset_of_a_locked_axis_fades_out_clears_and_fades_back_in(tmp_path):
    d = AmbdProc(tmp_path, "ambd", "sim", seconds=600.0, enable_at=0.5)
    try:
        d.wait_ready()
        ctl = Client(d.sock, timeout=60.0)   # a loaded host starves the supervisor
        try:
            _wait(lambda: all(ctl.call("status")["axes"][a]["state"] == "locked"
                              for a in ("1x", "1y", "2x", "2y")), 300, "every axis locked", d)
            rec = str(tmp_path / "reset.csv")
            ctl.call("record", action="start", path=rec)
            _wait(lambda: ctl.call("record", action="status")["rows"] >= 0.2 * FS, 120,
                  "0.2 s recorded", d)
            ctl.call("reset", axes=["1x"])
            n0 = ctl.call("record", action="status")["rows"]
            _wait(lambda: ctl.call("record", action="status")["rows"] >= n0 + 3.0 * FS, 120,
                  "3 s recorded after the reset", d)
            ctl.call("record", action="stop")
        finally:
            ctl.close()
        d.proc.terminate()
        d.finish(timeout=180)
    finally:
        d.close()
    r = read_record(rec, require_sidecar=True)
    side = r.sidecar["metadata"] if "metadata" in r.sidecar else r.sidecar
    assert side["missing_ticks"] == 0 and side["gaps"] == 0, side
    c = r.columns
    ends, amp = _per_rev(c, "1x")
    before = np.median(amp[ends < 0.2 * FS])
    assert before > 0.05, f"no correction on 1x before the reset: {before:.4f} V"
    # zeroed: the correction comes back from (near) nothing ...
    low = int(np.argmin(amp))
    assert amp[low] < 0.05 * before, (amp[low], before)
    # ... but never as a step: from one revolution to the next it falls by at most what the
    # fade_s ramp allows over a revolution (5 ms of 50 ms at 12,000 rpm: 10 %), with margin;
    # zeroing the weights at once was a fall of the whole amplitude in one revolution
    rev_s = np.median(np.diff(ends)) / FS
    drop = np.max(-np.diff(amp[: low + 1])) / before
    assert drop <= 2.0 * rev_s / FADE_S + 0.05, (drop, rev_s)
    # the fade-out took about fade_s, not less
    start = np.flatnonzero(amp[: low + 1] > 0.9 * before)[-1]
    assert (ends[low] - ends[start]) / FS >= 0.7 * FADE_S, (ends[low] - ends[start]) / FS
    # and it re-converged: back to the correction it had within the 3 s after
    assert np.max(amp[low:]) > 0.8 * before, (np.max(amp[low:]), before)
    # and no axis faulted (the others adapt to what 1x's fade does to the rotor -- bearing 2's
    # correction moved from ~1 mV to ~0.5 V and back here -- but nothing trips)
    for a in ("1x", "1y", "2x", "2y"):
        assert np.nanmax(c[f"fault_{a}"]) == 0, (a, np.unique(c[f"fault_{a}"]))
