"""Issue 12 item 4: crossing the critical speeds on a run-up and a coast-down at ±1,000 rpm/s.

Why: on main the run-up 1,000 -> 30,000 rpm kept only 20.7 dB just past the first rigid-body
critical (pitch, 45.7 Hz = 2,742 rpm; bounce 74.3 Hz = 4,458 rpm).  The cause was the tach,
not the canceller: on the ramp its innovation gate took the loop's own lag for a speed step and
restarted it with acc = 0, 13 times from 1,000 to 5,000 rpm, each restart an angle error of up
to 9° (|1 − e^{j9°}| is −16 dB) and a revolution of fade in the bank.  Then, with
``converge_s`` > 0, the 1× weight is carried along the ramp as ω² (``bank_sync._ramp_feedforward``):
the displacement-mode optimum is the bearing force that balances me·ω², whatever the rotor
dynamics (docs/lms.md, "Crossing the critical speeds").

The closed-loop checks use the parts of the issue's ramps that cross both criticals (the plant
is linear in the imbalance; the full 1k <-> 30k runs are in bench_envelope).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lms_core import bank as B
from lms_core.bank_sync import _ramp_feedforward
from lms_core import tach

FS = 2000.0


def _ramp_edges(rpm0, ramp_rpm_s, seconds, fs=FS):
    """Exact time-stamped tach edges of a constant-acceleration ramp: (level, age, count, angle, rpm)."""
    n = int(seconds * fs)
    t = np.arange(n) / fs
    w0 = 2 * math.pi * rpm0 / 60.0
    a = 2 * math.pi * ramp_rpm_s / 60.0
    theta = w0 * t + 0.5 * a * t * t
    turns = np.floor(theta / (2 * math.pi))
    # time of the latest edge (theta = 2πk) before each sample
    k = turns
    te = np.where(k > 0, (-w0 + np.sqrt(w0 * w0 + 2 * a * 2 * math.pi * k)) / a if a else 2 * math.pi * k / w0, 0.0)
    age = t - te
    level = np.where((theta % (2 * math.pi)) < math.pi, 5.0, 0.0)
    return level, age, k % 65536, theta % (2 * math.pi), (w0 + a * t) * 60 / (2 * math.pi)


def test_tach_tracks_a_ramp_without_taking_its_lag_for_a_step():
    """1,000 -> 5,000 rpm at 1,000 rpm/s, exact edges: re-acquisitions only in the first second
    (the first lock has no acceleration yet: two, at 0.56 and 0.60 s), then the angle within
    0.5° and the speed within 0.1 %.  On main: 13 re-acquisitions up to 4.9 s, the angle off by
    up to 9°, the speed by up to 80 rpm."""
    level, age, cnt, ang, rpm = _ramp_edges(1000.0, 1000.0, 4.0)
    r = tach.track(level, FS, edge_age=age, edge_count=cnt)
    imp = np.flatnonzero(np.diff(r["state"] == tach.TACH_IMPLAUSIBLE) > 0)
    assert imp.size <= 2 and np.all(imp < FS), imp / FS
    s = slice(int(1.0 * FS), None)
    assert np.all(r["state"][s] == tach.TACH_LOCKED)
    err = np.degrees(np.angle(np.exp(1j * (r["angle"][s] - ang[s]))))
    assert np.max(np.abs(err)) < 0.5, np.max(np.abs(err))
    assert np.max(np.abs(r["rpm"][s] - rpm[s]) / rpm[s]) < 1e-3


def test_tach_coast_down_also_tracks():
    level, age, cnt, ang, rpm = _ramp_edges(7000.0, -1000.0, 5.0)
    r = tach.track(level, FS, edge_age=age, edge_count=cnt)
    s = slice(int(1.0 * FS), None)
    assert np.all(r["state"][s] == tach.TACH_LOCKED)
    err = np.degrees(np.angle(np.exp(1j * (r["angle"][s] - ang[s]))))
    assert np.max(np.abs(err)) < 0.5, np.max(np.abs(err))


def test_ramp_feedforward_scales_the_weight_as_omega_squared():
    """Unit (runs without the JIT): over a whole ramp the product of the per-tick factors is
    (ω1/ω0)² to first order in the step; an implausible factor (a tach transient) is refused."""
    m = np.zeros(2)
    m[0], m[1] = 0.3, -0.4
    w0 = 2 * math.pi * 3000 / 60.0
    a = 2 * math.pi * 1000 / 60.0
    dt = 1.0 / FS
    w = w0
    for _ in range(2000):                       # 1 s: 3,000 -> 4,000 rpm
        _ramp_feedforward(m, 0, w, a, dt)
        w += a * dt
    g = (w / w0) ** 2
    assert m[0] == pytest.approx(0.3 * g, rel=2e-3) and m[1] == pytest.approx(-0.4 * g, rel=2e-3)
    m[:] = (1.0, 1.0)
    assert _ramp_feedforward(m, 0, 10.0, 1e5, dt) == 1.0 and m[0] == 1.0     # refused
    assert _ramp_feedforward(m, 0, 0.0, 10.0, dt) == 1.0                     # no speed
    assert _ramp_feedforward(m, 0, 100.0, math.nan, dt) == 1.0


@pytest.mark.needs_jit
@pytest.mark.slow
def test_run_up_across_both_criticals_keeps_30_db():
    """Natural imbalance, 1,000 -> 5,500 rpm at 1,000 rpm/s, sync with converge_s 0.2 on all
    four axes from 0.5 s: every 0.2 s window from 2 s on (3,000 rpm, just past the first
    critical; through the second) where the uncontrolled 1× amplitude is >= 1 µm is >= 30 dB
    below the PIDs-only run (true displacement), no fault.  On main: 20.5 dB at 3,200 rpm
    (raw μ 0.01: 20.6 dB)."""
    from hil_sim.critical_runup import crossing

    c = crossing(rpm0=1000.0, rpm1=5500.0, ramp=1000.0, converge_s=0.2)
    assert c.faults == [None] * 4, c.faults
    rpms = [w[1] for w in c.windows]
    assert min(rpms) <= 3201.0 and max(rpms) >= 5000.0 and len(c.windows) >= 40
    assert c.worst[4] >= 30.0, c.worst


@pytest.mark.needs_jit
@pytest.mark.slow
def test_coast_down_across_both_criticals_without_noise_keeps_30_db():
    """The crossing itself, without sensor noise: 7,000 -> 2,000 rpm at −1,000 rpm/s, every
    window >= 30 dB (measured: 35.8 dB at 2,800 rpm; 47-52 dB over the whole 30,000 -> 1,000 rpm
    coast-down at the schedule's full step, before the locked axis's quieter one; on main ~20 dB).  With the noise the windows of 1.2-1.3 µm uncontrolled are the
    weights' noise floor (the sensor's 0.4 µm rms): the test below."""
    from hil_sim.critical_runup import crossing

    c = crossing(rpm0=7000.0, rpm1=2000.0, ramp=1000.0, converge_s=0.2, noise=False)
    assert c.faults == [None] * 4, c.faults
    rpms = [w[1] for w in c.windows]
    assert min(rpms) <= 2601.0 and max(rpms) >= 4599.0
    assert c.worst[4] >= 30.0, c.worst


@pytest.mark.needs_jit
@pytest.mark.slow
def test_coast_down_across_both_criticals_keeps_30_db():
    """With the sensor noise: the windows of 1.2-1.3 µm uncontrolled are the weights' noise
    floor (28.1 dB at 2,400 rpm at the schedule's full step); the locked axis's quieter step
    (``bank.LOCKED_MU``) brings them over 30 dB."""
    from hil_sim.critical_runup import crossing

    c = crossing(rpm0=7000.0, rpm1=2000.0, ramp=1000.0, converge_s=0.2)
    assert c.faults == [None] * 4, c.faults
    assert c.worst[4] >= 30.0, c.worst
