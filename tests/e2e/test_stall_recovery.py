"""A PC that stops longer than the board's watchdog (issue 10): the board fades the correction
out at the watchdog, and the daemon brings it back without a kick and without a fault.

The real daemon on the embedded rig (``ambd --sim``, whose board model holds every sample in
its FIFO while the loop process is stopped), balancing all four axes; once converged, its
hard-loop process is SIGSTOPped for 100 ms (twice the 50 ms watchdog: the board's predictions
and continuation run out, it trips and fades to zero), and for 50 ms (the stall ends as the
board trips, mid-fade).  Judged on issue 10's target for the 100 ms stall -- back to >= 100x
within 1 s, no latched fault -- and, for the 50 ms one, no fault either (re-arming mid-fade at
zero or at full output kicked the rotor past the 145 um guard), and once for 400 ms: a freeze of
the whole host, such as a VM's vCPU descheduled (seen here: a 344 ms wake latency of the
SCHED_FIFO loop and a 125 ms late bench in the same second).  On the embedded rig that is the
same thing: the board catches up every period it owed at once.  The loop wakes to ~800 samples
that show the board tripped, with its one ARM in flight for all of them; before the fix the bank
faded back in and adapted on them, wound up to the clamp and kicked the rotor past the guard
(``displacement_limit`` on all four axes; tests/unit/daemon/test_rearm_backlog.py).  The same
targets.  With one busy process per core beside it (conftest ``cpu_noise``).
"""

from __future__ import annotations

import os
import signal
import time

import pytest
from bench._figures import AXES
from bench._procs import AmbdProc

STALLS_MS = (100, 100, 50, 50, 400)
SETTLE_S = 2.5              # after the enable, before the first stall
GAP_S = 1.2                 # between stalls (recovery is judged within 1 s of each)
RECOVERED = 100.0           # the target: >= 100x within 1 s of a 100 ms stall


def _att(st: dict) -> float | None:
    db = [st["axes"][a]["attenuation_db"] for a in AXES]
    return None if any(x is None for x in db) else 10 ** (min(db) / 20)


def _stall(pid: int, ms: float) -> tuple[float, float]:
    t0 = time.monotonic()
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(ms * 1e-3)
    finally:
        os.kill(pid, signal.SIGCONT)
    return t0, time.monotonic()


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.needs_jit
def test_a_stall_past_the_watchdog_fades_out_and_comes_back_without_a_fault(tmp_path, cpu_noise):
    # the stalls come out of the run's time: each is followed by a whole second of polls
    seconds = 0.5 + SETTLE_S + len(STALLS_MS) * GAP_S + sum(STALLS_MS) * 1e-3 + 0.5
    d = AmbdProc(tmp_path, "ambd", "sim", seconds=seconds, enable_at=0.5)
    try:
        d.wait_ready(poll_period_s=0.02)
        t_ready = time.monotonic()
        pid = d.loop_pid()
        assert pid, "the loop's pid is neither in status nor in the log"
        time.sleep(max(0.0, t_ready + 0.5 + SETTLE_S - time.monotonic()))
        stalls = []
        for ms in STALLS_MS:
            stalls.append((ms, *_stall(pid, ms)))
            time.sleep(max(0.0, stalls[-1][2] + GAP_S - time.monotonic()))
        summary = d.finish(timeout=seconds + 120)
    finally:
        d.close()
    obs = d.poller.obs
    faults = [e for e in d.events() if e.get("event") == "axis_fault"]
    assert not faults, f"axis faults after stalls of {STALLS_MS} ms: {faults}"
    assert summary["loop"]["samples_lost"] == 0, summary["loop"]
    report = []
    for ms, t0, t1 in stalls:
        after = [(t - t1, _att(st)) for t, st in obs if t1 <= t < t1 + 1.0]
        assert after, f"no status polls in the second after the {ms} ms stall"
        # recovered: from some poll on, every poll of the rest of that second is >= 100x
        rec = next((dt for i, (dt, a) in enumerate(after)
                    if all(b is not None and b >= RECOVERED for _, b in after[i:])), None)
        report.append((ms, rec, min((a for _, a in after if a is not None), default=None)))
    for ms, rec, low in report:
        assert rec is not None, (f"{ms} ms stall: not back to >= {RECOVERED:.0f}x within 1 s "
                                 f"(lowest {low}); all stalls (ms, recovered after s, lowest x): "
                                 f"{report}")
    # the board really did trip on the 100 ms stalls (else this test proves nothing)
    assert summary["loop"]["board_rearms"] >= 4, summary["loop"]   # the first ARM, one per 100 / 400 ms stall
