"""Issue 12 item 3 through the daemon in real time: a mass shed at 12,000 rpm, ``ambd --driver
serial`` against ``amb-hil serve --inject mass_shed@...`` over a pty, measured from the daemon's
own full-rate record (``bench/_shed_rt.py`` runs it and computes the figures; the bench table
``bench/bench_envelope.py`` ``_shed_rt_section`` prints the same).

Target (issue 12): back to 20 dB of the new uncontrolled runout within 0.3 s, no fault, no guard
trip; a re-convergence event on every axis at the shed.  Measured on the shared machine: the
loaded chain (periods with neither a fresh command nor a prediction at the board, a link hold)
kicks the rotor now and then, which the detector may take for an event and, once, the growth
guard for growth (1.7 s before a shed); those are asserted to be the chain's, not ignored.  With one busy process per core beside each run
(conftest ``cpu_noise``).  The time bound is widened on a loaded machine only as far as its
chain allows (``T20_SLACK_S`` and the unbridged periods): the balance figure itself (20 dB of
the new runout, held to the end of the record) is asserted as is.

Case here: the paper imbalance with a 90° step, the one that touches down (both planes of a
bearing can ride the backup bearing; the suite's time: a run is a minute); the bench table
(``bench/bench_envelope.py`` ``_shed_rt_section``) runs all six.  It was not the case here from
b001bd0: since the per-plane lift-off (987c941) and measured on the window the record's noise
allows (0.05 s for it, the offline table's; ``bench/_shed_rt.py`` ``choose_window``) it took
0.15-0.19 s in seven runs but 0.40 s in an eighth: bearing 1 pressed in both planes for 330 ms
while the contact-direction LMS drove 1x and 2x to the clamp, opposite (+1.5 and −1.5 V; 2x's
optimum ~0).  A late PC reproduced that offline (``tests/unit/hil_sim/test_shed_late_pc.py``),
and a pressed plane's weights now stay on one imbalance's family W = r·W₀ (docs/lms.md, "After
a mass shed"): 0.11, 0.11, 0.14 and 0.11 s in four real-time runs of ``bench/_shed_rt.py``'s
code with busy processes beside.  The natural imbalance's cases (the 0.2 s windows their noise
floor needs) are in the bench table and ``tests/unit/bench/test_shed_figures.py``.  A daemon
that comes up too late for the bench's shed runs once more with a later one
(``run_shed_in_time``).
"""

from __future__ import annotations

import math

import pytest
from bench._shed_rt import AXES, TARGET_S, run_shed_in_time, shed_figures

pytestmark = [pytest.mark.realtime, pytest.mark.needs_jit, pytest.mark.slow, pytest.mark.timeout(900)]

#: the target is 0.3 s; 0.1 s of slack on the time, none on the level, plus the time the loaded
#: machine's chain spent unbridged after the shed (periods with neither a fresh command nor a
#: prediction, flag 32 in the record: the board held the correction, the balancer could not act;
#: measured: 0 to 0.6 s of the 1.2 s after the shed, with a CI run and other work beside it)
T20_SLACK_S = 0.1


#: the shed in the suite's run: 25 s of board time, not the bench table's T_SHED (45 s, where
#: a late start fails its row): ambd up with a locked tach 6.4-33.1 s after the bench's ready
#: line on the shared machine, 58 s once (docs/lms.md); a later start raises LateStart and the
#: run goes again with the shed later (the same figures).  45 s was 20 s of waiting every run.
T_SHED_SUITE = 25.0


#: one case in the suite (each run is ~30 s of board time): the paper imbalance's 90° step, with
#: its touchdown (module docstring); the bench table (``bench/bench_envelope.py``
#: ``_shed_rt_section``) runs all six
@pytest.mark.parametrize("imbalance,factor,phase_deg", [("paper", 1.0, 90.0)])
def test_mass_shed_through_the_daemon_in_real_time(tmp_path, cpu_noise, imbalance, factor, phase_deg):
    # ambd may come up after the bench's scheduled shed (a loaded host: 99.8 s to a locked tach
    # once, 6-33 s usually): a timing bound, widened once -- the shed later, same figures
    run = run_shed_in_time(tmp_path, imbalance, factor, phase_deg, t_shed=T_SHED_SUITE)
    # the run is usable: the daemon's record is complete (a supervisor that fell behind loses
    # telemetry: 36,457 records in one run on the shared machine; the figures need every row)
    lost = run["final"].get("loop", {}).get("telemetry_lost")
    assert lost == 0, f"the run is not usable: {lost} telemetry records lost"
    f = shed_figures(run)
    print(f"{imbalance} x{factor:g} {phase_deg:g} deg: {f}")
    # one bench's samples, the LMS on well before the shed and converged at
    # it (the 0.2 s window that ends at the shed at or below the 20 dB limit; the loaded chain
    # kicked the rotor to 1.4 µm for 0.2 s half a second before a shed once: f["floor_um"])
    assert f["seq_restarts"] == 0, f
    assert f["on_before_shed_s"] >= 1.0, f
    assert all(math.isfinite(x) and x > 0 for x in f["before_um"]), f
    assert all(a <= b for a, b in zip(f["at_shed_um"], f["lim_um"])), f
    # no fault, no guard trip from the shed on (none in any row, none at the end); a fault
    # before it is the loaded chain's (issue 10's territory), reported in f["fault_codes"]
    assert f["fault_codes_after"] == [], f
    assert f["faults_final"] == {a: None for a in AXES}, f
    # detected: an event on every axis within 10 ms of the shed, shown as the state; any other
    # event must follow the chain's own trouble (unbridged or held-safe periods in the 0.2 s
    # before it: a late command's kick), never a quiet rotor
    assert f["events_at_shed"] == 4, f
    assert f["reconverging_rows"] > 0, f
    assert all(rows > 0 for _, rows in f["other_events"]), f
    # back to 20 dB of the new runout (the balance figure: not widened), in time
    assert f["t20"] <= TARGET_S + T20_SLACK_S + f["unbridged_after_s"], f
